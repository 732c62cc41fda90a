//! Persisted jobs: the store (rows of `jobs`, a queue shared by every replica on the same
//! database) and the bounded worker pool that runs them off the request path.
//!
//! A job is `queued` → `running` → `succeeded` | `failed` | `cancelled`. Every transition is a
//! database write. A worker *claims* the oldest queued job in one statement (`FOR UPDATE SKIP
//! LOCKED` on PostgreSQL; SQLite serialises writers), so each run belongs to exactly one replica,
//! and holds it with a lease it renews at every heartbeat. When a replica dies its lease lapses
//! and any other replica's next claim takes the job over (every kind can be re-run: most write
//! their results only at the end, idempotently; `fine_tune` resumes its training run from the
//! last completed epoch when the same replica's data directory has it, else starts it again), or
//! marks it `failed` with the reason once it has been interrupted [`MAX_ATTEMPTS`] times. A
//! restarting process releases its own runs at once instead of waiting for the lease (with
//! SQLite, one process owns the database, so every `running` row is its own). Cancelling a job
//! another replica runs sets a flag its heartbeat reads.

use std::collections::HashMap;
use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use sqlx::Row;
use sqlx::any::AnyRow;
use utoipa::ToSchema;

use super::admission::Refused;
use super::{Backend, Registry, RegistryError, now_unix_ms, now_unix_s};

/// What a job does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum JobKind {
    /// Induce a site's geometry from its uploaded tracks, then route it.
    InduceGeometry,
    /// Recompute a site's routing from stored validation evidence.
    Reroute,
    /// Evaluate checkpoints on sites' recordings at horizons; store the metrics.
    Evaluate,
    /// Fine-tune a site specialist from a zero-shot backbone, register it, re-route.
    FineTune,
    /// Calibrate the IDM baseline on a site's recording.
    CalibrateIdm,
}

impl JobKind {
    /// The snake-case name.
    pub fn as_str(self) -> &'static str {
        match self {
            JobKind::InduceGeometry => "induce_geometry",
            JobKind::Reroute => "reroute",
            JobKind::Evaluate => "evaluate",
            JobKind::FineTune => "fine_tune",
            JobKind::CalibrateIdm => "calibrate_idm",
        }
    }

    fn parse(s: &str) -> Result<Self, RegistryError> {
        serde_json::from_value(serde_json::Value::String(s.into())).map_err(|_| RegistryError::Corrupt(format!("unknown job kind {s:?}")))
    }

    /// How a run interrupted by a crash continues when it is queued again.
    pub fn resume_note(self) -> &'static str {
        match self {
            JobKind::FineTune => "resumed from its training run's last completed epoch",
            _ => "restarted from the start (results are written only at the end)",
        }
    }
}

/// Runs a job may start before an interruption marks it failed instead of re-queueing it.
pub const MAX_ATTEMPTS: i64 = 3;

/// Lifecycle state of a job.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum JobState {
    /// Waiting for a worker.
    Queued,
    /// A worker runs it.
    Running,
    /// Done; `result` holds the outcome.
    Succeeded,
    /// Ended with `error`.
    Failed,
    /// Cancelled by a client.
    Cancelled,
}

impl JobState {
    /// The snake-case name.
    pub fn as_str(self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Running => "running",
            JobState::Succeeded => "succeeded",
            JobState::Failed => "failed",
            JobState::Cancelled => "cancelled",
        }
    }

    /// Every state.
    pub const ALL: [JobState; 5] = [JobState::Queued, JobState::Running, JobState::Succeeded, JobState::Failed, JobState::Cancelled];

    fn parse(s: &str) -> Result<Self, RegistryError> {
        Self::ALL.into_iter().find(|k| k.as_str() == s).ok_or_else(|| RegistryError::Corrupt(format!("unknown job state {s:?}")))
    }

    /// Whether the job has ended.
    pub fn is_final(self) -> bool {
        matches!(self, JobState::Succeeded | JobState::Failed | JobState::Cancelled)
    }
}

/// A job as stored.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct JobRecord {
    /// Identifier.
    pub id: String,
    /// What it does.
    pub kind: JobKind,
    /// Its parameters as submitted.
    #[schema(value_type = Object)]
    pub params: serde_json::Value,
    /// Lifecycle state.
    pub state: JobState,
    /// Fraction done, 0–1.
    pub progress: f64,
    /// The outcome, once succeeded.
    #[schema(value_type = Option<Object>)]
    pub result: Option<serde_json::Value>,
    /// Why it failed or was cancelled.
    pub error: Option<String>,
    /// Runs started (more than one after a restart or another replica resumed it).
    pub attempts: i64,
    /// The replica that runs it, or ran it last.
    pub worker_id: Option<String>,
    /// Submission time, seconds since the Unix epoch.
    pub created_unix_s: i64,
    /// Start of the latest run.
    pub started_unix_s: Option<i64>,
    /// End time.
    pub finished_unix_s: Option<i64>,
}

/// The job rows of a registry.
#[derive(Debug, Clone)]
pub struct JobStore {
    registry: Registry,
}

/// How this replica takes part in the shared queue.
#[derive(Debug, Clone)]
pub struct QueueConfig {
    /// This replica's name in a claimed job's `worker_id`; unique among live replicas.
    pub replica_id: String,
    /// How long a claim holds without a heartbeat; a dead replica's jobs are taken over after it.
    pub lease: Duration,
    /// How often idle workers look for queued jobs (a submission to this replica wakes them at once).
    pub poll: Duration,
}

impl QueueConfig {
    /// A unique name for this process (`$HOSTNAME-pid`), a 30-s lease and 1-s polling.
    pub fn new() -> QueueConfig {
        let host = std::env::var("HOSTNAME").ok().filter(|h| !h.is_empty()).unwrap_or_else(|| "replica".into());
        QueueConfig { replica_id: format!("{host}-{}", std::process::id()), lease: Duration::from_secs(30), poll: Duration::from_secs(1) }
    }

    /// The heartbeat period: a quarter of the lease, at most half a second (progress rides on it).
    pub fn heartbeat(&self) -> Duration {
        (self.lease / 4).min(Duration::from_millis(500))
    }
}

impl Default for QueueConfig {
    fn default() -> Self {
        QueueConfig::new()
    }
}

/// What a heartbeat found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Lease {
    /// Still ours; whether a client asked to cancel.
    Held { cancel_requested: bool },
    /// Another replica took the job over (our lease lapsed) or it ended: stop, write nothing.
    Lost,
}

fn new_job_id() -> String {
    use rand::Rng;
    let bits: u64 = rand::rng().random();
    // Milliseconds first, fixed width: ids of one second sort by creation (the queue's order).
    format!("job-{:011x}-{bits:016x}", now_unix_ms())
}

impl JobStore {
    /// The store of `registry`.
    pub fn new(registry: Registry) -> Self {
        JobStore { registry }
    }

    /// Inserts a queued job.
    pub async fn create(&self, kind: JobKind, params: &serde_json::Value) -> Result<JobRecord, RegistryError> {
        let id = new_job_id();
        sqlx::query(
            "INSERT INTO jobs (id, kind, params_json, state, progress, attempts, created_unix_s) VALUES ($1, $2, $3, 'queued', 0, 0, $4)",
        )
        .bind(&id)
        .bind(kind.as_str())
        .bind(params.to_string())
        .bind(now_unix_s())
        .execute(self.registry.pool())
        .await?;
        self.get(&id).await?.ok_or_else(|| RegistryError::Corrupt(format!("job {id} vanished")))
    }

    /// Job `id`.
    pub async fn get(&self, id: &str) -> Result<Option<JobRecord>, RegistryError> {
        let row = sqlx::query("SELECT * FROM jobs WHERE id = $1").bind(id).fetch_optional(self.registry.pool()).await?;
        row.as_ref().map(job_from_row).transpose()
    }

    /// The newest `limit` jobs, newest first: of site `site` only (its id as the parameters'
    /// `site_id`), and in state `state` only, when given.
    pub async fn list(&self, site: Option<&str>, state: Option<JobState>, limit: usize) -> Result<Vec<JobRecord>, RegistryError> {
        // The parameters are stored as compact JSON; an exact substring search finds the site's
        // (site ids need no escaping), and the parsed parameters confirm it.
        let contains = match self.registry.backend() {
            Backend::Sqlite => "instr(params_json, $1) > 0",
            Backend::Postgres => "strpos(params_json, $1) > 0",
        };
        let sql = format!(
            "SELECT * FROM jobs WHERE ($1 = '' OR {contains}) AND ($2 = '' OR state = $2) ORDER BY created_unix_s DESC, id DESC LIMIT $3"
        );
        let needle = site.map(|s| format!("\"site_id\":{}", serde_json::Value::from(s))).unwrap_or_default();
        let rows = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(&needle)
            .bind(state.map(JobState::as_str).unwrap_or(""))
            .bind(limit as i64)
            .fetch_all(self.registry.pool())
            .await?;
        let jobs = rows.iter().map(job_from_row).collect::<Result<Vec<_>, _>>()?;
        Ok(jobs.into_iter().filter(|j| site.is_none_or(|s| j.params.get("site_id").and_then(|v| v.as_str()) == Some(s))).collect())
    }

    /// Jobs per state (for the metrics).
    pub async fn counts(&self) -> Result<HashMap<JobState, i64>, RegistryError> {
        let rows = sqlx::query("SELECT state, COUNT(*) AS n FROM jobs GROUP BY state").fetch_all(self.registry.pool()).await?;
        rows.iter().map(|r| Ok((JobState::parse(r.get("state"))?, r.get::<i64, _>("n")))).collect()
    }

    /// Claims the oldest runnable job for `replica` with a lease of `lease`: a queued one, or a
    /// running one whose lease lapsed (its replica died), whose note then says so. Lapsed runs that
    /// were asked to cancel end cancelled, and those interrupted [`MAX_ATTEMPTS`] times end failed,
    /// instead. Returns the claimed job's id.
    pub async fn claim(&self, replica: &str, lease: Duration) -> Result<Option<String>, RegistryError> {
        let pool = self.registry.pool();
        let now_ms = now_unix_ms();
        sqlx::query(
            "UPDATE jobs SET state = 'cancelled', error = 'cancelled while its replica was gone', finished_unix_s = $1
             WHERE state = 'running' AND lease_expires_unix_ms < $2 AND cancel_requested = 1",
        )
        .bind(now_unix_s())
        .bind(now_ms)
        .execute(pool)
        .await?;
        sqlx::query(
            "UPDATE jobs SET state = 'failed', error = $1, finished_unix_s = $2
             WHERE state = 'running' AND lease_expires_unix_ms < $3 AND attempts >= $4",
        )
        .bind(format!("interrupted {MAX_ATTEMPTS} times (its replica stopped renewing the lease); giving up"))
        .bind(now_unix_s())
        .bind(now_ms)
        .bind(MAX_ATTEMPTS)
        .execute(pool)
        .await?;
        let sql = format!(
            "UPDATE jobs SET state = 'running', attempts = attempts + 1, worker_id = $1, lease_expires_unix_ms = $2,
               started_unix_s = $3, progress = 0,
               error = CASE WHEN state = 'running' THEN $4 ELSE error END
             WHERE id = (SELECT id FROM jobs WHERE state = 'queued' OR (state = 'running' AND lease_expires_unix_ms < $5)
                         ORDER BY created_unix_s, id LIMIT 1{})
             RETURNING id",
            self.registry.backend().skip_locked()
        );
        let row = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(replica)
            .bind(now_ms + lease.as_millis() as i64)
            .bind(now_unix_s())
            .bind(format!("the previous attempt's replica stopped renewing its lease; taken over by {replica}"))
            .bind(now_ms)
            .fetch_optional(pool)
            .await?;
        Ok(row.map(|r| r.get("id")))
    }

    /// Renews `replica`'s lease on running job `id` and stores its progress.
    pub(crate) async fn heartbeat(&self, id: &str, replica: &str, fraction: f64, lease: Duration) -> Result<Lease, RegistryError> {
        let row = sqlx::query(
            "UPDATE jobs SET progress = $1, lease_expires_unix_ms = $2 WHERE id = $3 AND worker_id = $4 AND state = 'running'
             RETURNING cancel_requested",
        )
        .bind(fraction.clamp(0.0, 1.0))
        .bind(now_unix_ms() + lease.as_millis() as i64)
        .bind(id)
        .bind(replica)
        .fetch_optional(self.registry.pool())
        .await?;
        Ok(match row {
            Some(r) => Lease::Held { cancel_requested: r.get::<i64, _>("cancel_requested") != 0 },
            None => Lease::Lost,
        })
    }

    /// Ends `replica`'s run of job `id` at `fraction` done (1 when it succeeded); false (nothing
    /// written) when the run is no longer its own.
    pub(crate) async fn finish(
        &self,
        id: &str,
        replica: &str,
        state: JobState,
        fraction: f64,
        result: Option<&serde_json::Value>,
        error: Option<&str>,
    ) -> Result<bool, RegistryError> {
        let done = sqlx::query(
            "UPDATE jobs SET state = $1, result_json = $2, error = COALESCE($3, error), finished_unix_s = $4, progress = $5
             WHERE id = $6 AND worker_id = $7 AND state = 'running'",
        )
        .bind(state.as_str())
        .bind(result.map(|r| r.to_string()))
        .bind(error)
        .bind(now_unix_s())
        .bind(if state == JobState::Succeeded { 1.0 } else { fraction.clamp(0.0, 1.0) })
        .bind(id)
        .bind(replica)
        .execute(self.registry.pool())
        .await?;
        Ok(done.rows_affected() == 1)
    }

    /// Cancels a queued job at once. Returns whether it was queued.
    async fn cancel_queued(&self, id: &str) -> Result<bool, RegistryError> {
        let done = sqlx::query(
            "UPDATE jobs SET state = 'cancelled', error = 'cancelled before it started', finished_unix_s = $1 WHERE id = $2 AND state = 'queued'",
        )
        .bind(now_unix_s())
        .bind(id)
        .execute(self.registry.pool())
        .await?;
        Ok(done.rows_affected() == 1)
    }

    /// Asks whichever replica runs job `id` to stop it (read at its next heartbeat).
    async fn request_cancel(&self, id: &str) -> Result<(), RegistryError> {
        sqlx::query("UPDATE jobs SET cancel_requested = 1 WHERE id = $1 AND state = 'running'")
            .bind(id)
            .execute(self.registry.pool())
            .await?;
        Ok(())
    }

    /// At start: the `running` jobs a previous process of this replica left (with SQLite, every
    /// `running` job: one process owns the database) become `queued` again, or `failed` with the
    /// reason after [`MAX_ATTEMPTS`] interrupted runs, without waiting for their leases.
    pub async fn recover(&self, replica: &str) -> Result<(), RegistryError> {
        let pool = self.registry.pool();
        let rows = match self.registry.backend() {
            Backend::Sqlite => sqlx::query("SELECT id, kind, attempts FROM jobs WHERE state = 'running'").fetch_all(pool).await?,
            Backend::Postgres => {
                sqlx::query("SELECT id, kind, attempts FROM jobs WHERE state = 'running' AND worker_id = $1")
                    .bind(replica)
                    .fetch_all(pool)
                    .await?
            }
        };
        for r in &rows {
            let id: String = r.get("id");
            let kind = JobKind::parse(r.get("kind"))?;
            let attempts: i64 = r.get("attempts");
            let (state, note) = if attempts < MAX_ATTEMPTS {
                ("queued", format!("attempt {attempts} was interrupted by a service restart; {}", kind.resume_note()))
            } else {
                ("failed", format!("interrupted by a service restart {attempts} times; giving up"))
            };
            sqlx::query("UPDATE jobs SET state = $1, error = $2, finished_unix_s = $3 WHERE id = $4 AND state = 'running'")
                .bind(state)
                .bind(note)
                .bind((state == "failed").then(now_unix_s))
                .bind(&id)
                .execute(self.registry.pool())
                .await?;
        }
        Ok(())
    }
}

fn job_from_row(r: &AnyRow) -> Result<JobRecord, RegistryError> {
    let json = |s: Option<String>| s.map(|s| serde_json::from_str(&s).map_err(|e| RegistryError::Corrupt(e.to_string()))).transpose();
    Ok(JobRecord {
        id: r.get("id"),
        kind: JobKind::parse(r.get("kind"))?,
        params: json(Some(r.get("params_json")))?.unwrap_or_default(),
        state: JobState::parse(r.get("state"))?,
        progress: r.get("progress"),
        result: json(r.get("result_json"))?,
        error: r.get("error"),
        attempts: r.get("attempts"),
        worker_id: r.get("worker_id"),
        created_unix_s: r.get("created_unix_s"),
        started_unix_s: r.get("started_unix_s"),
        finished_unix_s: r.get("finished_unix_s"),
    })
}

/// What a running job sees: its cancel flag and its progress.
#[derive(Debug, Clone, Default)]
pub struct JobContext {
    cancelled: Arc<AtomicBool>,
    lease_lost: Arc<AtomicBool>,
    progress_bits: Arc<AtomicU64>,
}

/// A job body stopped because it was cancelled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Cancelled;

impl JobContext {
    /// Records the fraction done (0–1); the worker persists it periodically.
    pub fn set_progress(&self, fraction: f64) {
        self.progress_bits.store(fraction.clamp(0.0, 1.0).to_bits(), Ordering::Relaxed);
    }

    /// `Err(Cancelled)` once a client cancelled the job: bodies call this between units of work.
    pub fn check(&self) -> Result<(), Cancelled> {
        if self.cancelled.load(Ordering::Relaxed) { Err(Cancelled) } else { Ok(()) }
    }

    /// Whether the job was stopped because another replica took it over (its lease lapsed):
    /// the body must then leave shared state, such as a mirrored run, to the new owner.
    pub fn lease_lost(&self) -> bool {
        self.lease_lost.load(Ordering::Relaxed)
    }

    fn progress(&self) -> f64 {
        f64::from_bits(self.progress_bits.load(Ordering::Relaxed))
    }
}

/// How a job body ended.
#[derive(Debug)]
pub enum JobOutcome {
    /// Succeeded with a result.
    Done(serde_json::Value),
    /// Failed with a reason.
    Failed(String),
    /// Stopped by cancellation.
    Cancelled,
}

/// The job bodies, one async function from (job, context) to outcome.
pub type JobBody = Arc<dyn Fn(JobRecord, JobContext) -> Pin<Box<dyn Future<Output = JobOutcome> + Send>> + Send + Sync>;

/// The bounded worker pool of this replica.
#[derive(Clone)]
pub struct JobRunner {
    store: JobStore,
    queue: QueueConfig,
    wake: Arc<tokio::sync::Notify>,
    running: Arc<Mutex<HashMap<String, JobContext>>>,
}

impl JobRunner {
    /// Releases the runs a previous process of this replica left behind, then starts `workers`
    /// workers that claim jobs from the shared queue and run `body`.
    pub async fn start(store: JobStore, workers: usize, body: JobBody, queue: QueueConfig) -> Result<JobRunner, RegistryError> {
        store.recover(&queue.replica_id).await?;
        let runner = JobRunner { store, queue, wake: Arc::default(), running: Arc::default() };
        for _ in 0..workers.max(1) {
            let (runner, body) = (runner.clone(), body.clone());
            tokio::spawn(async move {
                loop {
                    match runner.store.claim(&runner.queue.replica_id, runner.queue.lease).await {
                        Ok(Some(id)) => {
                            if let Err(e) = runner.run_one(&id, &body).await {
                                tracing::error!(job = %id, error = %e, "job bookkeeping failed");
                            }
                        }
                        Ok(None) => {
                            tokio::select! {
                                () = runner.wake.notified() => {}
                                () = tokio::time::sleep(runner.queue.poll) => {}
                            }
                        }
                        Err(e) => {
                            tracing::warn!(error = %e, "claiming a job failed; retrying");
                            tokio::time::sleep(runner.queue.poll).await;
                        }
                    }
                }
            });
        }
        Ok(runner)
    }

    /// The store.
    pub fn store(&self) -> &JobStore {
        &self.store
    }

    /// Persists and queues a job (waking one of this replica's idle workers).
    pub async fn submit(&self, kind: JobKind, params: serde_json::Value) -> Result<JobRecord, RegistryError> {
        let job = self.store.create(kind, &params).await?;
        self.wake.notify_one();
        Ok(job)
    }

    /// Cancels job `id`: a queued job ends at once, a running one at its next check (on this
    /// replica) or heartbeat (on another). Returns the job afterwards; an unknown job is not
    /// found, one that has ended a conflict.
    pub async fn cancel(&self, id: &str) -> Result<JobRecord, Refused> {
        let job = self.store.get(id).await?.ok_or_else(|| Refused::NotFound { field: "id".into(), message: format!("no job {id:?}") })?;
        if job.state.is_final() {
            return Err(Refused::conflict("id", format!("job {id} has already ended ({})", job.state.as_str())));
        }
        if !self.store.cancel_queued(id).await? {
            self.store.request_cancel(id).await?;
            if let Some(ctx) = self.running.lock().expect("job table").get(id) {
                ctx.cancelled.store(true, Ordering::Relaxed);
            }
        }
        Ok(self.store.get(id).await?.unwrap_or(job))
    }

    async fn run_one(&self, id: &str, body: &JobBody) -> Result<(), RegistryError> {
        let Some(job) = self.store.get(id).await? else { return Ok(()) };
        let replica = self.queue.replica_id.as_str();
        let ctx = JobContext::default();
        self.running.lock().expect("job table").insert(id.to_string(), ctx.clone());
        let work = tokio::spawn(body(job, ctx.clone()));
        tokio::pin!(work);
        let mut ticker = tokio::time::interval(self.queue.heartbeat());
        let mut lost = false;
        let outcome = loop {
            tokio::select! {
                out = &mut work => break out.unwrap_or_else(|e| JobOutcome::Failed(format!("job panicked: {e}"))),
                _ = ticker.tick() => match self.store.heartbeat(id, replica, ctx.progress(), self.queue.lease).await {
                    Ok(Lease::Held { cancel_requested }) => if cancel_requested { ctx.cancelled.store(true, Ordering::Relaxed) },
                    Ok(Lease::Lost) => {
                        // Another replica owns the job now: stop ours and write nothing.
                        lost = true;
                        ctx.lease_lost.store(true, Ordering::Relaxed);
                        ctx.cancelled.store(true, Ordering::Relaxed);
                    }
                    Err(e) => tracing::warn!(job = %id, error = %e, "heartbeat failed; retrying"),
                },
            }
        };
        self.running.lock().expect("job table").remove(id);
        crate::util::release_freed_memory();
        if lost {
            tracing::warn!(job = %id, "lost the job's lease to another replica; dropped this run");
            return Ok(());
        }
        let fraction = ctx.progress();
        let finished = match outcome {
            JobOutcome::Done(result) => self.store.finish(id, replica, JobState::Succeeded, fraction, Some(&result), None).await?,
            JobOutcome::Failed(reason) => self.store.finish(id, replica, JobState::Failed, fraction, None, Some(&reason)).await?,
            JobOutcome::Cancelled => {
                self.store.finish(id, replica, JobState::Cancelled, fraction, None, Some("cancelled while running")).await?
            }
        };
        if !finished {
            tracing::warn!(job = %id, "the job's lease lapsed before it ended; its outcome is left to the replica that took it over");
        }
        Ok(())
    }
}
