//! CONJPOMDP (thesis Algorithm 2, Polak-Ribiere) with GSEARCH (Algorithm 3),
//! as a resumable state machine: one call to [`Trainer::update`] is one policy
//! update, and the whole state between updates serialises to bytes.
//!
//! Every gradient evaluation is a fresh GPOMDP simulation. Every line search
//! starts at s0 (SPEC: carrying the last step size over made most runs
//! collapse into saturated, looping policies); trial points are all measured
//! from the same start point theta0; after `line_search_tries` bracketing
//! evaluations without a bracket, no step is taken.
//!
//! Two ways an update can be abandoned, both restoring the state to what it
//! was before that update: a non-finite number (estimate, projection, step,
//! reward, parameter, direction) ends the run as [`StopReason::Diverged`];
//! a raised stop flag ([`Trainer::with_stop`]) only pauses it, so that a run
//! resumed from [`Trainer::state`] ends exactly as an uninterrupted one.

use std::collections::VecDeque;
use std::sync::atomic::AtomicBool;

use serde::{Deserialize, Serialize};

use super::batch::{Batch, EstimateWeights};
use super::gpomdp::{EstimateStats, Offset, Record, fast_estimate_with_stop, per_step_baseline};
use super::olpomdp::Online;
use super::problem::{BASELINE_FILTER_ALPHA, Baseline, Problem};
use super::rng::Rng;
use super::{EngineError, Interrupted, check_stop};

/// How a run turns gradient estimates into policy updates.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// The thesis's: conjugate directions with a GSEARCH line search.
    #[default]
    Conjpomdp,
    /// Adam (Kingma & Ba) ascent on each GPOMDP estimate: one estimate per
    /// update, no line search.
    Adam,
    /// OLPOMDP: GPOMDP's online form, theta moves after every time step by
    /// `learning_rate` (r - b) z; one policy update is T such steps.
    Olpomdp,
}

fn one() -> usize {
    1
}

fn default_learning_rate() -> f64 {
    0.01
}

/// Settings of the search (spec field `optimizer`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct OptimizerSettings {
    #[serde(default)]
    pub method: Method,
    /// Independent simulations of T steps averaged into every gradient
    /// estimate, each from its own seed (drawn in order from the run's
    /// generator, so the result does not depend on the thread count).
    #[serde(default = "one")]
    pub rollouts: usize,
    /// Adam's step size, or OLPOMDP's per-step one (ignored by `conjpomdp`).
    #[serde(default = "default_learning_rate")]
    pub learning_rate: f64,
    /// s0: the first trial step of every line search.
    pub initial_step: f64,
    /// epsilon: stop when ||Delta||^2 < epsilon; also GSEARCH's resolution.
    pub gradient_tolerance: f64,
    pub max_updates: u64,
    /// Bracketing evaluations per line search before giving up (no step).
    pub line_search_tries: u32,
    /// Stop when the average reward has stopped improving (thesis 5.2.1).
    pub reward_convergence: Option<RewardConvergence>,
    /// Beyond the thesis: an entropy bonus added to every estimate.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub entropy: Option<EntropyBonus>,
}

/// c_t * grad of the mean policy entropy over the estimate's observations is
/// added to each estimate, c_t = coefficient * (1 - t / anneal_updates)
/// falling to 0 (constant when `anneal_updates` is absent), so that the
/// policy explores early and still ends near-deterministic.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct EntropyBonus {
    pub coefficient: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub anneal_updates: Option<u64>,
    /// Where the annealed coefficient ends (default 0); a negative value
    /// turns the bonus into a penalty that sharpens the final policy.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub final_coefficient: f64,
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

impl EntropyBonus {
    /// The coefficient at policy update `t` (0-based).
    pub fn at(&self, t: u64) -> f64 {
        match self.anneal_updates {
            None => self.coefficient,
            Some(n) => {
                let progress = (t as f64 / n.max(1) as f64).min(1.0);
                if self.final_coefficient == 0.0 {
                    // Kept in this form so that existing runs stay bit-identical.
                    self.coefficient * (1.0 - progress)
                } else {
                    self.coefficient + (self.final_coefficient - self.coefficient) * progress
                }
            }
        }
    }
}

/// Thesis 5.2.1's third criterion, made precise: with m1 the mean of the
/// per-update average reward over the previous `window` updates and m2 over
/// the last `window`, stop once m2 - m1 < tolerance * |m1|.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RewardConvergence {
    pub window: usize,
    pub tolerance: f64,
}

/// Why a run stopped.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    GradientTolerance,
    MaxUpdates,
    RewardConverged,
    /// An update produced a non-finite number; the run keeps the parameters
    /// of the update before (kept last: checkpoints store the variant index).
    Diverged,
}

/// One point of a learning curve: what one policy update measured.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct CurvePoint {
    /// 1-based index of the policy update.
    pub update: u64,
    /// Average steps per episode in the simulation at the updated parameters
    /// (Adam: at the parameters before the step; OLPOMDP: over the segment,
    /// while they moved).
    pub mean_steps: f64,
    /// Average reward per agent-step in that simulation.
    pub mean_reward: f64,
    /// ||Delta||^2 of the gradient estimate of that simulation.
    pub gradient_norm_sq: f64,
    /// Time steps simulated by this run so far, every estimate counted.
    pub steps_during_learning: u64,
    /// Step taken along the search direction (0 when GSEARCH gave up).
    pub step_size: f64,
}

/// Everything that decides what a run does next. Serialised as a checkpoint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainingState {
    pub theta: Vec<f64>,
    /// g: the last gradient estimate (empty before the first one).
    pub gradient: Vec<f64>,
    /// h: the conjugate search direction.
    pub direction: Vec<f64>,
    pub rng: Rng,
    pub updates: u64,
    pub steps_during_learning: u64,
    pub gradient_evaluations: u64,
    /// b measured by the previous estimate (`previous` baseline).
    pub previous_baseline: f64,
    /// Low-pass filtered b (`filtered` baseline); `None` before the first.
    pub filtered_baseline: Option<f64>,
    /// Per-update average rewards kept for the convergence test (2 windows).
    pub reward_history: VecDeque<f64>,
    pub stopped: Option<StopReason>,
    /// Adam's first then second moment estimates (empty for CONJPOMDP).
    pub moments: Vec<f64>,
}

/// Version 1 states (before `moments`), still read so that checkpoints
/// written by an older server resume.
#[derive(Deserialize)]
struct TrainingStateV1 {
    theta: Vec<f64>,
    gradient: Vec<f64>,
    direction: Vec<f64>,
    rng: Rng,
    updates: u64,
    steps_during_learning: u64,
    gradient_evaluations: u64,
    previous_baseline: f64,
    filtered_baseline: Option<f64>,
    reward_history: VecDeque<f64>,
    stopped: Option<StopReason>,
}

/// Version tag in front of serialised states; bump on any layout change.
const STATE_VERSION: u8 = 2;

impl TrainingState {
    /// The update that produced a non-finite number when the run stopped
    /// [`StopReason::Diverged`]: the one after the last counted update.
    pub fn diverged_at_update(&self) -> Option<u64> {
        (self.stopped == Some(StopReason::Diverged)).then_some(self.updates + 1)
    }

    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = vec![STATE_VERSION];
        // Serialising plain data into a Vec cannot fail.
        out.extend(postcard::to_allocvec(self).unwrap_or_default());
        out
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<TrainingState, EngineError> {
        let bad = |e: postcard::Error| EngineError::BadCheckpoint(format!("cannot decode training state: {e}"));
        match bytes.split_first() {
            Some((&STATE_VERSION, body)) => postcard::from_bytes(body).map_err(bad),
            Some((1, body)) => {
                let v1: TrainingStateV1 = postcard::from_bytes(body).map_err(bad)?;
                Ok(TrainingState {
                    theta: v1.theta,
                    gradient: v1.gradient,
                    direction: v1.direction,
                    rng: v1.rng,
                    updates: v1.updates,
                    steps_during_learning: v1.steps_during_learning,
                    gradient_evaluations: v1.gradient_evaluations,
                    previous_baseline: v1.previous_baseline,
                    filtered_baseline: v1.filtered_baseline,
                    reward_history: v1.reward_history,
                    stopped: v1.stopped,
                    moments: Vec::new(),
                })
            }
            Some((v, _)) => Err(EngineError::BadCheckpoint(format!("unknown training state version {v}"))),
            None => Err(EngineError::BadCheckpoint("empty training state".into())),
        }
    }
}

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
    /// Team sizes trained on, one per rollout in turn (empty: `problem`'s).
    teams: &'p [Problem],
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
            teams: &[],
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

    /// Trains on these team sizes (problems of one shape), rollout r on
    /// `teams[r % len]`; evaluation stays with the problem's own team.
    pub fn with_teams(mut self, teams: &'p [Problem]) -> Trainer<'p> {
        self.teams = teams;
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
        let theta = if theta_is_trial { &self.trial } else { &self.state.theta };
        let out = if out_is_delta { &mut self.delta } else { &mut self.state.gradient };
        let tracked = match self.problem.baseline {
            Baseline::Previous => self.state.previous_baseline,
            Baseline::Filtered => self.state.filtered_baseline.unwrap_or(0.0),
            Baseline::None | Baseline::Current | Baseline::PerStep => 0.0,
        };
        let entropy = self.settings.entropy.map_or(0.0, |e| e.at(self.state.updates));
        let stats = if self.settings.rollouts <= 1 && self.teams.is_empty() {
            // One simulation on the run's own generator (the thesis's setting).
            let stats = self.record.simulate_with_stop(self.problem, theta, &mut self.state.rng, self.stop)?;
            let per_step;
            let offset = match self.problem.baseline {
                Baseline::Current => Offset::Constant(stats.mean_return_to_go),
                Baseline::PerStep => {
                    per_step = per_step_baseline([&self.record]);
                    Offset::ByEpisodeStep(&per_step)
                }
                Baseline::None | Baseline::Previous | Baseline::Filtered => Offset::Constant(tracked),
            };
            fast_estimate_with_stop(self.problem, theta, &mut self.record, offset, entropy, out, self.stop)?;
            stats
        } else {
            let rollouts = self.settings.rollouts.max(self.teams.len());
            let seeds: Vec<u64> = (0..rollouts).map(|_| self.state.rng.next_u64()).collect();
            let weights = EstimateWeights { constant_baseline: tracked, entropy };
            self.batch.estimate(self.problem, self.teams, theta, &seeds, weights, self.threads, out, self.stop)?
        };
        self.note_estimate(stats.mean_return_to_go, stats.steps);
        Ok(stats)
    }

    /// Books one estimate: its baseline quantity b for the `previous` and
    /// `filtered` baselines, and its steps.
    fn note_estimate(&mut self, b: f64, steps: usize) {
        self.state.previous_baseline = b;
        self.state.filtered_baseline = Some(match self.state.filtered_baseline {
            None => b,
            Some(f) => f + BASELINE_FILTER_ALPHA * (b - f),
        });
        self.state.steps_during_learning += steps as u64;
        self.state.gradient_evaluations += 1;
    }

    /// Delta . h at theta0 + s h, with Delta written to `self.delta`.
    fn projection_at(&mut self, step: f64) -> Result<f64, Abandon> {
        for ((t, th), h) in self.trial.iter_mut().zip(&self.state.theta).zip(&self.state.direction) {
            *t = th + step * h;
        }
        self.grad(true, true)?;
        // A non-finite projection would silently fail every comparison below
        // and end the search with no step.
        let p = dot(&self.delta, &self.state.direction);
        finite(p)?;
        Ok(p)
    }

    /// GSEARCH: returns the chosen step size, 0 if nothing was bracketed.
    fn gsearch(&mut self) -> Result<f64, Abandon> {
        let eps = self.settings.gradient_tolerance;
        let tries = self.settings.line_search_tries;
        let mut s = self.settings.initial_step;
        let mut p = self.projection_at(s)?;
        let (s_minus, p_minus, s_plus, p_plus);
        if p < 0.0 {
            // Step back to bracket the maximum.
            let (mut sp, mut pp) = (s, p);
            let mut bracketed = false;
            for _ in 0..tries {
                (sp, pp) = (s, p);
                s /= 2.0;
                p = self.projection_at(s)?;
                if p > -eps {
                    bracketed = true;
                    break;
                }
            }
            if !bracketed {
                return Ok(0.0);
            }
            (s_minus, p_minus, s_plus, p_plus) = (s, p, sp, pp);
        } else {
            // Step forward to bracket the maximum.
            let (mut sm, mut pm) = (s, p);
            let mut bracketed = false;
            for _ in 0..tries {
                (sm, pm) = (s, p);
                s *= 2.0;
                p = self.projection_at(s)?;
                if p < eps {
                    bracketed = true;
                    break;
                }
            }
            if !bracketed {
                return Ok(0.0);
            }
            (s_minus, p_minus, s_plus, p_plus) = (sm, pm, s, p);
        }
        let step = if p_minus > 0.0 && p_plus < 0.0 {
            (s_minus * p_plus - s_plus * p_minus) / (p_plus - p_minus)
        } else {
            (s_minus + s_plus) / 2.0
        };
        finite(step)?;
        Ok(step)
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

    /// Adam ascent: one fresh estimate at theta, then
    /// theta += lr m_hat / (sqrt(v_hat) + eps). The curve point reports that
    /// estimate's simulation (at theta before the step).
    fn adam_update(&mut self) -> Result<Option<CurvePoint>, Abandon> {
        const BETA1: f64 = 0.9;
        const BETA2: f64 = 0.999;
        const EPS: f64 = 1e-8;
        if self.state.updates >= self.settings.max_updates {
            self.state.stopped = Some(StopReason::MaxUpdates);
            return Ok(None);
        }
        let k = self.problem.shape.params();
        if self.state.moments.len() != 2 * k {
            self.state.moments = vec![0.0; 2 * k];
        }
        let stats = self.grad(false, true)?;
        let delta_norm = dot(&self.delta, &self.delta);
        finite(delta_norm)?;
        finite(stats.mean_reward)?;
        if delta_norm < self.settings.gradient_tolerance {
            self.state.stopped = Some(StopReason::GradientTolerance);
            return Ok(None);
        }
        let t = (self.state.updates + 1) as i32;
        let (c1, c2) = (1.0 - BETA1.powi(t), 1.0 - BETA2.powi(t));
        let lr = self.settings.learning_rate;
        let (m, v) = self.state.moments.split_at_mut(k);
        for (((th, g), m), v) in self.state.theta.iter_mut().zip(&self.delta).zip(m).zip(v) {
            *m = BETA1 * *m + (1.0 - BETA1) * g;
            *v = BETA2 * *v + (1.0 - BETA2) * g * g;
            *th += lr * (*m / c1) / ((*v / c2).sqrt() + EPS);
        }
        all_finite(&self.state.theta)?;
        all_finite(&self.state.moments)?;
        Ok(Some(self.finish_update(&stats, delta_norm, lr)))
    }

    /// One OLPOMDP segment of T online steps. The baseline b is on the
    /// reward scale: the previous segment's mean reward per agent-step
    /// (`previous`) or its low-pass filter (`filtered`); the spec refuses the
    /// after-the-fact baselines (`current`, `per_step`).
    fn olpomdp_update(&mut self) -> Result<Option<CurvePoint>, Abandon> {
        if self.state.updates >= self.settings.max_updates {
            self.state.stopped = Some(StopReason::MaxUpdates);
            return Ok(None);
        }
        let b = match self.problem.baseline {
            Baseline::Previous => self.state.previous_baseline,
            Baseline::Filtered => self.state.filtered_baseline.unwrap_or(0.0),
            Baseline::None | Baseline::Current | Baseline::PerStep => 0.0,
        };
        let lr = self.settings.learning_rate;
        let entropy = self.settings.entropy.map_or(0.0, |e| e.at(self.state.updates));
        let (stats, norm_sq) = self.online.segment_with_stop(
            self.problem,
            &mut self.state.theta,
            lr,
            b,
            entropy,
            &mut self.state.rng,
            self.stop,
        )?;
        // theta moved every step: one look at the end sees any step's overflow.
        finite(norm_sq)?;
        finite(stats.mean_reward)?;
        all_finite(&self.state.theta)?;
        self.note_estimate(stats.mean_reward, stats.steps);
        let point = self.finish_update(&stats, norm_sq, lr);
        if norm_sq < self.settings.gradient_tolerance {
            self.state.stopped = Some(StopReason::GradientTolerance);
        }
        Ok(Some(point))
    }

    /// One CONJPOMDP iteration.
    fn conjpomdp_update(&mut self) -> Result<Option<CurvePoint>, Abandon> {
        if self.state.gradient.is_empty() {
            self.state.gradient = vec![0.0; self.problem.shape.params()];
            let stats = self.grad(false, false)?;
            finite(stats.mean_reward)?;
            self.state.direction = self.state.gradient.clone();
        }
        let g_norm = dot(&self.state.gradient, &self.state.gradient);
        finite(g_norm)?;
        if g_norm < self.settings.gradient_tolerance {
            self.state.stopped = Some(StopReason::GradientTolerance);
            return Ok(None);
        }
        if self.state.updates >= self.settings.max_updates {
            self.state.stopped = Some(StopReason::MaxUpdates);
            return Ok(None);
        }
        let step = self.gsearch()?;
        for (th, h) in self.state.theta.iter_mut().zip(&self.state.direction) {
            *th += step * h;
        }
        all_finite(&self.state.theta)?;
        let stats = self.grad(false, true)?;
        finite(stats.mean_reward)?;
        // Polak-Ribiere: gamma = (Delta - g).Delta / ||g||^2, h = Delta + gamma h.
        let delta_norm = dot(&self.delta, &self.delta);
        finite(delta_norm)?;
        // ||g||^2 can underflow to 0 once the softmax saturates (scores near
        // 1e-303): gamma = 0/0 would turn h, and then theta, into NaN.
        let gamma = (delta_norm - dot(&self.state.gradient, &self.delta)) / g_norm;
        finite(gamma)?;
        for (h, d) in self.state.direction.iter_mut().zip(&self.delta) {
            *h = d + gamma * *h;
        }
        let along = dot(&self.state.direction, &self.delta);
        // Any non-finite entry of h makes this non-finite (inf * 0 is NaN).
        finite(along)?;
        if along < 0.0 {
            self.state.direction.copy_from_slice(&self.delta);
        }
        self.state.gradient.copy_from_slice(&self.delta);
        Ok(Some(self.finish_update(&stats, delta_norm, step)))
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn entropy_schedule_moves_linearly_then_holds() {
        let fade = EntropyBonus { coefficient: 2.0, anneal_updates: Some(4), final_coefficient: 0.0 };
        let got: Vec<f64> = (0..6).map(|t| fade.at(t)).collect();
        assert_eq!(got, vec![2.0, 1.5, 1.0, 0.5, 0.0, 0.0]);
        let sharpen = EntropyBonus { final_coefficient: -1.0, ..fade };
        let got: Vec<f64> = (0..6).map(|t| sharpen.at(t)).collect();
        assert_eq!(got, vec![2.0, 1.25, 0.5, -0.25, -1.0, -1.0]);
        let constant = EntropyBonus { anneal_updates: None, ..fade };
        assert_eq!(constant.at(1_000), 2.0);
    }

    /// `Diverged` came last, so the variant indices that older checkpoints
    /// store keep their meaning; it serialises as "diverged".
    #[test]
    fn diverged_is_the_last_stop_reason() {
        let reasons =
            [StopReason::GradientTolerance, StopReason::MaxUpdates, StopReason::RewardConverged, StopReason::Diverged];
        for (i, r) in reasons.iter().enumerate() {
            assert_eq!(postcard::to_allocvec(r).ok(), Some(vec![i as u8]));
        }
        assert_eq!(serde_json::to_string(&StopReason::Diverged).ok().as_deref(), Some("\"diverged\""));
    }

    /// A version-1 checkpoint (written before Adam's moments existed) still
    /// resumes: its bytes are version 2's without the trailing empty vector.
    #[test]
    fn version_1_states_are_read() {
        let mut rng = Rng::new(4, 0);
        let state = TrainingState {
            theta: vec![0.5, -1.0],
            gradient: vec![0.1, 0.2],
            direction: vec![0.3, 0.4],
            rng: rng.clone(),
            updates: 7,
            steps_during_learning: 700,
            gradient_evaluations: 30,
            previous_baseline: -0.5,
            filtered_baseline: Some(-0.4),
            reward_history: VecDeque::from(vec![0.1, 0.2]),
            stopped: None,
            moments: Vec::new(),
        };
        let mut v1 = state.to_bytes();
        assert_eq!(v1.pop(), Some(0), "an empty moments vector is one zero byte");
        v1[0] = 1;
        assert_eq!(TrainingState::from_bytes(&v1).ok(), Some(state.clone()));
        rng.next_u64();
        assert_eq!(TrainingState::from_bytes(&state.to_bytes()).ok(), Some(state));
    }
}
