//! Sweeps: one spec with a `sweep` field becomes several experiments.
//!
//! `"sweep": {"grid": {"beta": [0.9, 0.95], "optimizer.learning_rate": [0.01, 0.03]}}`
//! takes every combination (fields in alphabetical order of their paths, the
//! last varying fastest); `"sweep": {"random": {"samples": 6, "seed": 1, "fields":
//! {...}}}` draws each field's value uniformly from its list, per child. Any
//! spec field can be swept, by its dotted path; each child is validated like
//! any spec and named `<name> [field=value, ...]`.

use serde_json::{Map, Value};

use super::rng::Rng;
use super::spec::{Experiment, SpecError};

/// The most children one sweep may have.
pub const MAX_CHILDREN: usize = 64;

fn err(field: &str, value: impl ToString, rule: impl Into<String>) -> SpecError {
    SpecError { field: field.into(), value: value.to_string(), rule: rule.into() }
}

/// One child: its label (`beta=0.9, hidden=24`) and validated experiment.
#[derive(Clone, Debug, PartialEq)]
pub struct Child {
    pub label: String,
    pub experiment: Experiment,
}

/// The fields and their value lists, by path (JSON objects are sorted).
fn fields(obj: &Map<String, Value>, at: &str) -> Result<Vec<(String, Vec<Value>)>, SpecError> {
    if obj.is_empty() {
        return Err(err(at, "{}", "must name at least one field to sweep"));
    }
    obj.iter()
        .map(|(path, values)| match values {
            Value::Array(list) if !list.is_empty() => Ok((path.clone(), list.clone())),
            other => Err(err(&format!("{at}.{path}"), other, "must be a non-empty list of values")),
        })
        .collect()
}

fn set_path(doc: &mut Value, path: &str, value: Value) {
    let mut node = doc;
    let mut parts = path.split('.').peekable();
    while let Some(part) = parts.next() {
        let Value::Object(obj) = node else { return };
        if parts.peek().is_none() {
            obj.insert(part.to_string(), value);
            return;
        }
        node = obj.entry(part.to_string()).or_insert_with(|| Value::Object(Map::new()));
        if !node.is_object() {
            *node = Value::Object(Map::new());
        }
    }
}

/// The children of a spec document holding `sweep` (which is removed from
/// each child); `None` when the document has no `sweep`.
pub fn expand(doc: &Value) -> Result<Option<Vec<Child>>, SpecError> {
    let Some(sweep) = doc.get("sweep") else { return Ok(None) };
    let Value::Object(sweep) = sweep else {
        return Err(err("sweep", sweep, "must be {\"grid\": {...}} or {\"random\": {...}}"));
    };
    let mut base = doc.clone();
    if let Value::Object(b) = &mut base {
        b.remove("sweep");
    }
    let combos: Vec<Vec<(String, Value)>> = match (sweep.get("grid"), sweep.get("random")) {
        (Some(Value::Object(grid)), None) if sweep.len() == 1 => {
            let fields = fields(grid, "sweep.grid")?;
            let total = fields.iter().try_fold(1usize, |n, (_, v)| n.checked_mul(v.len())).unwrap_or(usize::MAX);
            if total > MAX_CHILDREN {
                return Err(err("sweep.grid", total, format!("makes {total} experiments; at most {MAX_CHILDREN}")));
            }
            (0..total)
                .map(|mut k| {
                    let mut combo = vec![(String::new(), Value::Null); fields.len()];
                    for (slot, (path, values)) in fields.iter().enumerate().rev() {
                        combo[slot] = (path.clone(), values[k % values.len()].clone());
                        k /= values.len();
                    }
                    combo
                })
                .collect()
        }
        (None, Some(Value::Object(random))) if sweep.len() == 1 => {
            if let Some(key) = random.keys().find(|k| !["samples", "seed", "fields"].contains(&k.as_str())) {
                return Err(err(&format!("sweep.random.{key}"), "", "unknown field; known: samples, seed, fields"));
            }
            let samples = match random.get("samples") {
                Some(Value::Number(n)) if n.as_u64().is_some_and(|s| (1..=MAX_CHILDREN as u64).contains(&s)) => {
                    n.as_u64().unwrap_or(1) as usize
                }
                other => {
                    return Err(err(
                        "sweep.random.samples",
                        other.map_or("missing".into(), Value::to_string),
                        format!("must be an integer between 1 and {MAX_CHILDREN}"),
                    ));
                }
            };
            let seed = match random.get("seed") {
                None => 1,
                Some(v) => v.as_u64().ok_or_else(|| err("sweep.random.seed", v, "must be a non-negative integer"))?,
            };
            let fields = match random.get("fields") {
                Some(Value::Object(f)) => fields(f, "sweep.random.fields")?,
                other => {
                    let shown = other.map_or("missing".into(), Value::to_string);
                    return Err(err("sweep.random.fields", shown, "must be an object of field: [values]"));
                }
            };
            let mut rng = Rng::new(seed, 9);
            (0..samples)
                .map(|_| {
                    fields
                        .iter()
                        .map(|(path, values)| (path.clone(), values[rng.below(values.len() as u32) as usize].clone()))
                        .collect()
                })
                .collect()
        }
        _ => {
            return Err(err("sweep", Value::Object(sweep.clone()), "must hold exactly one of \"grid\" or \"random\""));
        }
    };
    let name = doc.get("name").and_then(Value::as_str).unwrap_or("sweep").to_string();
    let mut children = Vec::with_capacity(combos.len());
    for combo in combos {
        let label = combo.iter().map(|(p, v)| format!("{p}={v}")).collect::<Vec<_>>().join(", ");
        let mut child = base.clone();
        for (path, value) in &combo {
            set_path(&mut child, path, value.clone());
        }
        set_path(&mut child, "name", Value::String(format!("{name} [{label}]")));
        let experiment = Experiment::from_json(&child.to_string()).map_err(|e| {
            let path = e.field.clone();
            err(&format!("sweep ({path})"), &e.value, format!("the child [{label}] is invalid: {e}"))
        })?;
        children.push(Child { label, experiment });
    }
    Ok(Some(children))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn doc(text: &str) -> Value {
        serde_json::from_str(text).expect("test JSON")
    }

    #[test]
    fn grid_takes_every_combination_last_field_fastest() {
        let d = doc(
            r#"{"name": "s", "map": "thesis-3x3", "sweep": {"grid": {"beta": [0.9, 0.95], "optimizer.learning_rate": [0.01, 0.02, 0.03]}}}"#,
        );
        let children = expand(&d).expect("valid").expect("a sweep");
        assert_eq!(children.len(), 6);
        assert_eq!(children[1].label, "beta=0.9, optimizer.learning_rate=0.02");
        assert_eq!(children[1].experiment.optimizer.learning_rate, 0.02);
        assert_eq!(children[5].experiment.beta, 0.95);
        assert_eq!(children[0].experiment.name.as_deref(), Some("s [beta=0.9, optimizer.learning_rate=0.01]"));
        assert!(expand(&doc(r#"{"map": "thesis-3x3"}"#)).expect("valid").is_none());
    }

    #[test]
    fn random_is_seeded_and_children_are_validated() {
        let text = r#"{"map": "thesis-3x3", "sweep": {"random": {"samples": 5, "seed": 3, "fields": {"hidden": [4, 8, 16, 32]}}}}"#;
        let a = expand(&doc(text)).expect("valid").expect("a sweep");
        assert_eq!(a, expand(&doc(text)).expect("valid").expect("a sweep"));
        assert_eq!(a.len(), 5);
        let bad = expand(&doc(r#"{"map": "thesis-3x3", "sweep": {"grid": {"beta": [0.5, 1.5]}}}"#)).unwrap_err();
        assert_eq!(bad.field, "sweep (beta)");
        assert!(bad.to_string().contains("[beta=1.5]"), "{bad}");
        for (text, field) in [
            (r#"{"map": "thesis-3x3", "sweep": {"grid": {}}}"#, "sweep.grid"),
            (r#"{"map": "thesis-3x3", "sweep": {"grid": {"beta": 0.5}}}"#, "sweep.grid.beta"),
            (r#"{"map": "thesis-3x3", "sweep": {"grid": {"hidden": [1,2,3,4,5,6,7,8,9]}, "random": {}}}"#, "sweep"),
            (
                r#"{"map": "thesis-3x3", "sweep": {"random": {"samples": 0, "fields": {"beta": [0.5]}}}}"#,
                "sweep.random.samples",
            ),
            (
                r#"{"map": "thesis-3x3", "sweep": {"grid": {"seed": [1,2,3,4,5,6,7,8,9], "hidden": [1,2,3,4,5,6,7,8]}}}"#,
                "sweep.grid",
            ),
        ] {
            assert_eq!(expand(&doc(text)).unwrap_err().field, field, "{text}");
        }
    }
}
