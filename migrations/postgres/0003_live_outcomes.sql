-- Scoring from live outcomes: a prediction whose observed future a client sent, waiting to be
-- scored (or scored), and the per-target score of every candidate on it. Both are pruned by age
-- and count (`registry::live::LiveRetention`); SQLite migration 0005.

CREATE TABLE live_outcomes (
    -- The prediction's id (as answered by /v1/predict).
    id                   TEXT PRIMARY KEY,
    site_id              TEXT NOT NULL,
    -- The horizon the routing decision that served it decides (steps).
    routed_horizon_steps BIGINT NOT NULL,
    -- The checkpoint that served the prediction.
    serving_checkpoint   TEXT NOT NULL,
    -- The PredictRequest with its seed fixed and each scored target's observed future filled in;
    -- emptied once scored.
    request_json         TEXT NOT NULL,
    -- The served TargetOutput per scored target (its samples); emptied once scored.
    answer_json          TEXT NOT NULL,
    -- 'pending', 'scoring' (claimed), 'scored', 'failed'.
    state                TEXT NOT NULL,
    -- The replica scoring it and until when its claim holds, milliseconds since the Unix epoch.
    worker_id            TEXT,
    claim_expires_unix_ms BIGINT,
    error                TEXT,
    predicted_unix_s     BIGINT NOT NULL,
    received_unix_s      BIGINT NOT NULL,
    scored_unix_s        BIGINT
);
CREATE INDEX live_outcomes_by_state ON live_outcomes (state, received_unix_s);
CREATE INDEX live_outcomes_by_site ON live_outcomes (site_id, received_unix_s);

CREATE TABLE live_scores (
    prediction_id   TEXT NOT NULL REFERENCES live_outcomes(id) ON DELETE CASCADE,
    target_id       TEXT NOT NULL,
    checkpoint_id   TEXT NOT NULL,
    site_id         TEXT NOT NULL,
    horizon_steps   BIGINT NOT NULL,
    -- 1 for the checkpoint that served the prediction (scored from its stored samples).
    serving         BIGINT NOT NULL,
    min_ade_m       DOUBLE PRECISION NOT NULL,
    min_fde_m       DOUBLE PRECISION NOT NULL,
    nll             DOUBLE PRECISION,
    future_steps    BIGINT NOT NULL,
    scored_unix_s   BIGINT NOT NULL,
    PRIMARY KEY (prediction_id, target_id, checkpoint_id)
);
CREATE INDEX live_scores_by_site ON live_scores (site_id, horizon_steps, checkpoint_id);

-- What a routing decision was decided on: 'validation' evidence or 'live' outcomes, and the live
-- outcomes a candidate needed for its live evidence to count.
ALTER TABLE routing_decisions ADD COLUMN basis TEXT NOT NULL DEFAULT 'validation';
ALTER TABLE routing_decisions ADD COLUMN live_min_outcomes BIGINT NOT NULL DEFAULT 0;
