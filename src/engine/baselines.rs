//! Two baselines a user understands, for comparison with learned policies:
//! - **lawnmower**: the columns are split into one band per robot; each
//!   robot goes to the nearest corner of its band and sweeps it row by row,
//!   turning at the band's edges (boustrophedon), and stops when done; it
//!   uses no sensor and no map knowledge;
//! - **greedy oracle**: every step each robot moves toward the nearest target
//!   still to search (Manhattan distance; robots may pass anywhere), skipping
//!   targets that an earlier robot already chose this step while others are
//!   left; it knows the whole map, which no sensor-only policy does.
//!
//! Both follow the task's rules: the start cells are searched at once, one
//! time step moves every robot one cell, the episode ends with the last
//! target. Averages are taken over every start tuple when there are at most
//! [`EXHAUSTIVE_STARTS`](super::eval::EXHAUSTIVE_STARTS) of them, else over
//! random start tuples drawn as evaluation draws them.

use serde::{Deserialize, Serialize};

use super::eval::EXHAUSTIVE_STARTS;
use super::generate;
use super::map::Map;
use super::rng::Rng;

/// Mean and spread of a baseline's steps over start tuples.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct BaselineStats {
    pub mean_steps: f64,
    /// Population standard deviation over the start tuples.
    pub std_steps: f64,
    /// Start tuples averaged over.
    pub starts: usize,
}

/// Both baselines for one map and team size, and a lower bound on the
/// optimum, on the same starts.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Baselines {
    pub lawnmower: BaselineStats,
    pub greedy_oracle: BaselineStats,
    /// [`generate::team_lower_bound`]: no policy can do better.
    pub lower_bound: BaselineStats,
}

/// Steps of the lawnmower sweep from `starts` (one cell per robot).
pub fn lawnmower_steps(map: &Map, starts: &[usize]) -> usize {
    let (w, h) = (map.width(), map.height());
    let n = starts.len().max(1);
    let mut first_visit = vec![usize::MAX; map.cells()];
    for (a, &start) in starts.iter().enumerate() {
        let (x0, x1) = (a * w / n, (a + 1) * w / n);
        let mut t = 0;
        let mut visit = |cell: usize, t: usize| first_visit[cell] = first_visit[cell].min(t);
        visit(start, 0);
        if x0 == x1 {
            continue; // more robots than columns: this one has no band
        }
        let (sx, sy) = (start % w, start / w);
        let corners = [(x0, 0), (x1 - 1, 0), (x0, h - 1), (x1 - 1, h - 1)];
        let distance = |&(cx, cy): &(usize, usize)| sx.abs_diff(cx) + sy.abs_diff(cy);
        let Some(&(cx, cy)) = corners.iter().min_by_key(|c| distance(c)) else { continue };
        // To the corner, along the row first.
        let (mut x, mut y) = (sx, sy);
        while (x, y) != (cx, cy) {
            if x != cx {
                x = if x < cx { x + 1 } else { x - 1 };
            } else {
                y = if y < cy { y + 1 } else { y - 1 };
            }
            t += 1;
            visit(y * w + x, t);
        }
        // Then row by row away from the corner's row, alternating direction.
        let rows: Vec<usize> = if cy == 0 { (0..h).collect() } else { (0..h).rev().collect() };
        let mut left_to_right = cx == x0;
        for (i, &row) in rows.iter().enumerate() {
            if i > 0 {
                t += 1; // the step into the next row
                visit(row * w + x, t);
            }
            let columns: Vec<usize> = if left_to_right { (x..x1).collect() } else { (x0..=x).rev().collect() };
            for &col in &columns[1..] {
                t += 1;
                visit(row * w + col, t);
            }
            x = *columns.last().unwrap_or(&x);
            left_to_right = !left_to_right;
        }
    }
    (0..map.cells()).filter(|&c| map.targets()[c]).map(|c| first_visit[c]).max().unwrap_or(0)
}

/// The greedy oracle's goal for a robot at `pos` on a `width` x `height`
/// grid: the nearest cell still to search (`left`; Manhattan distance, the
/// lowest cell among equals), skipping those `chosen` by an earlier robot
/// this step while others are left. Searched ring by ring outward, so a
/// robot inside a blob looks at a handful of cells, not the whole grid.
fn greedy_goal(
    width: usize,
    height: usize,
    pos: usize,
    left: impl Fn(usize) -> bool,
    chosen: &[bool],
) -> Option<usize> {
    let (x, y) = ((pos % width) as i64, (pos / width) as i64);
    let (w, h) = (width as i64, height as i64);
    // The nearest left cell, chosen or not: the goal when every left cell is chosen.
    let mut fallback = None;
    for d in 0..w + h - 1 {
        let mut best: Option<usize> = None;
        let mut nearest_any: Option<usize> = None;
        for dy in -d..=d {
            let cy = y + dy;
            if !(0..h).contains(&cy) {
                continue;
            }
            let dx = d - dy.abs();
            for cx in [x - dx, x + dx] {
                if !(0..w).contains(&cx) {
                    continue;
                }
                let c = (cy * w + cx) as usize;
                if left(c) {
                    nearest_any = Some(nearest_any.map_or(c, |b: usize| b.min(c)));
                    if !chosen[c] {
                        best = Some(best.map_or(c, |b: usize| b.min(c)));
                    }
                }
            }
        }
        if best.is_some() {
            return best;
        }
        fallback = fallback.or(nearest_any);
    }
    fallback
}

/// Steps of the greedy oracle from `starts`.
pub fn greedy_oracle_steps(map: &Map, starts: &[usize]) -> usize {
    let (w, h) = (map.width(), map.height());
    let mut left: Vec<bool> = map.targets().to_vec();
    let mut positions = starts.to_vec();
    for &p in &positions {
        left[p] = false;
    }
    let mut remaining = left.iter().filter(|&&t| t).count();
    let mut steps = 0;
    let mut chosen = vec![false; map.cells()];
    let mut goals = Vec::with_capacity(positions.len());
    while remaining > 0 {
        for g in goals.drain(..) {
            chosen[g] = false;
        }
        for p in positions.iter_mut() {
            let Some(goal) = greedy_goal(w, h, *p, |c| left[c], &chosen) else { break };
            chosen[goal] = true;
            goals.push(goal);
            let (x, y) = (*p % w, *p / w);
            let (gx, gy) = (goal % w, goal / w);
            *p = if gx != x {
                if gx < x { *p - 1 } else { *p + 1 }
            } else if gy < y {
                *p - w
            } else {
                *p + w
            };
        }
        steps += 1;
        for &p in &positions {
            if left[p] {
                left[p] = false;
                remaining -= 1;
            }
        }
    }
    steps
}

/// The greedy oracle's choice as a set of moves: per robot (in order), a
/// bit mask over the actions (bit u for action u: 0 up, 1 left, 2 down,
/// 3 right) of the moves that bring it one step nearer the target the
/// oracle heads for, given the cells still to search (`left`). The oracle
/// itself takes the horizontal one first; either is as short. `chosen` is
/// scratch of one flag per cell, all false (and left so).
pub fn greedy_oracle_moves(
    width: usize,
    height: usize,
    left: impl Fn(usize) -> bool,
    positions: &[usize],
    chosen: &mut [bool],
    masks: &mut [u8],
) {
    for (mask, &p) in masks.iter_mut().zip(positions) {
        *mask = 0;
        let Some(goal) = greedy_goal(width, height, p, &left, chosen) else { continue };
        chosen[goal] = true;
        let (x, y, gx, gy) = (p % width, p / width, goal % width, goal / width);
        *mask = u8::from(gy < y) | u8::from(gx < x) << 1 | u8::from(gy > y) << 2 | u8::from(gx > x) << 3;
    }
    chosen.fill(false);
}

/// Both baselines and the lower bound averaged over the same start tuples
/// of `agents` robots.
pub fn baselines(map: &Map, agents: usize, samples: usize, seed: u64) -> Baselines {
    let cells = map.cells();
    let agents = agents.max(1);
    let tuples = (cells as u128).checked_pow(agents as u32).unwrap_or(u128::MAX);
    let starts: Vec<Vec<usize>> = if tuples <= EXHAUSTIVE_STARTS as u128 {
        (0..tuples as usize)
            .map(|mut i| {
                (0..agents)
                    .map(|_| {
                        let c = i % cells;
                        i /= cells;
                        c
                    })
                    .collect()
            })
            .collect()
    } else {
        let mut rng = Rng::new(seed, 0);
        (0..samples.max(1)).map(|_| (0..agents).map(|_| rng.below(cells as u32) as usize).collect()).collect()
    };
    let stats = |steps: &dyn Fn(&[usize]) -> usize| {
        let all: Vec<f64> = starts.iter().map(|s| steps(s) as f64).collect();
        let mean = all.iter().sum::<f64>() / all.len() as f64;
        let var = all.iter().map(|s| (s - mean) * (s - mean)).sum::<f64>() / all.len() as f64;
        BaselineStats { mean_steps: mean, std_steps: var.sqrt(), starts: all.len() }
    };
    Baselines {
        lawnmower: stats(&|s| lawnmower_steps(map, s)),
        greedy_oracle: stats(&|s| greedy_oracle_steps(map, s)),
        lower_bound: stats(&|s| generate::team_lower_bound(map, s) as usize),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn map(rows: &[&str]) -> Map {
        Map::from_rows(rows).unwrap_or_else(|e| panic!("{rows:?}: {e}"))
    }

    /// The oracle's moves by hand. On a row `#.R.#` (targets at cells 0
    /// and 4, equally near) a lone robot heads for the lower cell, 0: left.
    /// Two robots there: the second takes the other target: right. On a
    /// 3x3 grid with the one target at the far corner, both shortest moves.
    #[test]
    fn greedy_oracle_moves_by_hand() {
        let (up, left, down, right) = (1u8, 2u8, 4u8, 8u8);
        let mut chosen = vec![false; 9];
        let mut masks = [9u8; 2];
        greedy_oracle_moves(5, 1, |c| [0, 4].contains(&c), &[2], &mut chosen, &mut masks[..1]);
        assert_eq!(masks[0], left);
        greedy_oracle_moves(5, 1, |c| [0, 4].contains(&c), &[2, 2], &mut chosen, &mut masks);
        assert_eq!(masks, [left, right]);
        // One target for two robots: both head for it.
        greedy_oracle_moves(5, 1, |c| c == 4, &[2, 0], &mut chosen, &mut masks);
        assert_eq!(masks, [right, right]);
        greedy_oracle_moves(3, 3, |c| c == 8, &[4], &mut chosen, &mut masks[..1]);
        assert_eq!(masks[0], down | right);
        greedy_oracle_moves(3, 3, |c| c == 0, &[8], &mut chosen, &mut masks[..1]);
        assert_eq!(masks[0], up | left);
        greedy_oracle_moves(3, 3, |_| false, &[8], &mut chosen, &mut masks[..1]);
        assert_eq!(masks[0], 0, "no target left, no move");
        assert!(chosen.iter().all(|&c| !c), "the scratch is left clear");
    }

    /// The oracle written plainly: every robot scans every cell for its goal.
    fn scanning_oracle_steps(map: &Map, starts: &[usize]) -> usize {
        let w = map.width();
        let mut left: Vec<bool> = map.targets().to_vec();
        let mut positions = starts.to_vec();
        positions.iter().for_each(|&p| left[p] = false);
        let mut steps = 0;
        while left.iter().any(|&t| t) {
            let mut chosen = vec![false; map.cells()];
            for p in positions.iter_mut() {
                let (x, y) = (*p % w, *p / w);
                let distance = |c: usize| x.abs_diff(c % w) + y.abs_diff(c / w);
                let nearest = |skip: bool| {
                    (0..left.len()).filter(|&c| left[c] && !(skip && chosen[c])).min_by_key(|&c| (distance(c), c))
                };
                let Some(goal) = nearest(true).or_else(|| nearest(false)) else { break };
                chosen[goal] = true;
                let (gx, gy) = (goal % w, goal / w);
                *p = if gx != x {
                    if gx < x { *p - 1 } else { *p + 1 }
                } else if gy < y {
                    *p - w
                } else {
                    *p + w
                };
            }
            steps += 1;
            positions.iter().for_each(|&p| left[p] = false);
        }
        steps
    }

    /// Taking the horizontal one of the oracle's moves first (as the oracle
    /// does) replays `greedy_oracle_steps` exactly, and both equal the
    /// oracle written as a scan of every cell, on random maps and teams:
    /// the moves a policy imitates are the baseline's.
    #[test]
    fn following_the_oracle_moves_replays_the_oracle() {
        let mut rng = Rng::new(5, 0);
        for _ in 0..300 {
            let (w, h) = (2 + rng.below(11) as usize, 1 + rng.below(11) as usize);
            let rows: Vec<String> =
                (0..h).map(|_| (0..w).map(|_| if rng.below(3) == 0 { '#' } else { '.' }).collect()).collect();
            let Ok(m) = Map::from_rows(&rows) else { continue };
            let agents = 1 + rng.below(3) as usize;
            let starts: Vec<usize> = (0..agents).map(|_| rng.below(m.cells() as u32) as usize).collect();
            let mut positions = starts.clone();
            let mut left: Vec<bool> = m.targets().to_vec();
            positions.iter().for_each(|&p| left[p] = false);
            let (mut chosen, mut masks, mut steps) = (vec![false; m.cells()], vec![0u8; agents], 0);
            while left.iter().any(|&t| t) {
                greedy_oracle_moves(w, h, |c| left[c], &positions, &mut chosen, &mut masks);
                for (p, &mask) in positions.iter_mut().zip(&masks) {
                    *p = match mask {
                        m if m & 2 != 0 => *p - 1,
                        m if m & 8 != 0 => *p + 1,
                        m if m & 1 != 0 => *p - w,
                        m if m & 4 != 0 => *p + w,
                        _ => panic!("{rows:?}: no move with targets left"),
                    };
                }
                positions.iter().for_each(|&p| left[p] = false);
                steps += 1;
            }
            assert_eq!(steps, greedy_oracle_steps(&m, &starts), "{rows:?} from {starts:?}");
            assert_eq!(steps, scanning_oracle_steps(&m, &starts), "{rows:?} from {starts:?}");
        }
    }

    /// A row of three targets: from an end both take 2 steps; from the
    /// middle 3 (to one end, back and on to the other).
    #[test]
    fn a_row_of_three_by_hand() {
        let row = map(&["###"]);
        for (start, steps) in [(0, 2), (1, 3), (2, 2)] {
            assert_eq!(lawnmower_steps(&row, &[start]), steps, "lawnmower from {start}");
            assert_eq!(greedy_oracle_steps(&row, &[start]), steps, "greedy from {start}");
        }
        let b = baselines(&row, 1, 0, 0);
        assert_eq!((b.lawnmower.mean_steps, b.greedy_oracle.starts), (7.0 / 3.0, 3));
    }

    /// Four corner targets, one robot in the middle. Greedy: to the top
    /// left (2), top right (4), bottom right (6), bottom left (8). Lawnmower:
    /// to the top-left corner (2), then rows 0, 1, 2; the last corner (the
    /// bottom right) is its 11th cell: 10 steps.
    #[test]
    fn corners_of_a_square_by_hand() {
        let square = map(&["#.#", "...", "#.#"]);
        assert_eq!(greedy_oracle_steps(&square, &[4]), 8);
        assert_eq!(lawnmower_steps(&square, &[4]), 10);
        // From a corner the sweep is the serpentine alone: 8 steps to the
        // opposite corner.
        assert_eq!(lawnmower_steps(&square, &[0]), 8);
    }

    /// Two robots on four targets in a row, one at each end: bands of two
    /// columns each, both done after one step; greedy the same.
    #[test]
    fn two_robots_split_the_work() {
        let row = map(&["####"]);
        assert_eq!(lawnmower_steps(&row, &[0, 3]), 1);
        assert_eq!(greedy_oracle_steps(&row, &[0, 3]), 1);
        // Both at the left end: greedy sends the second robot toward the
        // next free target, but both then walk the same way (3 steps); the
        // lawnmower's second robot walks to its band first (3 steps too).
        assert_eq!(greedy_oracle_steps(&row, &[0, 0]), 3);
        assert_eq!(lawnmower_steps(&row, &[0, 0]), 3);
    }

    /// Neither baseline beats the exact optimum on the thesis maps, and the
    /// lower bound does not exceed it.
    #[test]
    fn baselines_bound_the_thesis_maps_from_above() {
        for name in ["thesis-3x3", "thesis-6x6", "thesis-8x8"] {
            let m = Map::preset(name).unwrap_or_else(|| panic!("{name}"));
            let optimum = super::super::optimal::single_agent_average(&m).map(|a| a.value()).unwrap_or(f64::NAN);
            let b = baselines(&m, 1, 0, 0);
            assert!(b.greedy_oracle.mean_steps >= optimum - 1e-9, "{name}: {b:?} vs {optimum}");
            assert!(b.lawnmower.mean_steps >= optimum - 1e-9, "{name}: {b:?} vs {optimum}");
            assert!(b.lower_bound.mean_steps <= optimum + 1e-9, "{name}: {b:?} vs {optimum}");
            assert_eq!(b.lawnmower.starts, m.cells());
        }
    }
}
