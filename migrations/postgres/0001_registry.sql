-- The PhaseShift registry on PostgreSQL (several replicas): the same tables as the SQLite
-- migrations 0001-0003 give, in PostgreSQL's types. Weights never live here: a checkpoint row
-- points at its immutable, content-addressed objects in the object store.

CREATE TABLE sites (
    id              TEXT PRIMARY KEY,
    -- 'ready' (geometry known), 'inducing' (a job is building it), 'failed'.
    status          TEXT NOT NULL,
    -- The SiteGeometry as JSON; NULL until induced.
    geometry_json   TEXT,
    -- 'uploaded', 'induced', 'shipped'.
    source          TEXT NOT NULL,
    -- Object-store key of the stored recording (tracks), if any.
    recording_path  TEXT,
    error           TEXT,
    created_unix_s  BIGINT NOT NULL,
    updated_unix_s  BIGINT NOT NULL
);

CREATE TABLE checkpoints (
    id              TEXT PRIMARY KEY,
    preset          TEXT NOT NULL,
    regime          TEXT NOT NULL,
    target_site     TEXT,
    -- The whole CheckpointMeta as JSON.
    meta_json       TEXT NOT NULL,
    -- Object-store key (without extension) of the checkpoint's two objects.
    base_path       TEXT NOT NULL,
    created_unix_s  BIGINT NOT NULL,
    -- SHA-256 (hex) of the weights object, verified on every load.
    weights_sha256  TEXT
);

CREATE TABLE evaluations (
    checkpoint_id   TEXT NOT NULL REFERENCES checkpoints(id),
    site_id         TEXT NOT NULL,
    horizon_steps   BIGINT NOT NULL,
    metrics_json    TEXT NOT NULL,
    windows         BIGINT NOT NULL,
    source          TEXT NOT NULL,
    evaluated_unix_s BIGINT NOT NULL,
    PRIMARY KEY (checkpoint_id, site_id, horizon_steps)
);

CREATE TABLE routing_decisions (
    id              BIGSERIAL PRIMARY KEY,
    site_id         TEXT NOT NULL,
    horizon_steps   BIGINT NOT NULL,
    checkpoint_id   TEXT NOT NULL,
    objective       TEXT NOT NULL,
    reason          TEXT NOT NULL,
    domain_flag     BIGINT NOT NULL,
    evidence_json   TEXT NOT NULL,
    decided_unix_s  BIGINT NOT NULL
);
CREATE INDEX routing_by_site ON routing_decisions (site_id, horizon_steps, id);

CREATE TABLE jobs (
    id              TEXT PRIMARY KEY,
    kind            TEXT NOT NULL,
    params_json     TEXT NOT NULL,
    -- 'queued', 'running', 'succeeded', 'failed', 'cancelled'.
    state           TEXT NOT NULL,
    progress        DOUBLE PRECISION NOT NULL,
    result_json     TEXT,
    error           TEXT,
    attempts        BIGINT NOT NULL,
    created_unix_s  BIGINT NOT NULL,
    started_unix_s  BIGINT,
    finished_unix_s BIGINT,
    -- The replica holding the lease while running, and when the lease lapses unless renewed.
    worker_id       TEXT,
    lease_expires_unix_ms BIGINT,
    -- 1 once a client asked to cancel a running job.
    cancel_requested BIGINT NOT NULL DEFAULT 0
);
CREATE INDEX jobs_by_state ON jobs (state);
CREATE INDEX jobs_by_lease ON jobs (state, lease_expires_unix_ms);

CREATE TABLE idm_calibrations (
    site_id           TEXT PRIMARY KEY REFERENCES sites(id),
    calibration_json  TEXT NOT NULL,
    job_id            TEXT NOT NULL,
    calibrated_unix_s BIGINT NOT NULL
);
