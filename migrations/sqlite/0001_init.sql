-- sweep's durable state. Never edit this file once released; add a new one.

-- One row per accepted submission.
CREATE TABLE experiments (
    id              TEXT PRIMARY KEY,          -- "exp_" + 16 hex digits
    seq             INTEGER NOT NULL UNIQUE,   -- submission order: FIFO within a priority
    name            TEXT,
    spec_json       TEXT NOT NULL,             -- the resolved engine spec (all defaults filled)
    policy_channel  TEXT NOT NULL,             -- where the trained policy is published
    priority        INTEGER NOT NULL DEFAULT 0,-- higher runs first
    state           TEXT NOT NULL CHECK (state IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')),
    runs_total      INTEGER NOT NULL,
    updates_max     INTEGER NOT NULL,          -- runs_total x optimizer.max_updates (progress bar)
    error           TEXT,                      -- why it failed (never internal details)
    summary_json    TEXT,                      -- thesis-style row, once succeeded
    evaluation_json TEXT,                      -- summary + per-run outcomes, once succeeded
    created_at      TEXT NOT NULL,
    updated_at      TEXT NOT NULL
);
CREATE INDEX experiments_by_state ON experiments (state, seq);

-- The queue: one job per training run of an experiment.
CREATE TABLE runs (
    experiment_id TEXT NOT NULL REFERENCES experiments (id),
    run_index     INTEGER NOT NULL,
    priority      INTEGER NOT NULL,            -- copied from the experiment for the claim order
    seq           INTEGER NOT NULL,
    state         TEXT NOT NULL CHECK (state IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')),
    lock_by       TEXT,                        -- lease owner (worker id); fences every write
    lock_until    INTEGER,                     -- lease expiry, unix milliseconds
    attempts      INTEGER NOT NULL DEFAULT 0,  -- claims so far; bounded retries
    updates_done  INTEGER NOT NULL DEFAULT 0,  -- policy updates covered by the last checkpoint
    outcome_json  TEXT,                        -- the run's evaluation, once succeeded
    theta         BLOB,                        -- final parameters, little-endian f64
    error         TEXT,
    PRIMARY KEY (experiment_id, run_index)
);
CREATE INDEX runs_claim_order ON runs (state, priority DESC, seq, run_index);

-- Full training state (engine TrainingState bytes) every N updates, on
-- shutdown, and at the end; the last few are kept plus the final one.
CREATE TABLE checkpoints (
    experiment_id TEXT NOT NULL,
    run_index     INTEGER NOT NULL,
    updates       INTEGER NOT NULL,
    state         BLOB NOT NULL,
    sha256        TEXT NOT NULL,               -- checksum of state, verified on resume
    is_final      INTEGER NOT NULL DEFAULT 0,
    created_at    TEXT NOT NULL,
    PRIMARY KEY (experiment_id, run_index, updates)
);

-- Learning curves: one row per policy update of each run.
CREATE TABLE curve_points (
    experiment_id         TEXT NOT NULL,
    run_index             INTEGER NOT NULL,
    update_index          INTEGER NOT NULL,
    mean_steps            REAL NOT NULL,
    mean_reward           REAL NOT NULL,
    gradient_norm_sq      REAL NOT NULL,
    steps_during_learning INTEGER NOT NULL,
    step_size             REAL NOT NULL,
    PRIMARY KEY (experiment_id, run_index, update_index)
) WITHOUT ROWID;

-- Published policy versions; a version row is written in the same
-- transaction that marks its experiment succeeded, so it is never partial.
CREATE TABLE policies (
    channel       TEXT NOT NULL,
    version       INTEGER NOT NULL,
    experiment_id TEXT NOT NULL,
    run_index     INTEGER NOT NULL,
    theta         BLOB NOT NULL,
    sha256        TEXT NOT NULL,
    spec_json     TEXT NOT NULL,
    created_at    TEXT NOT NULL,
    PRIMARY KEY (channel, version)
);
CREATE INDEX policies_by_experiment ON policies (experiment_id);
