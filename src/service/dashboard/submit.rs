//! `/submit`: a spec as fields (a preset map and the common knobs) or as
//! raw JSON. A bad spec comes back with the server's validation error next
//! to the field it names. Works without JavaScript.

use std::collections::HashMap;
use std::sync::Arc;

use axum::extract::State as AxState;
use axum::response::{Html, IntoResponse, Redirect, Response};
use maud::{Markup, html};
use serde_json::{Map, Value};

use super::{Live, page};
use crate::service::app::App;
use crate::service::auth::Identity;
use crate::service::error::ServiceError;

const DEFAULT_SPEC: &str =
    "{\n  \"name\": \"my experiment\",\n  \"map\": \"thesis-6x6\",\n  \"agents\": 1,\n  \"runs\": 4\n}";

/// Form inputs, named by their JSON path in the spec. `choices` makes a select.
struct Field {
    path: &'static str,
    label: &'static str,
    choices: &'static [&'static str],
    number: bool,
}

const FIELDS: &[Field] = &[
    Field { path: "name", label: "name", choices: &[], number: false },
    Field { path: "map", label: "map", choices: &["thesis-3x3", "thesis-6x6", "thesis-8x8"], number: false },
    Field { path: "agents", label: "agents", choices: &[], number: true },
    Field {
        path: "reward",
        label: "reward scheme",
        choices: &["", "local", "global", "combined", "difference"],
        number: false,
    },
    Field { path: "beta", label: "β (discount)", choices: &[], number: true },
    Field { path: "hidden", label: "hidden nodes", choices: &[], number: true },
    Field { path: "steps_per_estimate", label: "steps per estimate", choices: &[], number: true },
    Field { path: "runs", label: "runs", choices: &[], number: true },
    Field { path: "seed", label: "seed", choices: &[], number: true },
    Field {
        path: "baseline",
        label: "baseline",
        choices: &["", "none", "previous", "current", "filtered", "per_step", "per_step_per_team", "critic"],
        number: false,
    },
    Field { path: "sensor_window", label: "sensor window radius", choices: &[], number: true },
    Field {
        path: "optimizer.method",
        label: "optimizer",
        choices: &["", "conjpomdp", "adam", "olpomdp", "ppo"],
        number: false,
    },
    Field { path: "optimizer.learning_rate", label: "learning rate (Adam, OLPOMDP, PPO)", choices: &[], number: true },
    Field { path: "optimizer.rollouts", label: "rollouts per estimate", choices: &[], number: true },
    Field { path: "optimizer.max_updates", label: "max policy updates", choices: &[], number: true },
    Field { path: "policy_channel", label: "policy channel", choices: &[], number: false },
];

/// The spec the fields describe: blank fields are left to the defaults; a
/// number that does not parse is passed on as text, so the validator names it.
fn spec_from_fields(form: &HashMap<String, String>) -> String {
    let mut spec = Map::new();
    for f in FIELDS {
        let Some(raw) = form.get(f.path).map(|v| v.trim()).filter(|v| !v.is_empty()) else { continue };
        let value = if f.number {
            serde_json::from_str::<serde_json::Number>(raw).map_or_else(|_| Value::String(raw.into()), Value::Number)
        } else {
            Value::String(raw.into())
        };
        match f.path.split_once('.') {
            Some((outer, inner)) => {
                if let Value::Object(o) = spec.entry(outer).or_insert_with(|| Value::Object(Map::new())) {
                    o.insert(inner.into(), value);
                }
            }
            None => {
                spec.insert(f.path.into(), value);
            }
        }
    }
    Value::Object(spec).to_string()
}

fn error_text(error: &ServiceError) -> (String, String) {
    let field = match error {
        ServiceError::InvalidArgument { field, .. } => field.clone(),
        _ => String::new(),
    };
    (field, error.to_string())
}

/// One field's row: its input (empty when the form came as JSON) and,
/// if the error names it, the error next to it.
fn field_row(f: &Field, value: &str, note: Option<&str>) -> Markup {
    html! {
        tr {
            td.l { label { (f.label) } }
            td.l {
                @if f.choices.is_empty() {
                    input name=(f.path) value=(value) size="24";
                } @else {
                    select name=(f.path) {
                        @for c in f.choices {
                            option value=(c) selected[*c == value] { @if c.is_empty() { "default" } @else { (c) } }
                        }
                    }
                }
            }
            td.l {
                @if let Some(message) = note { span.error id={ "error-" (f.path) } { (message) } }
            }
        }
    }
}

fn submit_page(form: &HashMap<String, String>, error: Option<&ServiceError>, csrf: &Markup) -> Markup {
    let (bad_field, message) = error.map(error_text).unwrap_or_default();
    let from_json = form.contains_key("spec");
    // The error goes next to its field when the fields were sent and one
    // of them is named, else under the JSON.
    let placed = !from_json && error.is_some() && FIELDS.iter().any(|f| f.path == bad_field);
    let json = form.get("spec").map_or(DEFAULT_SPEC, String::as_str);
    html! {
        h1 { "Submit an experiment" }
        @if error.is_some() { p.error #error data-field=(bad_field) { (message) } }
        h2 { "With fields" }
        form #fields-form method="post" action="/submit" {
            table {
                (csrf)
                @for f in FIELDS {
                    @let value = if from_json { "" } else { form.get(f.path).map_or("", String::as_str) };
                    @let note = (placed && bad_field == f.path).then_some(message.as_str());
                    (field_row(f, value, note))
                }
            }
            p { button #submit-fields { "submit" } " (blank fields take the defaults)" }
        }
        h2 { "As JSON" }
        form #json-form method="post" action="/submit" {
            p {
                "Every field of the spec: see the README or " a href="/openapi.json" { "the API" }
                ". Maps: thesis-3x3, thesis-6x6, thesis-8x8, or {\"rows\": [\"#..\", ...]}."
            }
            (csrf)
            textarea name="spec" rows="14" cols="70" { (json) }
            @if error.is_some() && !placed { p.error #error-json data-field=(bad_field) { (message) } }
            p { button #submit-json { "submit" } }
        }
    }
}

/// `GET /submit`.
#[utoipa::path(get, path = "/submit", tag = "dashboard", operation_id = "page_submit", responses((status = 200, description = "An HTML page", content_type = "text/html", body = String)))]
pub async fn submit_form(
    AxState(app): AxState<Arc<App>>,
    axum::Extension(identity): axum::Extension<Identity>,
) -> Html<String> {
    page("submit", Live::No, submit_page(&HashMap::new(), None, &super::csrf_field(&app, &identity)))
}

/// `POST /submit`: a `spec` (JSON) or the fields. On success to the new
/// experiment's page; on a bad spec the form again with the error (400).
#[utoipa::path(post, path = "/submit", tag = "dashboard", operation_id = "form_submit", request_body(content = inline(Object), content_type = "application/x-www-form-urlencoded", description = "The form's fields, with `csrf`"), responses((status = 303, description = "To the new experiment"), (status = 200, description = "The form again, with the error", content_type = "text/html", body = String)))]
pub async fn submit(
    AxState(app): AxState<Arc<App>>,
    axum::Extension(identity): axum::Extension<Identity>,
    axum::Form(form): axum::Form<HashMap<String, String>>,
) -> Response {
    let body = match form.get("spec") {
        Some(spec) => spec.clone(),
        None => spec_from_fields(&form),
    };
    match app.submit(&identity, &body, None).await {
        Ok((row, _)) => Redirect::to(&format!("/experiments/{}", row.id)).into_response(),
        Err(e @ ServiceError::InvalidArgument { .. }) => (
            axum::http::StatusCode::BAD_REQUEST,
            page("submit", Live::No, submit_page(&form, Some(&e), &super::csrf_field(&app, &identity))),
        )
            .into_response(),
        Err(e) => e.into_response(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every select offers exactly the values the spec's JSON Schema allows
    /// (after the blank that leaves the field out), so the form cannot fall
    /// behind the enums.
    #[test]
    fn selects_offer_every_value_the_schema_allows() {
        let schema: serde_json::Value =
            serde_json::from_str(include_str!("../../../schema/experiment-spec.schema.json")).unwrap();
        for (path, def) in [("baseline", "Baseline"), ("reward", "RewardScheme"), ("optimizer.method", "Method")] {
            let field = FIELDS.iter().find(|f| f.path == path).unwrap();
            let allowed: Vec<&str> =
                schema["$defs"][def]["enum"].as_array().unwrap().iter().filter_map(|v| v.as_str()).collect();
            assert_eq!(field.choices, [&[""][..], &allowed].concat(), "{path}");
        }
    }

    #[test]
    fn fields_become_a_spec_with_blank_ones_left_out() {
        let form: HashMap<String, String> = [
            ("name", "a"),
            ("map", "thesis-3x3"),
            ("agents", "2"),
            ("beta", ""),
            ("runs", "x"),
            ("optimizer.max_updates", "50"),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
        let spec: Value = serde_json::from_str(&spec_from_fields(&form)).unwrap();
        assert_eq!(
            spec,
            serde_json::json!({"name": "a", "map": "thesis-3x3", "agents": 2, "runs": "x", "optimizer": {"max_updates": 50}})
        );
    }
}
