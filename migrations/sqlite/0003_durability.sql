-- Durability and retries.

-- A write probe: /readyz and the workers commit one tiny write here to learn
-- whether the database can be written at all (disk full, read-only).
CREATE TABLE store_probe (
    id    INTEGER PRIMARY KEY CHECK (id = 1),
    at_ms INTEGER NOT NULL                     -- when the last probe committed
);
INSERT INTO store_probe (id, at_ms) VALUES (1, 0);

-- Idempotent submissions: a retried submission with the same key returns the
-- first one's experiment. request_sha256 tells a retry from a different body.
ALTER TABLE experiments ADD COLUMN idempotency_key TEXT;
ALTER TABLE experiments ADD COLUMN request_sha256 TEXT;
CREATE UNIQUE INDEX experiments_by_idempotency_key ON experiments (idempotency_key) WHERE idempotency_key IS NOT NULL;
ALTER TABLE sweeps ADD COLUMN idempotency_key TEXT;
ALTER TABLE sweeps ADD COLUMN request_sha256 TEXT;
CREATE UNIQUE INDEX sweeps_by_idempotency_key ON sweeps (idempotency_key) WHERE idempotency_key IS NOT NULL;

-- Attempts that count against --max-attempts: a lease that expired without
-- any progress since its claim (a crash that made progress is not the run's
-- fault), or a retry's fresh start.
ALTER TABLE runs ADD COLUMN failures INTEGER NOT NULL DEFAULT 0;
ALTER TABLE runs ADD COLUMN claimed_updates INTEGER NOT NULL DEFAULT 0;  -- updates_done at the last claim
ALTER TABLE runs ADD COLUMN train_ms INTEGER NOT NULL DEFAULT 0;         -- wall time spent training, all attempts

-- Curve values may be absent (NULL) instead of refusing a non-finite number:
-- SQLite stores NaN as NULL, which the NOT NULL columns turned into a failed write.
CREATE TABLE curve_points_v2 (
    experiment_id         TEXT NOT NULL,
    run_index             INTEGER NOT NULL,
    update_index          INTEGER NOT NULL,
    mean_steps            REAL,
    mean_reward           REAL,
    gradient_norm_sq      REAL,
    steps_during_learning INTEGER NOT NULL,
    step_size             REAL,
    PRIMARY KEY (experiment_id, run_index, update_index)
) WITHOUT ROWID;
INSERT INTO curve_points_v2 SELECT * FROM curve_points;
DROP TABLE curve_points;
ALTER TABLE curve_points_v2 RENAME TO curve_points;
