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

/// `--team-sizes` evaluates each good run's policy with other team sizes,
/// and is refused before any training for a size out of range or a policy
/// whose inputs depend on the team.
#[test]
fn train_evaluates_the_policy_with_other_team_sizes() {
    let dir = std::env::temp_dir().join(format!("sweep-teams-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp dir");
    let spec = dir.join("spec.json");
    let path = spec.to_str().unwrap_or_default();
    std::fs::write(
        &spec,
        r#"{"map": "thesis-3x3", "observe_others": "density", "runs": 1, "evaluation_episodes": 50, "optimizer": {"max_updates": 30}}"#,
    )
    .expect("write");
    let doc = json(&["train", path, "--json", "--team-sizes", "1,3"]);
    let rows = doc["team_sizes"].as_array().expect("team_sizes rows");
    assert_eq!(rows.iter().map(|r| r["agents"].as_u64()).collect::<Vec<_>>(), vec![Some(1), Some(3)]);
    assert_eq!(rows[0]["mean_steps"], doc["summary"]["mean_steps"], "one robot is the run's own evaluation");
    assert!(rows[1]["mean_steps"].as_f64().unwrap_or(f64::NAN) < rows[0]["mean_steps"].as_f64().unwrap_or(0.0));
    let (ok, _, stderr) = sweep(&["train", path, "--team-sizes", "0"]);
    assert!(!ok && stderr.contains("--team-sizes 0: must be between 1 and"), "{stderr}");
    std::fs::write(&spec, r#"{"map": "thesis-3x3", "agents": 2, "observe_others": "relative"}"#).expect("write");
    let (ok, _, stderr) = sweep(&["train", path, "--team-sizes", "4"]);
    assert!(!ok && stderr.contains("--team-sizes 4") && stderr.contains("observe_others"), "{stderr}");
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
        if let Some(children) = sweep::engine::variants::expand(&doc).expect("example sweep") {
            assert!(children.len() > 1, "{}", entry.path().display());
            continue;
        }
        let exp = Experiment::from_json(&text).unwrap_or_else(|e| panic!("{}: {e}", entry.path().display()));
        examples.push(exp);
    }
    for row in sweep::studies::reproduce::plan(false) {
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

fn status(args: &[&str], envs: &[(&str, &str)]) -> (Option<i32>, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_sweep"))
        .args(args)
        .envs(envs.iter().copied())
        .env("SWEEP_THREADS", "2")
        .output()
        .expect("run sweep");
    (out.status.code(), String::from_utf8_lossy(&out.stdout).into(), String::from_utf8_lossy(&out.stderr).into())
}

/// Scripts tell failures apart by exit status (the table in the README).
#[test]
fn exit_statuses_separate_usage_invalid_missing_and_unavailable() {
    assert_eq!(status(&["--help"], &[]).0, Some(0));
    assert_eq!(status(&["maps", "--no-such-flag"], &[]).0, Some(2));
    assert_eq!(status(&["optimal"], &[]).0, Some(2), "a missing required flag is usage");
    // `--table` names one of the tables, and only with --beyond.
    assert_eq!(status(&["reproduce", "--table", "fields"], &[]).0, Some(2));
    assert_eq!(status(&["reproduce", "--seed", "11"], &[]).0, Some(2));
    let (code, _, stderr) = status(&["reproduce", "--beyond", "--table", "nonsense"], &[]);
    assert!(code == Some(2) && stderr.contains("recommended"), "{stderr}");
    let dir = std::env::temp_dir().join(format!("sweep-cli-exit-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp dir");
    let spec = dir.join("bad.json");
    std::fs::write(&spec, r#"{"map": "thesis-3x3", "beta": 2}"#).expect("write");
    let (code, _, stderr) = status(&["train", spec.to_str().unwrap_or_default()], &[]);
    assert_eq!(code, Some(3), "{stderr}");
    let missing = dir.join("missing.json");
    let (code, _, stderr) = status(&["train", missing.to_str().unwrap_or_default()], &[]);
    assert_eq!(code, Some(4), "{stderr}");
    // Nothing listens on a port just freed.
    let port = std::net::TcpListener::bind("127.0.0.1:0").expect("bind").local_addr().expect("addr").port();
    let server = format!("http://127.0.0.1:{port}");
    let (code, _, stderr) = status(&["status", "--server", &server], &[]);
    assert_eq!(code, Some(5), "{stderr}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Boolean environment values read as people write them.
#[test]
fn boolean_env_values_accept_the_usual_spellings() {
    for yes in ["1", "true", "yes", "on"] {
        let (code, stdout, stderr) = status(&["maps"], &[("SWEEP_JSON", yes)]);
        assert_eq!(code, Some(0), "SWEEP_JSON={yes}: {stderr}");
        assert!(serde_json::from_str::<serde_json::Value>(&stdout).is_ok(), "SWEEP_JSON={yes}: {stdout}");
    }
    for no in ["0", "false", "no", "off"] {
        let (code, stdout, stderr) = status(&["maps"], &[("SWEEP_JSON", no)]);
        assert_eq!(code, Some(0), "SWEEP_JSON={no}: {stderr}");
        assert!(serde_json::from_str::<serde_json::Value>(&stdout).is_err(), "SWEEP_JSON={no} printed JSON");
    }
}

/// `sweep maps | head -1`: a reader that has gone ends the command as
/// SIGPIPE ends any Unix tool, never with a panic.
#[test]
fn a_closed_pipe_is_not_a_panic() {
    use std::os::unix::process::ExitStatusExt;
    let (reader, writer) = std::io::pipe().expect("pipe");
    drop(reader);
    let out = Command::new(env!("CARGO_BIN_EXE_sweep"))
        .args(["maps"])
        .stdout(writer)
        .stderr(std::process::Stdio::piped())
        .output()
        .expect("run sweep");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert_eq!(out.status.signal(), Some(13), "{:?}: {stderr}", out.status);
}

/// Every flag and argument of every command says what it is for.
#[test]
fn every_flag_and_argument_has_help() {
    fn walk(cmd: &clap::Command, path: &str, missing: &mut Vec<String>) {
        for arg in cmd.get_arguments() {
            let builtin = matches!(arg.get_id().as_str(), "help" | "version");
            if !builtin && arg.get_help().is_none() && arg.get_long_help().is_none() {
                missing.push(format!("{path} {}", arg.get_id()));
            }
        }
        for sub in cmd.get_subcommands() {
            if sub.get_about().is_none() && sub.get_name() != "help" {
                missing.push(format!("{path} {} (command)", sub.get_name()));
            }
            walk(sub, &format!("{path} {}", sub.get_name()), missing);
        }
    }
    let mut missing = Vec::new();
    walk(&sweep::cli::command(), "sweep", &mut missing);
    assert!(missing.is_empty(), "no help text: {missing:#?}");
}

/// Completions and man pages come from the same definition as the parser.
#[test]
fn completions_and_man_pages_are_generated() {
    let (code, stdout, stderr) = status(&["completions", "bash"], &[]);
    assert_eq!(code, Some(0), "{stderr}");
    assert!(stdout.contains("complete") && stdout.contains("reproduce") && stdout.contains("--role"), "{stdout}");
    let (code, stdout, _) = status(&["man"], &[]);
    assert_eq!(code, Some(0));
    assert!(stdout.starts_with(".ie") || stdout.contains(".TH sweep 1"), "{}", &stdout[..stdout.len().min(200)]);
    assert!(stdout.contains("serve"), "the page lists the commands");
    let dir = std::env::temp_dir().join(format!("sweep-man-{}", std::process::id()));
    let (code, _, stderr) = status(&["man", "--dir", dir.to_str().unwrap_or_default()], &[]);
    assert_eq!(code, Some(0), "{stderr}");
    let serve = std::fs::read_to_string(dir.join("sweep-serve.1")).expect("sweep-serve.1 written");
    assert!(serve.contains("SWEEP_ROLE"), "flags' environment variables are on the page");
    assert_eq!(status(&["completions", "tcsh"], &[]).0, Some(2), "an unknown shell is usage");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Without a terminal, a long command still says how far it is and when it
/// should end.
#[test]
fn progress_lines_with_an_eta_when_stderr_is_not_a_terminal() {
    let dir = std::env::temp_dir().join(format!("sweep-cli-progress-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp dir");
    let spec = dir.join("spec.json");
    std::fs::write(
        &spec,
        r#"{"map": "thesis-3x3", "runs": 2, "evaluation_episodes": 20, "optimizer": {"max_updates": 200}}"#,
    )
    .expect("write");
    let (code, _, stderr) =
        status(&["train", spec.to_str().unwrap_or_default(), "--json"], &[("SWEEP_PROGRESS_SECONDS", "0")]);
    assert_eq!(code, Some(0), "{stderr}");
    let line = stderr.lines().find(|l| l.contains("updates (max)")).unwrap_or_else(|| panic!("no progress: {stderr}"));
    assert!(line.contains("% (64/400 updates (max)), ") && line.contains(" elapsed, eta "), "{line}");
    assert!(!stderr.contains('\u{1b}'), "no escape codes off a terminal: {stderr:?}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `sweep bench act` against a live server in each mode: no errors, the
/// actions it counts match its calls, and the body it prints for outside
/// load generators is the same request, accepted by gRPC and REST alike.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bench_act_drives_every_mode_and_prints_request_bodies() {
    use prost::Message;
    use sweep::service::grpc::pb;

    let server = crate::common::start("bench-act", 1).await;
    let spec = r#"{"map": "thesis-6x6", "runs": 1, "evaluation_episodes": 5, "policy_channel": "bench", "optimizer": {"max_updates": 3}}"#;
    let id = crate::common::submit(&server.http, spec, None).await;
    assert_eq!(crate::common::watch_to_end(&server, &id).await.state_name, "succeeded");
    let grpc = server.grpc.clone();
    let run = move |extra: &[&str]| {
        let mut args = vec!["bench", "act", "--server", &grpc, "--channel", "bench"];
        args.extend_from_slice(extra);
        let args: Vec<String> = args.iter().map(|s| s.to_string()).collect();
        std::thread::spawn(move || {
            let out = Command::new(env!("CARGO_BIN_EXE_sweep")).args(&args).output().expect("run sweep");
            assert!(out.status.success(), "sweep {args:?}: {}", String::from_utf8_lossy(&out.stderr));
            out.stdout
        })
        .join()
        .unwrap()
    };
    for (mode, per_call) in [("unary", 1), ("batch", 5), ("stream", 1)] {
        let common = ["--seconds", "0.4", "--warmup", "0.1", "--connections", "2", "--streams", "2", "--batch", "5"];
        let mut args = vec!["--mode", mode];
        args.extend_from_slice(&common);
        let doc: serde_json::Value = serde_json::from_slice(&tokio::task::block_in_place(|| run(&args))).unwrap();
        assert_eq!(doc["errors"], 0, "{mode}: {doc}");
        let calls = doc["calls"].as_u64().unwrap();
        assert!(calls > 0, "{mode}: {doc}");
        assert_eq!(doc["actions"].as_u64().unwrap(), calls * per_call, "{mode}: {doc}");
        assert!(doc["p50_us"].as_f64().unwrap() <= doc["p999_us"].as_f64().unwrap(), "{mode}: {doc}");
    }
    let framed = tokio::task::block_in_place(|| run(&["--request-body", "grpc"]));
    let length = u32::from_be_bytes(framed[1..5].try_into().unwrap()) as usize;
    assert_eq!((framed[0], framed.len()), (0, 5 + length));
    let request = pb::ActRequest::decode(&framed[5..]).unwrap();
    assert_eq!(request.channel, "bench");
    assert_eq!(request.rows.len(), 6);
    let answer = server.policies().await.act(request).await.unwrap().into_inner();
    assert!(answer.action < 4);
    let body = tokio::task::block_in_place(|| run(&["--request-body", "json"]));
    let r = reqwest::Client::new()
        .post(format!("{}/v1/policies/bench/act", server.http))
        .header("content-type", "application/json")
        .body(body)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    server.stop().await;
}

/// `sweep baselines`: both baselines on the same starts, never below the
/// exact optimum, and bad flags named.
#[test]
fn baselines_sit_above_the_optimum_and_name_bad_flags() {
    let doc = json(&["baselines", "--map", "thesis-6x6", "--agents", "2", "--json"]);
    let optimum = doc["optimal_average_steps"].as_f64().unwrap();
    assert!((optimum - 9809.0 / 1296.0).abs() < 1e-12, "{doc}");
    for baseline in ["lawnmower", "greedy_oracle"] {
        assert_eq!(doc[baseline]["starts"], 1296, "{doc}");
        assert!(doc[baseline]["mean_steps"].as_f64().unwrap() >= optimum, "{doc}");
    }
    // The two-robot lower bound holds on the same starts.
    assert!(doc["lower_bound_average_steps"].as_f64().unwrap() <= optimum, "{doc}");
    let one = json(&["baselines", "--map", "thesis-8x8", "--json"]);
    assert!(one["lower_bound_average_steps"].as_f64().unwrap() <= one["optimal_average_steps"].as_f64().unwrap());
    let (ok, _, stderr) = sweep(&["baselines", "--map", "thesis-8x8", "--agents", "9"]);
    assert!(!ok && stderr.contains("--agents 9"), "{stderr}");
}
