-- Sites, checkpoints, evaluations, routing decisions and jobs of the PhaseShift registry.
-- Weights never live here: a checkpoint row points at its immutable files under checkpoints/.

CREATE TABLE sites (
    id              TEXT PRIMARY KEY,
    -- 'ready' (geometry known), 'inducing' (a job is building it), 'failed'.
    status          TEXT NOT NULL,
    -- The SiteGeometry as JSON (movements, stop lines, signal mapping); NULL until induced.
    geometry_json   TEXT,
    -- 'uploaded', 'induced', 'shipped'.
    source          TEXT NOT NULL,
    -- Relative path of the stored recording (tracks) under the data directory, if any.
    recording_path  TEXT,
    error           TEXT,
    created_unix_s  INTEGER NOT NULL,
    updated_unix_s  INTEGER NOT NULL
);

CREATE TABLE checkpoints (
    id              TEXT PRIMARY KEY,
    preset          TEXT NOT NULL,
    regime          TEXT NOT NULL,
    target_site     TEXT,
    -- The whole CheckpointMeta as JSON.
    meta_json       TEXT NOT NULL,
    -- Relative path (without extension) of the two checkpoint files under the data directory.
    base_path       TEXT NOT NULL,
    created_unix_s  INTEGER NOT NULL
);

-- Validation metrics of one checkpoint at one site and horizon (from an evaluate job or from the
-- checkpoint's own metadata when it was trained for that site).
CREATE TABLE evaluations (
    checkpoint_id   TEXT NOT NULL REFERENCES checkpoints(id),
    site_id         TEXT NOT NULL,
    horizon_steps   INTEGER NOT NULL,
    metrics_json    TEXT NOT NULL,
    windows         INTEGER NOT NULL,
    source          TEXT NOT NULL,
    evaluated_unix_s INTEGER NOT NULL,
    PRIMARY KEY (checkpoint_id, site_id, horizon_steps)
);

CREATE TABLE routing_decisions (
    id              INTEGER PRIMARY KEY AUTOINCREMENT,
    site_id         TEXT NOT NULL,
    horizon_steps   INTEGER NOT NULL,
    checkpoint_id   TEXT NOT NULL,
    objective       TEXT NOT NULL,
    reason          TEXT NOT NULL,
    domain_flag     INTEGER NOT NULL,
    evidence_json   TEXT NOT NULL,
    decided_unix_s  INTEGER NOT NULL
);
CREATE INDEX routing_by_site ON routing_decisions (site_id, horizon_steps, id);

CREATE TABLE jobs (
    id              TEXT PRIMARY KEY,
    kind            TEXT NOT NULL,
    params_json     TEXT NOT NULL,
    -- 'queued', 'running', 'succeeded', 'failed', 'cancelled'.
    state           TEXT NOT NULL,
    progress        REAL NOT NULL,
    result_json     TEXT,
    error           TEXT,
    attempts        INTEGER NOT NULL,
    created_unix_s  INTEGER NOT NULL,
    started_unix_s  INTEGER,
    finished_unix_s INTEGER
);
CREATE INDEX jobs_by_state ON jobs (state);
