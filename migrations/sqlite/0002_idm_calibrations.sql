-- Per-site IDM calibrations (the `calibrate_idm` job): the latest posterior summary per site.

CREATE TABLE idm_calibrations (
    site_id           TEXT PRIMARY KEY REFERENCES sites(id),
    -- The whole baselines::calibrate::Calibration as JSON (posterior means, config, diagnostics).
    calibration_json  TEXT NOT NULL,
    -- The job that produced it.
    job_id            TEXT NOT NULL,
    calibrated_unix_s INTEGER NOT NULL
);
