-- Exact optima per map, computed once and shared by every worker and node:
-- the two-agent solver takes seconds and hundreds of MB on an 8x8 map.
-- map_key is optima_key() of src/engine/experiment.rs (a digest of the map
-- and of whether the two-agent optimum is wanted, with a solver version).
CREATE TABLE map_optima (
    map_key             TEXT PRIMARY KEY,
    single              DOUBLE PRECISION,
    two                 DOUBLE PRECISION,
    single_lower_bound  DOUBLE PRECISION,
    computed_at         TEXT NOT NULL
);
