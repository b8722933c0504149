//! Prometheus counters and the Act latency histogram (text format 0.0.4).

use std::fmt::Write;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

/// Upper bounds of the Act latency buckets, in seconds.
const ACT_BUCKETS: [f64; 10] = [0.000_05, 0.000_1, 0.000_25, 0.000_5, 0.001, 0.002, 0.005, 0.01, 0.05, 0.25];

/// Values read when rendering, not counted here.
pub struct Gauges {
    pub store_writable: bool,
    pub store_write_failures: u64,
    pub sensor_cache_bytes: usize,
    /// (open, refused) connections of the HTTP and the gRPC port.
    pub connections: [(u64, u64); 2],
    /// (transactions, submissions) of the submissions' group commit.
    pub submission_groups: (u64, u64),
}

#[derive(Default)]
pub struct Metrics {
    pub submissions: AtomicU64,
    pub checkpoint_writes: AtomicU64,
    /// Agent-steps simulated by training (every gradient estimate).
    pub training_agent_steps: AtomicU64,
    pub policy_updates: AtomicU64,
    act_buckets: [AtomicU64; ACT_BUCKETS.len()],
    act_count: AtomicU64,
    act_micros: AtomicU64,
}

impl Metrics {
    pub fn observe_act(&self, elapsed: Duration) {
        let secs = elapsed.as_secs_f64();
        for (bound, bucket) in ACT_BUCKETS.iter().zip(&self.act_buckets) {
            if secs <= *bound {
                bucket.fetch_add(1, Ordering::Relaxed);
            }
        }
        self.act_count.fetch_add(1, Ordering::Relaxed);
        self.act_micros.fetch_add(elapsed.as_micros() as u64, Ordering::Relaxed);
    }

    /// Renders everything; the gauges come from the store and the caches.
    pub fn render(&self, states: &[(&str, i64)], queue_depth: i64, running_runs: usize, gauges: &Gauges) -> String {
        let mut out = String::new();
        let get = |c: &AtomicU64| c.load(Ordering::Relaxed);
        let _ = writeln!(out, "# HELP sweep_experiments Experiments by state.\n# TYPE sweep_experiments gauge");
        for (state, n) in states {
            let _ = writeln!(out, "sweep_experiments{{state=\"{state}\"}} {n}");
        }
        let _ = writeln!(
            out,
            "# HELP sweep_queue_depth Training runs waiting for a worker.\n# TYPE sweep_queue_depth gauge\nsweep_queue_depth {queue_depth}"
        );
        let _ = writeln!(
            out,
            "# HELP sweep_running_runs Training runs in this process.\n# TYPE sweep_running_runs gauge\nsweep_running_runs {running_runs}"
        );
        for (name, help, value) in [
            (
                "sweep_store_writable",
                "1 while the database takes writes, 0 after a refused write until one commits.",
                gauges.store_writable as u64,
            ),
            ("sweep_sensor_cache_bytes", "Bytes of Act's cached sensor tables.", gauges.sensor_cache_bytes as u64),
        ] {
            let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} gauge\n{name} {value}");
        }
        for (name, help, value) in [
            (
                "sweep_submission_commits_total",
                "Transactions that committed experiment submissions (several per transaction under load: group commit).",
                gauges.submission_groups.0,
            ),
            (
                "sweep_submissions_committed_total",
                "Experiment submissions that went through those transactions (accepted or refused).",
                gauges.submission_groups.1,
            ),
            (
                "sweep_store_write_failures_total",
                "Writes the database refused (disk full, read-only, I/O error, busy); nothing of them was acknowledged.",
                gauges.store_write_failures,
            ),
            ("sweep_submissions_total", "Accepted submissions.", get(&self.submissions)),
            ("sweep_checkpoint_writes_total", "Checkpoints written.", get(&self.checkpoint_writes)),
            (
                "sweep_training_agent_steps_total",
                "Agent-steps simulated by training; rate() gives agent-steps/s.",
                get(&self.training_agent_steps),
            ),
            ("sweep_policy_updates_total", "Policy updates, every optimizer.", get(&self.policy_updates)),
        ] {
            let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} counter\n{name} {value}");
        }
        let _ = writeln!(
            out,
            "# HELP sweep_connections_open Open connections by port.\n# TYPE sweep_connections_open gauge"
        );
        for (port, (open, _)) in ["http", "grpc"].iter().zip(gauges.connections) {
            let _ = writeln!(out, "sweep_connections_open{{port=\"{port}\"}} {open}");
        }
        let _ = writeln!(
            out,
            "# HELP sweep_connections_refused_total Connections closed at once because the port had --max-connections open, or their address --max-connections-per-address.\n# TYPE sweep_connections_refused_total counter"
        );
        for (port, (_, refused)) in ["http", "grpc"].iter().zip(gauges.connections) {
            let _ = writeln!(out, "sweep_connections_refused_total{{port=\"{port}\"}} {refused}");
        }
        let _ = writeln!(out, "# HELP sweep_act_seconds Act latency.\n# TYPE sweep_act_seconds histogram");
        for (bound, bucket) in ACT_BUCKETS.iter().zip(&self.act_buckets) {
            let _ = writeln!(out, "sweep_act_seconds_bucket{{le=\"{bound}\"}} {}", get(bucket));
        }
        let count = get(&self.act_count);
        let _ = writeln!(out, "sweep_act_seconds_bucket{{le=\"+Inf\"}} {count}");
        let _ = writeln!(out, "sweep_act_seconds_sum {}", get(&self.act_micros) as f64 / 1e6);
        let _ = writeln!(out, "sweep_act_seconds_count {count}");
        out
    }
}
