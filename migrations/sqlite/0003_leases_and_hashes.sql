-- Scale-out: jobs are claimed with a lease that the claiming replica renews (heartbeat), and a
-- checkpoint's weights are content-addressed by their SHA-256, verified on every load.

-- The replica holding the job's lease, while running.
ALTER TABLE jobs ADD COLUMN worker_id TEXT;
-- When the lease lapses unless renewed, milliseconds since the Unix epoch.
ALTER TABLE jobs ADD COLUMN lease_expires_unix_ms INTEGER;
-- 1 once a client asked to cancel a running job; its replica stops it at the next heartbeat.
ALTER TABLE jobs ADD COLUMN cancel_requested INTEGER NOT NULL DEFAULT 0;
CREATE INDEX jobs_by_lease ON jobs (state, lease_expires_unix_ms);

-- SHA-256 (hex) of the weights object; NULL only for rows written before this migration, which
-- the registry fills in when it opens.
ALTER TABLE checkpoints ADD COLUMN weights_sha256 TEXT;
