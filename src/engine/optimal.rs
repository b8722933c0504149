//! Exact optima of the search task, to measure every policy against.
//!
//! Agents may share cells and moves are free of obstacles, so the fewest
//! steps to search a set of targets from a start is a shortest Hamiltonian
//! path in the Manhattan metric (Held-Karp over the targets). Two agents
//! finish when the slower one does: the best split of the targets between two
//! single-agent tables is exact. Exhaustive dynamic programming over joint
//! states (`exhaustive_min_steps`) cross-checks both on small maps.
//!
//! Limits: one agent up to [`MAX_TARGETS_SINGLE`] targets; two agents while
//! cells^2 * 2^targets / 2 <= [`MAX_WORK_TWO`] (the thesis maps are far
//! inside). Beyond them the optimum is reported as unavailable.

use super::EngineError;
use super::env::Rewards;
use super::map::Map;

pub const MAX_TARGETS_SINGLE: usize = 20;
pub const MAX_WORK_TWO: u64 = 1 << 31;

/// An average over start cells, kept as an exact fraction.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Average {
    pub total_steps: u64,
    pub starts: u64,
}

impl Average {
    pub fn value(&self) -> f64 {
        self.total_steps as f64 / self.starts as f64
    }
}

fn manhattan(map: &Map, a: usize, b: usize) -> u32 {
    let (ax, ay) = map.coords(a);
    let (bx, by) = map.coords(b);
    (ax.abs_diff(bx) + ay.abs_diff(by)) as u32
}

/// Held-Karp tables: `path[mask * k + i]` is the fewest steps of a walk that
/// starts at target i and visits every target in mask (i in mask).
struct HeldKarp {
    k: usize,
    path: Vec<u32>,
}

impl HeldKarp {
    fn new(map: &Map, targets: &[usize]) -> HeldKarp {
        let k = targets.len();
        let mut dist = vec![0u32; k * k];
        for i in 0..k {
            for j in 0..k {
                dist[i * k + j] = manhattan(map, targets[i], targets[j]);
            }
        }
        let mut path = vec![u32::MAX; (1usize << k) * k];
        for mask in 1usize..1 << k {
            for i in 0..k {
                if mask & (1 << i) == 0 {
                    continue;
                }
                let rest = mask & !(1 << i);
                let best = if rest == 0 {
                    0
                } else {
                    (0..k)
                        .filter(|&j| rest & (1 << j) != 0)
                        .map(|j| dist[i * k + j] + path[rest * k + j])
                        .min()
                        .unwrap_or(u32::MAX)
                };
                path[mask * k + i] = best;
            }
        }
        HeldKarp { k, path }
    }

    /// Fewest steps from `start` to search every target of `mask`.
    fn steps_from(&self, map: &Map, targets: &[usize], mask: usize, start: usize) -> u32 {
        if mask == 0 {
            return 0;
        }
        (0..self.k)
            .filter(|&i| mask & (1 << i) != 0)
            .map(|i| manhattan(map, start, targets[i]) + self.path[mask * self.k + i])
            .min()
            .unwrap_or(0)
    }
}

/// Fewest steps for one agent from each start cell (row-major).
pub fn single_agent_steps(map: &Map) -> Result<Vec<u32>, EngineError> {
    let targets = map.target_cells();
    if targets.len() > MAX_TARGETS_SINGLE {
        return Err(EngineError::OptimumUnavailable(format!(
            "{} targets; the exact single-agent solver handles at most {MAX_TARGETS_SINGLE}",
            targets.len()
        )));
    }
    let hk = HeldKarp::new(map, &targets);
    let full = (1usize << targets.len()) - 1;
    Ok((0..map.cells()).map(|s| hk.steps_from(map, &targets, full, s)).collect())
}

/// The optimal single agent's average over all W*H start cells.
pub fn single_agent_average(map: &Map) -> Result<Average, EngineError> {
    let steps = single_agent_steps(map)?;
    Ok(Average { total_steps: steps.iter().map(|&s| u64::from(s)).sum(), starts: steps.len() as u64 })
}

/// The two-agent solver's work on `map`: cells^2 * 2^targets / 2 (its time
/// and memory grow with it; about 14 s and 180 MB at 2^30 here).
pub fn two_agent_work(map: &Map) -> u64 {
    (map.cells() as u64).pow(2).saturating_mul(1u64 << map.target_count().min(63)) / 2
}

/// The optimal two-agent average over all ordered pairs of start cells.
pub fn two_agent_average(map: &Map) -> Result<Average, EngineError> {
    let targets = map.target_cells();
    let (k, cells) = (targets.len(), map.cells());
    let work = two_agent_work(map);
    if k > MAX_TARGETS_SINGLE || work > MAX_WORK_TWO {
        return Err(EngineError::OptimumUnavailable(format!(
            "{k} targets on {cells} cells; the exact two-agent solver needs cells^2 * 2^targets / 2 <= {MAX_WORK_TWO}"
        )));
    }
    let hk = HeldKarp::new(map, &targets);
    let masks = 1usize << k;
    let full = masks - 1;
    // per_start[s * masks + mask]: fewest steps from s over the targets of mask.
    let mut per_start = vec![0u32; cells * masks];
    for s in 0..cells {
        for mask in 0..masks {
            per_start[s * masks + mask] = hk.steps_from(map, &targets, mask, s);
        }
    }
    let mut total = 0u64;
    for s1 in 0..cells {
        for s2 in s1..cells {
            let (a, b) = (&per_start[s1 * masks..][..masks], &per_start[s2 * masks..][..masks]);
            let best = (0..masks).map(|m| a[m].max(b[full ^ m])).min().unwrap_or(0);
            total += u64::from(best) * if s1 == s2 { 1 } else { 2 };
        }
    }
    Ok(Average { total_steps: total, starts: (cells * cells) as u64 })
}

/// Exhaustive DP over (agent positions, searched set) for 1 or 2 agents:
/// fewest time steps to finish from every start (ordered tuples, row-major).
/// Exponential in everything; a cross-check for small maps only.
pub fn exhaustive_min_steps(map: &Map, agents: usize) -> Vec<u32> {
    let targets = map.target_cells();
    let cells = map.cells();
    let bit_of: Vec<usize> = (0..cells).map(|c| targets.iter().position(|&t| t == c).map_or(0, |i| 1 << i)).collect();
    let full = (1usize << targets.len()) - 1;
    let tuples = cells.pow(agents as u32);
    let decode = |p: usize| -> Vec<usize> { (0..agents).map(|a| (p / cells.pow(a as u32)) % cells).collect() };
    let encode = |pos: &[usize]| -> usize { pos.iter().enumerate().map(|(a, &c)| c * cells.pow(a as u32)).sum() };
    let step = |c: usize, action: usize| -> usize {
        let (x, y) = map.coords(c);
        let (w, h) = (map.width(), map.height());
        match action {
            0 if y > 0 => c - w,
            1 if x > 0 => c - 1,
            2 if y + 1 < h => c + w,
            3 if x + 1 < w => c + 1,
            _ => c,
        }
    };
    let mut value = vec![u32::MAX; (full + 1) * tuples];
    for mask in (0..full).rev() {
        loop {
            let mut changed = false;
            for p in 0..tuples {
                let pos = decode(p);
                let mut best = u32::MAX;
                for joint in 0..4usize.pow(agents as u32) {
                    let next: Vec<usize> = (0..agents).map(|a| step(pos[a], (joint >> (2 * a)) & 3)).collect();
                    let m2 = next.iter().fold(mask, |m, &c| m | bit_of[c]);
                    let cost = if m2 == full { 1 } else { value[m2 * tuples + encode(&next)].saturating_add(1) };
                    best = best.min(cost);
                }
                if best < value[mask * tuples + p] {
                    value[mask * tuples + p] = best;
                    changed = true;
                }
            }
            if !changed {
                break;
            }
        }
    }
    (0..tuples)
        .map(|p| {
            let pos = decode(p);
            let m0 = pos.iter().fold(0, |m, &c| m | bit_of[c]);
            if m0 == full { 0 } else { value[m0 * tuples + p] }
        })
        .collect()
}

/// The optimal expected discounted return of one agent from a uniform start
/// (SPEC's check of the reward reading: 6.2040 on thesis-3x3, beta 0.95).
pub fn single_agent_optimal_return(map: &Map, rewards: &Rewards, beta: f64) -> Result<f64, EngineError> {
    Ok(discounted_optimum(map, rewards, beta)?.average_return)
}

/// What the best policy for the discounted objective achieves.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DiscountedOptimum {
    /// Optimal expected discounted return from a uniform start.
    pub average_return: f64,
    /// Average steps of an optimal policy for that return (among optimal
    /// actions, the fewest steps). Above the step optimum when beta < 1
    /// values early searches over an early finish: what a learner that
    /// maximised eta_beta exactly would end with.
    pub average_steps: f64,
}

/// Actions counted as optimal when their value is within this of the best.
const TIE: f64 = 1e-9;

/// Exact value iteration over (cell, searched set), layer by layer (values
/// only rise, so each layer's sweep ends), then, per layer, the fewest steps
/// to the end among actions within [`TIE`] of optimal (steps only fall).
pub fn discounted_optimum(map: &Map, rewards: &Rewards, beta: f64) -> Result<DiscountedOptimum, EngineError> {
    let targets = map.target_cells();
    if targets.len() > 16 {
        return Err(EngineError::OptimumUnavailable(format!(
            "{} targets; the optimal-return solver handles at most 16",
            targets.len()
        )));
    }
    if beta >= 1.0 && (rewards.step > 0.0 || rewards.off_map > 0.0) {
        // A rewarded loop would make the undiscounted value unbounded.
        return Err(EngineError::OptimumUnavailable("beta 1 with a positive move reward has no optimum".into()));
    }
    let cells = map.cells();
    let bit_of: Vec<usize> = (0..cells).map(|c| targets.iter().position(|&t| t == c).map_or(0, |i| 1 << i)).collect();
    let full = (1usize << targets.len()) - 1;
    let (w, h) = (map.width(), map.height());
    let mv = |c: usize, action: usize| -> Option<usize> {
        let (x, y) = map.coords(c);
        match action {
            0 if y > 0 => Some(c - w),
            1 if x > 0 => Some(c - 1),
            2 if y + 1 < h => Some(c + w),
            3 if x + 1 < w => Some(c + 1),
            _ => None,
        }
    };
    // (successor index, reward, terminal) of each (mask, cell, action).
    let outcome = |mask: usize, c: usize, action: usize| -> (usize, f64, bool) {
        let (to, mut r) = match mv(c, action) {
            Some(to) => (to, rewards.step),
            None => (c, rewards.off_map),
        };
        let m2 = mask | bit_of[to];
        if m2 != mask {
            r += rewards.search;
        }
        if m2 == full { (m2 * cells + to, r + rewards.terminal, true) } else { (m2 * cells + to, r, false) }
    };
    let mut value = vec![f64::NEG_INFINITY; (full + 1) * cells];
    let mut steps = vec![u32::MAX; (full + 1) * cells];
    value[full * cells..].fill(0.0);
    steps[full * cells..].fill(0);
    for mask in (0..full).rev() {
        loop {
            let mut changed = false;
            for c in 0..cells {
                let mut best = f64::NEG_INFINITY;
                for action in 0..4 {
                    let (i, r, terminal) = outcome(mask, c, action);
                    best = best.max(if terminal { r } else { r + beta * value[i] });
                }
                if best > value[mask * cells + c] {
                    value[mask * cells + c] = best;
                    changed = true;
                }
            }
            if !changed {
                break;
            }
        }
        loop {
            let mut changed = false;
            for c in 0..cells {
                let v = value[mask * cells + c];
                let mut fewest = u32::MAX;
                for action in 0..4 {
                    let (i, r, terminal) = outcome(mask, c, action);
                    let q = if terminal { r } else { r + beta * value[i] };
                    if q >= v - TIE {
                        fewest = fewest.min(steps[i].saturating_add(1));
                    }
                }
                if fewest < steps[mask * cells + c] {
                    steps[mask * cells + c] = fewest;
                    changed = true;
                }
            }
            if !changed {
                break;
            }
        }
    }
    let (mut total_return, mut total_steps) = (0.0, 0.0);
    for c in 0..cells {
        let m0 = bit_of[c];
        if m0 != full {
            total_return += value[m0 * cells + c];
            total_steps += f64::from(steps[m0 * cells + c]);
        }
    }
    Ok(DiscountedOptimum { average_return: total_return / cells as f64, average_steps: total_steps / cells as f64 })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn preset(name: &str) -> Map {
        Map::preset(name).expect("preset")
    }

    #[test]
    fn thesis_single_agent_optima() {
        let got: Vec<(u64, u64)> = ["thesis-3x3", "thesis-6x6", "thesis-8x8"]
            .iter()
            .map(|n| single_agent_average(&preset(n)).map(|a| (a.total_steps, a.starts)).expect("solvable"))
            .collect();
        assert_eq!(got, vec![(28, 9), (544, 36), (1288, 64)]);
    }

    #[test]
    fn thesis_two_agent_optima() {
        let got: Vec<(u64, u64)> = ["thesis-3x3", "thesis-6x6", "thesis-8x8"]
            .iter()
            .map(|n| two_agent_average(&preset(n)).map(|a| (a.total_steps, a.starts)).expect("solvable"))
            .collect();
        // maps/README.md: 154/81, 9809/1296, 41589/4096.
        assert_eq!(got, vec![(154, 81), (9809, 1296), (41589, 4096)]);
    }

    /// Undiscounted (beta 1) the return-optimal policy is step-optimal; at
    /// the thesis's beta 0.95 it trades steps for early searches on 6x6.
    #[test]
    fn discounted_optimum_steps() {
        for name in ["thesis-3x3", "thesis-6x6"] {
            let map = preset(name);
            let d = discounted_optimum(&map, &Rewards::default(), 1.0).expect("solvable");
            let exact = single_agent_average(&map).expect("solvable").value();
            assert!((d.average_steps - exact).abs() < 1e-12, "{name}: {} vs {exact}", d.average_steps);
        }
        let d = discounted_optimum(&preset("thesis-6x6"), &Rewards::default(), 0.95).expect("solvable");
        assert!((d.average_steps - 15.25).abs() < 1e-12, "{}", d.average_steps);
        // Free moves, no discount: every finishing policy ties, and the tie
        // break must still find the step optimum.
        let free = Rewards { step: 0.0, off_map: 0.0, ..Rewards::default() };
        for name in ["thesis-3x3", "thesis-6x6"] {
            let map = preset(name);
            let d = discounted_optimum(&map, &free, 1.0).expect("solvable");
            let exact = single_agent_average(&map).expect("solvable").value();
            assert!((d.average_steps - exact).abs() < 1e-12, "{name} free moves: {} vs {exact}", d.average_steps);
        }
        let paid = Rewards { step: 0.1, ..Rewards::default() };
        assert!(discounted_optimum(&preset("thesis-3x3"), &paid, 1.0).is_err());
    }

    #[test]
    fn held_karp_equals_exhaustive_single_agent() {
        for name in ["thesis-3x3", "thesis-6x6", "thesis-8x8"] {
            let map = preset(name);
            assert_eq!(single_agent_steps(&map).expect("solvable"), exhaustive_min_steps(&map, 1), "{name}");
        }
    }

    #[test]
    fn split_equals_joint_state_dp_for_two_agents() {
        for text in ["##.\n.#.\n...", "#..#\n.##.\n#...", "#.#.\n....\n.#.#", "##\n##\n.#"] {
            let map = Map::parse(text).expect("map");
            let joint: u64 = exhaustive_min_steps(&map, 2).iter().map(|&s| u64::from(s)).sum();
            let split = two_agent_average(&map).expect("solvable");
            assert_eq!(split.total_steps, joint, "{text}");
        }
    }

    #[test]
    fn optimal_return_matches_spec_check() {
        let r = single_agent_optimal_return(&preset("thesis-3x3"), &Rewards::default(), 0.95).expect("solvable");
        assert!((r - 6.2040).abs() < 5e-5, "{r}");
    }

    #[test]
    fn too_many_targets_is_unavailable() {
        let rows: Vec<String> = (0..5).map(|_| "#####".to_string()).collect();
        let map = Map::from_rows(&rows).expect("map");
        assert!(matches!(single_agent_average(&map), Err(EngineError::OptimumUnavailable(_))));
    }
}
