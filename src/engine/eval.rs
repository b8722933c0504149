//! Evaluation of a final policy (thesis 5.1): episodes from uniform random
//! starts, actions sampled from the stochastic policy (or greedy, as an extra
//! column); s = mean steps, sigma = their standard deviation (population),
//! eta_beta = mean discounted return sum_t beta^t r_{t+1}, averaged over
//! agents. Episodes stop at the cap and are counted; a capped episode counts
//! with its capped length.

use std::sync::atomic::AtomicBool;

use serde::{Deserialize, Serialize};

use super::env::EnvState;
use super::policy::{self, OUTPUTS, Policy};
use super::problem::Problem;
use super::rng::Rng;
use super::{Interrupted, check_stop};

/// Steps of one evaluation episode between two looks at a stop flag (long
/// capped episodes of large teams).
const EVAL_STOP_CHECK_STEPS: usize = 4096;

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalStats {
    pub episodes: usize,
    pub mean_steps: f64,
    pub std_steps: f64,
    pub mean_discounted_return: f64,
    pub capped_episodes: usize,
}

/// Greedy evaluation enumerates every start tuple up to this many.
pub const EXHAUSTIVE_STARTS: usize = 4096;

/// How actions are chosen during evaluation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ActionChoice {
    Sampled,
    Greedy,
}

/// Running sums of a batch of episodes.
#[derive(Default)]
struct Tally {
    sum: f64,
    sum_sq: f64,
    ret_sum: f64,
    capped: usize,
}

impl Tally {
    fn add(&mut self, steps: usize, ret: f64, capped: bool) {
        let s = steps as f64;
        self.sum += s;
        self.sum_sq += s * s;
        self.ret_sum += ret;
        self.capped += usize::from(capped);
    }

    fn finish(&self, episodes: usize) -> EvalStats {
        let n = episodes.max(1) as f64;
        let mean = self.sum / n;
        EvalStats {
            episodes,
            mean_steps: mean,
            std_steps: (self.sum_sq / n - mean * mean).max(0.0).sqrt(),
            mean_discounted_return: self.ret_sum / n,
            capped_episodes: self.capped,
        }
    }
}

/// Reusable buffers so that an evaluation step allocates nothing.
pub struct Evaluator<'p> {
    problem: &'p Problem,
    env: EnvState,
    x: Vec<f64>,
    hidden: Vec<f64>,
    actions: Vec<usize>,
    rewards: Vec<f64>,
    /// Joint positions visited since the last search (greedy loop check).
    seen: Vec<u64>,
}

impl<'p> Evaluator<'p> {
    pub fn new(problem: &'p Problem) -> Evaluator<'p> {
        Evaluator {
            problem,
            env: EnvState::new(&problem.world),
            x: vec![0.0; problem.shape.inputs],
            hidden: vec![0.0; problem.shape.hidden],
            actions: vec![0; problem.world.agents],
            rewards: vec![0.0; problem.world.agents],
            seen: Vec::new(),
        }
    }

    /// Every agent's action in the current state.
    fn choose_actions(&mut self, net: &Policy, choice: ActionChoice, rng: &mut Rng) {
        let p = self.problem;
        let mut probs = [0.0; OUTPUTS];
        for a in 0..p.world.agents {
            p.sensor.observe_cells(self.env.cells(), &self.env.positions, a, self.env.last_move(a), &mut self.x);
            net.forward(&self.x, &mut self.hidden, &mut probs);
            self.actions[a] = match choice {
                ActionChoice::Sampled => policy::sample(&probs, rng),
                ActionChoice::Greedy => policy::greedy(&probs),
            };
        }
    }

    /// Plays one episode from the current start; returns (steps, mean
    /// discounted return over agents, capped).
    fn play(
        &mut self,
        net: &Policy,
        choice: ActionChoice,
        rng: &mut Rng,
        stop: Option<&AtomicBool>,
    ) -> Result<(usize, f64, bool), Interrupted> {
        let p = self.problem;
        let n = p.world.agents;
        let mut ret = 0.0;
        let mut discount = 1.0;
        // A greedy policy is deterministic: if what it decides from (the
        // agents' cells, and their last moves when it observes them) repeats
        // before another target is searched, it loops forever. Stop there
        // and count the episode as capped (joint states are tracked in a
        // bitset when there are few enough of them).
        // Per agent: its cell, times (no move yet or one of four) with memory.
        let memory = p.sensor.observes_last_move();
        let moves = if memory { OUTPUTS + 1 } else { 1 };
        let per_agent = p.world.map.cells() * moves;
        let tuples = per_agent.checked_pow(n as u32).filter(|&t| t <= 1 << 16);
        let track = choice == ActionChoice::Greedy && tuples.is_some();
        if track {
            self.seen.clear();
            self.seen.resize(tuples.unwrap_or(0).div_ceil(64), 0);
        }
        let mut remaining = self.env.remaining;
        while !self.env.done() {
            if self.env.steps >= p.max_episode_steps {
                return Ok((self.env.steps, ret, true));
            }
            if self.env.steps.is_multiple_of(EVAL_STOP_CHECK_STEPS) {
                check_stop(stop)?;
            }
            if track {
                if self.env.remaining < remaining {
                    remaining = self.env.remaining;
                    self.seen.iter_mut().for_each(|w| *w = 0);
                }
                let env = &self.env;
                let joint = (0..n).rev().fold(0, |acc, a| {
                    let last = if memory { env.last_move(a).unwrap_or(OUTPUTS) } else { 0 };
                    acc * per_agent + env.positions[a] * moves + last
                });
                let (word, bit) = (joint / 64, 1u64 << (joint % 64));
                if self.seen[word] & bit != 0 {
                    return Ok((p.max_episode_steps, ret, true));
                }
                self.seen[word] |= bit;
            }
            self.choose_actions(net, choice, rng);
            self.env.step(&p.world, &self.actions, &mut self.rewards);
            ret += discount * self.rewards.iter().sum::<f64>() / n as f64;
            discount *= p.beta;
        }
        Ok((self.env.steps, ret, false))
    }

    /// `episodes` episodes from random starts drawn from `rng`.
    pub fn evaluate(&mut self, theta: &[f64], episodes: usize, choice: ActionChoice, rng: &mut Rng) -> EvalStats {
        match self.evaluate_with_stop(theta, episodes, choice, rng, None) {
            Ok(stats) => stats,
            Err(Interrupted) => unreachable!("no stop flag to raise"),
        }
    }

    /// [`Evaluator::evaluate`], given up once `stop` is raised (looked at
    /// every episode start and every few thousand steps within one).
    pub fn evaluate_with_stop(
        &mut self,
        theta: &[f64],
        episodes: usize,
        choice: ActionChoice,
        rng: &mut Rng,
        stop: Option<&AtomicBool>,
    ) -> Result<EvalStats, Interrupted> {
        let net = Policy::new(self.problem.shape, theta);
        let mut tally = Tally::default();
        for _ in 0..episodes {
            // Also here: an episode that starts finished plays no step.
            check_stop(stop)?;
            self.env.reset_random(&self.problem.world, rng);
            let (steps, ret, cap) = self.play(&net, choice, rng, stop)?;
            tally.add(steps, ret, cap);
        }
        Ok(tally.finish(episodes))
    }

    /// Greedy evaluation: from every start tuple when there are at most
    /// `EXHAUSTIVE_STARTS` of them (the exact average of a deterministic
    /// policy), else from `episodes` random starts.
    pub fn evaluate_greedy(&mut self, theta: &[f64], episodes: usize, rng: &mut Rng) -> EvalStats {
        match self.evaluate_greedy_with_stop(theta, episodes, rng, None) {
            Ok(stats) => stats,
            Err(Interrupted) => unreachable!("no stop flag to raise"),
        }
    }

    /// [`Evaluator::evaluate_greedy`], given up once `stop` is raised.
    pub fn evaluate_greedy_with_stop(
        &mut self,
        theta: &[f64],
        episodes: usize,
        rng: &mut Rng,
        stop: Option<&AtomicBool>,
    ) -> Result<EvalStats, Interrupted> {
        let p = self.problem;
        let (cells, n) = (p.world.map.cells(), p.world.agents);
        let tuples = cells.checked_pow(n as u32).filter(|&t| t <= EXHAUSTIVE_STARTS);
        let Some(tuples) = tuples else {
            return self.evaluate_with_stop(theta, episodes, ActionChoice::Greedy, rng, stop);
        };
        let net = Policy::new(p.shape, theta);
        let mut tally = Tally::default();
        let mut starts = vec![0; n];
        for t in 0..tuples {
            for (a, s) in starts.iter_mut().enumerate() {
                *s = (t / cells.pow(a as u32)) % cells;
            }
            check_stop(stop)?;
            self.env.reset_at(&p.world, &starts);
            let (steps, ret, cap) = self.play(&net, ActionChoice::Greedy, rng, stop)?;
            tally.add(steps, ret, cap);
        }
        Ok(tally.finish(tuples))
    }

    /// One episode from given start cells, cut after `max_steps` moves (and
    /// at the problem's episode cap); the cells visited step by step (index
    /// 0 is the start), for replays and tests; `true` when every target was
    /// searched (else the episode was cut).
    pub fn trajectory(
        &mut self,
        theta: &[f64],
        starts: &[usize],
        choice: ActionChoice,
        rng: &mut Rng,
        max_steps: usize,
    ) -> (Vec<Vec<usize>>, bool) {
        let net = Policy::new(self.problem.shape, theta);
        self.env.reset_at(&self.problem.world, starts);
        let mut path = vec![self.env.positions.clone()];
        let p = self.problem;
        let limit = p.max_episode_steps.min(max_steps);
        while !self.env.done() && self.env.steps < limit {
            self.choose_actions(&net, choice, rng);
            self.env.step(&p.world, &self.actions, &mut self.rewards);
            path.push(self.env.positions.clone());
        }
        (path, self.env.done())
    }
}
