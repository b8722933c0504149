#!/usr/bin/env python3
"""Trains the tiny policies onboard_matches_act.py was run against.

    python3 tests/python/train_tiny_policies.py HTTP_BASE_URL

Publishes py-a (1 agent), py-b (2 agents, relative, window 1, last move),
py-c (2 agents, density, window 2, 6x6), py-d (rows map, custom layers, last
move, adam), py-e (3 agents, relative, 8x8, weights U(-5, 5), 3 updates) and
py-f (2 agents, density, nearest targets, window 1, last move, weights U(-5, 5)),
py-g (3 agents, density, nearest targets and teammate distances, last move,
weights U(-5, 5)) and py-h (2 agents, 8x8, density, nearest targets relative to
the nearest, window 1, last move, weights U(-5, 5)), waits for each, and prints the checker's command line for each channel.
"""

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "clients", "python"))

from sweep_client import Client  # noqa: E402

TINY = {"runs": 1, "evaluation_episodes": 20, "optimizer": {"max_updates": 20}}
SPECS = {
    "py-a": {"map": "thesis-3x3"},
    "py-b": {"map": "thesis-3x3", "agents": 2, "sensor_window": 1, "observe_last_move": True},
    "py-c": {"map": "thesis-6x6", "agents": 2, "observe_others": "density", "sensor_window": 2},
    "py-d": {"map": {"rows": ["#...#", ".#...", "...#.", "#...."]}, "observe_last_move": True,
             "sensor_layers": [1, 2, 1], "optimizer": {"method": "adam", "max_updates": 20}},
    "py-e": {"map": "thesis-8x8", "agents": 3, "sensor_window": 1, "observe_last_move": True,
             "initial_weight_range": 5.0, "optimizer": {"max_updates": 3}},
    "py-f": {"map": "thesis-6x6", "agents": 2, "observe_others": "density", "observe_nearest_targets": True,
             "sensor_window": 1, "observe_last_move": True, "initial_weight_range": 5.0,
             "optimizer": {"max_updates": 3}},
    "py-g": {"map": "thesis-6x6", "agents": 3, "observe_others": "density", "observe_nearest_targets": True,
             "observe_teammate_distances": True, "observe_last_move": True, "initial_weight_range": 5.0,
             "optimizer": {"max_updates": 3}},
    "py-h": {"map": "thesis-8x8", "agents": 2, "observe_others": "density", "observe_nearest_targets": True,
             "nearest_targets_proximity": "relative_to_nearest", "sensor_window": 1, "observe_last_move": True,
             "initial_weight_range": 5.0, "optimizer": {"max_updates": 3}},
}


def main():
    base = sys.argv[1]
    api = Client(base)
    ids = {ch: api.submit({**TINY, **spec, "policy_channel": ch})["id"] for ch, spec in SPECS.items()}
    failed = 0
    for ch, id in ids.items():
        row = api.wait(id, timeout=900)
        print(f"{ch} {id} {row['state']}" + (f" ({row['error']})" if row.get("error") else ""))
        failed += row["state"] != "succeeded"
    for ch in ids:
        print(f"python3 tests/python/onboard_matches_act.py {base} {ch}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
