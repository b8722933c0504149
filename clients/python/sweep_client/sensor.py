"""The engine's sensor (src/engine/sensor.rs) as Act builds it
(src/service/act.rs), in numpy, giving the engine's bits.

Observation layout, in order:
  1. 4 features per ring (up, left, down, right): the weighted mean of the
     cell values of that ring's area (target 1.0, clear 0.2, off the grid 0.0;
     a diagonal cell counts half in each of its two areas), the whole block
     then scaled to unit Euclidean length (left as is when all zero);
  2. others: nothing ("none"); (dx/(W-1), dy/(H-1)) per other agent in
     position order ("relative", W and H of the grid given, each at least 2);
     or 4 per ring, the share of the other agents in each area ("density");
  3. the egocentric window of radius r, row by row, the agent's own cell left
     out ((2r+1)^2 - 1 raw values, 0.0 off the grid);
  4. with observe_nearest_targets, per area (up, left, down, right, over the
     whole grid, a diagonal cell in both of its areas) 1/d for the nearest
     target at Manhattan distance d from the agent, 0.0 if none; with
     nearest_targets_proximity "relative_to_nearest", d_min/d instead, d_min
     the least d over the four areas;
  4b. with observe_teammate_distances as well, per area 1/d' for the
     distance d' (at least 1) from the closest other agent to that area's
     nearest target (the first in cell order among equals), 0.0 with no
     target there or no other agent;
  5. one-hot of the previous move (4 features, all 0 when None).
"""

import math

import numpy as np

TARGET_VALUE = 1.0
CLEAR_VALUE = 0.2
LAST_MOVE_FEATURES = 4
NEAREST_FEATURES = 4
OUTPUTS = 4


class InvalidInput(ValueError):
    """An observation Act would refuse (400): names the field."""

    def __init__(self, field, message):
        super().__init__(message)
        self.field = field


def window_features(radius):
    return (2 * radius + 1) ** 2 - 1


def observation_len(layers, mode, agents, window, last_move, nearest_targets=False, teammate_distances=False):
    n = len(layers)
    if mode == "none":
        rings = 4 * n
    elif mode == "relative":
        rings = 4 * n + 2 * (agents - 1)
    elif mode == "density":
        rings = 8 * n
    else:
        raise ValueError(f"unknown observe_others {mode!r}")
    return (rings + window_features(window) + (NEAREST_FEATURES if nearest_targets else 0)
            + (NEAREST_FEATURES if nearest_targets and teammate_distances else 0)
            + (LAST_MOVE_FEATURES if last_move else 0))


def grid_values(rows, max_side=64):
    """Rows of '#' (target) and '.' (clear) -> (width, height, values), with
    Act's rules: 1x1 to max_side x max_side, every row as long as row 0."""
    rows = list(rows)
    height = len(rows)
    width = len(rows[0]) if rows else 0
    if width == 0 or height == 0 or width > max_side or height > max_side:
        raise InvalidInput("rows", f"rows: the grid must be 1x1 to {max_side}x{max_side} (got {width}x{height})")
    values = np.empty(width * height)
    for y, row in enumerate(rows):
        if len(row) != width:
            raise InvalidInput("rows", f"rows: row {y} has {len(row)} cells, row 0 has {width}")
        for x, ch in enumerate(row):
            if ch == "#":
                values[y * width + x] = TARGET_VALUE
            elif ch == ".":
                values[y * width + x] = CLEAR_VALUE
            else:
                raise InvalidInput("rows", f"rows: row {y}, column {x}: {ch!r} is neither '#' nor '.'")
    return width, height, values


def _areas(dx, dy):
    """sensor::areas_of: (area, weight) pairs, area order up, left, down, right."""
    vertical = 0 if dy < 0 else 2
    horizontal = 1 if dx < 0 else 3
    ax, ay = abs(dx), abs(dy)
    if ax == ay:
        return ((vertical, 0.5), (horizontal, 0.5))
    if ay > ax:
        return ((vertical, 1.0), (vertical, 0.0))
    return ((horizontal, 1.0), (horizontal, 0.0))


class Sensor:
    """Tables for one grid size and one sensor layout (they do not depend on
    the cells). Per-position tables are built on first use."""

    def __init__(self, width, height, layers, mode, window=0, last_move=False, nearest_targets=False,
                 teammate_distances=False, nearest_relative=False):
        self.width, self.height = width, height
        self.nearest_targets = bool(nearest_targets)
        self.teammate_distances = self.nearest_targets and bool(teammate_distances)
        self.nearest_relative = self.nearest_targets and bool(nearest_relative)
        self.layers = [int(l) for l in layers]
        self.mode = mode
        self.window = int(window)
        self.last_move = bool(last_move)
        max_distance = max(width, height)
        self.ring_of_distance = [-1] * (max_distance + 1)
        inner = 0
        for ring, length in enumerate(self.layers):
            for d in range(inner + 1, inner + length + 1):
                if d <= max_distance:
                    self.ring_of_distance[d] = ring
            inner += length
        # Every cell of a ring counts in its areas' totals, in the grid or not.
        self.area_total = [0.0] * (4 * len(self.layers))
        inner = 0
        for ring, length in enumerate(self.layers):
            for d in range(inner + 1, inner + length + 1):
                for a in range(4):
                    self.area_total[4 * ring + a] += 2.0 * d
            inner += length
        self._entries = {}
        self._windows = {}

    def map_features(self):
        return 4 * len(self.layers)

    def input_len(self, agents):
        return observation_len(self.layers, self.mode, agents, self.window, self.last_move, self.nearest_targets,
                               self.teammate_distances)

    def _entries_of(self, pos):
        got = self._entries.get(pos)
        if got is None:
            w, h = self.width, self.height
            px, py = pos % w, pos // w
            cells, feats, weights = [], [], []
            for cell in range(w * h):
                dx, dy = cell % w - px, cell // w - py
                d = max(abs(dx), abs(dy))
                if d == 0 or self.ring_of_distance[d] < 0:
                    continue
                ring = self.ring_of_distance[d]
                for area, weight in _areas(dx, dy):
                    if weight > 0.0:
                        f = 4 * ring + area
                        cells.append(cell)
                        feats.append(f)
                        weights.append(weight / self.area_total[f])
            got = (np.array(cells, dtype=np.intp), np.array(feats, dtype=np.intp), np.array(weights))
            self._entries[pos] = got
        return got

    def _window_of(self, pos):
        got = self._windows.get(pos)
        if got is None:
            w, h, r = self.width, self.height, self.window
            px, py = pos % w, pos // w
            side = 2 * r + 1
            centre = r * side + r
            cells, slots = [], []
            for dy in range(-r, r + 1):
                for dx in range(-r, r + 1):
                    x, y = px + dx, py + dy
                    if (dx, dy) == (0, 0) or x < 0 or y < 0 or x >= w or y >= h:
                        continue
                    slot = (dy + r) * side + (dx + r)
                    cells.append(y * w + x)
                    slots.append(slot - (1 if slot > centre else 0))
            got = (np.array(cells, dtype=np.intp), np.array(slots, dtype=np.intp))
            self._windows[pos] = got
        return got

    def observe(self, values, cells, me, last_move=None):
        """The observation of agent `me`; `values` per cell, `cells` every
        agent's cell index (y * width + x)."""
        pos = cells[me]
        nf = self.map_features()
        ecell, efeat, eweight = self._entries_of(pos)
        # bincount adds in entry order from 0.0, as the engine's loop does.
        map_part = np.bincount(efeat, weights=eweight * values[ecell], minlength=nf).astype(np.float64)
        norm_sq = 0.0
        for v in map_part.tolist():
            norm_sq += v * v
        norm = math.sqrt(norm_sq)
        if norm > 0.0:
            map_part = map_part * (1.0 / norm)
        parts = [map_part]
        if self.mode == "relative":
            parts.append(self._relative(cells, me))
        elif self.mode == "density":
            parts.append(self._density(cells, me))
        if self.window > 0:
            win = np.zeros(window_features(self.window))
            wcell, wslot = self._window_of(pos)
            win[wslot] = values[wcell]
            parts.append(win)
        if self.nearest_targets:
            proximity, closest = self._nearest(values, pos)
            parts.append(proximity)
            if self.teammate_distances:
                parts.append(self._teammates(closest, cells, me))
        if self.last_move:
            memory = np.zeros(LAST_MOVE_FEATURES)
            if last_move is not None and 0 <= last_move < LAST_MOVE_FEATURES:
                memory[last_move] = 1.0
            parts.append(memory)
        return np.concatenate(parts)

    def _nearest(self, values, pos):
        px, py = self._xy(pos)
        closest = [None] * NEAREST_FEATURES  # (distance, cell) per area
        for cell in range(self.width * self.height):
            if cell == pos or values[cell] != TARGET_VALUE:
                continue
            x, y = self._xy(cell)
            dx, dy = x - px, y - py
            d = abs(dx) + abs(dy)
            for area, weight in _areas(dx, dy):
                if weight > 0.0 and (closest[area] is None or d < closest[area][0]):
                    closest[area] = (d, cell)
        found = [c[0] for c in closest if c is not None]
        scale = min(found) if self.nearest_relative and found else 1.0
        return np.array([0.0 if c is None else scale / c[0] for c in closest]), closest

    def _teammates(self, closest, cells, me):
        others = [self._xy(p) for i, p in enumerate(cells) if i != me]
        out = []
        for c in closest:
            if c is None or not others:
                out.append(0.0)
                continue
            tx, ty = self._xy(c[1])
            d = min(abs(x - tx) + abs(y - ty) for x, y in others)
            out.append(1.0 / max(d, 1))
        return np.array(out)

    def _xy(self, cell):
        return cell % self.width, cell // self.width

    def _relative(self, cells, me):
        px, py = self._xy(cells[me])
        sx = float(max(self.width, 2) - 1)
        sy = float(max(self.height, 2) - 1)
        out = []
        for i, p in enumerate(cells):
            if i == me:
                continue
            x, y = self._xy(p)
            out.append((x - px) / sx)
            out.append((y - py) / sy)
        return np.array(out, dtype=np.float64)

    def _density(self, cells, me):
        out = [0.0] * (4 * len(self.layers))
        others = len(cells) - 1
        if others > 0:
            share = 1.0 / others
            px, py = self._xy(cells[me])
            for i, p in enumerate(cells):
                if i == me:
                    continue
                x, y = self._xy(p)
                dx, dy = x - px, y - py
                d = max(abs(dx), abs(dy))
                if d == 0 or d >= len(self.ring_of_distance) or self.ring_of_distance[d] < 0:
                    continue
                ring = self.ring_of_distance[d]
                for area, weight in _areas(dx, dy):
                    out[4 * ring + area] += weight * share
        return np.array(out, dtype=np.float64)
