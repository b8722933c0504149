//! Every validation rule of the experiment spec, with its message.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use sweep::engine::spec::{Experiment, SpecError};

fn rejects(json: &str) -> SpecError {
    match Experiment::from_json(json) {
        Ok(_) => panic!("accepted {json}"),
        Err(e) => e,
    }
}

#[test]
fn minimal_spec_takes_thesis_defaults() {
    let one = Experiment::from_json(r##"{"map": "thesis-6x6"}"##).expect("valid");
    assert_eq!((one.hidden, one.steps_per_estimate, one.sensor_layers.clone()), (24, 100, vec![1, 2, 2]));
    assert_eq!((one.beta, one.optimizer.initial_step, one.optimizer.gradient_tolerance), (0.95, 0.01, 1e-4));
    assert_eq!((one.optimizer.max_updates, one.runs, one.evaluation_episodes), (10_000, 10, 1000));
    let two = Experiment::from_json(r##"{"map": "thesis-8x8", "agents": 2}"##).expect("valid");
    assert_eq!((two.hidden, two.steps_per_estimate), (64, 400));
    let two_small = Experiment::from_json(r##"{"map": "thesis-3x3", "agents": 2}"##).expect("valid");
    assert_eq!((two_small.hidden, two_small.steps_per_estimate), (16, 100));
    // The resolved experiment is itself a valid spec that resolves to itself.
    let text = serde_json::to_string(&two).expect("serialise");
    assert_eq!(Experiment::from_json(&text).expect("round trip"), two);
    // Options left off stay out of the JSON, so stored experiments keep their bytes.
    assert!(!text.contains("observe_last_move"), "{text}");
    let memory = Experiment::from_json(r##"{"map": "thesis-6x6", "observe_last_move": true}"##).expect("valid");
    assert_eq!(memory.shape().inputs, one.shape().inputs + 4);
    assert_eq!(memory.problem().sensor.input_len(), memory.shape().inputs);
    let text = serde_json::to_string(&memory).expect("serialise");
    assert_eq!(Experiment::from_json(&text).expect("round trip"), memory);
    assert!(!text.contains("observe_nearest_targets"), "{text}");
    let nearest =
        Experiment::from_json(r##"{"map": "thesis-6x6", "observe_nearest_targets": true, "observe_last_move": true}"##)
            .expect("valid");
    assert_eq!(nearest.shape().inputs, memory.shape().inputs + 4);
    assert_eq!(nearest.problem().sensor.input_len(), nearest.shape().inputs);
    let text = serde_json::to_string(&nearest).expect("serialise");
    assert_eq!(Experiment::from_json(&text).expect("round trip"), nearest);
    assert!(!text.contains("observe_teammate_distances"), "{text}");
    let teammates = Experiment::from_json(
        r##"{"map": "thesis-6x6", "agents": 2, "observe_nearest_targets": true, "observe_teammate_distances": true}"##,
    )
    .expect("valid");
    let plain = Experiment::from_json(r##"{"map": "thesis-6x6", "agents": 2, "observe_nearest_targets": true}"##)
        .expect("valid");
    assert_eq!(teammates.shape().inputs, plain.shape().inputs + 4);
    assert_eq!(teammates.problem().sensor.input_len(), teammates.shape().inputs);
    let text = serde_json::to_string(&teammates).expect("serialise");
    assert_eq!(Experiment::from_json(&text).expect("round trip"), teammates);
    // The default scaling stays out of the JSON; the other one round-trips
    // and keeps the input count.
    assert!(!text.contains("nearest_targets_proximity"), "{text}");
    let relative = Experiment::from_json(
        r##"{"map": "thesis-6x6", "agents": 2, "observe_nearest_targets": true, "nearest_targets_proximity": "relative_to_nearest"}"##,
    )
    .expect("valid");
    assert_eq!(relative.shape().inputs, plain.shape().inputs);
    let text = serde_json::to_string(&relative).expect("serialise");
    assert!(text.contains(r#""nearest_targets_proximity":"relative_to_nearest""#), "{text}");
    assert_eq!(Experiment::from_json(&text).expect("round trip"), relative);
}

#[test]
fn every_rule_names_field_value_and_rule() {
    let cases: &[(&str, &str, &str)] = &[
        (r##"{}"##, "map", "is required"),
        (r##"{"map": "nowhere"}"##, "map", "unknown preset"),
        (r##"{"map": 3}"##, "map", "must be a preset name"),
        (r##"{"map": {"rows": ["#.", ".x"]}}"##, "map.rows", "line 2, column 2"),
        (r##"{"map": {"rows": ["#..", ".#"]}}"##, "map.rows", "line 2: row has 2 cells"),
        (r##"{"map": {"rows": []}}"##, "map.rows", "empty"),
        (r##"{"map": {"rows": ["..", ".."]}}"##, "map.rows", "no target"),
        (r##"{"map": {"rows": [1]}}"##, "map.rows[0]", "must be a string"),
        (r##"{"map": {"rows": ["#."], "cols": 2}}"##, "map.cols", "unknown field"),
        (r##"{"map": {"generate": {"width": 40, "height": 8}}}"##, "map.generate.width", "between 2 and 32"),
        (r##"{"map": {"generate": {"width": 8}}}"##, "map.generate.height", "is required"),
        (r##"{"map": {"generate": {"width": 8, "height": 8, "holes": 1}}}"##, "map.generate.holes", "unknown field"),
        (r##"{"map": {"generate": {"width": 8, "height": 8, "seed": -1}}}"##, "map.generate.seed", "non-negative"),
        (r##"{"map": {"generate": 3}}"##, "map.generate", "must be an object"),
        (r##"{"map": "thesis-3x3", "sensor_window": 16}"##, "sensor_window", "between 0 and 15"),
        (
            r##"{"map": "thesis-3x3", "agents": 2, "observe_teammate_distances": true}"##,
            "observe_teammate_distances",
            "needs observe_nearest_targets",
        ),
        (r##"{"map": "thesis-3x3", "baseline": "critic"}"##, "baseline", "needs optimizer.method \"ppo\""),
        (
            r##"{"map": "thesis-3x3", "nearest_targets_proximity": "relative_to_nearest"}"##,
            "nearest_targets_proximity",
            "needs observe_nearest_targets",
        ),
        (
            r##"{"map": "thesis-3x3", "agents": 2, "observe_nearest_targets": true, "observe_teammate_distances": true, "nearest_targets_proximity": "relative_to_nearest"}"##,
            "nearest_targets_proximity",
            "not defined with observe_teammate_distances",
        ),
        (r##"{"map": "thesis-3x3", "agents": 2, "train_agents": [1, 2]}"##, "train_agents", "needs observe_others"),
        (
            r##"{"map": "thesis-3x3", "observe_others": "density", "train_agents": [1, 2]}"##,
            "optimizer.rollouts",
            "at least the number of train_agents",
        ),
        (
            r##"{"map": "thesis-3x3", "observe_others": "density", "train_agents": [9]}"##,
            "train_agents[0]",
            "between 1 and 8",
        ),
        (r##"{"map": "thesis-3x3", "optimizer": {"method": "sgd"}}"##, "optimizer.method", "unknown variant"),
        (r##"{"map": "thesis-3x3", "optimizer": {"rollouts": 0}}"##, "optimizer.rollouts", "between 1 and 256"),
        (r##"{"map": "thesis-3x3", "optimizer": {"learning_rate": 0}}"##, "optimizer.learning_rate", "above 0"),
        (
            r##"{"map": "thesis-3x3", "optimizer": {"method": "olpomdp", "rollouts": 2}}"##,
            "optimizer.rollouts",
            "must be 1 with optimizer.method \"olpomdp\"",
        ),
        (
            r##"{"map": "thesis-3x3", "baseline": "per_step", "optimizer": {"method": "olpomdp"}}"##,
            "baseline",
            "none, previous or filtered",
        ),
        (
            r##"{"map": "thesis-3x3", "episodes": "non_repeating", "optimizer": {"method": "olpomdp"}}"##,
            "episodes",
            "must be repeating",
        ),
        (r##"{"map": "thesis-3x3", "map_distribution": {"width": 8}}"##, "map_distribution.height", "is required"),
        (
            r##"{"map": "thesis-3x3", "map_distribution": {"width": 40, "height": 8}}"##,
            "map_distribution.width",
            "between 2 and 32",
        ),
        (
            r##"{"map": "thesis-3x3", "map_distribution": {"width": 8, "height": 8, "training_maps": 0}}"##,
            "map_distribution.training_maps",
            "between 1 and 1024",
        ),
        (
            r##"{"map": "thesis-3x3", "map_distribution": {"width": 2, "height": 2, "training_maps": 10, "held_out_maps": 20}}"##,
            "map_distribution.held_out_maps",
            "distinct maps besides its training maps",
        ),
        (
            r##"{"map": "thesis-3x3", "map_distribution": {"width": 4, "height": 4, "shape": "round"}}"##,
            "map_distribution.shape",
            "unknown field",
        ),
        (
            r##"{"map": "thesis-3x3", "optimizer": {"ppo": {"epochs": 2}}}"##,
            "optimizer.ppo",
            "only read with optimizer.method \"ppo\"",
        ),
        (
            r##"{"map": "thesis-3x3", "optimizer": {"method": "ppo", "ppo": {"epochs": 0}}}"##,
            "optimizer.ppo.epochs",
            "between 1 and 64",
        ),
        (
            r##"{"map": "thesis-3x3", "steps_per_estimate": 8, "optimizer": {"method": "ppo", "ppo": {"minibatches": 9}}}"##,
            "optimizer.ppo.minibatches",
            "at most steps_per_estimate (8)",
        ),
        (
            r##"{"map": "thesis-3x3", "optimizer": {"method": "ppo", "ppo": {"clip": 1}}}"##,
            "optimizer.ppo.clip",
            "above 0 and below 1",
        ),
        (
            r##"{"map": "thesis-3x3", "optimizer": {"method": "ppo", "ppo": {"final_learning_rate": -0.1}}}"##,
            "optimizer.ppo.final_learning_rate",
            "at least 0 and at most 10",
        ),
        (
            r##"{"map": "thesis-3x3", "optimizer": {"method": "ppo", "max_updates": 20, "ppo": {"imitation_updates": 21}}}"##,
            "optimizer.ppo.imitation_updates",
            "at most optimizer.max_updates (20)",
        ),
        (
            r##"{"map": "thesis-3x3", "optimizer": {"method": "ppo", "ppo": {"lambda": 1}}}"##,
            "optimizer.ppo.lambda",
            "unknown field",
        ),
        (
            r##"{"map": "thesis-3x3", "optimizer": {"entropy": {"coefficient": -1}}}"##,
            "optimizer.entropy.coefficient",
            "at least 0 and at most 10",
        ),
        (
            r##"{"map": "thesis-3x3", "optimizer": {"entropy": {"coefficient": 1, "anneal_updates": 0}}}"##,
            "optimizer.entropy.anneal_updates",
            "between 1",
        ),
        (
            r##"{"map": "thesis-3x3", "optimizer": {"entropy": {"coefficient": 1, "final_coefficient": -1}}}"##,
            "optimizer.entropy.final_coefficient",
            "needs optimizer.entropy.anneal_updates",
        ),
        (
            r##"{"map": "thesis-3x3", "optimizer": {"entropy": {"coefficient": 1, "anneal_updates": 5, "final_coefficient": -11}}}"##,
            "optimizer.entropy.final_coefficient",
            "between -10 and 10",
        ),
        (
            r##"{"map": "thesis-3x3", "optimizer": {"entropy": {"coefficient": 1, "decay": 2}}}"##,
            "optimizer.entropy.decay",
            "unknown field",
        ),
        (r##"{"map": "thesis-3x3", "agents": 0}"##, "agents", "between 1 and 8"),
        (r##"{"map": "thesis-3x3", "agents": 9}"##, "agents", "between 1 and 8"),
        (r##"{"map": "thesis-3x3", "beta": 1.0}"##, "beta", "below 1"),
        (r##"{"map": "thesis-3x3", "beta": -0.1}"##, "beta", "at least 0"),
        (r##"{"map": "thesis-3x3", "hidden": 0}"##, "hidden", "between 1 and 512"),
        (r##"{"map": "thesis-3x3", "sensor_layers": []}"##, "sensor_layers", "1 to 8"),
        (r##"{"map": "thesis-3x3", "sensor_layers": [1, 0]}"##, "sensor_layers[1]", "between 1 and 64"),
        (r##"{"map": "thesis-3x3", "steps_per_estimate": 0}"##, "steps_per_estimate", "between 1 and 1000000"),
        (r##"{"map": "thesis-3x3", "rewards": {"step": 1e7}}"##, "rewards.step", "between -1000000 and 1000000"),
        (r##"{"map": "thesis-3x3", "optimizer": {"initial_step": 0}}"##, "optimizer.initial_step", "above 0"),
        (
            r##"{"map": "thesis-3x3", "optimizer": {"gradient_tolerance": -1}}"##,
            "optimizer.gradient_tolerance",
            "at least 0",
        ),
        (r##"{"map": "thesis-3x3", "optimizer": {"max_updates": 0}}"##, "optimizer.max_updates", "between 1"),
        (
            r##"{"map": "thesis-3x3", "optimizer": {"line_search_tries": 31}}"##,
            "optimizer.line_search_tries",
            "between 1 and 30",
        ),
        (
            r##"{"map": "thesis-3x3", "optimizer": {"reward_convergence": {"window": 0, "tolerance": 0.1}}}"##,
            "optimizer.reward_convergence.window",
            "between 1",
        ),
        (
            r##"{"map": "thesis-3x3", "optimizer": {"reward_convergence": {"window": 5, "tolerance": -1}}}"##,
            "optimizer.reward_convergence.tolerance",
            "at least 0",
        ),
        (r##"{"map": "thesis-3x3", "runs": 0}"##, "runs", "between 1 and 100"),
        (r##"{"map": "thesis-3x3", "evaluation_episodes": 0}"##, "evaluation_episodes", "between 1"),
        (r##"{"map": "thesis-3x3", "max_episode_steps": 0}"##, "max_episode_steps", "between 1"),
        (r##"{"map": "thesis-3x3", "initial_weight_range": 0}"##, "initial_weight_range", "above 0"),
        (r##"{"map": "thesis-3x3", "name": "a\u0007b"}"##, "name", "control characters"),
        (
            r##"{"map": "thesis-8x8", "agents": 8, "hidden": 512, "steps_per_estimate": 1000000}"##,
            "steps_per_estimate",
            "MiB",
        ),
        (
            r##"{"map": "thesis-8x8", "evaluation_episodes": 100000, "max_episode_steps": 1000000}"##,
            "max_episode_steps",
            "agent-steps",
        ),
        (
            r##"{"map": "thesis-8x8", "agents": 8, "hidden": 512, "steps_per_estimate": 1000000}"##,
            "steps_per_estimate",
            "MiB",
        ),
        (
            r##"{"map": "thesis-8x8", "evaluation_episodes": 100000, "max_episode_steps": 1000000}"##,
            "max_episode_steps",
            "agent-steps",
        ),
        (r##"{"map": "thesis-3x3", "colour": "red"}"##, "colour", "unknown field `colour`"),
        (r##"{"map": "thesis-3x3", "optimizer": {"speed": 1}}"##, "optimizer.speed", "unknown field `speed`"),
        (r##"{"map": "thesis-3x3", "rewards": {"bonus": 1}}"##, "rewards.bonus", "unknown field `bonus`"),
        (r##"{"map": "thesis-3x3", "agents": "two"}"##, "agents", "invalid type"),
        (r##"{"map": "thesis-3x3", "reward": "selfish"}"##, "reward", "unknown variant `selfish`"),
        (r##"{"map": "thesis-3x3", "baseline": "median"}"##, "baseline", "unknown variant"),
        (r##"{"map": "thesis-3x3", "episodes": "forever"}"##, "episodes", "unknown variant"),
        (r##"{"map": "thesis-3x3", "observe_others": "all"}"##, "observe_others", "unknown variant"),
        (r##"{"map": "thesis-3x3", "runs": 2.5}"##, "runs", "invalid type"),
        (r##"{"map": "thesis-3x3", "seed": -1}"##, "seed", "invalid value"),
        (r##"{"map": "thesis-3x3""##, "", "not valid JSON"),
        (r##"[1, 2]"##, "", "must be a JSON object"),
    ];
    for (json, field, rule) in cases {
        let e = rejects(json);
        assert_eq!(e.field, *field, "{json}: {e}");
        assert!(e.to_string().contains(rule), "{json}: message {e:?} lacks {rule:?}");
    }
    let long_name = format!(r##"{{"map": "thesis-3x3", "name": "{}"}}"##, "x".repeat(201));
    assert_eq!(rejects(&long_name).field, "name");
}

#[test]
fn value_is_reported() {
    let e = rejects(r##"{"map": "thesis-3x3", "beta": 1.5}"##);
    assert_eq!(e.value, "1.5");
    assert_eq!(e.to_string(), "beta: must be at least 0 and below 1 (got 1.5)");
}

fn sorted_keys(v: &serde_json::Value) -> Vec<String> {
    let mut keys: Vec<String> = v.as_object().unwrap().keys().cloned().collect();
    keys.sort();
    keys
}

/// The JSON Schema in schema/ (generated from `ExperimentSpec`) lists every
/// field a resolved experiment has, so that a resolved spec can be submitted
/// again as it is.
#[test]
fn json_schema_matches_the_spec() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("schema/experiment-spec.schema.json");
    let schema: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    // Optional fields that serialise only when set are set here.
    let exp = Experiment::from_json(
        r#"{"map": "thesis-3x3", "observe_last_move": true, "max_wall_seconds": 60, "map_distribution": {"width": 8, "height": 8}, "optimizer": {"method": "ppo", "entropy": {"coefficient": 1}}}"#,
    )
    .unwrap();
    let spec_fields = sorted_keys(&schema["$defs"]["Submission"]["properties"]);
    for field in sorted_keys(&serde_json::to_value(&exp).unwrap()) {
        assert!(spec_fields.contains(&field), "{field} is not in the schema");
    }
    let optimizer_fields = sorted_keys(&schema["$defs"]["OptimizerSpec"]["properties"]);
    assert_eq!(optimizer_fields, sorted_keys(&serde_json::to_value(exp.optimizer).unwrap()));
}

/// Generated maps and windows resolve, round-trip, and regenerate the same map.
#[test]
fn generated_maps_and_beyond_specs_resolve() {
    let e = Experiment::from_json(
        r#"{"map": {"generate": {"width": 32, "height": 32, "seed": 4}}, "sensor_window": 3, "optimizer": {"method": "adam", "rollouts": 4}}"#,
    )
    .unwrap();
    let again = Experiment::from_json(&serde_json::to_string(&e).unwrap()).unwrap();
    assert_eq!(e, again);
    assert_eq!(e.map(), again.map());
    assert_eq!((e.map().width(), e.map().height()), (32, 32));
    assert_eq!(e.shape().inputs, 4 * e.sensor_layers.len() + 48);
    assert_eq!(e.problem().sensor.input_len(), e.shape().inputs);
    // A map distribution round-trips with its defaults filled in, and its
    // episode cap suits its maps when they are larger than `map`.
    let d = Experiment::from_json(r#"{"map": "thesis-3x3", "map_distribution": {"width": 8, "height": 8}}"#).unwrap();
    assert_eq!(d, Experiment::from_json(&serde_json::to_string(&d).unwrap()).unwrap());
    let dist = d.map_distribution.unwrap();
    assert_eq!((dist.blobs, dist.blob_radius, dist.seed), (1, 1, 1));
    assert_eq!((dist.training_maps, dist.held_out_maps, dist.held_out_episodes), (256, 100, 100));
    assert_eq!(d.max_episode_steps, 32 * 64);
    // The recommended specs of `sweep reproduce --beyond` are full experiments.
    let full = sweep::studies::beyond::plan(false);
    for p in &full {
        assert_eq!(p.experiment.runs, 10, "{}", p.map);
        assert_eq!(p.experiment.agents, p.agents);
    }
    // Every (map, robots) has a recommended row and an online one.
    for (map, agents) in [
        ("thesis-3x3", 1),
        ("thesis-6x6", 1),
        ("thesis-8x8", 1),
        ("thesis-6x6", 2),
        ("thesis-8x8", 2),
        ("thesis-3x3", 2),
    ] {
        let labels: Vec<&str> = full.iter().filter(|p| p.map == map && p.agents == agents).map(|p| p.label).collect();
        assert_eq!(labels, ["sweep recommended", "sweep online"], "{map} x{agents}");
    }
    // The one-robot online rows keep to the thesis's steps during learning
    // (its policy updates times the steps one update takes here).
    for (map, thesis_steps) in [("thesis-3x3", 260_000), ("thesis-6x6", 1_200_000), ("thesis-8x8", 3_900_000)] {
        let online = full.iter().find(|p| p.map == map && p.agents == 1 && p.label == "sweep online").unwrap();
        let e = &online.experiment;
        assert_eq!(e.estimates_per_update(), 1, "{map}: one estimate per update");
        let steps = e.optimizer.max_updates * (e.steps_per_estimate * e.optimizer.rollouts) as u64;
        assert!(steps <= thesis_steps, "{map}: {steps} steps during learning");
    }
    // The teams table's mixed-team policies: Adam with 1, 2 and 4 robots,
    // the bigger fields' recipe (PPO) and the two-robot one (OLPOMDP) with
    // 1, 2, 4 and 8 (nearest targets).
    for (text, teams, nearest) in [
        (sweep::studies::beyond::MIXED, vec![1, 2, 4], false),
        (sweep::studies::beyond::ANY_TEAM_PPO, vec![1, 2, 4, 8], true),
        (sweep::studies::beyond::ANY_TEAM, vec![1, 2, 4, 8], true),
    ] {
        let e = Experiment::from_json(text).unwrap();
        assert_eq!((e.train_agents.clone(), e.observe_nearest_targets), (teams, nearest), "{:?}", e.name);
    }
    // Its specialists for 4 and 8 robots are the two-robot recipe with that
    // team alone, and the any-team OLPOMDP policy differs from it only in
    // the teams it trains with, the previous move it sees and its hidden
    // layer (a one-robot spec's default, 48 nodes against 64).
    let (map, agents, label, text) = sweep::studies::beyond::RECOMMENDED[10];
    assert_eq!((map, agents, label), ("thesis-8x8", 2, "sweep recommended"));
    let two = Experiment::from_json(text).unwrap();
    for (n, text) in sweep::studies::beyond::SPECIALISTS {
        let mut e = Experiment::from_json(text).unwrap();
        assert_eq!((e.agents, e.runs), (n, 2));
        (e.agents, e.runs, e.name) = (two.agents, two.runs, two.name.clone());
        assert_eq!(e, two, "{n} robots");
    }
    let mut any = Experiment::from_json(sweep::studies::beyond::ANY_TEAM).unwrap();
    assert_eq!((any.hidden, two.hidden), (48, 64));
    (any.agents, any.runs, any.name, any.train_agents, any.observe_last_move, any.hidden) =
        (two.agents, two.runs, two.name.clone(), Vec::new(), false, two.hidden);
    assert_eq!(any, two);
    // The unseen-maps rows train on a distribution and never on the thesis maps.
    for (full, quick) in sweep::studies::unseen::plan(false).iter().zip(sweep::studies::unseen::plan(true)) {
        let d = full.map_distribution.expect("a map distribution");
        // Two robots train twice as long, so that row keeps to 4 runs.
        let runs = if full.agents == 1 { 10 } else { 4 };
        assert_eq!((full.runs, d.held_out_maps), (runs, 100));
        assert!(quick.runs < runs && quick.map_distribution.unwrap().held_out_maps <= 20);
        assert_eq!(full.observe_teammate_distances, full.agents > 1, "teams see their teammates' distances");
        for map in sweep::studies::unseen::THESIS_MAPS {
            assert!(!d.trains_on(&sweep::engine::map::Map::preset(map).unwrap()), "{map}");
        }
    }
    // The bigger-field rows: one policy per field, trained with every team
    // size it is measured with, on maps of its own size.
    let fields = sweep::studies::fields::plan(false);
    let quick_fields = sweep::studies::fields::plan(true);
    assert_eq!(fields.len(), sweep::studies::fields::FIELDS.len());
    for ((side, _), (full, quick)) in sweep::studies::fields::FIELDS.iter().zip(fields.iter().zip(&quick_fields)) {
        let d = full.map_distribution.expect("a map distribution");
        assert_eq!((d.width, d.height, d.held_out_maps), (*side, *side, 100));
        assert_eq!(full.train_agents, sweep::studies::fields::TEAMS.to_vec());
        assert!(full.observe_nearest_targets && full.observe_others == sweep::engine::sensor::ObserveOthers::Density);
        assert_eq!(full.sensor_layers.iter().sum::<usize>(), side - 1, "the rings reach across the field");
        assert!(quick.optimizer.max_updates < full.optimizer.max_updates);
        assert!(quick.runs <= full.runs && quick.map_distribution.unwrap().held_out_maps <= 10);
    }
    // Quick mode shortens the entropy schedule with the run.
    for p in sweep::studies::beyond::plan(true) {
        let o = p.experiment.optimizer;
        if let Some(n) = o.entropy.and_then(|e| e.anneal_updates) {
            assert!(n < o.max_updates, "{} {}: anneal {n} of {}", p.map, p.label, o.max_updates);
        }
    }
    // A relative-observation policy cannot change its team size.
    let rel = Experiment::from_json(r#"{"map": "thesis-3x3", "agents": 2}"#).unwrap();
    let theta = vec![0.0; rel.shape().params()];
    let e = sweep::engine::experiment::evaluate_with_agents(&rel, &theta, 3, 1).unwrap_err();
    assert!(e.to_string().contains("observe_others"), "{e}");
}
