//! The `sweep` command line. `--json` prints exactly one JSON document on
//! stdout; progress and logs go to stderr.

mod bench;
mod bench_queue;
mod client;
mod db;
mod exit;
mod keys;
mod net;
mod progress;
mod serve;
mod table;
mod token;

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Mutex;

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use serde_json::json;

use crate::engine::conj::CurvePoint;
use crate::engine::env::Rewards;
use crate::engine::experiment::{RunHooks, run_experiment};
use crate::engine::map::{Map, PRESETS};
use crate::engine::optimal;
use crate::engine::spec::Experiment;
use crate::reproduce;

#[derive(Parser, Debug)]
#[command(name = "sweep", version, about = "Train and serve cooperative search policies for robot teams")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Args, Debug, Clone, Copy)]
struct Compute {
    /// Worker threads for training runs (default: all cores).
    #[arg(long, env = "SWEEP_THREADS")]
    threads: Option<usize>,
}

impl Compute {
    fn threads(&self) -> usize {
        self.threads.filter(|&t| t > 0).unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
    }
}

#[derive(Args, Debug)]
struct Remote {
    /// gRPC address of the sweep server (https:// with TLS).
    #[arg(long, env = "SWEEP_SERVER", default_value = "http://127.0.0.1:50051")]
    server: String,
    /// Access token (`sweep token create`), sent as a bearer token.
    #[arg(long, env = "SWEEP_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// PEM CA certificate that signed the server's TLS certificate.
    #[arg(long, env = "SWEEP_CA")]
    ca: Option<PathBuf>,
    /// Print exactly one JSON document on stdout instead of text.
    #[arg(long, env = "SWEEP_JSON", value_parser = clap::builder::BoolishValueParser::new())]
    json: bool,
}

impl Remote {
    fn target(&self) -> client::Target {
        client::Target { server: self.server.clone(), token: self.token.clone(), ca: self.ca.clone() }
    }
}

#[derive(Subcommand, Debug)]
enum BenchCommand {
    /// Act requests from N concurrent gRPC clients: requests/s, p50/p99/p999.
    Act {
        /// Policy channel to act with.
        #[arg(long, env = "SWEEP_BENCH_CHANNEL", default_value = "latest")]
        channel: String,
        /// Concurrent gRPC clients, each on its own connection.
        #[arg(long, env = "SWEEP_BENCH_CLIENTS", default_value_t = 8)]
        clients: usize,
        /// How long to measure.
        #[arg(long, env = "SWEEP_BENCH_SECONDS", default_value_t = 10.0)]
        seconds: f64,
        /// Extra clients asking with a new grid size every time (not measured).
        #[arg(long, env = "SWEEP_BENCH_FLOOD", default_value_t = 0)]
        flood: usize,
        /// Largest grid side the flood asks for.
        #[arg(long, env = "SWEEP_BENCH_FLOOD_SIDE", default_value_t = 32)]
        flood_side: usize,
        /// gRPC address of the sweep server.
        #[arg(long, env = "SWEEP_SERVER", default_value = "http://127.0.0.1:50051")]
        server: String,
    },
    /// The queue on a scratch database (SQLite path or postgres:// URL):
    /// claims/s with N claimers, end-to-end runs/s with N worker processes
    /// (one-update runs), and submissions/s from concurrent clients.
    Queue {
        /// Scratch database to fill (SQLite path or postgres:// URL); must be empty.
        #[arg(long, env = "SWEEP_BENCH_DB")]
        db: String,
        /// Claimers and worker processes to measure with.
        #[arg(long, env = "SWEEP_BENCH_PROCESSES", value_delimiter = ',', default_value = "1,2,4")]
        processes: Vec<usize>,
        /// Runs claimed per measurement.
        #[arg(long, env = "SWEEP_BENCH_CLAIMS", default_value_t = 2000)]
        claims: usize,
        /// One-update experiments trained per end-to-end measurement.
        #[arg(long, env = "SWEEP_BENCH_RUNS", default_value_t = 300)]
        runs: usize,
        /// Concurrent submitting clients.
        #[arg(long, env = "SWEEP_BENCH_CLIENTS", default_value_t = 8)]
        clients: usize,
        /// Submissions in the submission measurement.
        #[arg(long, env = "SWEEP_BENCH_COUNT", default_value_t = 2000)]
        submissions: usize,
    },
    /// Submission throughput: N clients submitting COUNT tiny specs.
    Submit {
        /// Concurrent gRPC clients, each on its own connection.
        #[arg(long, env = "SWEEP_BENCH_CLIENTS", default_value_t = 8)]
        clients: usize,
        /// Specs to submit in all.
        #[arg(long, env = "SWEEP_BENCH_COUNT", default_value_t = 500)]
        count: usize,
        /// gRPC address of the sweep server.
        #[arg(long, env = "SWEEP_SERVER", default_value = "http://127.0.0.1:50051")]
        server: String,
    },
}

#[derive(Subcommand, Debug)]
enum PolicyCommand {
    /// Check a policy's signature against trusted public keys; fails (exit
    /// status 3) unless it verifies.
    Verify {
        /// Policy JSON (from `sweep policy --out` or GET /v1/policies/{channel}); '-' for stdin.
        file: Option<PathBuf>,
        /// Fetch this channel's served policy from the server instead.
        #[arg(long)]
        channel: Option<String>,
        /// Trusted Ed25519 public key, 64 hex digits (repeat, or separate by commas, for several).
        #[arg(long = "key", env = "SWEEP_TRUSTED_KEY", value_delimiter = ',')]
        keys: Vec<String>,
        #[command(flatten)]
        remote: Remote,
    },
}

#[derive(Subcommand, Debug)]
enum KeyCommand {
    /// Make a new signing key current; older public keys stay listed, so
    /// their signatures still verify.
    Rotate {
        /// The database: a SQLite file path or a postgres:// URL.
        #[arg(long, env = "SWEEP_DB", default_value = "sweep.db")]
        db: String,
        /// Print exactly one JSON document on stdout instead of text.
        #[arg(long, env = "SWEEP_JSON", value_parser = clap::builder::BoolishValueParser::new())]
        json: bool,
    },
    /// Every key's id and public key, the current one first.
    List {
        /// The database: a SQLite file path or a postgres:// URL.
        #[arg(long, env = "SWEEP_DB", default_value = "sweep.db")]
        db: String,
        /// Print exactly one JSON document on stdout instead of text.
        #[arg(long, env = "SWEEP_JSON", value_parser = clap::builder::BoolishValueParser::new())]
        json: bool,
    },
}

#[derive(Subcommand, Debug)]
enum Command {
    /// List the built-in maps.
    Maps {
        /// Print exactly one JSON document on stdout instead of text.
        #[arg(long, env = "SWEEP_JSON", value_parser = clap::builder::BoolishValueParser::new())]
        json: bool,
    },
    /// Exact optimal average steps of a map (one or two agents).
    Optimal {
        /// Preset name or path to a map file ('#' target, '.' clear).
        #[arg(long, env = "SWEEP_MAP")]
        map: String,
        /// Number of agents (the exact solver handles 1 or 2).
        #[arg(long, default_value_t = 1, env = "SWEEP_AGENTS")]
        agents: usize,
        /// Also solve the discounted objective (one agent, default rewards)
        /// and report the steps of the policy that maximises it.
        #[arg(long, env = "SWEEP_BETA")]
        beta: Option<f64>,
        /// Print exactly one JSON document on stdout instead of text.
        #[arg(long, env = "SWEEP_JSON", value_parser = clap::builder::BoolishValueParser::new())]
        json: bool,
    },
    /// Train an experiment locally and print the thesis-style row.
    Train {
        /// Path to the spec JSON ('-' for stdin).
        spec: PathBuf,
        /// Print exactly one JSON document on stdout instead of text.
        #[arg(long, env = "SWEEP_JSON", value_parser = clap::builder::BoolishValueParser::new())]
        json: bool,
        /// Include every run's learning curve in the JSON.
        #[arg(long, env = "SWEEP_CURVES", value_parser = clap::builder::BoolishValueParser::new())]
        curves: bool,
        #[command(flatten)]
        compute: Compute,
    },
    /// Manage access tokens in the server's database (admin's tool).
    Token {
        #[command(subcommand)]
        what: token::TokenCommand,
    },
    /// Move a database to another backend (e.g. SQLite to PostgreSQL).
    Db {
        #[command(subcommand)]
        what: db::DbCommand,
    },
    /// Run the service: REST + gRPC, durable queue, worker pool.
    Serve(Box<serve::ServeArgs>),
    /// Submit a spec to a running server.
    Submit {
        /// Path to the spec JSON ('-' for stdin); a spec with `sweep` submits every child.
        spec: PathBuf,
        #[command(flatten)]
        remote: Remote,
    },
    /// One experiment, or the list (newest first).
    Status {
        /// Experiment id; without it, the list.
        id: Option<String>,
        /// Only experiments in this state (queued, running, succeeded, failed, cancelled).
        #[arg(long, env = "SWEEP_STATE")]
        state: Option<String>,
        #[command(flatten)]
        remote: Remote,
    },
    /// Follow an experiment to its end (a bar on a terminal, progress lines elsewhere).
    Watch {
        /// Experiment id.
        id: String,
        #[command(flatten)]
        remote: Remote,
    },
    /// Cancel a queued or running experiment.
    Cancel {
        /// Experiment id.
        id: String,
        #[command(flatten)]
        remote: Remote,
    },
    /// Fetch a published policy (channel, channel@VERSION, or latest), or
    /// verify one (`sweep policy verify`).
    #[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
    Policy {
        #[command(subcommand)]
        action: Option<PolicyCommand>,
        /// Channel name, `channel@VERSION` for one version, or `latest`.
        #[arg(required = true)]
        channel: Option<String>,
        /// Write it to a file instead of stdout.
        #[arg(long, env = "SWEEP_POLICY_OUT")]
        out: Option<PathBuf>,
        #[command(flatten)]
        remote: Remote,
    },
    /// The server's policy signing keys (on its database file).
    Key {
        #[command(subcommand)]
        what: KeyCommand,
    },
    /// Load generators against a running server (prints one JSON document).
    Bench {
        #[command(subcommand)]
        what: BenchCommand,
    },
    /// Print a shell completion script (e.g. `sweep completions bash > /etc/bash_completion.d/sweep`).
    Completions {
        /// The shell to complete for.
        #[arg(value_enum)]
        shell: clap_complete::Shell,
    },
    /// Print the man page (roff), or write one page per command into a folder.
    Man {
        /// Write sweep.1, sweep-serve.1, ... into this folder instead of printing sweep.1.
        #[arg(long, env = "SWEEP_MAN_DIR")]
        dir: Option<PathBuf>,
    },
    /// Print the REST API's OpenAPI 3.1 document (what `GET /openapi.json` serves).
    Openapi,
    /// Print the JSON Schema of an experiment submission (schema/experiment-spec.schema.json).
    Schema,
    /// Run the thesis's experiments (Tables 5.1 and 5.2) beside its numbers.
    Reproduce {
        /// Fewer runs and updates (all 27 rows still present), about a minute.
        #[arg(long, env = "SWEEP_QUICK", value_parser = clap::builder::BoolishValueParser::new())]
        quick: bool,
        /// sweep's recommended settings beside the thesis's best row per map
        /// and team size, and the two-robot policy with 1, 2, 4, 8 robots.
        #[arg(long, env = "SWEEP_BEYOND", value_parser = clap::builder::BoolishValueParser::new())]
        beyond: bool,
        /// Print exactly one JSON document on stdout instead of text.
        #[arg(long, env = "SWEEP_JSON", value_parser = clap::builder::BoolishValueParser::new())]
        json: bool,
        #[command(flatten)]
        compute: Compute,
    },
}

/// The command-line definition, for generated completions and man pages.
pub fn command() -> clap::Command {
    <Cli as clap::CommandFactory>::command()
}

pub fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => {
            // Help and --version are successes; everything else is usage (2).
            let _ = e.print();
            return if e.use_stderr() { exit::Exit::Usage.into() } else { ExitCode::SUCCESS };
        }
    };
    // A closed pipe (`sweep maps | head -1`) ends a command quietly, as it
    // does for every Unix tool; the server keeps the runtime's default
    // (EPIPE as an error), so a client closing its socket cannot stop it.
    if !matches!(cli.command, Command::Serve(_)) {
        sigpipe::reset();
    }
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => exit::report(&e),
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Bench { what } => print_json(&match what {
            BenchCommand::Act { channel, clients, seconds, flood, flood_side, server } => {
                bench::act(&server, &channel, clients.max(1), seconds, flood, flood_side)?
            }
            BenchCommand::Submit { clients, count, server } => bench::submit(&server, clients.max(1), count)?,
            BenchCommand::Queue { db, processes, claims, runs, clients, submissions } => {
                bench_queue::queue(&bench_queue::QueueBench {
                    db,
                    processes: processes.into_iter().map(|n| n.clamp(1, 64)).collect(),
                    claims: claims.max(1),
                    runs: runs.max(1),
                    clients: clients.clamp(1, 256),
                    submissions: submissions.max(1),
                })?
            }
        }),
        Command::Serve(args) => serve::run(*args),
        Command::Submit { spec, remote } => client::submit(&remote.target(), &spec, remote.json),
        Command::Status { id, state, remote } => client::status(&remote.target(), id, state, remote.json),
        Command::Watch { id, remote } => client::watch(&remote.target(), id, remote.json),
        Command::Cancel { id, remote } => client::cancel(&remote.target(), id, remote.json),
        Command::Policy { action: Some(PolicyCommand::Verify { file, channel, keys, remote }), .. } => {
            keys::verify(file, channel, &keys, &remote.target())
        }
        Command::Policy { action: None, channel, out, remote } => {
            client::policy(&remote.target(), channel.unwrap_or_default(), out, remote.json)
        }
        Command::Key { what: KeyCommand::Rotate { db, json } } => keys::rotate(&db, json),
        Command::Key { what: KeyCommand::List { db, json } } => keys::list(&db, json),
        Command::Token { what } => token::run(what),
        Command::Db { what } => db::run(what),
        Command::Maps { json } => maps(json),
        Command::Completions { shell } => {
            clap_complete::generate(shell, &mut command(), "sweep", &mut std::io::stdout());
            Ok(())
        }
        Command::Man { dir: None } => Ok(clap_mangen::Man::new(command()).render(&mut std::io::stdout())?),
        Command::Man { dir: Some(dir) } => {
            std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
            clap_mangen::generate_to(command(), &dir)
                .with_context(|| format!("cannot write man pages into {}", dir.display()))
        }
        Command::Openapi => {
            println!("{}", serde_json::to_string_pretty(&crate::service::http::openapi())?);
            Ok(())
        }
        Command::Schema => {
            let schema = crate::service::openapi::spec_json_schema(&crate::service::http::openapi());
            println!("{}", serde_json::to_string_pretty(&schema)?);
            Ok(())
        }
        Command::Optimal { map, agents, beta, json } => optimal_cmd(&map, agents, beta, json),
        Command::Train { spec, json, curves, compute } => train(&spec, json, curves, compute.threads()),
        Command::Reproduce { quick, json, beyond: true, compute } => beyond_cmd(quick, json, compute.threads()),
        Command::Reproduce { quick, json, beyond: false, compute } => reproduce_cmd(quick, json, compute.threads()),
    }
}

fn print_json(value: &serde_json::Value) -> Result<()> {
    let mut out = std::io::stdout().lock();
    serde_json::to_writer_pretty(&mut out, value)?;
    writeln!(out)?;
    Ok(())
}

fn maps(json: bool) -> Result<()> {
    let mut list = Vec::new();
    for (name, _) in PRESETS {
        let map = Map::preset(name).context("preset map")?;
        let opt = optimal::single_agent_average(&map)?;
        list.push(json!({
            "name": name, "width": map.width(), "height": map.height(),
            "targets": map.target_count(), "rows": map.rows(),
            "optimal_average_steps": opt.value(),
        }));
        if !json {
            println!(
                "{name}  {}x{}  {} targets  optimal {:.4} steps",
                map.width(),
                map.height(),
                map.target_count(),
                opt.value()
            );
            for row in map.rows() {
                println!("    {row}");
            }
        }
    }
    if json {
        print_json(&json!({ "maps": list }))?;
    }
    Ok(())
}

/// A preset name, or else a file path.
pub fn load_map(arg: &str) -> Result<Map> {
    if let Some(map) = Map::preset(arg) {
        return Ok(map);
    }
    let text = std::fs::read_to_string(arg)
        .with_context(|| format!("{arg:?} is neither a preset ({}) nor a readable file", preset_names()))?;
    Map::parse(&text).with_context(|| format!("map file {arg}"))
}

fn preset_names() -> String {
    PRESETS.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(", ")
}

fn optimal_cmd(map_arg: &str, agents: usize, beta: Option<f64>, json: bool) -> Result<()> {
    match beta {
        Some(b) if agents != 1 => bail!("--beta {b}: the discounted solver handles one agent"),
        Some(b) if !(b > 0.0 && b <= 1.0) => bail!("--beta {b}: must be in (0, 1]"),
        _ => {}
    }
    let map = load_map(map_arg)?;
    let avg = match agents {
        1 => optimal::single_agent_average(&map)?,
        2 => optimal::two_agent_average(&map)?,
        n => bail!("--agents {n}: the exact solver handles 1 or 2 agents"),
    };
    let single = optimal::single_agent_average(&map)?;
    let mut doc = json!({
        "map": map_arg, "agents": agents,
        "optimal_average_steps": avg.value(),
        "total_steps": avg.total_steps, "starts": avg.starts,
    });
    if agents == 2 {
        doc["percent_of_single_agent"] = json!(100.0 * avg.value() / single.value());
    }
    let discounted = match beta {
        Some(b) => Some((b, optimal::discounted_optimum(&map, &Rewards::default(), b)?)),
        None => None,
    };
    if let Some((b, d)) = discounted {
        doc["discounted"] = json!({
            "beta": b, "optimal_average_return": d.average_return,
            "average_steps_of_that_policy": d.average_steps,
            "percent_above_optimal_steps": 100.0 * (d.average_steps / single.value() - 1.0),
        });
    }
    if json {
        return print_json(&doc);
    }
    println!(
        "{map_arg}, {agents} agent(s): optimal average {:.4} steps (= {}/{})",
        avg.value(),
        avg.total_steps,
        avg.starts
    );
    if agents == 2 {
        println!("  {:.1} % of the optimal single agent's {:.4}", 100.0 * avg.value() / single.value(), single.value());
    }
    if let Some((b, d)) = discounted {
        println!(
            "  beta {b}: optimal eta_beta {:.4}; the policy attaining it takes {:.4} steps ({:+.2} % above optimal)",
            d.average_return,
            d.average_steps,
            100.0 * (d.average_steps / single.value() - 1.0)
        );
    }
    Ok(())
}

/// Progress fed by policy updates of all runs.
struct Progress {
    meter: progress::Meter,
    seen: Mutex<u64>,
}

impl Progress {
    fn new(total_updates: u64, label: &str) -> Progress {
        Progress { meter: progress::Meter::new(total_updates, "updates (max)", label), seen: Mutex::new(0) }
    }
}

impl RunHooks for Progress {
    fn on_update(&self, _run: usize, _point: &CurvePoint) {
        if let Ok(mut seen) = self.seen.lock() {
            *seen += 1;
            if *seen % 64 == 0 {
                self.meter.set_position(*seen);
            }
        }
    }
}

fn read_text(path: &PathBuf) -> Result<String> {
    if path.as_os_str() == "-" {
        Ok(std::io::read_to_string(std::io::stdin())?)
    } else {
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))
    }
}

/// A sweep trained locally: every child in turn, then one comparison table.
fn train_sweep(
    path: &std::path::Path,
    children: Vec<crate::engine::sweep::Child>,
    json: bool,
    threads: usize,
) -> Result<()> {
    let mut reports = Vec::with_capacity(children.len());
    for child in &children {
        let e = &child.experiment;
        let progress = Progress::new(e.runs as u64 * e.optimizer.max_updates, &child.label);
        reports.push(run_experiment(e, threads, &progress));
        progress.meter.finish();
    }
    if json {
        let docs: Vec<_> =
            children.iter().zip(&reports).map(|(c, r)| json!({ "label": c.label, "report": r })).collect();
        return print_json(&json!({ "sweep": path.display().to_string(), "children": docs }));
    }
    println!("{}", table::sweep(&children, &reports));
    Ok(())
}

fn train(path: &PathBuf, json: bool, curves: bool, threads: usize) -> Result<()> {
    let text = read_text(path)?;
    if let Ok(doc) = serde_json::from_str::<serde_json::Value>(&text) {
        let children =
            crate::engine::sweep::expand(&doc).map_err(|e| anyhow::anyhow!("invalid sweep {}: {e}", path.display()))?;
        if let Some(children) = children {
            return train_sweep(path, children, json, threads);
        }
    }
    let experiment = Experiment::from_json(&text)
        .map_err(|e| exit::fail(exit::Exit::Invalid, format!("invalid spec {}: {e}", path.display())))?;
    let progress = Progress::new(experiment.runs as u64 * experiment.optimizer.max_updates, &experiment.label());
    let report = run_experiment(&experiment, threads, &progress);
    progress.meter.finish();
    if json {
        let mut doc = serde_json::to_value(&report)?;
        if curves {
            doc["curves"] = serde_json::to_value(report.runs.iter().map(|r| &r.curve).collect::<Vec<_>>())?;
        }
        return print_json(&doc);
    }
    println!("{}", table::report(&report));
    Ok(())
}

fn beyond_cmd(quick: bool, json: bool, threads: usize) -> Result<()> {
    let plan = crate::beyond::plan(quick);
    let total: u64 = plan.iter().map(|r| r.experiment.runs as u64 * r.experiment.optimizer.max_updates).sum();
    let progress = Progress::new(total, "beyond");
    let report = crate::beyond::run(&plan, threads, &progress);
    progress.meter.finish();
    if json {
        return print_json(&serde_json::to_value(&report)?);
    }
    println!("{}", table::beyond(&report));
    Ok(())
}

fn reproduce_cmd(quick: bool, json: bool, threads: usize) -> Result<()> {
    let plan = reproduce::plan(quick);
    let total: u64 = plan.iter().map(|r| r.experiment.runs as u64 * r.experiment.optimizer.max_updates).sum();
    let progress = Progress::new(total, "reproduce");
    let rows = reproduce::run(&plan, threads, &progress);
    progress.meter.finish();
    if json {
        return print_json(&json!({ "quick": quick, "threads": threads, "rows": rows }));
    }
    println!("{}", table::reproduction(&rows));
    Ok(())
}
