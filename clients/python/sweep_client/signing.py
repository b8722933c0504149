"""The signed byte string of a policy (src/engine/signing.rs, version 1) and
Ed25519 verification (needs the optional `cryptography` package)."""

import hashlib
import struct

DOMAIN = b"sweep.policy.v1\x00"


class SignatureError(ValueError):
    """The policy is unsigned, signed by an untrusted key, or changed."""


def _str(out, text):
    data = text.encode("utf-8")
    out += struct.pack("<I", len(data)) + data


def canonical_bytes(doc):
    """The byte string the server signs, from a policy document's fields."""
    out = bytearray(DOMAIN)
    _str(out, doc["channel"])
    out += struct.pack("<Q", int(doc["version"]))
    _str(out, doc["experiment_id"])
    out += struct.pack("<IIII", int(doc["run"]), int(doc["inputs"]), int(doc["hidden"]), int(doc["agents"]))
    _str(out, doc["observe_others"])
    layers = doc["sensor_layers"]
    out += struct.pack("<I", len(layers)) + b"".join(struct.pack("<I", int(l)) for l in layers)
    out += struct.pack("<I", int(doc["sensor_window"]))
    out += bytes([1 if doc["observe_last_move"] else 0])
    out += struct.pack("<I", len(doc["actions"]))
    for a in doc["actions"]:
        _str(out, a)
    w = [float(x) for x in doc["weights"]]
    out += struct.pack("<I", len(w)) + struct.pack(f"<{len(w)}d", *w)
    _str(out, doc["spec_json"])
    # Present only for policies that observe the nearest targets: 1, plus 2
    # with the teammates' distances to them, plus 4 when scaled relative to
    # the nearest.
    relative = doc.get("nearest_targets_proximity") == "relative_to_nearest"
    flags = ((1 if doc.get("observe_nearest_targets") else 0) | (2 if doc.get("observe_teammate_distances") else 0)
             | (4 if relative else 0))
    if flags:
        out += bytes([flags])
    return bytes(out)


def key_id(public_key_hex):
    """First 16 hex digits of sha256 of the 32-byte public key."""
    return hashlib.sha256(bytes.fromhex(public_key_hex.strip())).hexdigest()[:16]


def verify_document(doc, trusted_public_key_hex):
    """Raises SignatureError unless doc is signed by one of the trusted keys
    (one hex key, or a list of them). Returns the key id that verified."""
    try:
        from cryptography.exceptions import InvalidSignature
        from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey
    except ImportError as e:  # pragma: no cover
        raise RuntimeError("signature verification needs the `cryptography` package "
                           "(pip install './clients/python[verify]')") from e
    keys = [trusted_public_key_hex] if isinstance(trusted_public_key_hex, str) else list(trusted_public_key_hex)
    signature = doc.get("signature") or ""
    if not signature:
        raise SignatureError("the policy carries no signature")
    given = doc.get("key_id") or ""
    key = next((k for k in keys if key_id(k) == given), None)
    if key is None:
        raise SignatureError(f"signed by key {given}, which is not a trusted key")
    try:
        sig = bytes.fromhex(signature)
    except ValueError as e:
        raise SignatureError("signature: must be 128 hex digits") from e
    if len(sig) != 64:
        raise SignatureError("signature: must be 128 hex digits (64 bytes)")
    try:
        Ed25519PublicKey.from_public_bytes(bytes.fromhex(key.strip())).verify(sig, canonical_bytes(doc))
    except InvalidSignature as e:
        raise SignatureError("the signature does not verify: the policy was changed after signing, "
                             "or signed by another key") from e
    return given
