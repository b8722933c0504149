//! The `sweep` binary: one JSON document on stdout with `--json`, clear
//! errors, and the shipped example specs.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::Command;

use sweep::engine::spec::Experiment;

fn sweep(args: &[&str]) -> (bool, String, String) {
    let out =
        Command::new(env!("CARGO_BIN_EXE_sweep")).args(args).env("SWEEP_THREADS", "2").output().expect("run sweep");
    (out.status.success(), String::from_utf8_lossy(&out.stdout).into(), String::from_utf8_lossy(&out.stderr).into())
}

fn json(args: &[&str]) -> serde_json::Value {
    let (ok, stdout, stderr) = sweep(args);
    assert!(ok, "sweep {args:?} failed: {stderr}");
    serde_json::from_str(&stdout)
        .unwrap_or_else(|e| panic!("stdout of {args:?} is not one JSON document ({e}): {stdout}"))
}

#[test]
fn optimal_prints_the_thesis_numbers() {
    for (map, agents, want) in [
        ("thesis-3x3", "1", 28.0 / 9.0),
        ("thesis-6x6", "1", 544.0 / 36.0),
        ("thesis-8x8", "1", 20.125),
        ("thesis-3x3", "2", 154.0 / 81.0),
        ("thesis-6x6", "2", 9809.0 / 1296.0),
    ] {
        let doc = json(&["optimal", "--map", map, "--agents", agents, "--json"]);
        assert_eq!(doc["map"], map);
        let got = doc["optimal_average_steps"].as_f64().unwrap_or(0.0);
        assert!((got - want).abs() < 1e-12, "{map} x{agents}: {got}");
    }
}

/// `--beta` reports the steps of the policy that maximises eta_beta.
#[test]
fn optimal_with_beta_reports_the_discounted_policy() {
    let doc = json(&["optimal", "--map", "thesis-6x6", "--beta", "0.95", "--json"]);
    let d = &doc["discounted"];
    assert_eq!(d["average_steps_of_that_policy"], 15.25);
    assert!((d["percent_above_optimal_steps"].as_f64().unwrap_or(0.0) - 0.919_117_647).abs() < 1e-6, "{d}");
    let (ok, _, stderr) = sweep(&["optimal", "--map", "thesis-3x3", "--beta", "1.5"]);
    assert!(!ok && stderr.contains("--beta 1.5: must be in (0, 1]"), "{stderr}");
    let (ok, _, stderr) = sweep(&["optimal", "--map", "thesis-3x3", "--agents", "2", "--beta", "0.9"]);
    assert!(!ok && stderr.contains("one agent"), "{stderr}");
}

#[test]
fn optimal_reads_map_files_and_reports_errors() {
    let dir = std::env::temp_dir().join(format!("sweep-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp dir");
    let good = dir.join("good.txt");
    std::fs::write(&good, "#.\n.#\n").expect("write");
    let doc = json(&["optimal", "--map", good.to_str().unwrap_or_default(), "--json"]);
    // Starts on a target need 2 steps, starts on a clear cell 3.
    assert_eq!(doc["optimal_average_steps"], 2.5);
    let bad = dir.join("bad.txt");
    std::fs::write(&bad, "#.\n.?\n").expect("write");
    let (ok, stdout, stderr) = sweep(&["optimal", "--map", bad.to_str().unwrap_or_default()]);
    assert!(!ok && stdout.is_empty());
    assert!(stderr.contains("line 2, column 2"), "{stderr}");
    let (ok, _, stderr) = sweep(&["optimal", "--map", "no-such-map"]);
    assert!(!ok && stderr.contains("neither a preset"), "{stderr}");
}

#[test]
fn maps_lists_presets() {
    let doc = json(&["maps", "--json"]);
    let names: Vec<&str> = doc["maps"].as_array().into_iter().flatten().filter_map(|m| m["name"].as_str()).collect();
    assert_eq!(names, ["thesis-3x3", "thesis-6x6", "thesis-8x8"]);
}

#[test]
fn train_json_has_the_documented_fields() {
    let dir = std::env::temp_dir().join(format!("sweep-train-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp dir");
    let spec = dir.join("spec.json");
    std::fs::write(
        &spec,
        r#"{"map": "thesis-3x3", "runs": 2, "evaluation_episodes": 50, "optimizer": {"max_updates": 40}}"#,
    )
    .expect("write");
    let doc = json(&["train", spec.to_str().unwrap_or_default(), "--json"]);
    for field in [
        "mean_steps",
        "std_steps",
        "mean_discounted_return",
        "percent_from_optimal",
        "bad_runs",
        "mean_policy_updates",
        "mean_steps_during_learning",
    ] {
        assert!(doc["summary"][field].is_number(), "summary.{field} missing: {}", doc["summary"]);
    }
    for field in ["seed", "mean_steps", "bad", "policy_updates", "steps_during_learning", "parameters_sha256"] {
        assert!(!doc["runs"][0][field].is_null(), "runs[0].{field} missing");
    }
    assert!(doc["optimal_average_steps"].is_number() && doc["wall_seconds"].is_number());
    std::fs::write(&spec, r#"{"map": "thesis-3x3", "beta": 2}"#).expect("write");
    let (ok, _, stderr) = sweep(&["train", spec.to_str().unwrap_or_default()]);
    assert!(!ok && stderr.contains("beta: must be at least 0 and below 1 (got 2"), "{stderr}");
}

/// `examples/` holds one spec per thesis experiment, identical to what
/// `sweep reproduce` runs.
#[test]
fn examples_match_the_reproduce_plan() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("examples");
    let mut examples = Vec::new();
    for entry in std::fs::read_dir(&dir)
        .expect("examples dir")
        .flatten()
        .filter(|e| e.path().extension().is_some_and(|x| x == "json"))
    {
        let text = std::fs::read_to_string(entry.path()).expect("read example");
        let doc: serde_json::Value = serde_json::from_str(&text).expect("example JSON");
        if let Some(children) = sweep::engine::sweep::expand(&doc).expect("example sweep") {
            assert!(children.len() > 1, "{}", entry.path().display());
            continue;
        }
        let exp = Experiment::from_json(&text).unwrap_or_else(|e| panic!("{}: {e}", entry.path().display()));
        examples.push(exp);
    }
    for row in sweep::reproduce::plan(false) {
        let found = examples.iter().find(|e| e.name == row.experiment.name);
        assert_eq!(found, Some(&row.experiment), "example for {:?}", row.experiment.name);
    }
}

/// `sweep train` on a sweep trains every child and reports each, and a
/// generated map beyond the exact solver is reported against its lower bound.
#[test]
fn train_runs_sweeps_and_bounds_generated_maps() {
    let dir = std::env::temp_dir().join(format!("sweep-cli-sweep-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("sweep.json");
    std::fs::write(
        &path,
        r#"{"map": "thesis-3x3", "runs": 1, "evaluation_episodes": 20, "optimizer": {"method": "adam", "max_updates": 20},
            "sweep": {"grid": {"sensor_window": [0, 1], "reward": ["local"]}}}"#,
    )
    .unwrap();
    let doc = json(&["train", path.to_str().unwrap(), "--json"]);
    let children = doc["children"].as_array().unwrap();
    assert_eq!(children.len(), 2);
    assert_eq!(children[1]["label"], "reward=\"local\", sensor_window=1");
    assert_eq!(children[1]["report"]["experiment"]["sensor_window"], 1);

    let big = dir.join("big.json");
    std::fs::write(
        &big,
        r#"{"map": {"generate": {"width": 20, "height": 20, "blobs": 6, "seed": 3}}, "runs": 1, "evaluation_episodes": 5,
            "max_episode_steps": 400, "optimizer": {"method": "adam", "max_updates": 3}}"#,
    )
    .unwrap();
    let doc = json(&["train", big.to_str().unwrap(), "--json"]);
    assert!(doc["optimal_average_steps"].is_null());
    let bound = doc["lower_bound_average_steps"].as_f64().unwrap();
    assert!(bound > 10.0, "{bound}");
    assert!(doc["summary"]["percent_above_lower_bound"].is_number(), "{}", doc["summary"]);
    let _ = std::fs::remove_dir_all(&dir);
}
