"""A published policy run on board: the network of src/engine/policy.rs and
Act's input rules (src/service/act.rs), in numpy, bit for bit."""

import hashlib
import struct

import numpy as np

from . import _fastmath
from ._rng import EngineRng
from .sensor import OUTPUTS, InvalidInput, Sensor, grid_values

#: The engine's action order (src/engine/env.rs ACTIONS); a policy document
#: carries it as `actions` too.
ACTIONS = ("up", "left", "down", "right")
#: Most agents Act accepts (src/engine/spec/mod.rs MAX_AGENTS).
MAX_AGENTS = 8
#: Act samples with Rng::new(seed, 3).
ACT_STREAM = 3


class IntegrityError(ValueError):
    """The policy document is inconsistent (sha256, sizes, action order)."""


def parameters_sha256(weights):
    """sha256 of the weights as consecutive little-endian IEEE 754 binary64
    (src/engine/experiment.rs parameters_sha256), lowercase hex."""
    w = [float(x) for x in weights]
    return hashlib.sha256(struct.pack(f"<{len(w)}d", *w)).hexdigest()


def softmax(logits):
    logits = [float(v) for v in logits]
    m = float("-inf")
    for v in logits:
        m = max(m, v)  # f64::max fold
    e = [float(_fastmath.exp(v - m)) for v in logits]
    s = 0.0
    for v in e:
        s += v
    inv = 1.0 / s
    return np.array([v * inv for v in e])


def greedy_action(probs):
    """Most likely action; ties go to the earlier action."""
    best = 0
    for k in range(1, OUTPUTS):
        if probs[k] > probs[best]:
            best = k
    return best


def sample(probs, u):
    """The engine's draw from probs with one uniform u in [0, 1)."""
    acc = 0.0
    for k in range(OUTPUTS - 1):
        acc += float(probs[k])
        if u < acc:
            return k
    return OUTPUTS - 1


class Policy:
    """A policy document (GET /v1/policies/{channel}) ready to act.

    Inputs follow Act: `rows` strings of '#' (target still to search) and '.'
    (clear); `positions` every agent's (x, y) = (column, row), the asking agent
    included; `agent` indexes positions; `last_move` the asking agent's
    previous action index (None at an episode's start). `searched`, a
    convenience Act does not have, lists (x, y) cells to read as clear.
    """

    def __init__(self, doc, verify_sha256=True, max_side=None):
        self.doc = doc
        self.channel = doc["channel"]
        self.version = int(doc["version"])
        self.sha256 = doc.get("sha256", "")
        self.inputs = int(doc["inputs"])
        self.hidden = int(doc["hidden"])
        self.agents = int(doc["agents"])
        self.observe_others = doc["observe_others"]
        self.sensor_layers = [int(l) for l in doc["sensor_layers"]]
        self.sensor_window = int(doc["sensor_window"])
        self.observe_last_move = bool(doc["observe_last_move"])
        self.observe_nearest_targets = bool(doc.get("observe_nearest_targets", False))
        self.observe_teammate_distances = bool(doc.get("observe_teammate_distances", False))
        proximity = doc.get("nearest_targets_proximity") or "inverse_distance"
        if proximity not in ("inverse_distance", "relative_to_nearest"):
            raise IntegrityError(f"nearest_targets_proximity {proximity!r}: expected inverse_distance or "
                                 "relative_to_nearest")
        self.nearest_targets_relative = proximity == "relative_to_nearest"
        self.actions = tuple(doc.get("actions", ACTIONS))
        self.max_side = int(max_side or min(doc.get("max_width", 64), doc.get("max_height", 64)))
        self.weights = np.array([float(w) for w in doc["weights"]], dtype=np.float64)
        if verify_sha256:
            got = parameters_sha256(self.weights)
            if got != self.sha256:
                raise IntegrityError(f"policy {self.channel}@{self.version}: sha256 of the weights is {got}, "
                                     f"the document says {self.sha256}")
        expected = self.hidden * self.inputs + self.hidden + OUTPUTS * self.hidden + OUTPUTS
        if len(self.weights) != expected:
            raise IntegrityError(f"{len(self.weights)} weights; inputs {self.inputs} and hidden {self.hidden} "
                                 f"need {expected}")
        if len(self.actions) != OUTPUTS:
            raise IntegrityError(f"actions {self.actions!r}: expected {OUTPUTS}")
        h_, i_ = self.hidden, self.inputs
        self._w1 = self.weights[: h_ * i_].reshape(h_, i_)
        self._w1t = np.ascontiguousarray(self._w1.T)
        self._b1 = self.weights[h_ * i_: h_ * i_ + h_]
        self._w2 = self.weights[h_ * i_ + h_: h_ * i_ + h_ + OUTPUTS * h_].reshape(OUTPUTS, h_)
        self._b2 = self.weights[h_ * i_ + h_ + OUTPUTS * h_:]
        self._sensors = {}

    @property
    def spec(self):
        return self.doc.get("spec")

    def _sensor(self, width, height):
        key = (width, height)
        s = self._sensors.get(key)
        if s is None:
            s = Sensor(width, height, self.sensor_layers, self.observe_others, self.sensor_window,
                       self.observe_last_move, self.observe_nearest_targets, self.observe_teammate_distances,
                       self.nearest_targets_relative)
            self._sensors[key] = s
        return s

    def observe(self, rows, positions, agent=0, last_move=None, searched=()):
        """The observation vector the engine builds for this input."""
        width, height, values = grid_values(rows, self.max_side)
        for (x, y) in searched:
            if 0 <= x < width and 0 <= y < height:
                values[y * width + x] = 0.2
        positions = [tuple(p) for p in positions]
        n = len(positions)
        if n > MAX_AGENTS:
            raise InvalidInput("positions", f"positions: at most {MAX_AGENTS} agents (got {n})")
        if n == 0:
            raise InvalidInput("positions", "positions: give every agent's (x, y), the asking agent included")
        if self.observe_others == "relative" and n != self.agents:
            raise InvalidInput("positions", f"positions: this policy observes others by relative position and "
                                            f"was trained for {self.agents} agents (got {n})")
        if not 0 <= agent < n:
            raise InvalidInput("agent", f"agent: must index positions (0..{n}, got {agent})")
        if last_move is not None and not 0 <= int(last_move) < OUTPUTS:
            raise InvalidInput("last_move", f"last_move: must be an action index 0 (up) to 3 (right), or absent "
                                            f"(got {last_move})")
        cells = []
        for i, (x, y) in enumerate(positions):
            if not (0 <= x < width and 0 <= y < height):
                raise InvalidInput("positions", f"positions[{i}]: ({x}, {y}) is outside the {width}x{height} grid")
            cells.append(int(y) * width + int(x))
        sensor = self._sensor(width, height)
        x = sensor.observe(values, cells, agent, None if last_move is None else int(last_move))
        if len(x) != self.inputs:
            raise IntegrityError(f"observation has {len(x)} features, the network takes {self.inputs}")
        return x

    def forward(self, x):
        """Probabilities of the four actions for observation x."""
        acc = self._b1.copy()
        for i, xi in enumerate(np.asarray(x, dtype=np.float64).tolist()):
            if xi == 0.0:
                continue
            acc = acc + xi * self._w1t[i]
        hid = _fastmath.tanh(acc)
        logits = _fastmath.dot_rows(self._w2, hid) + self._b2
        return softmax(logits)

    def probabilities(self, rows, positions, agent=0, last_move=None, searched=()):
        """Action probabilities in `self.actions` order (up, left, down, right)."""
        return self.forward(self.observe(rows, positions, agent, last_move, searched))

    def act(self, rows, positions, agent=0, last_move=None, searched=(), greedy=True, rng=None, seed=None):
        """An action index (0 up, 1 left, 2 down, 3 right).

        greedy=True: the most likely action (ties to the earlier one).
        greedy=False: sampled with `rng` (a numpy Generator, or anything with
        `.random()`), or, given `seed`, exactly as Act samples with that seed.
        """
        p = self.probabilities(rows, positions, agent, last_move, searched)
        if greedy:
            return greedy_action(p)
        if seed is not None:
            u = EngineRng(int(seed), ACT_STREAM).uniform()
        else:
            rng = rng if rng is not None else np.random.default_rng()
            u = float(rng.random())
        return sample(p, u)

    def action_name(self, index):
        return self.actions[index]
