-- Sweeps: one submission that became several experiments (a grid or a
-- random search over spec fields). Each child is an ordinary experiment
-- that points at its sweep.
CREATE TABLE sweeps (
    id          TEXT PRIMARY KEY,          -- "swp_" + 16 hex digits
    name        TEXT,
    spec_json   TEXT NOT NULL,             -- the submitted document, `sweep` field included
    created_at  TEXT NOT NULL
);

ALTER TABLE experiments ADD COLUMN sweep_id TEXT REFERENCES sweeps (id);
CREATE INDEX experiments_by_sweep ON experiments (sweep_id, seq);
