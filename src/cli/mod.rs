//! The `sweep` command line. `--json` prints exactly one JSON document on
//! stdout; progress and logs go to stderr.

mod bench;
mod bench_act;
mod bench_queue;
mod client;
mod db;
mod exit;
mod keys;
mod local;
mod net;
mod progress;
mod serve;
mod table;
mod token;

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};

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
    /// Act load over gRPC: several connections, several calls in flight on
    /// each, as single calls, batches or streams; actions/s and p50/p99/p999
    /// per call.
    Act(bench_act::ActBench),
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
        /// Preset name, path to a map file ('#' target, '.' clear), or a spec's
        /// map value inline, e.g. '{"generate": {"width": 16, "height": 16}}'.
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
    /// Two baselines on the same starts: a lawnmower sweep (a band of
    /// columns per robot) and the greedy nearest-target oracle (full map
    /// knowledge), with the team's lower bound (minimum spanning tree /
    /// robots) on the same starts and the exact optimum where known.
    Baselines {
        /// Preset name, path to a map file ('#' target, '.' clear), or a spec's
        /// map value inline, e.g. '{"generate": {"width": 16, "height": 16}}'.
        #[arg(long, env = "SWEEP_MAP")]
        map: String,
        /// Number of robots.
        #[arg(long, default_value_t = 1, env = "SWEEP_AGENTS")]
        agents: usize,
        /// Random start tuples when there are more than 4096 in all.
        #[arg(long, default_value_t = 1000, env = "SWEEP_SAMPLES")]
        samples: usize,
        /// Seed of those start tuples.
        #[arg(long, default_value_t = 1, env = "SWEEP_SEED")]
        seed: u64,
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
        /// Then evaluate each good run's policy with each of these team sizes
        /// on the spec's map, e.g. 1,2,4,8 (the policy must observe the
        /// others by density or not at all).
        #[arg(long, env = "SWEEP_TEAM_SIZES", value_delimiter = ',')]
        team_sizes: Vec<usize>,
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
        /// and team size, then policies with 1, 2, 4 and 8 robots, on maps
        /// never seen and on bigger fields.
        #[arg(long, env = "SWEEP_BEYOND", value_parser = clap::builder::BoolishValueParser::new())]
        beyond: bool,
        /// With --beyond, only these tables (repeat the flag or separate by
        /// commas; default all): recommended, teams, unseen, fields.
        #[arg(long = "table", env = "SWEEP_BEYOND_TABLES", value_enum, value_delimiter = ',', requires = "beyond")]
        tables: Vec<BeyondTable>,
        /// With --beyond, every spec's base seed instead of its own (runs
        /// use seed, seed + 1, ...; 11 repeats 10-run rows on seeds 11-20).
        #[arg(long, env = "SWEEP_BEYOND_SEED", requires = "beyond")]
        seed: Option<u64>,
        /// Print exactly one JSON document on stdout instead of text.
        #[arg(long, env = "SWEEP_JSON", value_parser = clap::builder::BoolishValueParser::new())]
        json: bool,
        #[command(flatten)]
        compute: Compute,
    },
}

/// A table of `sweep reproduce --beyond`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum BeyondTable {
    /// sweep's specs beside the thesis's best rows.
    Recommended,
    /// Policies with other team sizes than they trained with.
    Teams,
    /// Policies trained on generated 8x8 maps, on maps never trained on.
    Unseen,
    /// One policy per 16x16 and 32x32 field with 1, 2, 4 and 8 robots.
    Fields,
}

impl BeyondTable {
    fn table(self) -> crate::studies::beyond::Table {
        use crate::studies::beyond::Table;
        match self {
            Self::Recommended => Table::Recommended,
            Self::Teams => Table::Teams,
            Self::Unseen => Table::Unseen,
            Self::Fields => Table::Fields,
        }
    }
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
            BenchCommand::Act(bench) => {
                if let Some(format) = bench.request_body {
                    let body = bench_act::request_body(&bench.target(), &bench.channel, format)?;
                    std::io::stdout().lock().write_all(&body)?;
                    return Ok(());
                }
                bench_act::run(&bench)?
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
        Command::Maps { json } => local::maps(json),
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
        Command::Optimal { map, agents, beta, json } => local::optimal_cmd(&map, agents, beta, json),
        Command::Baselines { map, agents, samples, seed, json } => {
            local::baselines_cmd(&map, agents, samples, seed, json)
        }
        Command::Train { spec, json, curves, team_sizes, compute } => {
            local::train(&spec, json, curves, &team_sizes, compute.threads())
        }
        Command::Reproduce { quick, json, beyond: true, tables, seed, compute } => {
            let mut tables: Vec<_> = tables.into_iter().map(BeyondTable::table).collect();
            if tables.is_empty() {
                tables = crate::studies::beyond::Table::ALL.to_vec();
            }
            let options = crate::studies::beyond::Options { quick, tables: &tables, seed };
            local::beyond_cmd(&options, json, compute.threads())
        }
        Command::Reproduce { quick, json, beyond: false, compute, .. } => {
            local::reproduce_cmd(quick, json, compute.threads())
        }
    }
}

fn print_json(value: &serde_json::Value) -> Result<()> {
    let mut out = std::io::stdout().lock();
    serde_json::to_writer_pretty(&mut out, value)?;
    writeln!(out)?;
    Ok(())
}
