//! OLPOMDP (Baxter, Bartlett & Weaver 2001): GPOMDP's online form. The
//! parameters move after every time step, theta <- theta + alpha (r - b) z,
//! with one trace per agent, z <- beta z + score (eq. 4.12: the agents' terms
//! are averaged). Traces are reset at each episode's end, as GPOMDP's are in
//! the repeating variant. An entropy bonus c adds alpha c grad H(mu(.|o_t))
//! per step, the online twin of the batch estimate's term.
//!
//! One *policy update* here is one segment of T online steps, so that curves,
//! `max_updates` and checkpoints keep their meaning: a segment starts a fresh
//! episode with zero traces, and the state between segments is theta and the
//! run's generator only. On a map distribution each segment draws its map,
//! as each rollout of the batch methods does.

use std::sync::atomic::AtomicBool;

use crate::engine::env::EnvState;
use crate::engine::gpomdp::{EstimateStats, add_entropy_logit_gradient};
use crate::engine::policy::{self, OUTPUTS, Policy};
use crate::engine::problem::Problem;
use crate::engine::rng::Rng;
use crate::engine::{Interrupted, STOP_CHECK_STEPS, check_stop};

use super::{Abandon, Trainer, all_finite, finite};
use crate::engine::problem::{Baseline, filter_baseline};
use crate::engine::train::{CurvePoint, StopReason};

/// Scratch space of online segments, reused between updates.
#[derive(Default)]
pub struct Online {
    traces: Vec<f64>,
    /// The segment's sum of (r - b) z / N: its GPOMDP estimate times T.
    delta: Vec<f64>,
    steps: usize,
    /// One step's entropy gradient.
    bonus: Vec<f64>,
    xs: Vec<f64>,
    hs: Vec<f64>,
    ps: Vec<[f64; OUTPUTS]>,
    actions: Vec<usize>,
    rewards: Vec<f64>,
}

impl Online {
    /// Runs T online steps from a fresh episode, moving `theta` after every
    /// step by `learning_rate` ((r - `baseline`) z + `entropy` grad H).
    /// Returns the segment's statistics and ||Delta||^2 of its implied
    /// estimate (sum / T).
    #[allow(clippy::too_many_arguments)] // one segment's inputs; no natural grouping
    pub fn segment(
        &mut self,
        problem: &Problem,
        theta: &mut [f64],
        learning_rate: f64,
        baseline: f64,
        entropy: f64,
        rng: &mut Rng,
    ) -> (EstimateStats, f64) {
        match self.segment_with_stop(problem, theta, learning_rate, baseline, entropy, rng, None) {
            Ok(result) => result,
            Err(Interrupted) => unreachable!("no stop flag to raise"),
        }
    }

    /// [`Online::segment`], given up once `stop` is raised (looked at every
    /// episode start and every [`STOP_CHECK_STEPS`] steps); `theta` and `rng`
    /// are then half-way, for the caller to restore.
    #[allow(clippy::too_many_arguments)] // segment's inputs and the flag
    pub fn segment_with_stop(
        &mut self,
        problem: &Problem,
        theta: &mut [f64],
        learning_rate: f64,
        baseline: f64,
        entropy: f64,
        rng: &mut Rng,
        stop: Option<&AtomicBool>,
    ) -> Result<(EstimateStats, f64), Interrupted> {
        let (n, ni, nh) = (problem.world.agents, problem.shape.inputs, problem.shape.hidden);
        let k = problem.shape.params();
        self.traces.clear();
        self.traces.resize(n * k, 0.0);
        self.delta.clear();
        self.delta.resize(k, 0.0);
        self.bonus.resize(k, 0.0);
        self.xs.resize(n * ni, 0.0);
        self.hs.resize(n * nh, 0.0);
        self.ps.resize(n, [0.0; OUTPUTS]);
        self.actions.resize(n, 0);
        self.rewards.resize(n, 0.0);
        let mut env = EnvState::new(&problem.world);
        check_stop(stop)?;
        env.reset_random(&problem.world, rng);
        let mut net = Policy::new(problem.shape, theta);
        let mut stats = EstimateStats::default();
        let mut reward_sum = 0.0;
        let t_max = problem.steps_per_estimate;
        let mut t = 0;
        while t < t_max {
            if env.done() {
                check_stop(stop)?;
                stats.episodes_completed += 1;
                env.reset_random(&problem.world, rng);
                continue;
            }
            if t % STOP_CHECK_STEPS == 0 {
                check_stop(stop)?;
            }
            for a in 0..n {
                let x = &mut self.xs[a * ni..(a + 1) * ni];
                problem.sensor.observe_cells(env.cells(), &env.positions, a, env.last_move(a), x);
                let h = &mut self.hs[a * nh..(a + 1) * nh];
                net.forward(x, h, &mut self.ps[a]);
                self.actions[a] = policy::sample(&self.ps[a], rng);
            }
            // Every agent's score is taken at the theta it acted with.
            self.bonus.fill(0.0);
            for a in 0..n {
                let z = &mut self.traces[a * k..(a + 1) * k];
                z.iter_mut().for_each(|v| *v *= problem.beta);
                let (x, h) = (&self.xs[a * ni..(a + 1) * ni], &self.hs[a * nh..(a + 1) * nh]);
                net.add_score(x, h, &self.ps[a], self.actions[a], 1.0, z);
                if entropy != 0.0 {
                    let mut dlogit = [0.0; OUTPUTS];
                    add_entropy_logit_gradient(&self.ps[a], entropy / n as f64, &mut dlogit);
                    problem.shape.add_backprop(net.theta(), x, h, &dlogit, &mut self.bonus);
                }
            }
            let done = env.step(&problem.world, &self.actions, &mut self.rewards);
            reward_sum += self.rewards.iter().sum::<f64>();
            t += 1;
            for a in 0..n {
                let w = (self.rewards[a] - baseline) / n as f64;
                let z = &self.traces[a * k..(a + 1) * k];
                for ((th, d), zi) in theta.iter_mut().zip(self.delta.iter_mut()).zip(z) {
                    *th += learning_rate * w * zi;
                    *d += w * zi;
                }
            }
            if entropy != 0.0 {
                for ((th, d), g) in theta.iter_mut().zip(self.delta.iter_mut()).zip(&self.bonus) {
                    *th += learning_rate * g;
                    *d += g;
                }
            }
            net.set_theta(theta);
            if done {
                stats.episodes_completed += 1;
                stats.completed_steps += env.steps;
                self.traces.fill(0.0);
                check_stop(stop)?;
                env.reset_random(&problem.world, rng);
            }
        }
        stats.steps = t;
        self.steps = t;
        stats.mean_reward = reward_sum / (t * n).max(1) as f64;
        stats.mean_return_to_go = stats.mean_reward;
        let norm_sq = self.implied_estimate().map(|d| d * d).sum();
        Ok((stats, norm_sq))
    }

    /// The last segment's (1/T) sum_t (r_t - b) z_t (plus the entropy term):
    /// at learning rate 0 and b = 0 this is exactly GPOMDP's estimate
    /// (Algorithm 1) of the same trajectory. With b != 0 it differs from the
    /// batch estimate's baseline term (b sum z on the reward scale against
    /// b sum score on the return scale); both leave it unbiased.
    pub fn implied_estimate(&self) -> impl Iterator<Item = f64> + '_ {
        let scale = 1.0 / self.steps.max(1) as f64;
        self.delta.iter().map(move |d| d * scale)
    }
}

impl Trainer<'_> {
    /// One OLPOMDP segment of T online steps. The baseline b is on the
    /// reward scale: the previous segment's mean reward per agent-step
    /// (`previous`) or its low-pass filter (`filtered`); the spec refuses the
    /// after-the-fact baselines (`current`, `per_step`).
    pub(super) fn olpomdp_update(&mut self) -> Result<Option<CurvePoint>, Abandon> {
        if self.state.updates >= self.settings.max_updates {
            self.state.stopped = Some(StopReason::MaxUpdates);
            return Ok(None);
        }
        // With mixed teams, segment t trains team size t mod (team sizes):
        // one simulation per update, so the sizes take turns. Each size has
        // its own baseline: with global rewards a team's reward per step
        // grows with its size, and one baseline shared by all would be far
        // off for each of them.
        let teams = self.training.teams();
        let team = (teams > 1).then(|| self.state.updates as usize % teams);
        let (previous, filtered) = match team {
            Some(i) => self.state.team_baselines.get(i).copied().unwrap_or((0.0, None)),
            None => (self.state.previous_baseline, self.state.filtered_baseline),
        };
        let b = match self.problem.baseline {
            Baseline::Previous => previous,
            Baseline::Filtered => filtered.unwrap_or(0.0),
            Baseline::None | Baseline::Current | Baseline::PerStep | Baseline::PerStepPerTeam | Baseline::Critic => 0.0,
        };
        let lr = self.settings.learning_rate;
        let entropy = self.entropy_now();
        // With a map distribution each segment draws its map; the draw comes
        // from the run's generator only then, so one-map runs keep their stream.
        let map_seed = if self.training.maps() > 1 { self.state.rng.next_u64() } else { 0 };
        let problem = self.training.pick(self.problem, self.state.updates as usize, map_seed);
        let (stats, norm_sq) = self.online.segment_with_stop(
            problem,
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
        if let Some(i) = team {
            self.state.team_baselines.resize(teams, (0.0, None));
            let r = stats.mean_reward;
            self.state.team_baselines[i] = (r, Some(filter_baseline(filtered, r)));
        }
        let point = self.finish_update(&stats, norm_sq, lr);
        if norm_sq < self.settings.gradient_tolerance {
            self.state.stopped = Some(StopReason::GradientTolerance);
        }
        Ok(Some(point))
    }
}
