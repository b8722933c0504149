//! Validation: an [`ExperimentSpec`] as users wrote it, checked field by
//! field and resolved into an [`Experiment`] with every default filled in
//! (the thesis's settings on its maps, the same pattern elsewhere).

use std::fmt;

use serde_json::Value;

use super::*;
use crate::engine::generate::{Bombarded, MAX_GENERATED_SIDE};
use crate::engine::map::{Map, PRESETS};

fn size_class(map: &Map) -> usize {
    match map.width().max(map.height()) {
        0..=3 => 0,
        4..=6 => 1,
        _ => 2,
    }
}

fn check_range<T: PartialOrd + fmt::Display + Copy>(field: &str, v: T, lo: T, hi: T) -> Result<T, SpecError> {
    if v < lo || v > hi {
        return Err(err(field, v, format!("must be between {lo} and {hi}")));
    }
    Ok(v)
}

fn check_finite(field: &str, v: f64) -> Result<f64, SpecError> {
    if !v.is_finite() {
        return Err(err(field, v, "must be a finite number"));
    }
    Ok(v)
}

fn resolve_map(value: Option<&Value>) -> Result<(MapSource, Map), SpecError> {
    let presets = PRESETS.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(", ");
    match value {
        None | Some(Value::Null) => {
            Err(err("map", "", format!("is required: a preset ({presets}) or {{\"rows\": [...]}}")))
        }
        Some(Value::String(name)) => match Map::preset(name) {
            Some(map) => Ok((MapSource::Preset(name.clone()), map)),
            None => Err(err("map", format!("{name:?}"), format!("unknown preset; known: {presets}"))),
        },
        Some(Value::Object(obj)) if obj.contains_key("generate") => resolve_generated(obj),
        Some(Value::Object(obj)) => {
            if let Some(key) = obj.keys().find(|k| k.as_str() != "rows") {
                return Err(err(&format!("map.{key}"), "", "unknown field; a map object has \"rows\" or \"generate\""));
            }
            let rows = match obj.get("rows") {
                Some(Value::Array(rows)) => rows,
                _ => {
                    return Err(err("map.rows", "", "must be an array of strings such as \"#..#\""));
                }
            };
            let mut text = Vec::with_capacity(rows.len());
            for (i, row) in rows.iter().enumerate() {
                match row {
                    Value::String(s) => text.push(s.clone()),
                    other => {
                        return Err(err(&format!("map.rows[{i}]"), other, "must be a string of '#' and '.'"));
                    }
                }
            }
            let map = Map::from_rows(&text).map_err(|e| err("map.rows", "", e.to_string()))?;
            Ok((MapSource::Rows { rows: text }, map))
        }
        Some(other) => Err(err("map", other, format!("must be a preset name ({presets}) or {{\"rows\": [...]}}"))),
    }
}

/// `{"generate": {"width", "height", "blobs"?, "blob_radius"?, "seed"?}}`.
fn resolve_generated(obj: &serde_json::Map<String, Value>) -> Result<(MapSource, Map), SpecError> {
    if let Some(key) = obj.keys().find(|k| k.as_str() != "generate") {
        return Err(err(&format!("map.{key}"), "", "unknown field next to \"generate\""));
    }
    let Some(Value::Object(g)) = obj.get("generate") else {
        return Err(err("map.generate", "", "must be an object such as {\"width\": 32, \"height\": 32}"));
    };
    if let Some(key) = g.keys().find(|k| !["width", "height", "blobs", "blob_radius", "seed"].contains(&k.as_str())) {
        return Err(err(
            &format!("map.generate.{key}"),
            "",
            "unknown field; known: width, height, blobs, blob_radius, seed",
        ));
    }
    let int = |name: &str| -> Result<Option<u64>, SpecError> {
        match g.get(name) {
            None | Some(Value::Null) => Ok(None),
            Some(v) => v
                .as_u64()
                .map(Some)
                .ok_or_else(|| err(&format!("map.generate.{name}"), v, "must be a non-negative integer")),
        }
    };
    let side = |name: &str| -> Result<usize, SpecError> {
        let v = int(name)?.ok_or_else(|| err(&format!("map.generate.{name}"), "", "is required"))?;
        check_range(&format!("map.generate.{name}"), v as usize, 2, MAX_GENERATED_SIDE)
    };
    let (width, height) = (side("width")?, side("height")?);
    let blobs = int("blobs")?.map(|b| check_range("map.generate.blobs", b as usize, 1, 200)).transpose()?;
    let radius = int("blob_radius")?.map(|r| check_range("map.generate.blob_radius", r as usize, 1, 16)).transpose()?;
    let spec = Bombarded::with_defaults(width, height, blobs, radius, int("seed")?);
    Ok((MapSource::Generated { generate: spec }, spec.generate()))
}

impl ExperimentSpec {
    /// Parses JSON; type errors and unknown fields name their field.
    pub fn from_json(text: &str) -> Result<ExperimentSpec, SpecError> {
        // serde would accept a struct written as an array; a spec is an object.
        if !text.trim_start().starts_with('{') {
            return Err(err("", "", "the spec must be a JSON object such as {\"map\": \"thesis-6x6\"}"));
        }
        let de = &mut serde_json::Deserializer::from_str(text);
        serde_path_to_error::deserialize(de).map_err(|e| {
            let path = e.path().to_string();
            let inner = e.into_inner();
            let message = inner.to_string();
            // The path names the offending field itself (unknown ones included).
            let field = if path == "." || inner.is_syntax() || inner.is_eof() { String::new() } else { path };
            let rule = if inner.is_syntax() || inner.is_eof() {
                format!("the body is not valid JSON: {message}")
            } else {
                message
            };
            SpecError { field, value: String::new(), rule }
        })
    }

    /// Validates and fills in defaults.
    pub fn resolve(&self) -> Result<Experiment, SpecError> {
        let (map_source, map) = resolve_map(self.map.as_ref())?;
        if let Some(name) = &self.name {
            if name.chars().count() > 200 {
                return Err(err(
                    "name",
                    format!("{} characters", name.chars().count()),
                    "must be at most 200 characters",
                ));
            }
            if name.chars().any(char::is_control) {
                return Err(err("name", format!("{name:?}"), "must not contain control characters"));
            }
        }
        let agents = check_range("agents", self.agents.unwrap_or(1), 1, MAX_AGENTS)?;
        let class = size_class(&map);
        let multi = agents > 1;
        let reward = self.reward.unwrap_or(if multi { RewardScheme::Combined } else { RewardScheme::Local });
        let observe_others =
            self.observe_others.unwrap_or(if multi { ObserveOthers::Relative } else { ObserveOthers::None });
        let beta = check_finite("beta", self.beta.unwrap_or(0.95))?;
        if !(0.0..1.0).contains(&beta) {
            return Err(err("beta", beta, "must be at least 0 and below 1"));
        }
        let default_hidden = if multi { [16, 32, 64][class] } else { [12, 24, 48][class] };
        let hidden = check_range("hidden", self.hidden.unwrap_or(default_hidden), 1, 512)?;
        let sensor_layers = match &self.sensor_layers {
            None => default_layers(&map),
            Some(layers) => {
                if layers.is_empty() || layers.len() > 8 {
                    return Err(err("sensor_layers", format!("{layers:?}"), "must hold 1 to 8 layer lengths"));
                }
                for (i, &l) in layers.iter().enumerate() {
                    check_range(&format!("sensor_layers[{i}]"), l, 1, 64)?;
                }
                layers.clone()
            }
        };
        let sensor_window = check_range("sensor_window", self.sensor_window.unwrap_or(0), 0, 15)?;
        let observe_last_move = self.observe_last_move.unwrap_or(false);
        let observe_nearest_targets = self.observe_nearest_targets.unwrap_or(false);
        let observe_teammate_distances = self.observe_teammate_distances.unwrap_or(false);
        if observe_teammate_distances && !observe_nearest_targets {
            return Err(err(
                "observe_teammate_distances",
                true,
                "needs observe_nearest_targets: the distances are to those targets",
            ));
        }
        let nearest_targets_proximity = self.nearest_targets_proximity.unwrap_or_default();
        if !nearest_targets_proximity.is_inverse_distance() && !observe_nearest_targets {
            return Err(err(
                "nearest_targets_proximity",
                "relative_to_nearest",
                "needs observe_nearest_targets: it scales those inputs",
            ));
        }
        if !nearest_targets_proximity.is_inverse_distance() && observe_teammate_distances {
            return Err(err(
                "nearest_targets_proximity",
                "relative_to_nearest",
                "is not defined with observe_teammate_distances, whose inputs stay 1/d'",
            ));
        }
        let extras = Extras {
            window: sensor_window,
            nearest_targets: observe_nearest_targets,
            nearest_proximity: nearest_targets_proximity,
            teammate_distances: observe_teammate_distances,
            last_move: observe_last_move,
        };
        let default_t = if multi { [100, 200, 400][class] } else { 100 };
        let steps_per_estimate =
            check_range("steps_per_estimate", self.steps_per_estimate.unwrap_or(default_t), 1, 1_000_000)?;
        let rewards = self.rewards.unwrap_or_default();
        for (field, v) in [
            ("rewards.step", rewards.step),
            ("rewards.off_map", rewards.off_map),
            ("rewards.search", rewards.search),
            ("rewards.terminal", rewards.terminal),
            ("rewards.collision", rewards.collision),
        ] {
            check_finite(field, v)?;
            if v.abs() > 1e6 {
                return Err(err(field, v, "must be between -1000000 and 1000000"));
            }
        }
        let opt = self.optimizer.clone().unwrap_or_default();
        let initial_step = check_finite("optimizer.initial_step", opt.initial_step.unwrap_or(0.01))?;
        if initial_step <= 0.0 || initial_step > 1000.0 {
            return Err(err("optimizer.initial_step", initial_step, "must be above 0 and at most 1000"));
        }
        let gradient_tolerance = check_finite("optimizer.gradient_tolerance", opt.gradient_tolerance.unwrap_or(1e-4))?;
        if gradient_tolerance < 0.0 {
            return Err(err("optimizer.gradient_tolerance", gradient_tolerance, "must be at least 0"));
        }
        let max_updates = check_range("optimizer.max_updates", opt.max_updates.unwrap_or(10_000), 1, 1_000_000)?;
        let line_search_tries = check_range("optimizer.line_search_tries", opt.line_search_tries.unwrap_or(4), 1, 30)?;
        let rollouts = check_range("optimizer.rollouts", opt.rollouts.unwrap_or(1), 1, 256)?;
        let train_agents = self.train_agents.clone().unwrap_or_default();
        let map_distribution = self.map_distribution.map(|d| d.resolve()).transpose()?;
        let method = opt.method.unwrap_or_default();
        if method == Method::Olpomdp {
            // The online form has no batch to pool and no estimate to subtract
            // an after-the-fact baseline from.
            if rollouts > 1 {
                return Err(err("optimizer.rollouts", rollouts, "must be 1 with optimizer.method \"olpomdp\""));
            }
            if let Some(b) = self.baseline.filter(|b| b.is_after_the_fact()) {
                return Err(err(
                    "baseline",
                    serde_json::to_value(b).ok().and_then(|v| v.as_str().map(String::from)).unwrap_or_default(),
                    "must be none, previous or filtered with optimizer.method \"olpomdp\"",
                ));
            }
            if self.episodes == Some(EpisodeMode::NonRepeating) {
                return Err(err("episodes", "non_repeating", "must be repeating with optimizer.method \"olpomdp\""));
            }
        }
        if self.baseline == Some(Baseline::Critic) && method != Method::Ppo {
            return Err(err("baseline", "critic", "needs optimizer.method \"ppo\", whose epochs fit the critic"));
        }
        if !train_agents.is_empty() {
            if train_agents.len() > 8 {
                return Err(err("train_agents", format!("{train_agents:?}"), "must hold at most 8 team sizes"));
            }
            for (i, &n) in train_agents.iter().enumerate() {
                check_range(&format!("train_agents[{i}]"), n, 1, MAX_AGENTS)?;
            }
            if observe_others == ObserveOthers::Relative {
                return Err(err(
                    "train_agents",
                    format!("{train_agents:?}"),
                    "needs observe_others \"density\" or \"none\": with \"relative\" the inputs change with the team size",
                ));
            }
            if map.cells() > MAX_TRAIN_AGENTS_CELLS {
                return Err(err(
                    "train_agents",
                    format!("{train_agents:?}"),
                    format!(
                        "is available on maps of at most {MAX_TRAIN_AGENTS_CELLS} cells (each team size builds its own sensor tables)"
                    ),
                ));
            }
            // OLPOMDP's segments take the team sizes in turn instead.
            if rollouts < train_agents.len() && method != Method::Olpomdp {
                return Err(err(
                    "optimizer.rollouts",
                    rollouts,
                    format!(
                        "must be at least the number of train_agents ({}): one rollout per team size",
                        train_agents.len()
                    ),
                ));
            }
        }
        let learning_rate = check_finite("optimizer.learning_rate", opt.learning_rate.unwrap_or(0.01))?;
        if learning_rate <= 0.0 || learning_rate > 10.0 {
            return Err(err("optimizer.learning_rate", learning_rate, "must be above 0 and at most 10"));
        }
        if let Some(e) = opt.entropy {
            let c = check_finite("optimizer.entropy.coefficient", e.coefficient)?;
            if !(0.0..=10.0).contains(&c) {
                return Err(err("optimizer.entropy.coefficient", c, "must be at least 0 and at most 10"));
            }
            if let Some(n) = e.anneal_updates {
                check_range("optimizer.entropy.anneal_updates", n, 1, 1_000_000)?;
            }
            let f = check_finite("optimizer.entropy.final_coefficient", e.final_coefficient)?;
            if !(-10.0..=10.0).contains(&f) {
                return Err(err("optimizer.entropy.final_coefficient", f, "must be between -10 and 10"));
            }
            if f != 0.0 && e.anneal_updates.is_none() {
                return Err(err(
                    "optimizer.entropy.final_coefficient",
                    f,
                    "needs optimizer.entropy.anneal_updates (the schedule it ends)",
                ));
            }
        }
        let ppo = match (method, opt.ppo) {
            (Method::Ppo, spec) => {
                let spec = spec.unwrap_or_default();
                let d = PpoSettings::default();
                let epochs = check_range("optimizer.ppo.epochs", spec.epochs.unwrap_or(d.epochs), 1, 64)?;
                let minibatches =
                    check_range("optimizer.ppo.minibatches", spec.minibatches.unwrap_or(d.minibatches), 1, 64)?;
                if minibatches > steps_per_estimate {
                    return Err(err(
                        "optimizer.ppo.minibatches",
                        minibatches,
                        format!("must be at most steps_per_estimate ({steps_per_estimate}): each needs rows"),
                    ));
                }
                let clip = check_finite("optimizer.ppo.clip", spec.clip.unwrap_or(d.clip))?;
                if clip <= 0.0 || clip >= 1.0 {
                    return Err(err("optimizer.ppo.clip", clip, "must be above 0 and below 1"));
                }
                let final_learning_rate = match spec.final_learning_rate {
                    None => None,
                    Some(r) => {
                        let r = check_finite("optimizer.ppo.final_learning_rate", r)?;
                        if !(0.0..=10.0).contains(&r) {
                            return Err(err(
                                "optimizer.ppo.final_learning_rate",
                                r,
                                "must be at least 0 and at most 10",
                            ));
                        }
                        Some(r)
                    }
                };
                let imitation_updates = spec.imitation_updates.unwrap_or(0);
                if imitation_updates > max_updates {
                    return Err(err(
                        "optimizer.ppo.imitation_updates",
                        imitation_updates,
                        format!("must be at most optimizer.max_updates ({max_updates})"),
                    ));
                }
                Some(PpoSettings { epochs, minibatches, clip, final_learning_rate, imitation_updates })
            }
            (_, Some(_)) => {
                return Err(err("optimizer.ppo", "{…}", "is only read with optimizer.method \"ppo\""));
            }
            (_, None) => None,
        };
        let reward_convergence = match opt.reward_convergence {
            None => multi.then_some(RewardConvergence { window: 500, tolerance: 0.01 }),
            Some(rc) => rc,
        };
        if let Some(rc) = reward_convergence {
            check_range("optimizer.reward_convergence.window", rc.window, 1, 100_000)?;
            let tol = check_finite("optimizer.reward_convergence.tolerance", rc.tolerance)?;
            if tol < 0.0 {
                return Err(err("optimizer.reward_convergence.tolerance", tol, "must be at least 0"));
            }
        }
        let runs = check_range("runs", self.runs.unwrap_or(10), 1, 100)?;
        let evaluation_episodes =
            check_range("evaluation_episodes", self.evaluation_episodes.unwrap_or(1000), 1, 100_000)?;
        // The cap must suit every map the policy is evaluated on.
        let largest_cells = map_distribution.map_or(0, |d| d.width * d.height).max(map.cells());
        let max_episode_steps =
            check_range("max_episode_steps", self.max_episode_steps.unwrap_or(32 * largest_cells), 1, 1_000_000)?;
        // Every rollout may hold the largest team trained on.
        let largest_team = train_agents.iter().copied().max().unwrap_or(agents).max(agents);
        let record_bytes = crate::engine::cost::record_bytes(
            steps_per_estimate,
            largest_team,
            observation_len(sensor_layers.len(), observe_others, agents, extras),
            hidden,
            rollouts,
            method == Method::Ppo,
        );
        if record_bytes > MAX_RECORD_BYTES {
            return Err(err(
                "steps_per_estimate",
                steps_per_estimate,
                format!(
                    "with {agents} agent(s), {hidden} hidden nodes and {rollouts} rollout(s) one estimate would hold {} MiB; at most {} MiB is allowed",
                    record_bytes >> 20,
                    MAX_RECORD_BYTES >> 20
                ),
            ));
        }
        let held_out_episodes = map_distribution.map_or(0, |d| d.held_out_maps * d.held_out_episodes);
        let evaluation_steps =
            (evaluation_episodes + held_out_episodes).saturating_mul(max_episode_steps).saturating_mul(agents);
        if evaluation_steps > MAX_EVALUATION_AGENT_STEPS {
            return Err(err(
                "max_episode_steps",
                max_episode_steps,
                format!(
                    "(evaluation_episodes + held-out episodes) x max_episode_steps x agents may reach {evaluation_steps} agent-steps; at most {MAX_EVALUATION_AGENT_STEPS}"
                ),
            ));
        }
        let initial_weight_range = check_finite("initial_weight_range", self.initial_weight_range.unwrap_or(0.1))?;
        let max_wall_seconds = match self.max_wall_seconds {
            None => None,
            Some(v) => {
                let v = check_finite("max_wall_seconds", v)?;
                if !(1.0..=MAX_WALL_SECONDS).contains(&v) {
                    return Err(err(
                        "max_wall_seconds",
                        v,
                        format!("must be between 1 and {MAX_WALL_SECONDS} (30 days)"),
                    ));
                }
                Some(v)
            }
        };
        if initial_weight_range <= 0.0 || initial_weight_range > 10.0 {
            return Err(err("initial_weight_range", initial_weight_range, "must be above 0 and at most 10"));
        }
        Ok(Experiment {
            name: self.name.clone(),
            map: map_source,
            agents,
            reward,
            observe_others,
            beta,
            hidden,
            sensor_layers,
            sensor_window,
            observe_last_move,
            observe_nearest_targets,
            nearest_targets_proximity,
            observe_teammate_distances,
            train_agents,
            map_distribution,
            steps_per_estimate,
            episodes: self.episodes.unwrap_or(EpisodeMode::Repeating),
            baseline: self.baseline.unwrap_or(Baseline::None),
            rewards,
            optimizer: OptimizerSettings {
                method,
                rollouts,
                learning_rate,
                initial_step,
                gradient_tolerance,
                max_updates,
                line_search_tries,
                reward_convergence,
                entropy: opt.entropy,
                ppo,
            },
            runs,
            seed: self.seed.unwrap_or(1),
            evaluation_episodes,
            max_episode_steps,
            initial_weight_range,
            max_wall_seconds,
        })
    }
}
