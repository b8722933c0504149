-- Signed policies, channel promotion rules and pins, and an audit trail.

-- Ed25519 keys the server signs published policies with. The newest (highest
-- seq) signs; older ones stay listed so their signatures still verify.
-- secret_key is the 32-byte seed: this file is as secret as the key.
CREATE TABLE signing_keys (
    key_id      TEXT PRIMARY KEY,              -- first 16 hex digits of sha256(public_key)
    seq         INTEGER NOT NULL UNIQUE,       -- rotation order
    public_key  BLOB NOT NULL,                 -- 32 bytes
    secret_key  BLOB NOT NULL,                 -- 32 bytes
    created_at  TEXT NOT NULL
);

-- Every version's signature over the canonical byte string (src/engine/signing.rs).
-- Versions published before this migration are signed at the next start, once
-- a key exists (NULL until then). eval_mean_steps is the published run's
-- evaluated mean steps to cover the map, compared by the if_better rule.
ALTER TABLE policies ADD COLUMN signature BLOB;
ALTER TABLE policies ADD COLUMN key_id TEXT;
ALTER TABLE policies ADD COLUMN eval_mean_steps REAL;
UPDATE policies SET eval_mean_steps = (
    SELECT json_extract(r.outcome_json, '$.mean_steps') FROM runs r
    WHERE r.experiment_id = policies.experiment_id AND r.run_index = policies.run_index
);

-- What each channel serves: the pinned version if any, else the current
-- (promoted) one. Versions that were not promoted stay in `policies`.
-- changed_seq orders channels by their last change of what they serve (the
-- `latest` alias follows the most recent one).
CREATE TABLE channels (
    channel          TEXT PRIMARY KEY,
    rule             TEXT NOT NULL DEFAULT 'always' CHECK (rule IN ('always', 'if_better')),
    current_version  INTEGER,                  -- NULL until a version is promoted
    pinned_version   INTEGER,                  -- NULL unless pinned
    changed_seq      INTEGER NOT NULL DEFAULT 0,
    updated_at       TEXT NOT NULL
);
INSERT INTO channels (channel, current_version, changed_seq, updated_at)
    SELECT channel, MAX(version), MAX(rowid), MAX(created_at) FROM policies GROUP BY channel;

-- Who changed what a channel serves, and how: promote, hold (stored, not
-- promoted), pin, unpin, rule; key_create and key_rotate for signing keys.
CREATE TABLE audit (
    id            INTEGER PRIMARY KEY AUTOINCREMENT,
    at            TEXT NOT NULL,
    actor         TEXT NOT NULL,
    action        TEXT NOT NULL,
    channel       TEXT,
    details_json  TEXT NOT NULL
);
CREATE INDEX audit_by_channel ON audit (channel, id);
