//! The sensor of thesis 4.3 as fixed by SPEC: concentric square rings around
//! the agent, each cut by its diagonals into up/left/down/right areas; an
//! area's feature is the weighted mean of its cells' values (a diagonal cell
//! counts half in each of its two areas, outside cells count 0.0); the map
//! features are scaled to unit length. Other agents are appended per
//! [`ObserveOthers`].
//!
//! Per-grid tables are built once so that an observation
//! ([`Sensor::observe_cells`]) allocates nothing.

use serde::{Deserialize, Serialize};

use super::map::Map;

/// Value of a target cell, a clear cell, and anything outside the grid.
pub const TARGET_VALUE: f64 = 1.0;
pub const CLEAR_VALUE: f64 = 0.2;

/// How an agent perceives the other agents (thesis 4.5.3).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ObserveOthers {
    /// Not at all (the thesis's "independent" agents).
    None,
    /// (dx, dy) of each other agent divided by (W-1, H-1), appended after the
    /// normalisation; the input size depends on the agent count.
    Relative,
    /// One more feature per sensor area: the weighted share of the other
    /// agents standing in it; the input size is independent of agent count.
    Density,
}

/// How the nearest-target features scale with distance.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum NearestProximity {
    /// 1/d per direction: absolute, but far targets all read near 0.
    #[default]
    InverseDistance,
    /// d_min/d per direction, d_min the nearest target's distance over all
    /// directions: the nearest direction reads 1 however far it lies, so
    /// the direction to go stays as plain on a 32x32 field as on 8x8.
    RelativeToNearest,
}

impl NearestProximity {
    pub fn is_inverse_distance(&self) -> bool {
        *self == NearestProximity::InverseDistance
    }
}

/// One (area, weight) contribution of a cell to a feature. At most two per
/// cell (a diagonal cell belongs to two areas).
fn areas_of(dx: i64, dy: i64) -> [(usize, f64); 2] {
    // Area order follows the actions: 0 up, 1 left, 2 down, 3 right.
    let (ax, ay) = (dx.abs(), dy.abs());
    let vertical = if dy < 0 { 0 } else { 2 };
    let horizontal = if dx < 0 { 1 } else { 3 };
    if ax == ay {
        [(vertical, 0.5), (horizontal, 0.5)]
    } else if ay > ax {
        [(vertical, 1.0), (vertical, 0.0)]
    } else {
        [(horizontal, 1.0), (horizontal, 0.0)]
    }
}

/// Precomputed sensor for one map and one layer layout.
#[derive(Clone, Debug)]
pub struct Sensor {
    width: usize,
    height: usize,
    layers: usize,
    /// Ring index (0-based) of each Chebyshev distance, or `usize::MAX` when
    /// the distance lies beyond the outermost ring.
    ring_of_distance: Vec<usize>,
    /// Per agent cell, the map features of a grid with no target left:
    /// [`CLEAR_VALUE`] times each area's in-grid weight (`cell * 4L + feature`).
    clear_sums: Vec<f64>,
    /// Per offset (dx, dy) of a cell from the agent, what a target there adds
    /// to each map feature: (TARGET - CLEAR) times its weight in that area,
    /// already divided by the area's total weight (outside cells included).
    /// Row `(dy + H - 1) * (2W - 1) + dx + W - 1`; beyond the rings all 0.
    /// An observation is then a copy plus one vector add per target left,
    /// and the tables grow with the grid, not with its square.
    target_rows: Vec<f64>,
    /// Per cell, `y * (2W - 1) + x`: a target's row is this minus the agent's
    /// plus `centre_row`.
    wide_index: Vec<u32>,
    centre_row: usize,
    mode: ObserveOthers,
    agents: usize,
    /// Beyond the thesis: the radius r of an egocentric window of raw cell
    /// values (target 1.0, clear 0.2, off the grid 0.0), (2r+1)^2 - 1
    /// features after everything else; 0 = none. With r = max(W,H) - 1 the
    /// single agent's state is fully observed.
    window: usize,
    /// Per agent cell: range into `window_cell`/`window_feature`.
    window_offsets: Vec<u32>,
    window_cell: Vec<u16>,
    window_feature: Vec<u16>,
    /// Beyond the thesis: one-hot of the agent's previous move (4 features,
    /// all 0 at an episode's start), the last features. A one-step memory:
    /// the sensor alone cannot tell a sweep's direction from its reverse.
    last_move: bool,
    /// Beyond the thesis: per direction area (up, left, down, right, cut by
    /// the diagonals as the rings are, over the whole grid) 1/d for the
    /// nearest unsearched target at Manhattan distance d, 0 if none; 4
    /// features before the previous move. A ring's mean dilutes one far
    /// target among its many cells; this does not.
    nearest: bool,
    /// Beyond the thesis, with `nearest`: per direction area 1/d' for the
    /// Manhattan distance d' from the closest other agent to that area's
    /// nearest target, 0 with no target there or no other agent; 4 features
    /// after the nearest-target ones. With it a robot can tell a target its
    /// teammate is about to take from one that is its own to take.
    teammates: bool,
    /// How `nearest` scales with distance.
    proximity: NearestProximity,
}

/// What the sensor reads of the grid: each cell's value and, in ascending
/// order, the cells holding a target (those whose value is [`TARGET_VALUE`];
/// every other cell is [`CLEAR_VALUE`]).
#[derive(Clone, Copy, Debug)]
pub struct Cells<'a> {
    pub values: &'a [f64],
    pub targets: &'a [u16],
}

/// The cells of `values` holding a target, ascending.
pub fn targets_of(values: &[f64]) -> Vec<u16> {
    let mut targets = Vec::new();
    list_targets(values, &mut targets);
    targets
}

/// [`targets_of`] into a list kept between calls (no allocation once grown).
pub fn list_targets(values: &[f64], targets: &mut Vec<u16>) {
    targets.clear();
    targets.extend((0..values.len()).filter(|&c| values[c] == TARGET_VALUE).map(|c| c as u16));
}

/// Features of the nearest-target proximities.
pub const NEAREST_FEATURES: usize = 4;

/// Features of the previous-move memory.
pub const LAST_MOVE_FEATURES: usize = 4;

/// Features of a window of radius r (every cell but the agent's own; 0 for r = 0).
pub fn window_features(radius: usize) -> usize {
    (2 * radius + 1).pow(2) - 1
}

/// Which features a sensor appends beyond the rings and the other agents.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub struct Extras {
    /// Radius of the raw-cell window (0 = none).
    pub window: usize,
    pub nearest_targets: bool,
    /// Only with `nearest_targets` (the spec refuses it alone).
    pub nearest_proximity: NearestProximity,
    /// Only with `nearest_targets` (the spec refuses it alone).
    pub teammate_distances: bool,
    pub last_move: bool,
}

/// Length of the observation of a sensor with `layers` rings (what
/// [`Sensor::input_len`] gives, without building the tables).
pub fn observation_len(layers: usize, mode: ObserveOthers, agents: usize, extras: Extras) -> usize {
    let rings = match mode {
        ObserveOthers::None => 4 * layers,
        ObserveOthers::Relative => 4 * layers + 2 * (agents - 1),
        ObserveOthers::Density => 8 * layers,
    };
    rings
        + window_features(extras.window)
        + if extras.nearest_targets { NEAREST_FEATURES } else { 0 }
        + if extras.nearest_targets && extras.teammate_distances { NEAREST_FEATURES } else { 0 }
        + if extras.last_move { LAST_MOVE_FEATURES } else { 0 }
}

impl Sensor {
    /// `layers` are the ring lengths l_n (all >= 1, validated by the spec).
    pub fn new(map: &Map, layers: &[usize], mode: ObserveOthers, agents: usize) -> Sensor {
        Sensor::for_grid(map.width(), map.height(), layers, mode, agents)
    }

    /// The tables depend only on the grid's size, not on its cells.
    #[allow(clippy::needless_range_loop)] // distances index two tables at once
    pub fn for_grid(w: usize, h: usize, layers: &[usize], mode: ObserveOthers, agents: usize) -> Sensor {
        let max_distance = w.max(h);
        let mut ring_of_distance = vec![usize::MAX; max_distance + 1];
        let mut inner = 0;
        for (ring, &len) in layers.iter().enumerate() {
            for d in inner + 1..=inner + len {
                if d <= max_distance {
                    ring_of_distance[d] = ring;
                }
            }
            inner += len;
        }
        // Total weight of each area of each ring: every cell at that distance
        // counts, in the grid or not. Ring of distance d has 8d cells.
        let mut area_total = vec![0.0; 4 * layers.len()];
        let mut inner = 0;
        for (ring, &len) in layers.iter().enumerate() {
            // Each area of distance d holds 2d cells of weight (2d-1 full + 2 halves).
            for d in inner + 1..=inner + len {
                for a in 0..4 {
                    area_total[4 * ring + a] += 2.0 * d as f64;
                }
            }
            inner += len;
        }
        let nf = 4 * layers.len();
        // The share of the area `feature` that the cell at (dx, dy) holds.
        let shares = |dx: i64, dy: i64| {
            let d = dx.abs().max(dy.abs()) as usize;
            let ring = ring_of_distance.get(d).copied().unwrap_or(usize::MAX);
            let mut out = [(0usize, 0.0f64); 2];
            if d > 0 && ring != usize::MAX {
                for (slot, (area, weight)) in out.iter_mut().zip(areas_of(dx, dy)) {
                    let feature = 4 * ring + area;
                    *slot = (feature, weight / area_total[feature]);
                }
            }
            out
        };
        let (wi, hi) = (w as i64, h as i64);
        // saturating: an empty grid has no cells and no rows.
        let row_len = (2 * w).saturating_sub(1);
        let mut target_rows = vec![0.0; row_len * (2 * h).saturating_sub(1) * nf];
        for dy in -(hi - 1)..hi {
            for dx in -(wi - 1)..wi {
                let row = ((dy + hi - 1) * (2 * wi - 1) + dx + wi - 1) as usize;
                for (feature, share) in shares(dx, dy) {
                    if share > 0.0 {
                        target_rows[row * nf + feature] += (TARGET_VALUE - CLEAR_VALUE) * share;
                    }
                }
            }
        }
        let mut clear_sums = vec![0.0; w * h * nf];
        for pos in 0..w * h {
            let (px, py) = ((pos % w) as i64, (pos / w) as i64);
            let sums = &mut clear_sums[pos * nf..(pos + 1) * nf];
            for cell in 0..w * h {
                for (feature, share) in shares((cell % w) as i64 - px, (cell / w) as i64 - py) {
                    if share > 0.0 {
                        sums[feature] += CLEAR_VALUE * share;
                    }
                }
            }
        }
        let wide_index = (0..w * h).map(|c| ((c / w) * row_len + c % w) as u32).collect();
        let centre_row = h.saturating_sub(1) * row_len + w.saturating_sub(1);
        Sensor {
            width: w,
            height: h,
            layers: layers.len(),
            ring_of_distance,
            clear_sums,
            target_rows,
            wide_index,
            centre_row,
            mode,
            agents,
            window: 0,
            window_offsets: vec![0; w * h + 1],
            window_cell: Vec::new(),
            window_feature: Vec::new(),
            last_move: false,
            nearest: false,
            teammates: false,
            proximity: NearestProximity::InverseDistance,
        }
    }

    /// Adds (or removes) the nearest-target proximities.
    pub fn with_nearest_targets(mut self, on: bool) -> Sensor {
        self.nearest = on;
        self
    }

    pub fn observes_nearest_targets(&self) -> bool {
        self.nearest
    }

    /// Sets how the nearest-target features scale with distance.
    pub fn with_nearest_proximity(mut self, proximity: NearestProximity) -> Sensor {
        self.proximity = proximity;
        self
    }

    /// Adds (or removes) the teammates' distances to the nearest targets;
    /// they are observed only together with the nearest targets.
    pub fn with_teammate_distances(mut self, on: bool) -> Sensor {
        self.teammates = on;
        self
    }

    pub fn observes_teammate_distances(&self) -> bool {
        self.nearest && self.teammates
    }

    /// Adds the window, the nearest-target proximities and the previous
    /// move as `extras` says.
    pub fn with_extras(self, extras: Extras) -> Sensor {
        self.with_window(extras.window)
            .with_nearest_targets(extras.nearest_targets)
            .with_nearest_proximity(extras.nearest_proximity)
            .with_teammate_distances(extras.teammate_distances)
            .with_last_move(extras.last_move)
    }

    fn extras(&self) -> Extras {
        Extras {
            window: self.window,
            nearest_targets: self.nearest,
            nearest_proximity: self.proximity,
            teammate_distances: self.teammates,
            last_move: self.last_move,
        }
    }

    /// Adds (or removes) the previous-move features.
    pub fn with_last_move(mut self, on: bool) -> Sensor {
        self.last_move = on;
        self
    }

    /// Bytes held by the tables (what a cache of sensors must account for).
    pub fn heap_bytes(&self) -> usize {
        use std::mem::size_of;
        self.ring_of_distance.len() * size_of::<usize>()
            + (self.wide_index.len() + self.window_offsets.len()) * size_of::<u32>()
            + (self.window_cell.len() + self.window_feature.len()) * size_of::<u16>()
            + (self.clear_sums.len() + self.target_rows.len()) * size_of::<f64>()
    }

    pub fn observes_last_move(&self) -> bool {
        self.last_move
    }

    /// Adds the egocentric window of radius `radius` (0 removes it).
    pub fn with_window(mut self, radius: usize) -> Sensor {
        let (w, h) = (self.width as i64, self.height as i64);
        let r = radius as i64;
        let side = 2 * r + 1;
        self.window = radius;
        self.window_offsets = Vec::with_capacity((w * h + 1) as usize);
        self.window_offsets.push(0);
        self.window_cell.clear();
        self.window_feature.clear();
        for pos in 0..w * h {
            let (px, py) = (pos % w, pos / w);
            if radius > 0 {
                for dy in -r..=r {
                    for dx in -r..=r {
                        let (x, y) = (px + dx, py + dy);
                        if (dx, dy) == (0, 0) || x < 0 || y < 0 || x >= w || y >= h {
                            continue;
                        }
                        let slot = (dy + r) * side + (dx + r);
                        let centre = r * side + r;
                        self.window_cell.push((y * w + x) as u16);
                        self.window_feature.push((slot - i64::from(slot > centre)) as u16);
                    }
                }
            }
            self.window_offsets.push(self.window_cell.len() as u32);
        }
        self
    }

    /// Number of map features (4 per ring).
    pub fn map_features(&self) -> usize {
        4 * self.layers
    }

    /// Length of the whole observation vector.
    pub fn input_len(&self) -> usize {
        observation_len(self.layers, self.mode, self.agents, self.extras())
    }

    fn ring_input_len(&self) -> usize {
        observation_len(self.layers, self.mode, self.agents, Extras::default())
    }

    pub fn mode(&self) -> ObserveOthers {
        self.mode
    }

    /// Writes the observation of the agent `me` into `out` (length
    /// [`input_len`](Self::input_len)). `values` holds each cell's current
    /// value ([`TARGET_VALUE`] or [`CLEAR_VALUE`]); `positions` every
    /// agent's cell; `last_move` the agent's previous action this episode
    /// (read only when the sensor observes it). Lists the targets first;
    /// [`Sensor::observe_cells`] takes a list kept up to date instead.
    pub fn observe(&self, values: &[f64], positions: &[usize], me: usize, last_move: Option<usize>, out: &mut [f64]) {
        let targets = targets_of(values);
        self.observe_cells(Cells { values, targets: &targets }, positions, me, last_move, out);
    }

    /// [`Sensor::observe`] given the cells' values and the targets among them.
    pub fn observe_cells(
        &self,
        cells: Cells,
        positions: &[usize],
        me: usize,
        last_move: Option<usize>,
        out: &mut [f64],
    ) {
        let Cells { values, targets } = cells;
        debug_assert!(targets.windows(2).all(|p| p[0] < p[1]), "targets ascending");
        let pos = positions[me];
        let nf = self.map_features();
        let (map_part, rest) = out.split_at_mut(nf);
        // Every feature is the weighted mean of 0.2s and 1.0s: the all-clear
        // sum, then each target's extra, in ascending cell order.
        map_part.copy_from_slice(&self.clear_sums[pos * nf..(pos + 1) * nf]);
        let origin = self.centre_row - self.wide_index[pos] as usize;
        let row_of = |t: u16| (origin + self.wide_index[usize::from(t)] as usize) * nf;
        // Features in register blocks (a sum kept in `map_part` would wait on
        // its own store at every target); a block of 16 keeps four vectors'
        // chains of additions in flight at once. Each feature still adds its
        // targets in ascending order, whatever the blocking.
        let mut f0 = 0;
        while f0 < nf {
            f0 += match nf - f0 {
                rest if rest >= 16 => self.add_targets::<16>(targets, &row_of, f0, map_part),
                rest if rest >= 8 => self.add_targets::<8>(targets, &row_of, f0, map_part),
                _ => self.add_targets::<1>(targets, &row_of, f0, map_part),
            };
        }
        let norm = map_part.iter().map(|x| x * x).sum::<f64>().sqrt();
        if norm > 0.0 {
            let inv = 1.0 / norm;
            map_part.iter_mut().for_each(|x| *x *= inv);
        }
        let (others, window) = rest.split_at_mut(self.ring_input_len() - nf);
        match self.mode {
            ObserveOthers::None => {}
            ObserveOthers::Relative => self.relative(positions, me, others),
            ObserveOthers::Density => self.density(positions, me, others),
        }
        let (window, rest) = window.split_at_mut(window_features(self.window));
        if self.window > 0 {
            window.fill(0.0);
            let (lo, hi) = (self.window_offsets[pos] as usize, self.window_offsets[pos + 1] as usize);
            for k in lo..hi {
                window[self.window_feature[k] as usize] = values[self.window_cell[k] as usize];
            }
        }
        let nearest_len = if self.nearest { NEAREST_FEATURES } else { 0 };
        let teammates_len = if self.observes_teammate_distances() { NEAREST_FEATURES } else { 0 };
        let (nearest, rest) = rest.split_at_mut(nearest_len);
        let (teammates, memory) = rest.split_at_mut(teammates_len);
        if self.nearest {
            let closest = self.nearest_targets(targets, pos, nearest);
            if teammates_len > 0 {
                self.teammate_distances(&closest, positions, me, teammates);
            }
        }
        if self.last_move {
            memory.fill(0.0);
            if let Some(slot) = last_move.and_then(|u| memory.get_mut(u)) {
                *slot = 1.0;
            }
        }
    }

    /// Adds every target's extra to features `f0..f0 + L` (returns L).
    #[inline(always)]
    fn add_targets<const L: usize>(
        &self,
        targets: &[u16],
        row_of: &impl Fn(u16) -> usize,
        f0: usize,
        map_part: &mut [f64],
    ) -> usize {
        let mut acc = [0.0f64; L];
        acc.copy_from_slice(&map_part[f0..f0 + L]);
        for &t in targets {
            // A fixed-size array, as in the network's blocks.
            let Some(add) = self.target_rows[row_of(t) + f0..].first_chunk::<L>() else {
                unreachable!("a target's row lies inside the table")
            };
            for l in 0..L {
                acc[l] += add[l];
            }
        }
        map_part[f0..f0 + L].copy_from_slice(&acc);
        L
    }

    /// Writes each area's proximity (1/d, or d_min/d) and returns each area's nearest target and
    /// its distance (the first in ascending cell order among equals).
    fn nearest_targets(&self, targets: &[u16], pos: usize, out: &mut [f64]) -> [(u32, usize); NEAREST_FEATURES] {
        let mut closest = [(u32::MAX, usize::MAX); NEAREST_FEATURES];
        let (px, py) = self.xy(pos);
        for &t in targets {
            let cell = usize::from(t);
            if cell == pos {
                continue;
            }
            let (x, y) = self.xy(cell);
            let (dx, dy) = (x - px, y - py);
            let d = (dx.abs() + dy.abs()) as u32;
            for (area, weight) in areas_of(dx, dy) {
                if weight > 0.0 && d < closest[area].0 {
                    closest[area] = (d, cell);
                }
            }
        }
        // The numerator: 1, or the nearest distance over all areas.
        let scale = match self.proximity {
            NearestProximity::InverseDistance => 1.0,
            NearestProximity::RelativeToNearest => closest.iter().map(|&(d, _)| d).min().map_or(1.0, f64::from),
        };
        for (slot, (d, _)) in out.iter_mut().zip(closest) {
            *slot = if d == u32::MAX { 0.0 } else { scale / f64::from(d) };
        }
        closest
    }

    /// Per area, 1/d' of the closest other agent to that area's nearest
    /// target (d' at least 1), 0 with no target there or no other agent.
    fn teammate_distances(
        &self,
        closest: &[(u32, usize); NEAREST_FEATURES],
        positions: &[usize],
        me: usize,
        out: &mut [f64],
    ) {
        for (slot, &(d, target)) in out.iter_mut().zip(closest) {
            *slot = 0.0;
            if d == u32::MAX {
                continue;
            }
            let (tx, ty) = self.xy(target);
            let others = positions.iter().enumerate().filter(|&(i, _)| i != me);
            let nearest_other = others
                .map(|(_, &p)| {
                    let (x, y) = self.xy(p);
                    ((x - tx).abs() + (y - ty).abs()) as u32
                })
                .min();
            if let Some(d_other) = nearest_other {
                *slot = 1.0 / f64::from(d_other.max(1));
            }
        }
    }

    fn relative(&self, positions: &[usize], me: usize, out: &mut [f64]) {
        let (px, py) = self.xy(positions[me]);
        let sx = (self.width.max(2) - 1) as f64;
        let sy = (self.height.max(2) - 1) as f64;
        let others = positions.iter().enumerate().filter(|&(i, _)| i != me);
        for (slot, (_, &p)) in others.enumerate() {
            let (x, y) = self.xy(p);
            out[2 * slot] = (x - px) as f64 / sx;
            out[2 * slot + 1] = (y - py) as f64 / sy;
        }
    }

    fn density(&self, positions: &[usize], me: usize, out: &mut [f64]) {
        out.fill(0.0);
        let others = positions.len().saturating_sub(1);
        if others == 0 {
            return;
        }
        let share = 1.0 / others as f64;
        let (px, py) = self.xy(positions[me]);
        for (i, &p) in positions.iter().enumerate() {
            if i == me {
                continue;
            }
            let (x, y) = self.xy(p);
            let (dx, dy) = (x - px, y - py);
            let d = dx.abs().max(dy.abs()) as usize;
            if d == 0 || self.ring_of_distance[d] == usize::MAX {
                continue;
            }
            let ring = self.ring_of_distance[d];
            for (area, weight) in areas_of(dx, dy) {
                out[4 * ring + area] += weight * share;
            }
        }
    }

    fn xy(&self, cell: usize) -> (i64, i64) {
        ((cell % self.width) as i64, (cell / self.width) as i64)
    }
}

#[cfg(test)]
mod window_tests {
    use super::*;

    /// The previous move is a one-hot after everything else (window
    /// included), all zeros before the first move; the rest is unchanged.
    #[test]
    fn last_move_is_a_one_hot_after_the_window() {
        let map = Map::parse("#..\n.#.\n..#").expect("map");
        let plain = Sensor::new(&map, &[1, 1], ObserveOthers::None, 1).with_window(1);
        let sensor = plain.clone().with_last_move(true);
        assert_eq!(sensor.input_len(), plain.input_len() + LAST_MOVE_FEATURES);
        let values: Vec<f64> =
            (0..9).map(|c| if [0, 4, 8].contains(&c) { TARGET_VALUE } else { CLEAR_VALUE }).collect();
        let mut base = vec![0.0; plain.input_len()];
        plain.observe(&values, &[3], 0, Some(1), &mut base);
        let n = base.len();
        for (last, hot) in [(None, [0.0; 4]), (Some(0), [1.0, 0.0, 0.0, 0.0]), (Some(3), [0.0, 0.0, 0.0, 1.0])] {
            let mut x = vec![9.0; sensor.input_len()];
            sensor.observe(&values, &[3], 0, last, &mut x);
            assert_eq!(&x[..n], &base[..], "{last:?}");
            assert_eq!(&x[n..], &hot, "{last:?}");
        }
    }

    /// By hand on the 3x3 diagonal: per area (up, left, down, right) 1/d of
    /// the nearest target left, a diagonal cell in both of its areas, 0 with
    /// none; between the window and the previous move, the rest unchanged.
    #[test]
    fn nearest_targets_by_hand() {
        let map = Map::parse("#..\n.#.\n..#").expect("map");
        let plain = Sensor::new(&map, &[1, 1], ObserveOthers::None, 1).with_window(1).with_last_move(true);
        let sensor = plain.clone().with_nearest_targets(true);
        assert_eq!(sensor.input_len(), plain.input_len() + NEAREST_FEATURES);
        let values = |targets: &[usize]| -> Vec<f64> {
            (0..9).map(|c| if targets.contains(&c) { TARGET_VALUE } else { CLEAR_VALUE }).collect()
        };
        let cases: [(&[usize], usize, [f64; 4]); 4] = [
            // From (0,1): (0,0) is 1 up, (1,1) 1 right, (2,2) 3 right.
            (&[0, 4, 8], 3, [1.0, 0.0, 0.0, 1.0]),
            // From (1,0): (0,0) 1 left, (2,2) 3 down.
            (&[0, 8], 1, [0.0, 1.0, 1.0 / 3.0, 0.0]),
            // From the centre, two diagonal targets 2 away: all four areas.
            (&[0, 8], 4, [0.5, 0.5, 0.5, 0.5]),
            (&[], 4, [0.0; 4]),
        ];
        for (targets, pos, want) in cases {
            let v = values(targets);
            let (mut x, mut base) = (vec![9.0; sensor.input_len()], vec![9.0; plain.input_len()]);
            sensor.observe(&v, &[pos], 0, Some(2), &mut x);
            plain.observe(&v, &[pos], 0, Some(2), &mut base);
            let n = plain.input_len() - LAST_MOVE_FEATURES;
            assert_eq!(&x[n..n + NEAREST_FEATURES], &want, "targets {targets:?} from {pos}");
            assert_eq!(&x[..n], &base[..n]);
            assert_eq!(&x[n + NEAREST_FEATURES..], &base[n..]);
        }
    }

    /// By hand on a 5x1 row: relative to the nearest, the nearest area
    /// reads 1 and a farther one d_min/d, as far as the targets lie.
    #[test]
    fn relative_nearest_targets_by_hand() {
        let map = Map::parse("#...#").expect("map");
        let sensor = Sensor::new(&map, &[1], ObserveOthers::None, 1)
            .with_nearest_targets(true)
            .with_nearest_proximity(NearestProximity::RelativeToNearest);
        let inverse = Sensor::new(&map, &[1], ObserveOthers::None, 1).with_nearest_targets(true);
        let values = |targets: &[usize]| -> Vec<f64> {
            (0..5).map(|c| if targets.contains(&c) { TARGET_VALUE } else { CLEAR_VALUE }).collect()
        };
        let n = sensor.input_len() - NEAREST_FEATURES;
        // (targets, agent cell, relative [up, left, down, right], inverse).
        type Case<'a> = (&'a [usize], usize, [f64; 4], [f64; 4]);
        let cases: [Case; 3] = [
            // From cell 1: cell 0 is 1 left, cell 4 is 3 right.
            (&[0, 4], 1, [0.0, 1.0, 0.0, 1.0 / 3.0], [0.0, 1.0, 0.0, 1.0 / 3.0]),
            // From cell 3 with only cell 0 left: 3 left reads 1, not 1/3.
            (&[0], 3, [0.0, 1.0, 0.0, 0.0], [0.0, 1.0 / 3.0, 0.0, 0.0]),
            // From cell 2: both 2 away read 1.
            (&[0, 4], 2, [0.0, 1.0, 0.0, 1.0], [0.0, 0.5, 0.0, 0.5]),
        ];
        for (targets, pos, relative, plain) in cases {
            let v = values(targets);
            let (mut x, mut y) = (vec![9.0; sensor.input_len()], vec![9.0; inverse.input_len()]);
            sensor.observe(&v, &[pos], 0, None, &mut x);
            inverse.observe(&v, &[pos], 0, None, &mut y);
            assert_eq!(&x[n..], &relative, "targets {targets:?} from {pos}");
            assert_eq!(&y[n..], &plain, "targets {targets:?} from {pos}");
            assert_eq!(&x[..n], &y[..n]);
        }
    }

    /// Worked by hand on the same 3x3 map: per area, 1/d' of the closest
    /// teammate to that area's nearest target, after the nearest targets.
    #[test]
    fn teammate_distances_by_hand() {
        let map = Map::parse("#..\n.#.\n..#").expect("map");
        let nearest =
            Sensor::new(&map, &[1, 1], ObserveOthers::None, 2).with_nearest_targets(true).with_last_move(true);
        let sensor = nearest.clone().with_teammate_distances(true);
        assert_eq!(sensor.input_len(), nearest.input_len() + NEAREST_FEATURES);
        // Alone, the flag is ignored: nothing to measure against.
        let alone = Sensor::new(&map, &[1, 1], ObserveOthers::None, 2).with_teammate_distances(true);
        assert!(!alone.observes_teammate_distances());
        let values: Vec<f64> =
            (0..9).map(|c| if [0, 4, 8].contains(&c) { TARGET_VALUE } else { CLEAR_VALUE }).collect();
        let cases: [(&[usize], [f64; 4]); 4] = [
            // Me at (0,1): up's nearest is (0,0), right's (1,1); the teammate
            // at (2,1) is 3 from (0,0) and 1 from (1,1).
            (&[3, 5], [1.0 / 3.0, 0.0, 0.0, 1.0]),
            // No teammate: zeros.
            (&[3], [0.0; 4]),
            // Me at the centre (its own target is not counted): (0,0) is up
            // and left, (2,2) down and right; the teammate at (1,0) is 1 and 3
            // away from them.
            (&[4, 1], [1.0, 1.0, 1.0 / 3.0, 1.0 / 3.0]),
            // The closest of two teammates counts: (1,2) is 1 from (2,2).
            (&[4, 1, 7], [1.0, 1.0, 1.0, 1.0]),
        ];
        for (positions, want) in cases {
            let (mut x, mut base) = (vec![9.0; sensor.input_len()], vec![9.0; nearest.input_len()]);
            sensor.observe(&values, positions, 0, Some(1), &mut x);
            nearest.observe(&values, positions, 0, Some(1), &mut base);
            let n = nearest.input_len() - LAST_MOVE_FEATURES;
            assert_eq!(&x[n..n + NEAREST_FEATURES], &want, "positions {positions:?}");
            assert_eq!(&x[..n], &base[..n]);
            assert_eq!(&x[n + NEAREST_FEATURES..], &base[n..]);
        }
    }

    /// The window holds raw cell values around the agent, row by row, with
    /// 0.0 beyond the grid and the agent's own cell left out.
    #[test]
    fn window_reads_the_cells_around_the_agent() {
        let map = Map::parse("#..\n.#.\n..#").expect("map");
        let sensor = Sensor::new(&map, &[1, 1], ObserveOthers::None, 1).with_window(1);
        assert_eq!(sensor.input_len(), 8 + 8);
        let values: Vec<f64> =
            (0..9).map(|c| if [0, 4, 8].contains(&c) { TARGET_VALUE } else { CLEAR_VALUE }).collect();
        let mut x = vec![0.0; sensor.input_len()];
        sensor.observe(&values, &[0], 0, None, &mut x);
        // Around (0,0): up-left, up, up-right, left are off the grid.
        assert_eq!(&x[8..], &[0.0, 0.0, 0.0, 0.0, CLEAR_VALUE, 0.0, CLEAR_VALUE, TARGET_VALUE]);
        sensor.observe(&values, &[4], 0, None, &mut x);
        assert_eq!(&x[8..], &[TARGET_VALUE, 0.2, 0.2, 0.2, 0.2, 0.2, 0.2, TARGET_VALUE]);
        // The ring part is the same with or without the window.
        let plain = Sensor::new(&map, &[1, 1], ObserveOthers::None, 1);
        let mut y = vec![0.0; plain.input_len()];
        plain.observe(&values, &[4], 0, None, &mut y);
        assert_eq!(&x[..8], &y[..]);
    }
}

/// The default layer lengths (SPEC): the thesis's layouts for its maps and
/// the same pattern elsewhere, the last layer making the sum max(W,H)-1.
pub fn default_layers(map: &Map) -> Vec<usize> {
    let reach = map.width().max(map.height()) - 1;
    let prefix: &[usize] = match map.width().max(map.height()) {
        0..=3 => &[1],
        4..=6 => &[1, 2],
        _ => &[1, 1, 2],
    };
    let mut layers = Vec::new();
    let mut sum = 0;
    for &l in prefix {
        if sum + l >= reach {
            break;
        }
        layers.push(l);
        sum += l;
    }
    layers.push(reach - sum);
    layers
}

#[cfg(test)]
mod tests {
    use super::*;

    fn observe(map: &Map, layers: &[usize], positions: &[usize], mode: ObserveOthers) -> Vec<f64> {
        let sensor = Sensor::new(map, layers, mode, positions.len());
        let values: Vec<f64> =
            (0..map.cells()).map(|c| if map.is_target(c) { TARGET_VALUE } else { CLEAR_VALUE }).collect();
        let mut out = vec![f64::NAN; sensor.input_len()];
        sensor.observe(&values, positions, 0, None, &mut out);
        out
    }

    /// SPEC's worked example, computed by hand there.
    #[test]
    fn worked_example_from_spec() {
        let map = Map::preset("thesis-3x3").expect("preset");
        let got = observe(&map, &[1, 1], &[0], ObserveOthers::None);
        let raw = [0.0, 0.0, 0.35, 0.75, 0.0, 0.0, 0.125, 0.125];
        let norm = raw.iter().map(|x: &f64| x * x).sum::<f64>().sqrt();
        for (g, r) in got.iter().zip(raw) {
            assert!((g - r / norm).abs() < 1e-12, "{got:?}");
        }
        let printed = [0.0, 0.0, 0.4136, 0.8862, 0.0, 0.0, 0.1477, 0.1477];
        for (g, p) in got.iter().zip(printed) {
            assert!((g - p).abs() < 5e-5, "{got:?}");
        }
    }

    /// A second case by hand: centre of 3x3 with one target above it.
    /// Ring 1 up = (1.0 full + 0.2 x 0.5 twice)/2 = 0.6; left, down and right
    /// = (0.2 full + 0.2 x 0.5 twice)/2 = 0.2 each.
    /// Ring 2 is entirely outside: zeros.
    #[test]
    fn centre_cell_by_hand() {
        let map = Map::parse(".#.\n...\n...").expect("map");
        let got = observe(&map, &[1, 1], &[4], ObserveOthers::None);
        let raw = [0.6, 0.2, 0.2, 0.2, 0.0, 0.0, 0.0, 0.0];
        let norm = raw.iter().map(|x: &f64| x * x).sum::<f64>().sqrt();
        for (g, r) in got.iter().zip(raw) {
            assert!((g - r / norm).abs() < 1e-12, "{got:?}");
        }
    }

    #[test]
    fn relative_and_density_features() {
        let map = Map::preset("thesis-3x3").expect("preset");
        // Agent 0 at (0,0), agent 1 at (2,1): dx = 2/2, dy = 1/2.
        let rel = observe(&map, &[1, 1], &[0, 5], ObserveOthers::Relative);
        assert_eq!(&rel[8..], &[1.0, 0.5]);
        // Agent 1 at (1,1) is on ring 1's down/right diagonal: half each.
        let den = observe(&map, &[1, 1], &[0, 4], ObserveOthers::Density);
        assert_eq!(&den[8..], &[0.0, 0.0, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0]);
    }

    /// The ring features straight from their definition (SPEC's weighted
    /// means: a diagonal cell counts half in each area, an area's total
    /// counts its outside cells too), for the sum-of-targets tables to match.
    fn rings_by_definition(w: usize, layers: &[usize], values: &[f64], pos: usize) -> Vec<f64> {
        let (px, py) = ((pos % w) as i64, (pos / w) as i64);
        let mut sums = vec![0.0; 4 * layers.len()];
        let mut totals = vec![0.0; 4 * layers.len()];
        let (mut inner, mut ring) = (0usize, 0usize);
        for &len in layers {
            for d in inner + 1..=inner + len {
                for area in 0..4 {
                    totals[4 * ring + area] += 2.0 * d as f64;
                }
            }
            for (cell, &v) in values.iter().enumerate() {
                let (dx, dy) = ((cell % w) as i64 - px, (cell / w) as i64 - py);
                let d = dx.abs().max(dy.abs()) as usize;
                if d <= inner || d > inner + len {
                    continue;
                }
                let up_or_down = if dy < 0 { 0 } else { 2 };
                let left_or_right = if dx < 0 { 1 } else { 3 };
                let weight = if dx.abs() == dy.abs() { 0.5 } else { 1.0 };
                if dy.abs() >= dx.abs() {
                    sums[4 * ring + up_or_down] += weight * v;
                }
                if dx.abs() >= dy.abs() {
                    sums[4 * ring + left_or_right] += weight * v;
                }
            }
            inner += len;
            ring += 1;
        }
        let raw: Vec<f64> = sums.iter().zip(&totals).map(|(s, t)| s / t).collect();
        let norm = raw.iter().map(|x| x * x).sum::<f64>().sqrt();
        raw.iter().map(|x| if norm > 0.0 { x / norm } else { 0.0 }).collect()
    }

    /// On random grids, layouts, targets and cells the tables give the
    /// definition's features to rounding, and exactly 0 for areas wholly off
    /// the grid.
    #[test]
    fn tables_equal_the_definition_on_random_grids() {
        let mut rng = crate::engine::rng::Rng::new(17, 0);
        for trial in 0..200 {
            let (w, h) = (1 + rng.below(12) as usize, 1 + rng.below(12) as usize);
            let layers: Vec<usize> = (0..1 + rng.below(4)).map(|_| 1 + rng.below(4) as usize).collect();
            let values: Vec<f64> =
                (0..w * h).map(|_| if rng.below(3) == 0 { TARGET_VALUE } else { CLEAR_VALUE }).collect();
            let pos = rng.below((w * h) as u32) as usize;
            let sensor = Sensor::for_grid(w, h, &layers, ObserveOthers::None, 1);
            let mut got = vec![f64::NAN; sensor.input_len()];
            sensor.observe(&values, &[pos], 0, None, &mut got);
            let want = rings_by_definition(w, &layers, &values, pos);
            for (f, (g, e)) in got.iter().zip(&want).enumerate() {
                assert!(
                    (g - e).abs() < 1e-12,
                    "trial {trial} ({w}x{h}, {layers:?}, cell {pos}) feature {f}: {g} vs {e}"
                );
                if *e == 0.0 {
                    assert_eq!(*g, 0.0, "trial {trial}: feature {f} is off the grid");
                }
            }
        }
        // No cells, no rows: building must not underflow.
        assert_eq!(Sensor::for_grid(0, 3, &[2], ObserveOthers::None, 1).input_len(), 4);
    }

    /// The tables grow with the grid's cells, not with their square: the
    /// largest grid allowed, with its default rings, stays under 16 MiB.
    #[test]
    fn the_largest_grid_has_small_tables() {
        let side = crate::engine::map::MAX_SIDE;
        let mut rows = vec![".".repeat(side); side];
        rows[0].replace_range(0..1, "#");
        let map = Map::parse(&rows.join("\n")).expect("map");
        let layers = default_layers(&map);
        let bytes = Sensor::new(&map, &layers, ObserveOthers::Density, 8).heap_bytes();
        eprintln!("{side}x{side}, rings {layers:?}: {bytes} bytes of tables");
        assert!(bytes < 16 << 20, "{side}x{side}, rings {layers:?}: {bytes} bytes");
    }

    #[test]
    fn default_layers_match_the_thesis() {
        let layers: Vec<Vec<usize>> = ["thesis-3x3", "thesis-6x6", "thesis-8x8"]
            .iter()
            .filter_map(|n| Map::preset(n))
            .map(|m| default_layers(&m))
            .collect();
        assert_eq!(layers, vec![vec![1, 1], vec![1, 2, 2], vec![1, 1, 2, 3]]);
        let small = Map::parse("#.\n..").expect("map");
        assert_eq!(default_layers(&small), vec![1]);
    }
}
