//! Training: one run as a resumable state machine. One call to
//! [`Trainer::update`] is one policy update, and the whole state between
//! updates serialises to bytes ([`checkpoint`]). The methods share the
//! gradient estimates, the stop flag and the bookkeeping kept here; each
//! has its own file: [`conjpomdp`] (the thesis's, with GSEARCH), [`adam`],
//! [`olpomdp`] (the online form), [`ppo`] (clipped steps on one simulation).
//!
//! Two ways an update can be abandoned, both restoring the state to what it
//! was before that update: a non-finite number (estimate, projection, step,
//! reward, parameter, direction) ends the run as [`StopReason::Diverged`];
//! a raised stop flag ([`Trainer::with_stop`]) only pauses it, so that a run
//! resumed from [`Trainer::state`] ends exactly as an uninterrupted one.

pub mod adam;
pub mod checkpoint;
pub mod conjpomdp;
pub mod olpomdp;
pub mod ppo;
pub mod settings;

use std::collections::VecDeque;
use std::sync::atomic::AtomicBool;

pub use checkpoint::TrainingState;
pub use settings::{CurvePoint, EntropyBonus, Method, OptimizerSettings, PpoSettings, RewardConvergence, StopReason};

use super::batch::{Batch, EstimateWeights, OWN_PROBLEM, TrainingSet};
use super::gpomdp::{EstimateStats, Record, baseline_offsets, fast_estimate_with_stop};
use super::problem::{Baseline, Problem, filter_baseline};
use super::rng::Rng;
use super::{EngineError, Interrupted, check_stop};
use olpomdp::Online;

/// What an update may change before it is counted: everything but `updates`,
/// `reward_history` and `stopped`, which only change once an update has
/// succeeded (or before any work). Kept apart so that an abandoned update
/// can be undone without copying the (possibly long) reward history.
#[derive(Clone, Debug)]
struct Snapshot {
    theta: Vec<f64>,
    gradient: Vec<f64>,
    direction: Vec<f64>,
    rng: Rng,
    steps_during_learning: u64,
    gradient_evaluations: u64,
    previous_baseline: f64,
    filtered_baseline: Option<f64>,
    moments: Vec<f64>,
    team_baselines: Vec<(f64, Option<f64>)>,
    critic: Vec<f64>,
    critic_moments: Vec<f64>,
}

impl Snapshot {
    fn of(state: &TrainingState) -> Snapshot {
        let mut s = Snapshot {
            theta: Vec::new(),
            gradient: Vec::new(),
            direction: Vec::new(),
            rng: state.rng.clone(),
            steps_during_learning: 0,
            gradient_evaluations: 0,
            previous_baseline: 0.0,
            filtered_baseline: None,
            moments: Vec::new(),
            team_baselines: Vec::new(),
            critic: Vec::new(),
            critic_moments: Vec::new(),
        };
        s.save(state);
        s
    }

    /// Copies into buffers of the last update's sizes (no allocation).
    fn save(&mut self, state: &TrainingState) {
        // Every field named, so that a new one must be placed on one side.
        let TrainingState {
            theta,
            gradient,
            direction,
            rng,
            updates: _,
            steps_during_learning,
            gradient_evaluations,
            previous_baseline,
            filtered_baseline,
            reward_history: _,
            stopped: _,
            moments,
            team_baselines,
            critic,
            critic_moments,
        } = state;
        self.theta.clone_from(theta);
        self.gradient.clone_from(gradient);
        self.direction.clone_from(direction);
        self.rng.clone_from(rng);
        self.steps_during_learning = *steps_during_learning;
        self.gradient_evaluations = *gradient_evaluations;
        self.previous_baseline = *previous_baseline;
        self.filtered_baseline = *filtered_baseline;
        self.moments.clone_from(moments);
        self.team_baselines.clone_from(team_baselines);
        self.critic.clone_from(critic);
        self.critic_moments.clone_from(critic_moments);
    }

    fn restore(&self, state: &mut TrainingState) {
        state.theta.clone_from(&self.theta);
        state.gradient.clone_from(&self.gradient);
        state.direction.clone_from(&self.direction);
        state.rng.clone_from(&self.rng);
        state.steps_during_learning = self.steps_during_learning;
        state.gradient_evaluations = self.gradient_evaluations;
        state.previous_baseline = self.previous_baseline;
        state.filtered_baseline = self.filtered_baseline;
        state.moments.clone_from(&self.moments);
        state.team_baselines.clone_from(&self.team_baselines);
        state.critic.clone_from(&self.critic);
        state.critic_moments.clone_from(&self.critic_moments);
    }
}

/// Why an update was given up.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Abandon {
    Interrupted,
    Diverged,
}

impl From<Interrupted> for Abandon {
    fn from(_: Interrupted) -> Abandon {
        Abandon::Interrupted
    }
}

/// Err(Diverged) unless `x` is finite.
fn finite(x: f64) -> Result<(), Abandon> {
    if x.is_finite() { Ok(()) } else { Err(Abandon::Diverged) }
}

/// Err(Diverged) unless every entry is finite.
fn all_finite(v: &[f64]) -> Result<(), Abandon> {
    if v.iter().all(|x| x.is_finite()) { Ok(()) } else { Err(Abandon::Diverged) }
}

/// One training run: problem, settings, state and reusable scratch space.
pub struct Trainer<'p> {
    problem: &'p Problem,
    settings: OptimizerSettings,
    state: TrainingState,
    record: Record,
    batch: Batch,
    online: Online,
    /// Team sizes trained on, one per rollout in turn (OLPOMDP: one per
    /// update in turn; empty: `problem`'s).
    training: &'p TrainingSet,
    /// Threads for a batch's rollouts (results do not depend on it).
    threads: usize,
    trial: Vec<f64>,
    delta: Vec<f64>,
    /// Raised by the caller to abandon the update in progress.
    stop: Option<&'p AtomicBool>,
    /// The last call to `update` was abandoned on `stop`.
    interrupted: bool,
    /// The state as the update in progress found it.
    backup: Snapshot,
}

impl<'p> Trainer<'p> {
    /// A fresh run: weights U(-scale, scale) drawn from the run's generator.
    pub fn new(problem: &'p Problem, settings: OptimizerSettings, seed: u64) -> Trainer<'p> {
        let mut rng = Rng::new(seed, 0);
        let theta = problem.shape.init(problem.init_scale, &mut rng);
        let state = TrainingState {
            theta,
            gradient: Vec::new(),
            direction: Vec::new(),
            rng,
            updates: 0,
            steps_during_learning: 0,
            gradient_evaluations: 0,
            previous_baseline: 0.0,
            filtered_baseline: None,
            reward_history: VecDeque::new(),
            stopped: None,
            moments: Vec::new(),
            team_baselines: Vec::new(),
            critic: Vec::new(),
            critic_moments: Vec::new(),
        };
        Trainer::resume(problem, settings, state)
    }

    /// Continues from a saved state; the run then ends exactly as the
    /// uninterrupted run would have.
    pub fn resume(problem: &'p Problem, settings: OptimizerSettings, state: TrainingState) -> Trainer<'p> {
        let k = problem.shape.params();
        Trainer {
            problem,
            settings,
            backup: Snapshot::of(&state),
            state,
            record: Record::default(),
            batch: Batch::default(),
            online: Online::default(),
            training: &OWN_PROBLEM,
            threads: 1,
            trial: vec![0.0; k],
            delta: vec![0.0; k],
            stop: None,
            interrupted: false,
        }
    }

    /// Watches `stop` during every update: once it is raised, the update in
    /// progress is abandoned within a fraction of a second, the state is put
    /// back as it was before that update, `update` returns `None` and
    /// [`Trainer::interrupted`] turns true (the run is not stopped: lowering
    /// the flag, or resuming from the state, carries on bit-identically).
    pub fn with_stop(mut self, stop: &'p AtomicBool) -> Trainer<'p> {
        self.stop = Some(stop);
        self
    }

    /// Trains on these problems (team sizes, maps) instead of its own
    /// ([`TrainingSet::pick`]); evaluation stays with the run's own problem.
    pub fn with_training(mut self, training: &'p TrainingSet) -> Trainer<'p> {
        self.training = training;
        self
    }

    /// Spreads each batch of rollouts over `threads` threads.
    pub fn with_threads(mut self, threads: usize) -> Trainer<'p> {
        self.threads = threads.max(1);
        self
    }

    /// Resumes from serialised bytes, refusing a state of another shape.
    pub fn from_bytes(
        problem: &'p Problem,
        settings: OptimizerSettings,
        bytes: &[u8],
    ) -> Result<Trainer<'p>, EngineError> {
        let state = TrainingState::from_bytes(bytes)?;
        let k = problem.shape.params();
        let ok = |v: &Vec<f64>, allow_empty: bool| v.len() == k || (allow_empty && v.is_empty());
        let moments_ok = state.moments.is_empty() || state.moments.len() == 2 * k;
        if !ok(&state.theta, false) || !ok(&state.gradient, true) || !ok(&state.direction, true) || !moments_ok {
            return Err(EngineError::BadCheckpoint(format!(
                "state has {} parameters, this experiment's network has {k}",
                state.theta.len()
            )));
        }
        Ok(Trainer::resume(problem, settings, state))
    }

    pub fn state(&self) -> &TrainingState {
        &self.state
    }
    pub fn into_state(self) -> TrainingState {
        self.state
    }
    pub fn stopped(&self) -> Option<StopReason> {
        self.state.stopped
    }
    /// The last call to [`Trainer::update`] was given up on the stop flag.
    pub fn interrupted(&self) -> bool {
        self.interrupted
    }
    /// The update that produced a non-finite number, when the run stopped
    /// [`StopReason::Diverged`] (it was discarded: the state counts the ones
    /// before it).
    pub fn diverged_at_update(&self) -> Option<u64> {
        self.state.diverged_at_update()
    }

    /// GRAD(theta): one fresh simulation; writes Delta into `out`.
    fn grad(&mut self, theta_is_trial: bool, out_is_delta: bool) -> Result<EstimateStats, Interrupted> {
        let tracked = self.tracked_baseline();
        let entropy = self.entropy_now();
        let theta = if theta_is_trial { &self.trial } else { &self.state.theta };
        let out = if out_is_delta { &mut self.delta } else { &mut self.state.gradient };
        let stats = if self.settings.rollouts <= 1 && self.training.is_empty() {
            // One simulation on the run's own generator (the thesis's setting).
            let stats = self.record.simulate_with_stop(self.problem, theta, &mut self.state.rng, self.stop)?;
            let offsets = baseline_offsets(self.problem.baseline, stats.mean_return_to_go, tracked, [&self.record]);
            let offset = offsets.as_offset();
            fast_estimate_with_stop(self.problem, theta, &mut self.record, offset, entropy, out, self.stop)?;
            stats
        } else {
            let rollouts = self.settings.rollouts.max(self.training.teams());
            let seeds: Vec<u64> = (0..rollouts).map(|_| self.state.rng.next_u64()).collect();
            let weights = EstimateWeights { constant_baseline: tracked, entropy };
            self.batch.estimate(self.problem, self.training, theta, &seeds, weights, self.threads, out, self.stop)?
        };
        self.note_estimate(stats.mean_return_to_go, stats.steps);
        Ok(stats)
    }

    /// The baseline value carried between updates (`previous`, `filtered`;
    /// 0 for the others, which measure theirs on each batch).
    fn tracked_baseline(&self) -> f64 {
        match self.problem.baseline {
            Baseline::Previous => self.state.previous_baseline,
            Baseline::Filtered => self.state.filtered_baseline.unwrap_or(0.0),
            Baseline::None | Baseline::Current | Baseline::PerStep | Baseline::PerStepPerTeam | Baseline::Critic => 0.0,
        }
    }

    /// The entropy bonus's coefficient for the update in progress.
    fn entropy_now(&self) -> f64 {
        self.settings.entropy.map_or(0.0, |e| e.at(self.state.updates))
    }

    /// Books one estimate: its baseline quantity b for the `previous` and
    /// `filtered` baselines, and its steps.
    fn note_estimate(&mut self, b: f64, steps: usize) {
        self.state.previous_baseline = b;
        self.state.filtered_baseline = Some(filter_baseline(self.state.filtered_baseline, b));
        self.state.steps_during_learning += steps as u64;
        self.state.gradient_evaluations += 1;
    }

    /// One policy update; `None` once the run has stopped, or when the
    /// update was abandoned on the stop flag ([`Trainer::interrupted`]).
    pub fn update(&mut self) -> Option<CurvePoint> {
        self.interrupted = false;
        if self.state.stopped.is_some() {
            return None;
        }
        if check_stop(self.stop).is_err() {
            self.interrupted = true;
            return None;
        }
        self.backup.save(&self.state);
        let result = match self.settings.method {
            Method::Conjpomdp => self.conjpomdp_update(),
            Method::Adam => self.adam_update(),
            Method::Olpomdp => self.olpomdp_update(),
            Method::Ppo => self.ppo_update(),
        };
        match result {
            Ok(point) => point,
            Err(abandon) => {
                self.backup.restore(&mut self.state);
                match abandon {
                    Abandon::Interrupted => self.interrupted = true,
                    Abandon::Diverged => self.state.stopped = Some(StopReason::Diverged),
                }
                None
            }
        }
    }

    /// Counts the update, feeds the convergence test, and reports it.
    fn finish_update(&mut self, stats: &EstimateStats, gradient_norm_sq: f64, step_size: f64) -> CurvePoint {
        self.state.updates += 1;
        self.note_reward(stats.mean_reward);
        CurvePoint {
            update: self.state.updates,
            mean_steps: stats.mean_episode_steps(),
            mean_reward: stats.mean_reward,
            gradient_norm_sq,
            steps_during_learning: self.state.steps_during_learning,
            step_size,
        }
    }

    fn note_reward(&mut self, reward: f64) {
        let Some(rc) = self.settings.reward_convergence else {
            return;
        };
        let history = &mut self.state.reward_history;
        history.push_back(reward);
        while history.len() > 2 * rc.window {
            history.pop_front();
        }
        if history.len() == 2 * rc.window {
            let older: f64 = history.iter().take(rc.window).sum::<f64>() / rc.window as f64;
            let recent: f64 = history.iter().skip(rc.window).sum::<f64>() / rc.window as f64;
            if recent - older < rc.tolerance * older.abs() {
                self.state.stopped = Some(StopReason::RewardConverged);
            }
        }
    }

    /// Runs to the end, handing every curve point to `on_point`; `keep_going`
    /// is asked before each update (cancellation).
    pub fn run(&mut self, mut on_point: impl FnMut(&CurvePoint), mut keep_going: impl FnMut() -> bool) {
        while keep_going() {
            match self.update() {
                Some(point) => on_point(&point),
                None => break,
            }
        }
    }
}

#[inline]
pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}
