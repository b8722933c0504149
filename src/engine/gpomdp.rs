//! GPOMDP gradient estimates (thesis Algorithm 1, eqs. 4.12, 5.1, 5.4).
//!
//! One simulation of T time steps is recorded; two estimators read the same
//! record, so both see the very same random draws:
//! - [`trace_estimate`], the reference: one eligibility trace z per agent,
//!   z <- beta z + score, Delta <- Delta + (r z_mean - Delta)/(t+1);
//! - [`fast_estimate`], used in training: each step's score weighted by its
//!   discounted reward-to-go at the episode's end (or at T), one pass, no trace.
//!
//! They agree to rounding (tested to 1e-9).

use std::sync::atomic::AtomicBool;

use super::baselines::greedy_oracle_moves;
use super::env::EnvState;
use super::outer::outer_sum;
use super::policy::{self, OUTPUTS, Policy, Shape};
use super::problem::{Baseline, EpisodeMode, Problem};
use super::rng::Rng;
use super::sensor::TARGET_VALUE;
use super::{Interrupted, STOP_CHECK_STEPS, check_stop};

mod imitation;
mod ppo;

/// What one gradient estimate measured besides the gradient itself.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EstimateStats {
    /// Time steps simulated (each is one move of every agent).
    pub steps: usize,
    /// Episodes that reached the terminal state.
    pub episodes_completed: usize,
    /// Sum of the completed episodes' lengths.
    pub completed_steps: usize,
    /// Mean reward per agent per time step.
    pub mean_reward: f64,
    /// Mean discounted reward-to-go J(t+1) over agents and steps: the
    /// baseline quantity b (see [`Baseline`](super::problem::Baseline)).
    pub mean_return_to_go: f64,
}

impl EstimateStats {
    /// Average episode length: over completed episodes, else the steps spent
    /// (a lower bound, when no episode finished within T).
    pub fn mean_episode_steps(&self) -> f64 {
        if self.episodes_completed > 0 {
            self.completed_steps as f64 / self.episodes_completed as f64
        } else {
            self.steps as f64
        }
    }
}

/// The record of one simulation, reused between estimates (no allocation in
/// steady state).
#[derive(Clone, Debug, Default)]
pub struct Record {
    agents: usize,
    inputs: usize,
    hidden: usize,
    steps: usize,
    xs: Vec<f64>,
    hs: Vec<f64>,
    ps: Vec<[f64; OUTPUTS]>,
    actions: Vec<u8>,
    rewards: Vec<f64>,
    /// Discounted reward-to-go J(t+1) of each (step, agent).
    returns: Vec<f64>,
    /// `true` at the last step of an episode (terminal or cut at T).
    episode_end: Vec<bool>,
    /// Each time step's index within its episode (0 = the first move).
    episode_step: Vec<u32>,
    env: Option<EnvState>,
    policy: Option<Policy>,
    actions_now: Vec<usize>,
    rewards_now: Vec<f64>,
    /// Fast-form scratch: weighted d log mu / d logit and d / d hidden-input.
    dlogits: Vec<f64>,
    dhs: Vec<f64>,
    /// Clipped-surrogate scratch (advantages, activations at the new theta).
    surrogate: ppo::Scratch,
    /// Record the greedy oracle's moves too ([`Record::set_demonstrations`]).
    demonstrate: bool,
    /// Per row, with `demonstrate`: the oracle's moves as an action bit mask.
    oracle_moves: Vec<u8>,
    /// Scratch of the oracle: one flag per cell.
    oracle_chosen: Vec<bool>,
}

impl Record {
    fn prepare(&mut self, problem: &Problem) {
        let (n, i, h) = (problem.world.agents, problem.shape.inputs, problem.shape.hidden);
        let t = problem.steps_per_estimate;
        self.agents = n;
        self.inputs = i;
        self.hidden = h;
        self.steps = 0;
        self.xs.resize(t * n * i, 0.0);
        self.hs.resize(t * n * h, 0.0);
        self.ps.resize(t * n, [0.0; OUTPUTS]);
        self.actions.resize(t * n, 0);
        self.rewards.resize(t * n, 0.0);
        self.returns.resize(t * n, 0.0);
        self.episode_end.resize(t, false);
        self.episode_step.resize(t, 0);
        self.actions_now.resize(n, 0);
        self.rewards_now.resize(n, 0.0);
        if self.demonstrate {
            self.oracle_moves.resize(t * n, 0);
            self.oracle_chosen.resize(problem.world.map.cells(), false);
        } else {
            self.oracle_moves.clear();
        }
        if self.env.as_ref().is_none_or(|e| e.positions.len() != n || e.values.len() != problem.world.map.cells()) {
            self.env = Some(EnvState::new(&problem.world));
        }
    }

    /// The record's network set to `theta` (its buffers reused when the
    /// shape matches); give it back by putting it in `self.policy`.
    fn take_policy(&mut self, shape: Shape, theta: &[f64]) -> Policy {
        match self.policy.take() {
            Some(mut p) if p.shape() == shape => {
                p.set_theta(theta);
                p
            }
            _ => Policy::new(shape, theta),
        }
    }

    /// Simulates up to T steps of `theta` and records them.
    pub fn simulate(&mut self, problem: &Problem, theta: &[f64], rng: &mut Rng) -> EstimateStats {
        match self.simulate_with_stop(problem, theta, rng, None) {
            Ok(stats) => stats,
            Err(Interrupted) => unreachable!("no stop flag to raise"),
        }
    }

    /// [`Record::simulate`], given up once `stop` is raised (looked at every
    /// episode start and every [`STOP_CHECK_STEPS`] steps); the record is then
    /// empty and `rng` half-way, both to be discarded.
    pub fn simulate_with_stop(
        &mut self,
        problem: &Problem,
        theta: &[f64],
        rng: &mut Rng,
        stop: Option<&AtomicBool>,
    ) -> Result<EstimateStats, Interrupted> {
        self.prepare(problem);
        let Some(mut env) = self.env.take() else { unreachable!("prepared above") };
        let net = self.take_policy(problem.shape, theta);
        let result = self.record_steps(problem, &mut env, &net, rng, stop);
        self.env = Some(env);
        self.policy = Some(net);
        result
    }

    /// The simulation loop of [`Record::simulate_with_stop`].
    fn record_steps(
        &mut self,
        problem: &Problem,
        env: &mut EnvState,
        net: &Policy,
        rng: &mut Rng,
        stop: Option<&AtomicBool>,
    ) -> Result<EstimateStats, Interrupted> {
        let (n, ni, nh) = (self.agents, self.inputs, self.hidden);
        let t_max = problem.steps_per_estimate;
        let mut stats = EstimateStats::default();
        let mut reward_sum = 0.0;
        let mut episode_start = 0;
        check_stop(stop)?;
        env.reset_random(&problem.world, rng);
        let mut t = 0;
        while t < t_max {
            if env.done() {
                check_stop(stop)?;
                // A start that searched every target: nothing to learn from.
                stats.episodes_completed += 1;
                env.reset_random(&problem.world, rng);
                continue;
            }
            if t % STOP_CHECK_STEPS == 0 {
                check_stop(stop)?;
            }
            // Every agent's forward pass before any draw: the passes are
            // independent, so the CPU overlaps one with the next (the draws
            // keep their agent order, so the random stream is unchanged).
            for a in 0..n {
                let k = t * n + a;
                let x = &mut self.xs[k * ni..(k + 1) * ni];
                problem.sensor.observe_cells(env.cells(), &env.positions, a, env.last_move(a), x);
                let h = &mut self.hs[k * nh..(k + 1) * nh];
                net.forward(x, h, &mut self.ps[k]);
            }
            if self.demonstrate {
                let moves = &mut self.oracle_moves[t * n..(t + 1) * n];
                let (width, height) = (problem.world.map.width(), problem.world.map.height());
                let values = env.cells().values;
                let left = |c: usize| values[c] == TARGET_VALUE;
                greedy_oracle_moves(width, height, left, &env.positions, &mut self.oracle_chosen, moves);
            }
            for a in 0..n {
                let k = t * n + a;
                let u = policy::sample(&self.ps[k], rng);
                self.actions[k] = u as u8;
                self.actions_now[a] = u;
            }
            let done = env.step(&problem.world, &self.actions_now, &mut self.rewards_now);
            self.rewards[t * n..(t + 1) * n].copy_from_slice(&self.rewards_now);
            self.episode_step[t] = (t - episode_start) as u32;
            reward_sum += self.rewards_now.iter().sum::<f64>();
            t += 1;
            let cut = t == t_max;
            self.episode_end[t - 1] = done || cut;
            if done || cut {
                self.discount_back(problem.beta, episode_start, t);
                episode_start = t;
            }
            if done {
                stats.episodes_completed += 1;
                stats.completed_steps += env.steps;
                if problem.episodes == EpisodeMode::NonRepeating {
                    break;
                }
                check_stop(stop)?;
                env.reset_random(&problem.world, rng);
            }
        }
        self.steps = t;
        stats.steps = t;
        let agent_steps = (t * n).max(1) as f64;
        stats.mean_reward = reward_sum / agent_steps;
        stats.mean_return_to_go = self.returns[..t * n].iter().sum::<f64>() / agent_steps;
        Ok(stats)
    }

    /// J(t+1) = r_{t+1} + beta J(t+2) within the episode [start, end).
    fn discount_back(&mut self, beta: f64, start: usize, end: usize) {
        let n = self.agents;
        for a in 0..n {
            let mut j = 0.0;
            for t in (start..end).rev() {
                j = self.rewards[t * n + a] + beta * j;
                self.returns[t * n + a] = j;
            }
        }
    }

    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Adds every (step, agent)'s J(t+1) into `sums[i]` and 1 into
    /// `counts[i]`, i its step's index within the episode.
    pub fn add_returns_by_episode_step(&self, sums: &mut Vec<f64>, counts: &mut Vec<f64>) {
        let n = self.agents;
        for t in 0..self.steps {
            let i = self.episode_step[t] as usize;
            if sums.len() <= i {
                sums.resize(i + 1, 0.0);
                counts.resize(i + 1, 0.0);
            }
            sums[i] += self.returns[t * n..(t + 1) * n].iter().sum::<f64>();
            counts[i] += n as f64;
        }
    }

    /// Mean entropy of the policy `theta` over the recorded observations
    /// (the quantity whose gradient `fast_estimate`'s entropy term adds).
    pub fn mean_entropy(&self, problem: &Problem, theta: &[f64]) -> f64 {
        let net = Policy::new(problem.shape, theta);
        let (ni, nh) = (self.inputs, self.hidden);
        let mut hidden = vec![0.0; nh];
        let mut probs = [0.0; OUTPUTS];
        let rows = self.rows();
        let total: f64 = (0..rows)
            .map(|k| {
                net.forward(&self.xs[k * ni..(k + 1) * ni], &mut hidden, &mut probs);
                entropy(&probs)
            })
            .sum();
        total / rows.max(1) as f64
    }

    /// Each row's observation (agent-step order).
    pub fn observations(&self) -> impl Iterator<Item = &[f64]> {
        self.xs.chunks_exact(self.inputs.max(1)).take(self.rows())
    }

    /// Each row's discounted reward-to-go J(t+1).
    pub fn returns(&self) -> &[f64] {
        &self.returns[..self.rows()]
    }

    /// Each row's step index within its episode.
    pub fn row_episode_steps(&self) -> impl Iterator<Item = u32> + '_ {
        (0..self.rows()).map(|k| self.episode_step[k / self.agents.max(1)])
    }

    /// The team size the record was simulated with.
    pub fn agents(&self) -> usize {
        self.agents
    }

    /// Rows (agent-steps) in the record.
    pub fn rows(&self) -> usize {
        self.steps * self.agents
    }
}

/// What is subtracted from each step's reward-to-go in the estimate.
#[derive(Clone, Copy, Debug)]
pub enum Offset<'a> {
    Constant(f64),
    /// b[i] for a step i moves into its episode (the last entry beyond).
    ByEpisodeStep(&'a [f64]),
}

impl Offset<'_> {
    /// The offset of a step `index` moves into its episode.
    fn at(&self, index: u32) -> f64 {
        match *self {
            Offset::Constant(b) => b,
            Offset::ByEpisodeStep(bs) => bs.get(index as usize).or(bs.last()).copied().unwrap_or(0.0),
        }
    }
}

/// The per-episode-step baseline: mean J(t+1) at each step index over the
/// records given (every agent and episode in them).
pub fn per_step_baseline<'r>(records: impl IntoIterator<Item = &'r Record>) -> Vec<f64> {
    let (mut sums, mut counts) = (Vec::new(), Vec::new());
    for r in records {
        r.add_returns_by_episode_step(&mut sums, &mut counts);
    }
    sums.iter().zip(&counts).map(|(s, c)| if *c > 0.0 { s / c } else { 0.0 }).collect()
}

/// The offsets a baseline gives, owned (see [`baseline_offsets`]).
#[derive(Clone, Debug)]
pub enum Offsets {
    Constant(f64),
    ByEpisodeStep(Vec<f64>),
}

impl Offsets {
    pub fn as_offset(&self) -> Offset<'_> {
        match self {
            Offsets::Constant(b) => Offset::Constant(*b),
            Offsets::ByEpisodeStep(bs) => Offset::ByEpisodeStep(bs),
        }
    }
}

/// What `baseline` subtracts from the records' returns: their mean
/// reward-to-go `measured` (`current`), the per-step means (`per_step`;
/// `per_step_per_team` when the records are one team size's), or
/// the value the caller tracks between updates (`tracked`; 0 for `none`).
pub fn baseline_offsets<'r>(
    baseline: Baseline,
    measured: f64,
    tracked: f64,
    records: impl IntoIterator<Item = &'r Record>,
) -> Offsets {
    match baseline {
        Baseline::Current => Offsets::Constant(measured),
        // Per team: the caller passes one team's records (see `Batch`).
        Baseline::PerStep | Baseline::PerStepPerTeam => Offsets::ByEpisodeStep(per_step_baseline(records)),
        // The critic's b is per row, set by PPO itself (`Batch`).
        Baseline::None | Baseline::Previous | Baseline::Filtered | Baseline::Critic => Offsets::Constant(tracked),
    }
}

/// Fast form: Delta = 1/(T N) sum_{t,n} score_{t,n} (J_n(t+1) - b), plus
/// `entropy` times the gradient of the mean policy entropy over the recorded
/// observations (the A3C-style bonus: it keeps actions stochastic, so that
/// the search does not freeze into a deterministic local optimum early; its
/// effect on which states are visited is ignored).
pub fn fast_estimate(
    problem: &Problem,
    theta: &[f64],
    record: &mut Record,
    baseline: Offset,
    entropy: f64,
    grad: &mut [f64],
) {
    match fast_estimate_with_stop(problem, theta, record, baseline, entropy, grad, None) {
        Ok(()) => {}
        Err(Interrupted) => unreachable!("no stop flag to raise"),
    }
}

/// [`fast_estimate`], given up (`grad` then meaningless) once `stop` is
/// raised: looked at every [`STOP_CHECK_STEPS`] rows and every column block
/// of the two products, as on long records each takes as long as the
/// simulation.
#[allow(clippy::too_many_arguments)] // fast_estimate's inputs and the flag
pub fn fast_estimate_with_stop(
    problem: &Problem,
    theta: &[f64],
    record: &mut Record,
    baseline: Offset,
    entropy: f64,
    grad: &mut [f64],
    stop: Option<&AtomicBool>,
) -> Result<(), Interrupted> {
    let rows = record.steps * record.agents;
    let agents = record.agents;
    let returns = &record.returns;
    let episode_step = &record.episode_step;
    let weight_of = |k: usize| returns[k] - baseline.at(episode_step[k / agents]);
    let taken = Taken { xs: &record.xs, hs: &record.hs, ps: &record.ps, actions: &record.actions };
    let scratch = (&mut record.dlogits, &mut record.dhs);
    weighted_score_sum(problem.shape, theta, &taken, 0..rows, weight_of, entropy, scratch, grad, stop)?;
    let scale = 1.0 / (record.steps.max(1) * record.agents) as f64;
    grad.iter_mut().for_each(|g| *g *= scale);
    Ok(())
}

/// Recorded rows (agent-steps): inputs, hidden activations and action
/// probabilities of the network the scores are taken at, and the actions.
pub(crate) struct Taken<'a> {
    pub xs: &'a [f64],
    pub hs: &'a [f64],
    pub ps: &'a [[f64; OUTPUTS]],
    pub actions: &'a [u8],
}

/// grad = sum over the rows k in `range` of weight(k) d log mu(u_k | x_k),
/// plus `entropy` times the gradient of each row's policy entropy (unscaled
/// sums). Each row's weighted output and hidden deltas are formed first
/// (into the scratch buffers), so that the weight gradients become two small
/// matrix products (deltas^T x activations) with register-blocked sums.
#[allow(clippy::too_many_arguments)] // the rows, their weights and the buffers
pub(crate) fn weighted_score_sum(
    shape: super::policy::Shape,
    theta: &[f64],
    taken: &Taken,
    range: std::ops::Range<usize>,
    weight_of: impl Fn(usize) -> f64,
    entropy: f64,
    (dlogits, dhs): (&mut Vec<f64>, &mut Vec<f64>),
    grad: &mut [f64],
    stop: Option<&AtomicBool>,
) -> Result<(), Interrupted> {
    let (ni, nh) = (shape.inputs, shape.hidden);
    let rows = range.len();
    dlogits.resize(rows * OUTPUTS, 0.0);
    dhs.resize(rows * nh, 0.0);
    let w2 = &theta[shape.w2()];
    let (g_w1, rest) = grad.split_at_mut(nh * ni);
    let (g_b1, rest) = rest.split_at_mut(nh);
    let (g_w2, g_b2) = rest.split_at_mut(OUTPUTS * nh);
    g_b1.fill(0.0);
    g_b2.fill(0.0);
    for (row, k) in range.clone().enumerate() {
        if row % STOP_CHECK_STEPS == 0 {
            check_stop(stop)?;
        }
        let weight = weight_of(k);
        let u = usize::from(taken.actions[k]);
        let dl = &mut dlogits[row * OUTPUTS..(row + 1) * OUTPUTS];
        for (o, (d, p)) in dl.iter_mut().zip(&taken.ps[k]).enumerate() {
            *d = weight * (f64::from(u8::from(o == u)) - p);
        }
        if entropy != 0.0 {
            add_entropy_logit_gradient(&taken.ps[k], entropy, dl);
        }
        for (g, d) in g_b2.iter_mut().zip(dl.iter()) {
            *g += d;
        }
        let dh = &mut dhs[row * nh..(row + 1) * nh];
        let h = &taken.hs[k * nh..(k + 1) * nh];
        let mut j0 = 0;
        while j0 < nh {
            j0 += match nh - j0 {
                rest if rest >= 16 => delta_block::<16>(dl, w2, h, j0, dh, g_b1),
                rest if rest >= 4 => delta_block::<4>(dl, w2, h, j0, dh, g_b1),
                _ => delta_block::<1>(dl, w2, h, j0, dh, g_b1),
            };
        }
    }
    let hs = &taken.hs[range.start * nh..range.end * nh];
    let xs = &taken.xs[range.start * ni..range.end * ni];
    outer_sum(g_w2, &dlogits[..rows * OUTPUTS], hs, (rows, OUTPUTS, nh), stop)?;
    outer_sum(g_w1, &dhs[..rows * nh], xs, (rows, nh, ni), stop)?;
    Ok(())
}

/// Hidden deltas of nodes `j0..j0 + L` (returns L): dh_j = (sum_o dl_o
/// W2[o, j]) (1 - h_j^2), summed in output order in registers, and added
/// into the b1 gradient.
// Never inlined, as the product blocks (see `outer`): the same code in every binary.
#[inline(never)]
fn delta_block<const L: usize>(
    dl: &[f64],
    w2: &[f64],
    h: &[f64],
    j0: usize,
    dh: &mut [f64],
    g_b1: &mut [f64],
) -> usize {
    let nh = h.len();
    let mut acc = [0.0f64; L];
    for (o, &d) in dl.iter().enumerate().take(OUTPUTS) {
        // A fixed-size array, so the block vectorises whatever the caller.
        let Some(w) = w2[o * nh + j0..].first_chunk::<L>() else { unreachable!("the block lies inside W2") };
        for l in 0..L {
            acc[l] = d.mul_add(w[l], acc[l]);
        }
    }
    for ((s, hj), g) in acc.iter_mut().zip(&h[j0..j0 + L]).zip(&mut g_b1[j0..j0 + L]) {
        *s *= 1.0 - hj * hj;
        *g += *s;
    }
    dh[j0..j0 + L].copy_from_slice(&acc);
    L
}

/// p ln p, taken as 0 at p = 0 (its limit).
fn p_ln_p(p: f64) -> f64 {
    if p > 0.0 { p * p.ln() } else { 0.0 }
}

/// Entropy of one action distribution.
pub fn entropy(probs: &[f64; OUTPUTS]) -> f64 {
    -probs.iter().map(|&p| p_ln_p(p)).sum::<f64>()
}

/// dl += c dH/dlogit, with dH/dlogit_o = -p_o (ln p_o + H) for a softmax.
pub(crate) fn add_entropy_logit_gradient(probs: &[f64; OUTPUTS], c: f64, dl: &mut [f64]) {
    let h = entropy(probs);
    for (d, &p) in dl.iter_mut().zip(probs) {
        let ln_p = if p > 0.0 { p.ln() } else { 0.0 };
        *d -= c * p * (ln_p + h);
    }
}

/// Reference form: Algorithm 1 with one trace per agent and eq. 4.12; the
/// baseline enters as b times the sum of scores (its trace-free equivalent).
pub fn trace_estimate(problem: &Problem, theta: &[f64], record: &Record, baseline: f64, grad: &mut [f64]) {
    let (n, ni, nh) = (record.agents, record.inputs, record.hidden);
    let k_params = problem.shape.params();
    let mut z = vec![0.0; n * k_params];
    let mut score = vec![0.0; k_params];
    let mut score_sum = vec![0.0; k_params];
    let mut delta = vec![0.0; k_params];
    let mut rz = vec![0.0; k_params];
    for t in 0..record.steps {
        rz.fill(0.0);
        for a in 0..n {
            let k = t * n + a;
            score.fill(0.0);
            let x = &record.xs[k * ni..(k + 1) * ni];
            let h = &record.hs[k * nh..(k + 1) * nh];
            let u = usize::from(record.actions[k]);
            problem.shape.add_score(theta, x, h, &record.ps[k], u, 1.0, &mut score);
            let za = &mut z[a * k_params..(a + 1) * k_params];
            let r = record.rewards[k];
            for p in 0..k_params {
                za[p] = problem.beta * za[p] + score[p];
                rz[p] += r * za[p] / n as f64;
                score_sum[p] += score[p] / n as f64;
            }
        }
        let step = 1.0 / (t + 1) as f64;
        for p in 0..k_params {
            delta[p] += step * (rz[p] - delta[p]);
        }
        if record.episode_end[t] {
            z.fill(0.0);
        }
    }
    let steps = record.steps.max(1) as f64;
    for p in 0..k_params {
        grad[p] = delta[p] - baseline * score_sum[p] / steps;
    }
}
