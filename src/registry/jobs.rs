//! Persisted jobs: the store (rows of `jobs`) and the bounded worker pool that runs them off
//! the request path.
//!
//! A job is `queued` → `running` → `succeeded` | `failed` | `cancelled`. Every transition is a
//! database write, so a crash leaves at most `running` rows behind; [`JobStore::recover`] turns
//! those into `queued` again on the next start (every kind can be re-run: most write their
//! results only at the end, idempotently, and `fine_tune` resumes its training run from the last
//! completed epoch), or `failed` with the reason once a job has been interrupted
//! [`MAX_ATTEMPTS`] times. Nothing is ever left `running` by a dead process.

use std::collections::HashMap;
use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use serde::{Deserialize, Serialize};
use sqlx::Row;
use utoipa::ToSchema;

use super::{Registry, RegistryError, now_unix_s};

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
        serde_json::from_value(serde_json::Value::String(s.into()))
            .map_err(|_| RegistryError::Corrupt(format!("unknown job kind {s:?}")))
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
    pub const ALL: [JobState; 5] =
        [JobState::Queued, JobState::Running, JobState::Succeeded, JobState::Failed, JobState::Cancelled];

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
    /// Runs started (more than one after a restart resumed it).
    pub attempts: i64,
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

fn new_job_id() -> String {
    use rand::Rng;
    let bits: u64 = rand::rng().random();
    format!("job-{:x}-{bits:016x}", now_unix_s())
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
            "INSERT INTO jobs (id, kind, params_json, state, progress, attempts, created_unix_s) VALUES (?, ?, ?, 'queued', 0, 0, ?)",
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
        let row = sqlx::query("SELECT * FROM jobs WHERE id = ?").bind(id).fetch_optional(self.registry.pool()).await?;
        row.as_ref().map(job_from_row).transpose()
    }

    /// Jobs per state (for the metrics).
    pub async fn counts(&self) -> Result<HashMap<JobState, i64>, RegistryError> {
        let rows = sqlx::query("SELECT state, COUNT(*) AS n FROM jobs GROUP BY state").fetch_all(self.registry.pool()).await?;
        rows.iter().map(|r| Ok((JobState::parse(r.get("state"))?, r.get::<i64, _>("n")))).collect()
    }

    /// Moves a queued job to running (one more attempt). False if it was not queued.
    async fn start(&self, id: &str) -> Result<bool, RegistryError> {
        let done = sqlx::query(
            "UPDATE jobs SET state = 'running', attempts = attempts + 1, started_unix_s = ?, progress = 0 WHERE id = ? AND state = 'queued'",
        )
        .bind(now_unix_s())
        .bind(id)
        .execute(self.registry.pool())
        .await?;
        Ok(done.rows_affected() == 1)
    }

    async fn progress(&self, id: &str, fraction: f64) -> Result<(), RegistryError> {
        sqlx::query("UPDATE jobs SET progress = ? WHERE id = ? AND state = 'running'")
            .bind(fraction.clamp(0.0, 1.0))
            .bind(id)
            .execute(self.registry.pool())
            .await?;
        Ok(())
    }

    async fn finish(&self, id: &str, state: JobState, result: Option<&serde_json::Value>, error: Option<&str>) -> Result<(), RegistryError> {
        sqlx::query(
            "UPDATE jobs SET state = ?, result_json = ?, error = COALESCE(?, error), finished_unix_s = ?,
             progress = CASE WHEN ? = 'succeeded' THEN 1.0 ELSE progress END WHERE id = ?",
        )
        .bind(state.as_str())
        .bind(result.map(|r| r.to_string()))
        .bind(error)
        .bind(now_unix_s())
        .bind(state.as_str())
        .bind(id)
        .execute(self.registry.pool())
        .await?;
        Ok(())
    }

    /// Cancels a queued job at once. Returns the state it was in.
    async fn cancel_queued(&self, id: &str) -> Result<bool, RegistryError> {
        let done = sqlx::query(
            "UPDATE jobs SET state = 'cancelled', error = 'cancelled before it started', finished_unix_s = ? WHERE id = ? AND state = 'queued'",
        )
        .bind(now_unix_s())
        .bind(id)
        .execute(self.registry.pool())
        .await?;
        Ok(done.rows_affected() == 1)
    }

    /// After a restart: every `running` job (its process died) becomes `queued` again, or
    /// `failed` with the reason after [`MAX_ATTEMPTS`] interrupted runs. Returns the ids to run,
    /// oldest first.
    pub async fn recover(&self) -> Result<Vec<String>, RegistryError> {
        let rows = sqlx::query("SELECT id, kind, attempts FROM jobs WHERE state = 'running'").fetch_all(self.registry.pool()).await?;
        for r in &rows {
            let id: String = r.get("id");
            let kind = JobKind::parse(r.get("kind"))?;
            let attempts: i64 = r.get("attempts");
            if attempts < MAX_ATTEMPTS {
                sqlx::query("UPDATE jobs SET state = 'queued', error = ? WHERE id = ?")
                    .bind(format!("attempt {attempts} was interrupted by a service restart; {}", kind.resume_note()))
                    .bind(&id)
                    .execute(self.registry.pool())
                    .await?;
            } else {
                let reason = format!("interrupted by a service restart {attempts} times; giving up");
                self.finish(&id, JobState::Failed, None, Some(&reason)).await?;
            }
        }
        let queued = sqlx::query("SELECT id FROM jobs WHERE state = 'queued' ORDER BY created_unix_s, id")
            .fetch_all(self.registry.pool())
            .await?;
        Ok(queued.iter().map(|r| r.get("id")).collect())
    }
}

fn job_from_row(r: &sqlx::sqlite::SqliteRow) -> Result<JobRecord, RegistryError> {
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
        created_unix_s: r.get("created_unix_s"),
        started_unix_s: r.get("started_unix_s"),
        finished_unix_s: r.get("finished_unix_s"),
    })
}

/// What a running job sees: its cancel flag and its progress.
#[derive(Debug, Clone, Default)]
pub struct JobContext {
    cancelled: Arc<AtomicBool>,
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

/// The bounded worker pool.
#[derive(Clone)]
pub struct JobRunner {
    store: JobStore,
    queue: tokio::sync::mpsc::UnboundedSender<String>,
    running: Arc<Mutex<HashMap<String, JobContext>>>,
}

impl JobRunner {
    /// Starts `workers` workers running `body`, after recovering the jobs a previous process
    /// left behind (which are queued first).
    pub async fn start(store: JobStore, workers: usize, body: JobBody) -> Result<JobRunner, RegistryError> {
        let (tx, rx) = tokio::sync::mpsc::unbounded_channel::<String>();
        let rx = Arc::new(tokio::sync::Mutex::new(rx));
        let runner = JobRunner { store: store.clone(), queue: tx, running: Arc::default() };
        for _ in 0..workers.max(1) {
            let (rx, runner, body) = (rx.clone(), runner.clone(), body.clone());
            tokio::spawn(async move {
                loop {
                    let next = rx.lock().await.recv().await;
                    let Some(id) = next else { break };
                    if let Err(e) = runner.run_one(&id, &body).await {
                        tracing::error!(job = %id, error = %e, "job bookkeeping failed");
                    }
                }
            });
        }
        for id in store.recover().await? {
            let _ = runner.queue.send(id);
        }
        Ok(runner)
    }

    /// The store.
    pub fn store(&self) -> &JobStore {
        &self.store
    }

    /// Persists and queues a job.
    pub async fn submit(&self, kind: JobKind, params: serde_json::Value) -> Result<JobRecord, RegistryError> {
        let job = self.store.create(kind, &params).await?;
        let _ = self.queue.send(job.id.clone());
        Ok(job)
    }

    /// Cancels job `id`: a queued job ends at once, a running one at its next check. Returns the
    /// job afterwards (`None` if unknown).
    pub async fn cancel(&self, id: &str) -> Result<Option<JobRecord>, RegistryError> {
        if !self.store.cancel_queued(id).await?
            && let Some(ctx) = self.running.lock().expect("job table").get(id)
        {
            ctx.cancelled.store(true, Ordering::Relaxed);
        }
        self.store.get(id).await
    }

    async fn run_one(&self, id: &str, body: &JobBody) -> Result<(), RegistryError> {
        if !self.store.start(id).await? {
            return Ok(());
        }
        let Some(job) = self.store.get(id).await? else { return Ok(()) };
        let ctx = JobContext::default();
        self.running.lock().expect("job table").insert(id.to_string(), ctx.clone());
        let work = tokio::spawn(body(job, ctx.clone()));
        tokio::pin!(work);
        let mut ticker = tokio::time::interval(std::time::Duration::from_millis(250));
        let outcome = loop {
            tokio::select! {
                out = &mut work => break out.unwrap_or_else(|e| JobOutcome::Failed(format!("job panicked: {e}"))),
                _ = ticker.tick() => { self.store.progress(id, ctx.progress()).await?; }
            }
        };
        self.running.lock().expect("job table").remove(id);
        self.store.progress(id, ctx.progress()).await?;
        match outcome {
            JobOutcome::Done(result) => self.store.finish(id, JobState::Succeeded, Some(&result), None).await,
            JobOutcome::Failed(reason) => self.store.finish(id, JobState::Failed, None, Some(&reason)).await,
            JobOutcome::Cancelled => self.store.finish(id, JobState::Cancelled, None, Some("cancelled while running")).await,
        }
    }
}
