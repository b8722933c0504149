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
    let mut points: Vec<(i64, i64)> = vec![xy(map, start)];
    points.extend(map.target_cells().into_iter().filter(|&c| c != start).map(|c| xy(map, c)));
    mst_weight(&points)
}

/// The average of [`single_agent_lower_bound`] over every start cell.
pub fn single_agent_lower_bound_average(map: &Map) -> f64 {
    let total: u64 = (0..map.cells()).map(|s| u64::from(single_agent_lower_bound(map, s))).sum();
    total as f64 / map.cells() as f64
}

fn xy(map: &Map, cell: usize) -> (i64, i64) {
    let (x, y) = map.coords(cell);
    (x as i64, y as i64)
}

/// Prim's algorithm on the complete graph, O(n^2).
fn mst_weight(points: &[(i64, i64)]) -> u32 {
    let n = points.len();
    if n < 2 {
        return 0;
    }
    let dist = |a: (i64, i64), b: (i64, i64)| ((a.0 - b.0).abs() + (a.1 - b.1).abs()) as u32;
    let mut best: Vec<u32> = points.iter().map(|&p| dist(points[0], p)).collect();
    let mut in_tree = vec![false; n];
    in_tree[0] = true;
    let mut total = 0;
    for _ in 1..n {
        let (next, d) = (0..n).filter(|&i| !in_tree[i]).map(|i| (i, best[i])).min_by_key(|&(_, d)| d).unwrap_or((0, 0));
        in_tree[next] = true;
        total += d;
        for i in 0..n {
            if !in_tree[i] {
                best[i] = best[i].min(dist(points[next], points[i]));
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
}
