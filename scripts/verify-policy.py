#!/usr/bin/env python3
"""Verifies a sweep policy's signature, independently of sweep's own code.

    scripts/verify-policy.py POLICY.json PUBLIC_KEY_HEX

POLICY.json is the policy as `GET /v1/policies/{channel}` or
`sweep policy CHANNEL --out FILE` gives it; PUBLIC_KEY_HEX the trusted
Ed25519 public key (64 hex digits). Exit status 0 if the signature verifies,
1 if not. Needs Python 3 and the `cryptography` package. The byte string is
the one the README documents under "Verifying a policy".
"""

import hashlib
import json
import struct
import sys

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey


def put_str(out, text):
    data = text.encode("utf-8")
    out += struct.pack("<I", len(data)) + data


def canonical_bytes(p):
    out = bytearray(b"sweep.policy.v1\x00")
    put_str(out, p["channel"])
    out += struct.pack("<Q", p["version"])
    put_str(out, p["experiment_id"])
    out += struct.pack("<IIII", p["run"], p["inputs"], p["hidden"], p["agents"])
    put_str(out, p["observe_others"])
    out += struct.pack("<I", len(p["sensor_layers"]))
    for layer in p["sensor_layers"]:
        out += struct.pack("<I", layer)
    out += struct.pack("<I", p["sensor_window"])
    out += bytes([1 if p["observe_last_move"] else 0])
    out += struct.pack("<I", len(p["actions"]))
    for action in p["actions"]:
        put_str(out, action)
    out += struct.pack("<I", len(p["weights"]))
    for w in p["weights"]:
        out += struct.pack("<d", float(w))
    put_str(out, p["spec_json"])
    relative = p.get("nearest_targets_proximity") == "relative_to_nearest"
    flags = ((1 if p.get("observe_nearest_targets") else 0) | (2 if p.get("observe_teammate_distances") else 0)
             | (4 if relative else 0))
    if flags:
        out += bytes([flags])
    return bytes(out)


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    with open(sys.argv[1], encoding="utf-8") as f:
        policy = json.load(f)
    key_bytes = bytes.fromhex(sys.argv[2])
    key_id = hashlib.sha256(key_bytes).hexdigest()[:16]
    name = f"{policy['channel']}@{policy['version']}"
    if not policy.get("signature"):
        print(f"policy {name} refused: it carries no signature")
        return 1
    if policy.get("key_id") != key_id:
        print(f"policy {name} refused: signed by key {policy.get('key_id')}, the trusted key is {key_id}")
        return 1
    try:
        Ed25519PublicKey.from_public_bytes(key_bytes).verify(
            bytes.fromhex(policy["signature"]), canonical_bytes(policy)
        )
    except InvalidSignature:
        print(f"policy {name} refused: the signature does not verify")
        return 1
    print(f"policy {name} verifies: signed by key {key_id}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
