#!/usr/bin/env python3
"""Checks that sweep_client's on-board policy answers exactly like the server.

    python3 tests/python/onboard_matches_act.py HTTP_BASE_URL CHANNEL [--cases N] [--seed S] [--token T]

Fetches the policy on CHANNEL with sweep_client (its sha256 checked), then for
N random valid inputs (random grids of the policy's training size and of other
sizes Act accepts, random targets/clear cells, agent positions, asking agent,
last move, greedy or seeded sampling) compares the client's probabilities with
the server's REST Act answer (POST /v1/policies/{channel}/act) and the action
chosen. Also checks that inputs Act refuses are refused on board too. Exits 1
naming the first case that disagrees (probabilities beyond 1e-12, or another
action); prints one JSON line on success.
"""

import argparse
import json
import os
import random
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "..", "clients", "python"))

from sweep_client import ApiError, Client, InvalidInput  # noqa: E402
from sweep_client.policy import greedy_action, sample  # noqa: E402
from sweep_client._rng import EngineRng  # noqa: E402

TOLERANCE = 1e-12
PRESET_SIZES = {"thesis-3x3": (3, 3), "thesis-6x6": (6, 6), "thesis-8x8": (8, 8)}


def training_size(spec):
    m = (spec or {}).get("map")
    if isinstance(m, str):
        return PRESET_SIZES.get(m)
    if isinstance(m, dict):
        if "rows" in m:
            return (len(m["rows"][0]), len(m["rows"]))
        g = m.get("generate")
        if g:
            return (int(g["width"]), int(g["height"]))
    return None


def random_case(rnd, policy, train):
    if train and rnd.random() < 0.5:
        w, h = train
    else:
        w, h = rnd.randint(1, 9), rnd.randint(1, 9)
    p_target = rnd.choice([0.0, 0.1, 0.3, 0.5, 0.9, 1.0])
    rows = ["".join("#" if rnd.random() < p_target else "." for _ in range(w)) for _ in range(h)]
    if policy.observe_others == "relative":
        n = policy.agents
    else:
        n = rnd.choice([1, policy.agents, rnd.randint(1, 8)])
    positions = [(rnd.randrange(w), rnd.randrange(h)) for _ in range(n)]
    return {
        "rows": rows,
        "positions": positions,
        "agent": rnd.randrange(n),
        "last_move": rnd.choice([None, 0, 1, 2, 3]),
        "greedy": rnd.random() < 0.5,
        "seed": rnd.getrandbits(64),
    }


def invalid_cases(policy, train):
    w, h = train or (3, 3)
    rows = ["." * w] * h
    n = policy.agents
    ok = [(0, 0)] * n
    cases = [
        dict(rows=rows, positions=[(w, 0)] + ok[1:], agent=0, last_move=None),
        dict(rows=rows, positions=ok, agent=n, last_move=None),
        dict(rows=rows, positions=ok, agent=0, last_move=4),
        dict(rows=rows[:1] + ["." * (w + 1)] + rows[2:] if h > 1 else ["x" * w], positions=ok, agent=0, last_move=None),
        dict(rows=["a" + rows[0][1:]] + rows[1:], positions=ok, agent=0, last_move=None),
        dict(rows=rows, positions=[], agent=0, last_move=None),
        dict(rows=rows, positions=[(0, 0)] * 9, agent=0, last_move=None),
    ]
    if policy.observe_others == "relative":
        cases.append(dict(rows=rows, positions=ok + [(0, 0)], agent=0, last_move=None))
    return cases


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("base_url")
    ap.add_argument("channel")
    ap.add_argument("--cases", type=int, default=200)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--token", default=os.environ.get("SWEEP_TOKEN"))
    args = ap.parse_args()

    client = Client(args.base_url, token=args.token)
    policy = client.policy(args.channel)  # raises unless the sha256 matches
    pinned = f"{policy.channel}@{policy.version}"  # every Act asks the very version fetched
    train = training_size(policy.spec)
    rnd = random.Random(args.seed)
    worst, identical, greedy_n = 0.0, 0, 0
    for i in range(args.cases):
        case = random_case(rnd, policy, train)
        try:
            mine = policy.probabilities(case["rows"], case["positions"], case["agent"], case["last_move"])
        except InvalidInput as e:
            sys.exit(f"FAIL case {i} {json.dumps(case)}: refused on board ({e}) but valid for Act")
        try:
            got = client.act(pinned, case["rows"], case["positions"], case["agent"], case["last_move"],
                             greedy=case["greedy"], seed=case["seed"], version=policy.version)
        except ApiError as e:
            sys.exit(f"FAIL case {i} {json.dumps(case)}: Act refused it: {e}")
        theirs = got["probabilities"]
        diff = max(abs(float(a) - float(b)) for a, b in zip(mine, theirs))
        worst = max(worst, diff)
        identical += all(float(a) == float(b) for a, b in zip(mine, theirs))
        if len(theirs) != 4 or diff > TOLERANCE:
            sys.exit(f"FAIL case {i} {json.dumps(case)}: on board {list(map(float, mine))}, Act {theirs}, "
                     f"largest difference {diff:.3e}")
        if case["greedy"]:
            greedy_n += 1
            action = greedy_action(mine)
        else:
            action = sample(mine, EngineRng(case["seed"], 3).uniform())
        if action != got["action"] or policy.actions[action] != got["action_name"]:
            sys.exit(f"FAIL case {i} {json.dumps(case)}: on board action {action}, Act {got['action']} "
                     f"({got['action_name']})")
        if got["sha256"] != policy.sha256 or got["version"] != policy.version:
            sys.exit(f"FAIL case {i}: Act answered with {got['version']}/{got['sha256'][:16]}, "
                     f"fetched {policy.version}/{policy.sha256[:16]}")
    refused = 0
    for j, case in enumerate(invalid_cases(policy, train)):
        try:
            client.act(pinned, case["rows"], case["positions"], case["agent"], case["last_move"])
            server = None
        except ApiError as e:
            server = e
        try:
            policy.probabilities(case["rows"], case["positions"], case["agent"], case["last_move"])
            local = None
        except InvalidInput as e:
            local = e
        if (server is None) != (local is None) or (server is not None and server.status != 400):
            sys.exit(f"FAIL invalid case {j} {json.dumps(case)}: Act {server}, on board {local!r}")
        if server is not None and server.field and server.field != local.field:
            sys.exit(f"FAIL invalid case {j}: Act names field {server.field!r}, on board {local.field!r}")
        refused += server is not None
    print(json.dumps({
        "ok": True, "channel": policy.channel, "version": policy.version, "sha256": policy.sha256,
        "inputs": policy.inputs, "hidden": policy.hidden, "agents": policy.agents,
        "observe_others": policy.observe_others, "sensor_layers": policy.sensor_layers,
        "sensor_window": policy.sensor_window, "observe_last_move": policy.observe_last_move,
        "cases": args.cases, "greedy_cases": greedy_n, "bit_identical_cases": identical,
        "max_abs_diff": worst, "invalid_cases_refused_by_both": refused,
    }))


if __name__ == "__main__":
    main()
