//! Batched gradient estimates: R independent simulations of T steps each,
//! averaged into one estimate. Each rollout's generator is seeded from a
//! seed the run's own generator drew in order, and the pooled sums run in
//! rollout order, so the estimate is the same whatever the thread count.

use std::sync::atomic::AtomicBool;

use super::Interrupted;
use super::critic::CriticShape;
use super::gpomdp::{EstimateStats, Offset, Offsets, Record, baseline_offsets, fast_estimate_with_stop};
use super::policy::Shape;
use super::problem::{Baseline, Problem};
use super::rng::Rng;

/// Stream of the rollout generators (training runs use 0, evaluation 1-2).
const ROLLOUT_STREAM: u64 = 5;
/// Stream that draws a rollout's map from its seed (a map distribution).
const MAP_STREAM: u64 = 6;

/// The problems a run trains on instead of its own: team sizes (rollout r
/// on team `r % teams`) for each map, and with a map distribution several
/// maps (each rollout's drawn from its seed). Problems are stored map by
/// map, every map with the same teams, so all share the network's shape.
#[derive(Clone, Debug)]
pub struct TrainingSet {
    problems: Vec<Problem>,
    teams: usize,
}

/// The run's own problem alone.
pub static OWN_PROBLEM: TrainingSet = TrainingSet { problems: Vec::new(), teams: 1 };

impl TrainingSet {
    /// `problems` holds `teams` problems per map, map by map.
    pub fn new(problems: Vec<Problem>, teams: usize) -> TrainingSet {
        let teams = teams.max(1);
        debug_assert!(problems.len().is_multiple_of(teams), "every map has every team");
        TrainingSet { problems, teams }
    }

    /// True when training uses the run's own problem only.
    pub fn is_empty(&self) -> bool {
        self.problems.is_empty()
    }

    /// Every problem, map by map, each map's teams in order.
    pub fn problems(&self) -> &[Problem] {
        &self.problems
    }

    /// Rollouts an estimate needs at least: one per team size.
    pub fn teams(&self) -> usize {
        self.teams
    }

    /// Maps trained on (0 when training uses the run's own problem).
    pub fn maps(&self) -> usize {
        self.problems.len() / self.teams
    }

    /// The problem rollout `r` with generator seed `seed` simulates.
    pub fn pick<'a>(&'a self, own: &'a Problem, r: usize, seed: u64) -> &'a Problem {
        match self.maps() {
            0 => own,
            1 => &self.problems[r % self.teams],
            maps => {
                let map = Rng::new(seed, MAP_STREAM).below(maps as u32) as usize;
                &self.problems[map * self.teams + r % self.teams]
            }
        }
    }
}

/// What an estimate adds beyond the plain score-weighted returns.
#[derive(Clone, Copy, Debug, Default)]
pub struct EstimateWeights {
    /// The baseline value for the baselines the caller tracks (none,
    /// previous, filtered); `current` and `per_step` are measured per batch.
    pub constant_baseline: f64,
    /// Weight of the entropy bonus's gradient (0 = none).
    pub entropy: f64,
}

#[derive(Default)]
struct Rollout {
    record: Record,
    /// This rollout's gradient (estimate, surrogate or critic, whichever
    /// was taken last).
    grad: Vec<f64>,
    /// Sum and sum of squares of the advantages last set.
    advantage_sums: (f64, f64),
    stats: EstimateStats,
    /// The last simulation or estimate was given up on a stop request.
    interrupted: bool,
}

/// Scratch space of batched estimates, reused between updates.
#[derive(Default)]
pub struct Batch {
    rollouts: Vec<Rollout>,
    /// Simulations record the greedy oracle's moves ([`Batch::imitation_gradient`]).
    demonstrations: bool,
}

/// Runs `f` on every item, on up to `threads` scoped threads, in fixed
/// contiguous chunks (results land in the items, never in a shared sum).
fn for_each<T: Send>(items: &mut [T], threads: usize, f: impl Fn(&mut T) + Sync) {
    let threads = threads.clamp(1, items.len().max(1));
    if threads == 1 {
        items.iter_mut().for_each(f);
        return;
    }
    let chunk = items.len().div_ceil(threads);
    std::thread::scope(|scope| {
        for part in items.chunks_mut(chunk) {
            let f = &f;
            scope.spawn(move || part.iter_mut().for_each(f));
        }
    });
}

impl Batch {
    /// Simulates one rollout per seed at `theta` and writes the pooled
    /// estimate into `out`.
    /// Rollout r simulates the problem `training` picks for it
    /// ([`TrainingSet::pick`]). Given up (`out` then meaningless) once
    /// `stop` is raised.
    #[allow(clippy::too_many_arguments)] // one estimate's inputs; no natural grouping
    pub fn estimate(
        &mut self,
        problem: &Problem,
        training: &TrainingSet,
        theta: &[f64],
        seeds: &[u64],
        weights: EstimateWeights,
        threads: usize,
        out: &mut [f64],
        stop: Option<&AtomicBool>,
    ) -> Result<EstimateStats, Interrupted> {
        let pooled = self.simulate(problem, training, theta, seeds, threads, stop)?;
        let (offsets, team_of) =
            self.rollout_offsets(problem.baseline, pooled.mean_return_to_go, weights.constant_baseline);
        let rows: usize = self.rollouts.iter().map(|r| r.record.rows()).sum();
        let k = out.len();
        let mut work: Vec<(&mut Rollout, &Problem, Offset)> = self
            .rollouts
            .iter_mut()
            .zip(seeds)
            .enumerate()
            .map(|(i, (r, &seed))| (r, training.pick(problem, i, seed), offsets[team_of[i]].as_offset()))
            .collect();
        for_each(&mut work, threads, |(r, p, offset)| {
            r.grad.resize(k, 0.0);
            r.interrupted =
                fast_estimate_with_stop(p, theta, &mut r.record, *offset, weights.entropy, &mut r.grad, stop).is_err();
        });
        if self.rollouts.iter().any(|r| r.interrupted) {
            return Err(Interrupted);
        }
        out.fill(0.0);
        for r in &self.rollouts {
            let w = r.record.rows() as f64 / rows.max(1) as f64;
            for (o, g) in out.iter_mut().zip(&r.grad) {
                *o += w * g;
            }
        }
        Ok(pooled)
    }

    /// Simulates one rollout per seed at `theta` (each on the problem
    /// `training` picks for it) and returns their pooled
    /// statistics; the records stay for an estimate to read.
    pub fn simulate(
        &mut self,
        problem: &Problem,
        training: &TrainingSet,
        theta: &[f64],
        seeds: &[u64],
        threads: usize,
        stop: Option<&AtomicBool>,
    ) -> Result<EstimateStats, Interrupted> {
        self.rollouts.resize_with(seeds.len(), Rollout::default);
        let mut work: Vec<(&mut Rollout, u64, &Problem)> = self
            .rollouts
            .iter_mut()
            .zip(seeds.iter().copied())
            .enumerate()
            .map(|(i, (r, s))| (r, s, training.pick(problem, i, s)))
            .collect();
        let demonstrations = self.demonstrations;
        for_each(&mut work, threads, |(r, seed, p)| {
            r.record.set_demonstrations(demonstrations);
            match r.record.simulate_with_stop(p, theta, &mut Rng::new(*seed, ROLLOUT_STREAM), stop) {
                Ok(stats) => (r.stats, r.interrupted) = (stats, false),
                Err(Interrupted) => r.interrupted = true,
            }
        });
        if self.rollouts.iter().any(|r| r.interrupted) {
            return Err(Interrupted);
        }
        let rows: usize = self.rollouts.iter().map(|r| r.record.rows()).sum();
        let mut pooled = EstimateStats::default();
        let (mut reward, mut to_go) = (0.0, 0.0);
        for r in &self.rollouts {
            pooled.steps += r.stats.steps;
            pooled.episodes_completed += r.stats.episodes_completed;
            pooled.completed_steps += r.stats.completed_steps;
            let w = r.record.rows() as f64;
            reward += r.stats.mean_reward * w;
            to_go += r.stats.mean_return_to_go * w;
        }
        pooled.mean_reward = reward / rows.max(1) as f64;
        pooled.mean_return_to_go = to_go / rows.max(1) as f64;
        Ok(pooled)
    }

    /// Records the greedy oracle's moves in the simulations from now on.
    pub fn set_demonstrations(&mut self, on: bool) {
        self.demonstrations = on;
    }

    /// Writes into `out` the gradient of log P(oracle moves) at `theta` (see
    /// [`Record::imitation_gradient`]), averaged over minibatch `part.0` of
    /// `part.1` (the shares [`Batch::surrogate`] takes); returns the rows
    /// it covered. Needs a simulation with demonstrations on.
    pub fn imitation_gradient(
        &mut self,
        shape: Shape,
        theta: &[f64],
        (part, parts): (usize, usize),
        threads: usize,
        out: &mut [f64],
        stop: Option<&AtomicBool>,
    ) -> Result<usize, Interrupted> {
        self.minibatch_gradient((part, parts), threads, out, |record, range, grad| {
            record.imitation_gradient(shape, theta, range, grad, stop)
        })
    }

    /// The records of the last simulation, in rollout order.
    pub fn records(&self) -> impl Iterator<Item = &Record> {
        self.rollouts.iter().map(|r| &r.record)
    }

    /// The baseline's offsets and, per rollout, which of them it takes:
    /// one set for every rollout, or with `per_step_per_team` one per team
    /// size (in order of first appearance), over that size's rollouts.
    fn rollout_offsets(&self, baseline: Baseline, measured: f64, tracked: f64) -> (Vec<Offsets>, Vec<usize>) {
        if baseline != Baseline::PerStepPerTeam {
            return (vec![baseline_offsets(baseline, measured, tracked, self.records())], vec![0; self.rollouts.len()]);
        }
        let mut teams: Vec<usize> = Vec::new();
        let team_of = self
            .rollouts
            .iter()
            .map(|r| {
                let agents = r.record.agents();
                teams.iter().position(|&t| t == agents).unwrap_or_else(|| {
                    teams.push(agents);
                    teams.len() - 1
                })
            })
            .collect();
        let offsets = teams
            .iter()
            .map(|&team| baseline_offsets(baseline, measured, tracked, self.records().filter(|r| r.agents() == team)))
            .collect();
        (offsets, team_of)
    }

    /// Sets the advantages of every recorded row to J(t+1) - b, normalised
    /// over the whole batch to mean 0 and standard deviation 1 (so that the
    /// step size does not depend on the reward scale).
    pub fn set_normalised_advantages(&mut self, baseline: Baseline, constant: f64, pooled: &EstimateStats) {
        let (offsets, team_of) = self.rollout_offsets(baseline, pooled.mean_return_to_go, constant);
        for (r, &team) in self.rollouts.iter_mut().zip(&team_of) {
            r.advantage_sums = r.record.set_advantages(offsets[team].as_offset());
        }
        self.normalise_advantages();
    }

    /// [`Batch::set_normalised_advantages`] with b = V(x) under the critic
    /// `phi` (`"baseline": "critic"`), each rollout on its own thread.
    pub fn set_normalised_critic_advantages(
        &mut self,
        shape: CriticShape,
        phi: &[f64],
        threads: usize,
        stop: Option<&AtomicBool>,
    ) -> Result<(), Interrupted> {
        for_each(&mut self.rollouts, threads, |r| match r.record.set_critic_advantages(shape, phi, stop) {
            Ok(sums) => {
                r.advantage_sums = sums;
                r.interrupted = false;
            }
            Err(Interrupted) => r.interrupted = true,
        });
        if self.rollouts.iter().any(|r| r.interrupted) {
            return Err(Interrupted);
        }
        self.normalise_advantages();
        Ok(())
    }

    /// Writes into `out` the critic's squared-error gradient at `phi`,
    /// averaged over minibatch `part.0` of `part.1` (the shares
    /// [`Batch::surrogate`] takes). Returns the rows it covered.
    pub fn critic_gradient(
        &mut self,
        shape: CriticShape,
        phi: &[f64],
        (part, parts): (usize, usize),
        threads: usize,
        out: &mut [f64],
        stop: Option<&AtomicBool>,
    ) -> Result<usize, Interrupted> {
        self.minibatch_gradient((part, parts), threads, out, |record, range, grad| {
            record.critic_gradient(shape, phi, range, grad, stop)
        })
    }

    /// Writes into `out` the mean over minibatch `part.0` of `part.1` (the
    /// same contiguous share of every rollout's rows) of the per-row
    /// gradient that `gradient` sums over a record's range, each rollout on
    /// its own thread; returns the rows it covered.
    fn minibatch_gradient(
        &mut self,
        (part, parts): (usize, usize),
        threads: usize,
        out: &mut [f64],
        gradient: impl Fn(&mut Record, std::ops::Range<usize>, &mut [f64]) -> Result<(), Interrupted> + Sync,
    ) -> Result<usize, Interrupted> {
        let k = out.len();
        let share = |rows: usize| rows * part / parts..rows * (part + 1) / parts;
        for_each(&mut self.rollouts, threads, |r| {
            r.grad.resize(k, 0.0);
            let range = share(r.record.rows());
            r.interrupted = gradient(&mut r.record, range, &mut r.grad).is_err();
        });
        if self.rollouts.iter().any(|r| r.interrupted) {
            return Err(Interrupted);
        }
        Ok(self.mean_of_shares(share, out))
    }

    /// Writes into `out` the rollouts' gradients summed in rollout order and
    /// divided by the rows of their shares; returns those rows.
    fn mean_of_shares(&self, share: impl Fn(usize) -> std::ops::Range<usize>, out: &mut [f64]) -> usize {
        let rows: usize = self.rollouts.iter().map(|r| share(r.record.rows()).len()).sum();
        out.fill(0.0);
        for r in &self.rollouts {
            for (o, g) in out.iter_mut().zip(&r.grad) {
                *o += g;
            }
        }
        let scale = 1.0 / rows.max(1) as f64;
        out.iter_mut().for_each(|o| *o *= scale);
        rows
    }

    /// Normalises the advantages last set to mean 0 and standard deviation
    /// 1 over the whole batch, the sums taken in rollout order.
    fn normalise_advantages(&mut self) {
        let (mut sum, mut squares, mut rows) = (0.0, 0.0, 0usize);
        for r in &self.rollouts {
            sum += r.advantage_sums.0;
            squares += r.advantage_sums.1;
            rows += r.record.rows();
        }
        let n = rows.max(1) as f64;
        let mean = sum / n;
        let variance = (squares / n - mean * mean).max(0.0);
        let scale = 1.0 / (variance.sqrt() + 1e-8);
        for r in &mut self.rollouts {
            r.record.normalise_advantages(mean, scale);
        }
    }

    /// Writes into `out` the clipped surrogate's gradient at `theta` (see
    /// [`Record::surrogate_gradient`]), averaged over minibatch `part.0` of
    /// `part.1`: the same contiguous share of every rollout's rows. Returns
    /// the rows it covered (0 when short records leave the share empty).
    #[allow(clippy::too_many_arguments)] // one minibatch's inputs
    pub fn surrogate(
        &mut self,
        shape: Shape,
        theta: &[f64],
        clip: f64,
        entropy: f64,
        (part, parts): (usize, usize),
        threads: usize,
        out: &mut [f64],
        stop: Option<&AtomicBool>,
    ) -> Result<usize, Interrupted> {
        self.minibatch_gradient((part, parts), threads, out, |record, range, grad| {
            record.surrogate_gradient(shape, theta, range, clip, entropy, grad, stop)
        })
    }
}
