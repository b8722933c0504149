-- Access tokens. Only the sha256 of a secret is stored; the secret itself is
-- shown once, when the token is created.
CREATE TABLE tokens (
    id             TEXT PRIMARY KEY,                 -- tok_ + 16 hex digits, not secret
    name           TEXT NOT NULL,                    -- a label; for robots, the TLS client certificate's common name
    role           TEXT NOT NULL CHECK (role IN ('admin', 'operator', 'viewer', 'robot')),
    channels_json  TEXT NOT NULL DEFAULT '[]',       -- robot/operator: the channels allowed; [] = all
    secret_sha256  TEXT NOT NULL UNIQUE,
    created_at     TEXT NOT NULL,
    revoked_at     TEXT
);
CREATE INDEX tokens_by_name ON tokens (name) WHERE revoked_at IS NULL;
