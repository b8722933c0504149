//! Seeded "bombarded area" maps: blobs of targets (craters' debris fields)
//! on a clear grid, up to 32x32, and a lower bound on the optimum where the
//! exact solvers cannot go.

use serde::{Deserialize, Serialize};

use super::map::Map;
use super::rng::Rng;

/// Work (cells x targets^2) up to which the lower bound is computed: about
/// a second on one core; every generated map (32x32) fits.
pub const LOWER_BOUND_BUDGET: u64 = 1 << 30;

/// The largest generated side.
pub const MAX_GENERATED_SIDE: usize = 32;

/// Spec field `map: {"generate": {...}}`; every field but the size optional.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Bombarded {
    pub width: usize,
    pub height: usize,
    /// Blobs of targets; default one per 100 cells (at least 1).
    #[schema(required = false)]
    pub blobs: usize,
    /// Largest blob radius in cells; default max(1, min(W, H) / 8).
    #[schema(required = false)]
    pub blob_radius: usize,
    /// Default 1.
    #[schema(required = false)]
    pub seed: u64,
}

impl Bombarded {
    pub fn with_defaults(
        width: usize,
        height: usize,
        blobs: Option<usize>,
        radius: Option<usize>,
        seed: Option<u64>,
    ) -> Self {
        Bombarded {
            width,
            height,
            blobs: blobs.unwrap_or((width * height / 100).max(1)),
            blob_radius: radius.unwrap_or((width.min(height) / 8).max(1)),
            seed: seed.unwrap_or(1),
        }
    }

    /// Each blob: a centre anywhere, a radius in 1..=blob_radius, and every
    /// cell within that Euclidean distance a target with probability 0.85.
    pub fn generate(&self) -> Map {
        let (w, h) = (self.width, self.height);
        let mut rng = Rng::new(self.seed, 7);
        let mut targets = vec![false; w * h];
        for _ in 0..self.blobs {
            let cx = rng.below(w as u32) as i64;
            let cy = rng.below(h as u32) as i64;
            let r = 1 + rng.below(self.blob_radius.max(1) as u32) as i64;
            for y in (cy - r).max(0)..=(cy + r).min(h as i64 - 1) {
                for x in (cx - r).max(0)..=(cx + r).min(w as i64 - 1) {
                    let inside = (x - cx).pow(2) + (y - cy).pow(2) <= r * r;
                    if inside && rng.uniform() < 0.85 {
                        targets[y as usize * w + x as usize] = true;
                    }
                }
            }
            // The centre is always hit: every blob leaves at least one target.
            targets[cy as usize * w + cx as usize] = true;
        }
        let rows: Vec<String> =
            targets.chunks(w).map(|row| row.iter().map(|&t| if t { '#' } else { '.' }).collect()).collect();
        Map::from_rows(&rows).unwrap_or_else(|_| unreachable!("sizes validated by the spec, a target set"))
    }
}

/// A lower bound on the single agent's optimal steps from `start`: the walk
/// visits every target, so it is a spanning path of {start} and the targets,
/// at least as long as their minimum spanning tree under grid (Manhattan)
/// distance, which is the exact distance on an open grid.
pub fn single_agent_lower_bound(map: &Map, start: usize) -> u32 {
    team_lower_bound(map, &[start])
}

/// The average of [`single_agent_lower_bound`] over every start cell.
pub fn single_agent_lower_bound_average(map: &Map) -> f64 {
    let total: u64 = (0..map.cells()).map(|s| u64::from(single_agent_lower_bound(map, s))).sum();
    total as f64 / map.cells() as f64
}

/// A lower bound on the steps of a team of `starts.len()` robots from
/// `starts`. Within T steps each robot walks at most T cells, so the k walks
/// together, each joined to its start, span the targets and the starts
/// merged into one node with at most kT edges: T >= MST / k, the tree taken
/// with a target's distance to the team as its nearest start's. Each target
/// also lies within T of some start. For one robot this is the spanning-path
/// bound above.
pub fn team_lower_bound(map: &Map, starts: &[usize]) -> u32 {
    let team: Vec<(i64, i64)> = starts.iter().map(|&s| xy(map, s)).collect();
    let targets: Vec<(i64, i64)> =
        map.target_cells().into_iter().filter(|c| !starts.contains(c)).map(|c| xy(map, c)).collect();
    let to_team = |p: (i64, i64)| team.iter().map(|&s| manhattan(s, p)).min().unwrap_or(0);
    let farthest = targets.iter().map(|&p| to_team(p)).max().unwrap_or(0);
    let robots = starts.len().max(1) as u32;
    mst_weight(&targets, to_team).div_ceil(robots).max(farthest)
}

fn xy(map: &Map, cell: usize) -> (i64, i64) {
    let (x, y) = map.coords(cell);
    (x as i64, y as i64)
}

fn manhattan(a: (i64, i64), b: (i64, i64)) -> u32 {
    ((a.0 - b.0).abs() + (a.1 - b.1).abs()) as u32
}

/// Prim's algorithm on the complete graph of `points` plus a root whose
/// distance to each point is `to_root`, O(n^2).
fn mst_weight(points: &[(i64, i64)], to_root: impl Fn((i64, i64)) -> u32) -> u32 {
    let n = points.len();
    let mut best: Vec<u32> = points.iter().map(|&p| to_root(p)).collect();
    let mut in_tree = vec![false; n];
    let mut total = 0;
    for _ in 0..n {
        let Some((next, d)) = (0..n).filter(|&i| !in_tree[i]).map(|i| (i, best[i])).min_by_key(|&(_, d)| d) else {
            break;
        };
        in_tree[next] = true;
        total += d;
        for i in 0..n {
            if !in_tree[i] {
                best[i] = best[i].min(manhattan(points[next], points[i]));
            }
        }
    }
    total
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::optimal;

    #[test]
    fn same_seed_same_map_and_sizes_hold() {
        let spec = Bombarded::with_defaults(32, 20, None, None, Some(9));
        let (a, b) = (spec.generate(), spec.generate());
        assert_eq!(a, b);
        assert_eq!((a.width(), a.height()), (32, 20));
        assert!(a.target_count() >= spec.blobs);
        assert_ne!(a, Bombarded { seed: 10, ..spec }.generate());
    }

    /// The bound never exceeds the exact optimum, start by start, and is
    /// reasonably tight on the thesis maps.
    #[test]
    fn lower_bound_is_below_the_exact_optimum() {
        for name in ["thesis-3x3", "thesis-6x6", "thesis-8x8"] {
            let map = Map::preset(name).expect("preset");
            let exact = optimal::single_agent_steps(&map).expect("solvable");
            for (s, &opt) in exact.iter().enumerate() {
                assert!(single_agent_lower_bound(&map, s) <= opt, "{name} start {s}");
            }
            let ratio =
                single_agent_lower_bound_average(&map) / optimal::single_agent_average(&map).expect("ok").value();
            assert!(ratio > 0.7 && ratio <= 1.0, "{name}: bound / optimum = {ratio}");
        }
    }

    /// The team bound never exceeds the exhaustive two-robot optimum, start
    /// pair by start pair.
    #[test]
    fn team_bound_is_below_the_two_robot_optimum() {
        let small = Bombarded::with_defaults(4, 3, Some(2), Some(1), Some(3)).generate();
        for map in [Map::preset("thesis-3x3").expect("preset"), small] {
            let cells = map.cells();
            let exact = optimal::exhaustive_min_steps(&map, 2);
            for (p, &opt) in exact.iter().enumerate() {
                let starts = [p % cells, p / cells];
                assert!(team_lower_bound(&map, &starts) <= opt, "{map:?} starts {starts:?}");
            }
        }
    }

    /// By hand: targets at both ends of a row of seven. Two robots in the
    /// middle each walk 3 (the tree 3 + 3 shared by two, and the farthest
    /// target 3 away); one robot's tree is 6 (it needs 9).
    #[test]
    fn team_bound_by_hand() {
        let row = Map::from_rows(&["#.....#"]).expect("a row");
        assert_eq!(team_lower_bound(&row, &[3, 3]), 3);
        assert_eq!(team_lower_bound(&row, &[3]), 6);
        assert_eq!(team_lower_bound(&row, &[0, 6]), 0);
        assert_eq!(team_lower_bound(&row, &[0, 1]), 5);
    }
}
