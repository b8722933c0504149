"""Validates every spec under an examples folder against the spec's JSON
Schema, and checks that the schema refuses specs the server refuses.

Usage: validate_examples.py SCHEMA EXAMPLES_DIR (run by tests/suite/contract.rs with
the contract virtual environment's python, which has jsonschema_rs).
"""

import json
import sys
from pathlib import Path

import jsonschema_rs

schema = json.loads(Path(sys.argv[1]).read_text())
validator = jsonschema_rs.validator_for(schema)
files = sorted(p for p in Path(sys.argv[2]).rglob("*.json"))
bad = []
for path in files:
    errors = [str(e).splitlines()[0] for e in validator.iter_errors(json.loads(path.read_text()))]
    if errors:
        bad.append(f"{path}: {errors[:3]}")
refused = [
    {"map": "thesis-3x3", "unknown_field": 1},
    {"map": "thesis-3x3", "agents": -1},
    {"map": "thesis-3x3", "reward": "selfish"},
    {"map": {"rows": 3}},
    {"map": "thesis-3x3", "priority": 1001},
    {"map": "thesis-3x3", "sweep": {"grid": {}}, "policy_channel": "a"},
    {"map": "thesis-3x3", "optimizer": {"method": "sgd"}},
]
for spec in refused:
    if validator.is_valid(spec):
        bad.append(f"the schema accepts {json.dumps(spec)}, which the server refuses")
if bad:
    print("\n".join(bad))
    sys.exit(1)
print(f"valid: {len(files)} examples; {len(refused)} bad specs refused")
