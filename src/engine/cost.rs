//! Upper bounds on what one experiment can cost, computed from its spec
//! alone, so a server can refuse a submission before it holds a worker for
//! days or fills the disk (the server's limits are flags; see `sweep serve
//! --help`).

use serde::Serialize;

use super::policy::{OUTPUTS, Shape};
use super::sensor::observation_len;
use super::spec::{Experiment, SpecError};
use super::train::Method;

/// Bytes one curve point takes in the database, key and row overhead
/// included (measured on SQLite: about 100; rounded up).
pub const CURVE_POINT_BYTES: u64 = 128;

/// The worst case of one experiment, per run unless named otherwise.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct Cost {
    /// Agent-steps simulated by one run if it never stops early: training
    /// (every estimate of every update, line-search trials included) plus
    /// the final evaluation at its episode cap.
    pub run_agent_steps: u64,
    /// Bytes of one gradient estimate's record, held in memory while it runs.
    pub record_bytes: u64,
    /// Bytes of one serialised training state (a checkpoint).
    pub checkpoint_bytes: u64,
    /// Bytes the whole experiment may leave in the database: every run's
    /// kept checkpoints, its curve and its policy.
    pub stored_bytes: u64,
}

/// Bytes of one gradient estimate's record: per agent-step the inputs, the
/// hidden activations and their scores, and a few scalars, as f64, plus
/// PPO's activations at the new parameters and advantage (`surrogate`); the
/// spec's hard limit and the server's flag use this one formula.
pub fn record_bytes(
    steps: usize,
    team: usize,
    inputs: usize,
    hidden: usize,
    rollouts: usize,
    surrogate: bool,
) -> usize {
    let per_row = inputs + 2 * hidden + 10 + if surrogate { hidden + OUTPUTS + 1 } else { 0 };
    steps.saturating_mul(team).saturating_mul(per_row).saturating_mul(8).saturating_mul(rollouts)
}

impl Experiment {
    /// Inputs of the network (the observation's length).
    fn inputs(&self) -> usize {
        observation_len(self.sensor_layers.len(), self.observe_others, self.agents, self.extras())
    }

    /// The largest team any rollout simulates.
    fn largest_team(&self) -> usize {
        self.train_agents.iter().copied().max().unwrap_or(self.agents).max(self.agents)
    }

    /// Gradient estimates one policy update may take at most.
    pub fn estimates_per_update(&self) -> u64 {
        match self.optimizer.method {
            // One gradient, the first trial step, then up to `tries` more.
            Method::Conjpomdp => 2 + u64::from(self.optimizer.line_search_tries),
            Method::Adam | Method::Olpomdp => 1,
            // The simulation, then each epoch's pass over its rows (a
            // forward and a backward pass, about one simulated step each).
            Method::Ppo => 1 + self.optimizer.ppo.unwrap_or_default().epochs as u64,
        }
    }

    /// The network's parameter count.
    pub fn parameter_count(&self) -> usize {
        Shape { inputs: self.inputs(), hidden: self.hidden }.params()
    }

    /// Upper bounds of this experiment's cost, for `checkpoints_kept`
    /// checkpoints per run.
    pub fn cost(&self, checkpoints_kept: u64) -> Cost {
        let team = self.largest_team() as u64;
        let rollouts = self.optimizer.rollouts as u64;
        let steps = self.steps_per_estimate as u64;
        let training = self
            .optimizer
            .max_updates
            .saturating_mul(self.estimates_per_update())
            .saturating_mul(steps)
            .saturating_mul(rollouts)
            .saturating_mul(team);
        let held_out = self.map_distribution.map_or(0, |d| d.held_out_maps * d.held_out_episodes);
        let evaluation = ((self.evaluation_episodes + held_out) as u64)
            .saturating_mul(self.max_episode_steps as u64)
            .saturating_mul(self.agents as u64);
        let record_bytes = record_bytes(
            self.steps_per_estimate,
            self.largest_team(),
            self.inputs(),
            self.hidden,
            self.optimizer.rollouts,
            self.optimizer.method == Method::Ppo,
        ) as u64;
        let params = self.parameter_count() as u64;
        // theta, g, h and Adam's two moments, as f64, plus the small fields
        // and the convergence history (two windows of f64).
        let window = self.optimizer.reward_convergence.map_or(0, |rc| rc.window as u64);
        let checkpoint_bytes = params * 5 * 8 + 2 * window * 8 + 256;
        let per_run = checkpoint_bytes
            .saturating_mul(checkpoints_kept + 1)
            .saturating_add(self.optimizer.max_updates.saturating_mul(CURVE_POINT_BYTES))
            .saturating_add(params * 8);
        Cost {
            run_agent_steps: training.saturating_add(evaluation),
            record_bytes,
            checkpoint_bytes,
            stored_bytes: per_run.saturating_mul(self.runs as u64),
        }
    }
}

/// What a server accepts; each bound is one `sweep serve` flag.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct CostLimits {
    pub run_agent_steps: u64,
    pub record_bytes: u64,
    pub stored_bytes: u64,
}

impl Default for CostLimits {
    fn default() -> Self {
        CostLimits { run_agent_steps: 20_000_000_000, record_bytes: 1 << 30, stored_bytes: 2 << 30 }
    }
}

impl CostLimits {
    /// Refuses `cost` with the field a user would change and the flag an
    /// operator would raise.
    pub fn check(&self, cost: &Cost) -> Result<(), SpecError> {
        let mib = |b: u64| b.div_ceil(1 << 20);
        if cost.run_agent_steps > self.run_agent_steps {
            return Err(SpecError {
                field: "optimizer.max_updates".into(),
                value: String::new(),
                rule: format!(
                    "one run may simulate up to {} agent-steps (max_updates x estimates per update x steps_per_estimate x rollouts x agents, plus evaluation_episodes x max_episode_steps x agents); this server accepts at most {} (--max-run-agent-steps)",
                    cost.run_agent_steps, self.run_agent_steps
                ),
            });
        }
        if cost.record_bytes > self.record_bytes {
            return Err(SpecError {
                field: "steps_per_estimate".into(),
                value: String::new(),
                rule: format!(
                    "one gradient estimate would hold {} MiB in memory; this server accepts at most {} MiB (--max-record-mib)",
                    mib(cost.record_bytes),
                    mib(self.record_bytes)
                ),
            });
        }
        if cost.stored_bytes > self.stored_bytes {
            return Err(SpecError {
                field: "runs".into(),
                value: String::new(),
                rule: format!(
                    "the experiment may store up to {} MiB (checkpoints of {} KiB, curves and policies of all runs); this server accepts at most {} MiB (--max-stored-mib)",
                    mib(cost.stored_bytes),
                    cost.checkpoint_bytes.div_ceil(1024),
                    mib(self.stored_bytes)
                ),
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use crate::engine::spec::ExperimentSpec;

    fn cost(json: &str) -> super::Cost {
        let spec: ExperimentSpec = serde_json::from_str(json).expect("spec");
        spec.resolve().expect("valid").cost(3)
    }

    #[test]
    fn grows_with_what_it_counts() {
        let base = cost(r#"{"map": "thesis-6x6", "runs": 1}"#);
        let more_updates = cost(r#"{"map": "thesis-6x6", "runs": 1, "optimizer": {"max_updates": 20000}}"#);
        let more_runs = cost(r#"{"map": "thesis-6x6", "runs": 4}"#);
        assert!(more_updates.run_agent_steps > base.run_agent_steps);
        assert_eq!(more_runs.run_agent_steps, base.run_agent_steps, "per run");
        assert_eq!(more_runs.stored_bytes, 4 * base.stored_bytes);
        let wide = cost(r#"{"map": "thesis-6x6", "runs": 1, "hidden": 256}"#);
        assert!(wide.checkpoint_bytes > base.checkpoint_bytes && wide.record_bytes > base.record_bytes);
    }

    #[test]
    fn the_default_6x6_run_is_bounded_by_its_parts() {
        // 10 000 updates x (2 + 4) estimates x 100 steps, one agent, plus
        // 1000 evaluation episodes x 32 x 36 steps.
        let c = cost(r#"{"map": "thesis-6x6", "runs": 1}"#);
        assert_eq!(c.run_agent_steps, 10_000 * 6 * 100 + 1000 * 32 * 36);
    }

    #[test]
    fn limits_name_the_field_and_the_flag() {
        let c = cost(r#"{"map": "thesis-6x6", "runs": 10}"#);
        assert!(super::CostLimits::default().check(&c).is_ok());
        let tight = super::CostLimits { run_agent_steps: c.run_agent_steps - 1, ..Default::default() };
        let e = tight.check(&c).expect_err("over");
        assert_eq!(e.field, "optimizer.max_updates");
        assert!(e.rule.contains("--max-run-agent-steps"), "{e}");
        let tight = super::CostLimits { record_bytes: c.record_bytes - 1, ..Default::default() };
        assert_eq!(tight.check(&c).expect_err("over").field, "steps_per_estimate");
        let tight = super::CostLimits { stored_bytes: c.stored_bytes - 1, ..Default::default() };
        let e = tight.check(&c).expect_err("over");
        assert_eq!(e.field, "runs");
        assert!(e.rule.contains("--max-stored-mib"), "{e}");
    }

    /// Every example spec in the repository fits the default limits.
    #[test]
    fn examples_fit_the_defaults() {
        let mut dirs = vec![std::path::PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/examples"))];
        let mut largest = (0, String::new());
        while let Some(dir) = dirs.pop() {
            for entry in std::fs::read_dir(&dir).expect("examples") {
                let path = entry.expect("entry").path();
                if path.is_dir() {
                    dirs.push(path);
                    continue;
                }
                if path.extension().is_none_or(|e| e != "json") {
                    continue;
                }
                let text = std::fs::read_to_string(&path).expect("read");
                let doc: serde_json::Value = serde_json::from_str(&text).expect("json");
                let experiments = match crate::engine::variants::expand(&doc).expect("valid sweep") {
                    Some(children) => children.into_iter().map(|c| c.experiment).collect(),
                    None => vec![crate::engine::spec::Experiment::from_json(&text).expect("valid")],
                };
                for e in experiments {
                    let c = e.cost(3);
                    super::CostLimits::default().check(&c).unwrap_or_else(|err| panic!("{}: {err}", path.display()));
                    if c.run_agent_steps > largest.0 {
                        largest = (c.run_agent_steps, path.display().to_string());
                    }
                }
            }
        }
        println!("largest run: {} agent-steps ({})", largest.0, largest.1);
    }
}
