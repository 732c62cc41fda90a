//! The persistent registry: sites, checkpoints, evaluations, routing decisions and jobs in a
//! database ([`db`]: embedded SQLite under the data directory by default, PostgreSQL for several
//! replicas), with checkpoint weights and registered recordings in an object store ([`store`]: the
//! data directory by default, an S3-compatible bucket by URL). Checkpoint objects are immutable
//! and content-addressed (`checkpoints/<id>/<sha256>.{safetensors,json}`), their hash verified on
//! every load.
//!
//! Layout of a data directory with the defaults:
//!
//! ```text
//! registry.db                 SQLite (sqlx, migrations in migrations/sqlite/)
//! checkpoints/<id>/<sha256>.{safetensors,json}
//! recordings/<site>.json      tracks a site was registered with (JSON recording form)
//! cache/...                   a remote store's objects this replica has loaded
//! uploads/<job>/...           files a request reads (SUMO/SinD uploads), removed after
//! jobs/<job>/run              a fine-tune job's resumable training run
//! ```
//!
//! [`Registry::import_shipped`] copies a shipped `models/` directory in on first start and is a
//! no-op for what is already registered.

pub mod db;
pub mod jobs;
pub mod live;
pub mod physics;
pub mod refine;
pub mod routing;
pub mod store;
pub mod work;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sqlx::AnyPool;
use sqlx::Row;
use sqlx::any::AnyRow;
use utoipa::ToSchema;

use crate::baselines::calibrate::Calibration;
use crate::baselines::idm::IdmParams;
use crate::data::Recording;
use crate::geometry::SiteGeometry;
use crate::geometry::geo::GeoOrigin;
use crate::model::CheckpointMeta;

pub use db::{Backend, Db};
pub use jobs::{JobKind, JobRecord, JobState};
pub use routing::{Candidate, Decision, Objective, RoutingPolicy};
pub use store::BlobStore;

/// Errors of the registry.
#[derive(Debug, thiserror::Error)]
pub enum RegistryError {
    /// The database failed.
    #[error("database: {0}")]
    Db(#[from] sqlx::Error),
    /// A migration failed.
    #[error("migration: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    /// A file could not be read or written.
    #[error("{path}: {message}")]
    Io {
        /// The file.
        path: String,
        /// What went wrong.
        message: String,
    },
    /// Stored or shipped content is malformed.
    #[error("{0}")]
    Corrupt(String),
    /// A checkpoint with this id is registered already (checkpoints are immutable).
    #[error("checkpoint {0} exists and is immutable")]
    Exists(String),
    /// A database or object-store URL is unusable.
    #[error("{0}")]
    Config(String),
}

fn io_err(path: &Path, e: impl std::fmt::Display) -> RegistryError {
    RegistryError::Io { path: path.display().to_string(), message: e.to_string() }
}

/// Seconds since the Unix epoch now.
pub fn now_unix_s() -> i64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs() as i64).unwrap_or(0)
}

/// Milliseconds since the Unix epoch (job leases, outcome claims).
pub(crate) fn now_unix_ms() -> i64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_millis() as i64).unwrap_or(0)
}

/// Writes `bytes` to `path` through a temporary sibling, fsync and rename.
pub fn write_file_atomically(path: &Path, bytes: &[u8]) -> Result<(), RegistryError> {
    use std::io::Write;
    write_atomically_with(path, |w| w.write_all(bytes))
}

/// As [`write_file_atomically`], with the content streamed by `write` into a buffered writer,
/// so a large object (a registered recording) is never held in memory whole.
pub fn write_atomically_with(
    path: &Path,
    write: impl FnOnce(&mut std::io::BufWriter<std::fs::File>) -> std::io::Result<()>,
) -> Result<(), RegistryError> {
    use std::io::Write;
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| io_err(dir, e))?;
    }
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = path.with_file_name(format!(".{name}.tmp-{}-{:08x}", std::process::id(), rand::random::<u32>()));
    let file = std::fs::File::create(&tmp).map_err(|e| io_err(&tmp, e))?;
    let mut w = std::io::BufWriter::with_capacity(1 << 16, file);
    let written = write(&mut w).and_then(|()| w.flush()).and_then(|()| w.get_ref().sync_all()).map_err(|e| io_err(&tmp, e));
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    std::fs::rename(&tmp, path).map_err(|e| io_err(path, e))
}

/// The training regime a checkpoint came from: the training side's own enum.
pub use crate::train::regimes::Regime;

/// What a checkpoint's metadata `extra` carries (the training side's contract).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CheckpointExtra {
    /// The regime; required.
    pub regime: Option<Regime>,
    /// The site it was trained, held out or fine-tuned for.
    #[serde(default)]
    pub target_site: Option<String>,
    /// Sites whose windows it was trained on.
    #[serde(default)]
    pub source_sites: Vec<String>,
    /// Training windows per site.
    #[serde(default)]
    pub window_counts: BTreeMap<String, u64>,
    /// Validation NLL of checkpoint selection.
    #[serde(default)]
    pub val_nll: Option<f64>,
    /// Validation metrics per horizon (steps, as a string key) → metric name → value, on the
    /// target site's validation split when `target_site` is set, else on the pooled split.
    #[serde(default)]
    pub val_metrics: BTreeMap<String, BTreeMap<String, f64>>,
    /// Validation metrics at each site's own validation split: site → horizon (steps, as a
    /// string key) → metric name → value (e.g. every site for a pooled checkpoint). Each entry
    /// becomes an evaluation of that site with source `checkpoint_meta`; a metric named
    /// [`SCENARIOS_METRIC`] gives the validation windows behind the others. For the target site
    /// it overrides `val_metrics`.
    #[serde(default)]
    pub site_val_metrics: BTreeMap<String, BTreeMap<String, BTreeMap<String, f64>>>,
}

pub use crate::eval::SCENARIOS_METRIC;

/// An evaluation from a checkpoint's own metadata: `metrics` at `site` and `horizon` (a string
/// key of steps; `None` when it is not a number), with `fallback_windows` when the metrics do not
/// count their scenarios.
fn meta_evaluation(
    checkpoint_id: &str,
    site: &str,
    horizon: &str,
    metrics: &BTreeMap<String, f64>,
    fallback_windows: u64,
) -> Option<Evaluation> {
    let horizon_steps = horizon.parse::<u32>().ok()?;
    let mut metrics = metrics.clone();
    let windows = metrics.remove(SCENARIOS_METRIC).map(|n| n.max(0.0) as u64).unwrap_or(fallback_windows);
    Some(Evaluation {
        checkpoint_id: checkpoint_id.to_string(),
        site_id: site.to_string(),
        horizon_steps,
        metrics,
        windows,
        source: "checkpoint_meta".into(),
        evaluated_unix_s: now_unix_s(),
    })
}

/// A registered checkpoint: its metadata summary and where its files are.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct CheckpointRecord {
    /// Identifier (the shipped file name without extension, or a generated one).
    pub id: String,
    /// Preset name of its architecture.
    pub preset: String,
    /// Training regime.
    pub regime: Regime,
    /// The site it is specialised for, if any.
    pub target_site: Option<String>,
    /// Sites it was trained on.
    pub source_sites: Vec<String>,
    /// Training windows per site.
    pub window_counts: BTreeMap<String, u64>,
    /// Validation NLL of checkpoint selection.
    pub val_nll: Option<f64>,
    /// Validation metrics per horizon (steps) → metric → value.
    pub val_metrics: BTreeMap<String, BTreeMap<String, f64>>,
    /// Crate version that wrote it.
    pub code_version: String,
    /// Creation time, seconds since the Unix epoch.
    pub created_unix_s: i64,
    /// Everything else the metadata records (architecture, seed, ...).
    #[schema(value_type = Object)]
    pub meta: serde_json::Value,
    /// SHA-256 (hex) of the weights object, checked whenever the weights are loaded.
    pub weights_sha256: String,
    /// Object-store key of the checkpoint's objects (without extension).
    #[serde(skip)]
    pub base_path: String,
}

/// Lifecycle of a site.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum SiteStatus {
    /// Its geometry is known: it can be served.
    Ready,
    /// A job is inducing its geometry from uploaded tracks.
    Inducing,
    /// Induction failed (see `error`).
    Failed,
}

impl SiteStatus {
    /// The stored name.
    pub fn as_str(self) -> &'static str {
        match self {
            SiteStatus::Ready => "ready",
            SiteStatus::Inducing => "inducing",
            SiteStatus::Failed => "failed",
        }
    }
    fn parse(s: &str) -> Result<Self, RegistryError> {
        match s {
            "ready" => Ok(SiteStatus::Ready),
            "inducing" => Ok(SiteStatus::Inducing),
            "failed" => Ok(SiteStatus::Failed),
            other => Err(RegistryError::Corrupt(format!("unknown site status {other:?}"))),
        }
    }
}

/// A registered site.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct SiteRecord {
    /// Site identifier.
    pub id: String,
    /// Lifecycle state.
    pub status: SiteStatus,
    /// `uploaded` (a geometry), `induced` (from tracks), `map` (from a map) or `shipped`.
    pub source: String,
    /// The geometry (movements, stop lines, signal mapping) once known.
    #[schema(value_type = Option<Object>)]
    pub geometry: Option<SiteGeometry>,
    /// Why induction failed.
    pub error: Option<String>,
    /// Registration time, seconds since the Unix epoch.
    pub created_unix_s: i64,
    /// Last change, seconds since the Unix epoch.
    pub updated_unix_s: i64,
    /// The latest IDM calibration of the site (a `calibrate_idm` job), if any.
    pub idm: Option<SiteIdm>,
    /// The WGS84 origin of the site frame (east-north metres at it), when georeferenced.
    pub origin: Option<GeoOrigin>,
    /// Whether the site holds a recording (registered from tracks, or a map site given its
    /// tracks): what replay (`GET /v1/sites/{id}/recording`), evaluation and fine-tuning need.
    pub has_recording: bool,
    /// Object-store key of the stored recording.
    #[serde(skip)]
    pub recording_path: Option<String>,
}

/// A site's stored IDM calibration: the posterior means the IDM baseline uses there and how
/// well the sampler mixed.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct SiteIdm {
    /// Posterior means of (v0, s0, T, a, b): `v0_mps`, `s0_m`, `t_headway_s`, `a_mps2`, `b_mps2`.
    #[schema(value_type = Object)]
    pub posterior_mean: IdmParams,
    /// Posterior mean of the residual scale, metres.
    pub noise_sd_m: f64,
    /// Largest split R-hat over the sampled parameters (≈ 1 when the chains agree).
    pub max_r_hat: f64,
    /// Smallest multi-chain effective sample size over them.
    pub min_ess: f64,
    /// The job that ran it.
    pub job_id: String,
    /// When, seconds since the Unix epoch.
    pub calibrated_unix_s: i64,
}

impl SiteIdm {
    /// The summary of `calibration`, run by job `job_id` at `calibrated_unix_s`.
    pub fn new(calibration: &Calibration, job_id: &str, calibrated_unix_s: i64) -> SiteIdm {
        let params = &calibration.diagnostics.parameters;
        SiteIdm {
            posterior_mean: calibration.posterior_mean,
            noise_sd_m: calibration.noise_sd_m,
            max_r_hat: params.iter().map(|p| p.r_hat).fold(f64::NAN, f64::max),
            min_ess: params.iter().map(|p| p.ess).fold(f64::NAN, f64::min),
            job_id: job_id.to_string(),
            calibrated_unix_s,
        }
    }
}

/// Stored validation metrics of one checkpoint at one site and horizon.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Evaluation {
    /// The checkpoint.
    pub checkpoint_id: String,
    /// The site.
    pub site_id: String,
    /// Horizon, steps at 10 Hz.
    pub horizon_steps: u32,
    /// Metric name → value (`nll`, `min_ade_m`, `min_fde_m`, ...).
    pub metrics: BTreeMap<String, f64>,
    /// Validation windows behind the metrics.
    pub windows: u64,
    /// `checkpoint_meta` (the checkpoint's own validation) or `evaluate_job`.
    pub source: String,
    /// When, seconds since the Unix epoch.
    pub evaluated_unix_s: i64,
}

/// What [`Registry::import_shipped`] did.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct ImportReport {
    /// Checkpoints newly registered.
    pub checkpoints: Vec<String>,
    /// Sites newly registered.
    pub sites: Vec<String>,
}

/// The registry: a database, an object store and this replica's data directory.
#[derive(Debug, Clone)]
pub struct Registry {
    db: Db,
    blobs: BlobStore,
    dir: PathBuf,
}

/// Sites with their IDM calibration (`site_from_row`'s columns), as a literal for `concat!`.
macro_rules! site_select {
    () => {
        "SELECT s.*, c.calibration_json AS idm_json, c.job_id AS idm_job_id, c.calibrated_unix_s AS idm_unix_s
         FROM sites s LEFT JOIN idm_calibrations c ON c.site_id = s.id"
    };
}

/// Checks an identifier used in file names and URLs: 1–64 characters of `A-Za-z0-9_.-`, not
/// starting with a dot.
pub fn valid_id(id: &str) -> bool {
    (1..=64).contains(&id.len()) && !id.starts_with('.') && id.bytes().all(|b| b.is_ascii_alphanumeric() || matches!(b, b'_' | b'-' | b'.'))
}

impl Registry {
    /// Opens (creating if needed) the registry under `dir` with the defaults: SQLite in
    /// `dir/registry.db`, objects in `dir`.
    pub async fn open(dir: &Path) -> Result<Registry, RegistryError> {
        Registry::connect(dir, None, None).await
    }

    /// Opens the registry on `database_url` (default: SQLite in `dir/registry.db`) and the
    /// object store at `object_store_url` (default: `dir`), with `dir` as this replica's data
    /// directory; applies pending migrations and records the hash of any checkpoint registered
    /// before hashes were.
    pub async fn connect(dir: &Path, database_url: Option<&str>, object_store_url: Option<&str>) -> Result<Registry, RegistryError> {
        std::fs::create_dir_all(dir).map_err(|e| io_err(dir, e))?;
        let default_url = format!("sqlite://{}", dir.join("registry.db").display());
        let db = Db::connect(database_url.unwrap_or(&default_url)).await?;
        let blobs = BlobStore::open(object_store_url, dir)?;
        let registry = Registry { db, blobs, dir: dir.to_path_buf() };
        registry.hash_legacy_checkpoints().await?;
        registry.register_physics().await?;
        Ok(registry)
    }

    /// The data directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Whether the database and the object store answer.
    pub async fn ping(&self) -> bool {
        sqlx::query("SELECT 1").execute(&self.db.pool).await.is_ok() && self.blobs.ping().await
    }

    /// The database pool (for the job store).
    pub(crate) fn pool(&self) -> &AnyPool {
        &self.db.pool
    }

    /// Which database the registry is on.
    pub fn backend(&self) -> Backend {
        self.db.backend
    }

    /// The object store.
    pub fn blobs(&self) -> &BlobStore {
        &self.blobs
    }

    async fn hash_legacy_checkpoints(&self) -> Result<(), RegistryError> {
        let rows = sqlx::query("SELECT id, base_path FROM checkpoints WHERE weights_sha256 IS NULL").fetch_all(self.pool()).await?;
        for row in &rows {
            let (id, base): (String, String) = (row.get("id"), row.get("base_path"));
            let sha = store::sha256_hex(&self.blobs.get(&format!("{base}.safetensors")).await?);
            sqlx::query("UPDATE checkpoints SET weights_sha256 = $1 WHERE id = $2").bind(&sha).bind(&id).execute(self.pool()).await?;
            tracing::info!(checkpoint = %id, sha256 = %sha, "recorded the weights hash of a checkpoint registered before hashes were");
        }
        Ok(())
    }

    // ------------------------------------------------------------------ import

    /// Registers every checkpoint (`<name>.safetensors` + `<name>.json`) and site geometry
    /// (`sites/<id>.json`) of a shipped models directory that is not registered yet. A missing
    /// directory imports nothing.
    pub async fn import_shipped(&self, models: &Path) -> Result<ImportReport, RegistryError> {
        let mut report = ImportReport::default();
        let sites_dir = models.join("sites");
        for path in sorted_files(&sites_dir, "json")? {
            let bytes = std::fs::read(&path).map_err(|e| io_err(&path, e))?;
            let geometry = SiteGeometry::from_json(&bytes).map_err(|e| RegistryError::Corrupt(format!("{}: {e}", path.display())))?;
            if self.site(&geometry.site_id).await?.is_none() {
                self.put_site_geometry(&geometry, "shipped").await?;
                report.sites.push(geometry.site_id.clone());
            }
        }
        for json in sorted_files(models, "json")? {
            let Some(name) = json.file_stem().and_then(|s| s.to_str()).map(str::to_string) else { continue };
            let weights = json.with_extension("safetensors");
            if !weights.exists() || self.checkpoint(&name).await?.is_some() {
                continue;
            }
            let meta: CheckpointMeta = serde_json::from_slice(&std::fs::read(&json).map_err(|e| io_err(&json, e))?)
                .map_err(|e| RegistryError::Corrupt(format!("{}: {e}", json.display())))?;
            let weights_bytes = std::fs::read(&weights).map_err(|e| io_err(&weights, e))?;
            match self.add_checkpoint(&name, &weights_bytes, &meta).await {
                Ok(_) => report.checkpoints.push(name),
                // Another replica starting at the same time registered it first.
                Err(RegistryError::Exists(_)) => {}
                Err(e) => return Err(e),
            }
        }
        Ok(report)
    }

    // ------------------------------------------------------------------ checkpoints

    /// Registers checkpoint `id`: writes its two objects (weights first) under
    /// `checkpoints/<id>/<sha256 of the weights>`, then its row with that hash, and records its own
    /// validation metrics as evaluations of the sites they were measured at. Refuses an id that
    /// exists: checkpoints are immutable.
    pub async fn add_checkpoint(&self, id: &str, weights: &[u8], meta: &CheckpointMeta) -> Result<CheckpointRecord, RegistryError> {
        if !valid_id(id) {
            return Err(RegistryError::Corrupt(format!("checkpoint id {id:?} is not a valid identifier")));
        }
        let extra: CheckpointExtra =
            serde_json::from_value(meta.extra.clone()).map_err(|e| RegistryError::Corrupt(format!("checkpoint {id}: extra: {e}")))?;
        let regime = extra.regime.ok_or_else(|| RegistryError::Corrupt(format!("checkpoint {id}: extra.regime is missing")))?;
        if self.checkpoint(id).await?.is_some() {
            return Err(RegistryError::Exists(id.to_string()));
        }
        let sha = store::sha256_hex(weights);
        let base = format!("checkpoints/{id}/{sha}");
        self.blobs.put(&format!("{base}.safetensors"), weights.to_vec()).await?;
        let meta_text = serde_json::to_string_pretty(meta).map_err(|e| RegistryError::Corrupt(e.to_string()))?;
        self.blobs.put(&format!("{base}.json"), meta_text.clone().into_bytes()).await?;
        let mut tx = self.db.pool.begin().await?;
        let inserted = sqlx::query(
            "INSERT INTO checkpoints (id, preset, regime, target_site, meta_json, base_path, created_unix_s, weights_sha256)
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8) ON CONFLICT (id) DO NOTHING",
        )
        .bind(id)
        .bind(&meta.preset)
        .bind(regime.as_str())
        .bind(&extra.target_site)
        .bind(&meta_text)
        .bind(&base)
        .bind(meta.created_unix_s as i64)
        .bind(&sha)
        .execute(&mut *tx)
        .await?;
        if inserted.rows_affected() == 0 {
            return Err(RegistryError::Exists(id.to_string()));
        }
        let own = extra.target_site.iter().flat_map(|site| {
            let windows = extra.window_counts.get(site).copied().unwrap_or(0);
            extra.val_metrics.iter().map(move |(h, m)| (site.as_str(), h, m, windows))
        });
        let per_site = extra.site_val_metrics.iter().flat_map(|(site, hs)| hs.iter().map(move |(h, m)| (site.as_str(), h, m, 0)));
        let evaluations: Vec<Evaluation> = own
            .chain(per_site)
            .filter_map(|(site, horizon, metrics, windows)| meta_evaluation(id, site, horizon, metrics, windows))
            .collect();
        for evaluation in &evaluations {
            insert_evaluation(&mut *tx, evaluation).await?;
        }
        tx.commit().await?;
        self.checkpoint(id).await?.ok_or_else(|| RegistryError::Corrupt(format!("checkpoint {id} vanished")))
    }

    /// Every checkpoint, oldest first.
    pub async fn checkpoints(&self) -> Result<Vec<CheckpointRecord>, RegistryError> {
        let rows = sqlx::query("SELECT id, regime, meta_json, base_path, weights_sha256 FROM checkpoints ORDER BY created_unix_s, id")
            .fetch_all(self.pool())
            .await?;
        rows.iter().map(checkpoint_from_row).collect()
    }

    /// Checkpoint `id`.
    pub async fn checkpoint(&self, id: &str) -> Result<Option<CheckpointRecord>, RegistryError> {
        let row = sqlx::query("SELECT id, regime, meta_json, base_path, weights_sha256 FROM checkpoints WHERE id = $1")
            .bind(id)
            .fetch_optional(self.pool())
            .await?;
        row.as_ref().map(checkpoint_from_row).transpose()
    }

    /// Local files of checkpoint `record` to load (their path without extension): the weights
    /// verified against the registered SHA-256 (fetched into this replica's cache from a remote
    /// store), the metadata written from the database beside them. A corrupted object is refused.
    pub async fn checkpoint_files(&self, record: &CheckpointRecord) -> Result<PathBuf, RegistryError> {
        if record.regime == Regime::Physics {
            return Err(RegistryError::Corrupt(format!("{} is a physics candidate: it has no weights", record.id)));
        }
        let weights = self.blobs.verified_file(&format!("{}.safetensors", record.base_path), &record.weights_sha256).await?;
        let json = weights.with_extension("json");
        if !json.exists() {
            let text = serde_json::to_string_pretty(&record.meta).map_err(|e| RegistryError::Corrupt(e.to_string()))?;
            write_file_atomically(&json, text.as_bytes())?;
        }
        Ok(weights.with_extension(""))
    }

    // ------------------------------------------------------------------ sites

    /// Registers or replaces the geometry of site `geometry.site_id` (status ready).
    pub async fn put_site_geometry(&self, geometry: &SiteGeometry, source: &str) -> Result<(), RegistryError> {
        let json = serde_json::to_string(geometry).map_err(|e| RegistryError::Corrupt(e.to_string()))?;
        let now = now_unix_s();
        sqlx::query(
            "INSERT INTO sites (id, status, geometry_json, source, created_unix_s, updated_unix_s) VALUES ($1, 'ready', $2, $3, $4, $5)
             ON CONFLICT(id) DO UPDATE SET status = 'ready', geometry_json = excluded.geometry_json,
             source = excluded.source, error = NULL, updated_unix_s = excluded.updated_unix_s",
        )
        .bind(&geometry.site_id)
        .bind(json)
        .bind(source)
        .bind(now)
        .bind(now)
        .execute(self.pool())
        .await?;
        Ok(())
    }

    /// Registers the new site `geometry.site_id` as ready with its geometry and WGS84 origin (a
    /// map or an uploaded geometry). Returns false, storing nothing, when the site exists.
    pub async fn add_ready_site(&self, geometry: &SiteGeometry, origin: Option<GeoOrigin>, source: &str) -> Result<bool, RegistryError> {
        let json = serde_json::to_string(geometry).map_err(|e| RegistryError::Corrupt(e.to_string()))?;
        let now = now_unix_s();
        let inserted = sqlx::query(
            "INSERT INTO sites (id, status, geometry_json, source, origin_lat_deg, origin_lon_deg, created_unix_s, updated_unix_s)
             VALUES ($1, 'ready', $2, $3, $4, $5, $6, $7) ON CONFLICT(id) DO NOTHING",
        )
        .bind(&geometry.site_id)
        .bind(json)
        .bind(source)
        .bind(origin.map(|o| o.lat_deg))
        .bind(origin.map(|o| o.lon_deg))
        .bind(now)
        .bind(now)
        .execute(self.pool())
        .await?;
        Ok(inserted.rows_affected() == 1)
    }

    /// Registers site `recording.site_id` as inducing: stores its recording (atomically) for the
    /// induction job. Returns false, storing nothing, when the site exists.
    pub async fn add_inducing_site(&self, recording: &Recording) -> Result<bool, RegistryError> {
        let key = format!("recordings/{}.json", recording.site_id);
        let now = now_unix_s();
        let inserted = sqlx::query(
            "INSERT INTO sites (id, status, source, recording_path, created_unix_s, updated_unix_s) VALUES ($1, 'inducing', 'induced', $2, $3, $4)
             ON CONFLICT(id) DO NOTHING",
        )
        .bind(&recording.site_id)
        .bind(&key)
        .bind(now)
        .bind(now)
        .execute(self.pool())
        .await?
        .rows_affected()
            == 1;
        if inserted && let Err(e) = self.blobs.put_streamed(&key, |w| crate::data::json::write_json(recording, w)).await {
            sqlx::query("DELETE FROM sites WHERE id = $1").bind(&recording.site_id).execute(self.pool()).await?;
            return Err(e);
        }
        Ok(inserted)
    }

    /// Stores `recording` as the tracks of site `recording.site_id`, registered from a map
    /// without tracks, and its geometry refined by them ([`refine::confirm_movements`]). Returns
    /// false, storing nothing, when the site is not a map site or already has tracks.
    pub async fn attach_map_tracks(&self, recording: &Recording, geometry: &SiteGeometry) -> Result<bool, RegistryError> {
        let key = format!("recordings/{}.json", recording.site_id);
        // Claim the site first, so that of two concurrent uploads only one writes the recording.
        let claimed = sqlx::query("UPDATE sites SET recording_path = $1 WHERE id = $2 AND source = 'map' AND recording_path IS NULL")
            .bind(&key)
            .bind(&recording.site_id)
            .execute(self.pool())
            .await?
            .rows_affected()
            == 1;
        if !claimed {
            return Ok(false);
        }
        if let Err(e) = self.blobs.put_streamed(&key, |w| crate::data::json::write_json(recording, w)).await {
            sqlx::query("UPDATE sites SET recording_path = NULL WHERE id = $1").bind(&recording.site_id).execute(self.pool()).await?;
            return Err(e);
        }
        self.put_site_geometry(geometry, "map").await?;
        Ok(true)
    }

    /// Records the WGS84 origin of site `id`'s frame (kept when tracks later refine its geometry).
    pub async fn set_site_origin(&self, id: &str, origin: GeoOrigin) -> Result<(), RegistryError> {
        sqlx::query("UPDATE sites SET origin_lat_deg = $1, origin_lon_deg = $2 WHERE id = $3")
            .bind(origin.lat_deg)
            .bind(origin.lon_deg)
            .bind(id)
            .execute(self.pool())
            .await?;
        Ok(())
    }

    /// Marks site `id`'s induction as failed with `error`.
    pub async fn fail_site(&self, id: &str, error: &str) -> Result<(), RegistryError> {
        sqlx::query("UPDATE sites SET status = 'failed', error = $1, updated_unix_s = $2 WHERE id = $3")
            .bind(error)
            .bind(now_unix_s())
            .bind(id)
            .execute(self.pool())
            .await?;
        Ok(())
    }

    /// The recording site `id` was registered with, if it has one (from the object store).
    pub async fn site_recording(&self, site: &SiteRecord) -> Result<Option<Recording>, RegistryError> {
        let Some(key) = &site.recording_path else { return Ok(None) };
        let path = self.blobs.file(key).await?;
        let source = key.clone();
        tokio::task::spawn_blocking(move || {
            let file = std::fs::File::open(&path).map_err(|e| crate::data::ImportError::unreadable(&source, e))?;
            crate::data::json::from_json_reader(&source, std::io::BufReader::with_capacity(1 << 16, file))
        })
        .await
        .map_err(|e| RegistryError::Corrupt(e.to_string()))?
        .map(Some)
        .map_err(|e| RegistryError::Corrupt(e.to_string()))
    }

    /// Every site, by id.
    pub async fn sites(&self) -> Result<Vec<SiteRecord>, RegistryError> {
        let rows = sqlx::query(concat!(site_select!(), " ORDER BY s.id")).fetch_all(self.pool()).await?;
        rows.iter().map(site_from_row).collect()
    }

    /// Site `id`.
    pub async fn site(&self, id: &str) -> Result<Option<SiteRecord>, RegistryError> {
        let row = sqlx::query(concat!(site_select!(), " WHERE s.id = $1")).bind(id).fetch_optional(self.pool()).await?;
        row.as_ref().map(site_from_row).transpose()
    }

    /// Stores (replacing) site `calibration.site_id`'s IDM calibration, run by job `job_id`;
    /// returns its summary.
    pub async fn put_idm_calibration(&self, calibration: &Calibration, job_id: &str) -> Result<SiteIdm, RegistryError> {
        let json = serde_json::to_string(calibration).map_err(|e| RegistryError::Corrupt(e.to_string()))?;
        let now = now_unix_s();
        sqlx::query(
            "INSERT INTO idm_calibrations (site_id, calibration_json, job_id, calibrated_unix_s) VALUES ($1, $2, $3, $4)
             ON CONFLICT(site_id) DO UPDATE SET calibration_json = excluded.calibration_json, job_id = excluded.job_id,
             calibrated_unix_s = excluded.calibrated_unix_s",
        )
        .bind(&calibration.site_id)
        .bind(json)
        .bind(job_id)
        .bind(now)
        .execute(self.pool())
        .await?;
        Ok(SiteIdm::new(calibration, job_id, now))
    }

    // ------------------------------------------------------------------ evaluations

    /// Stores (replacing) an evaluation.
    pub async fn put_evaluation(&self, evaluation: &Evaluation) -> Result<(), RegistryError> {
        insert_evaluation(self.pool(), evaluation).await
    }

    /// Every evaluation at `site`.
    pub async fn evaluations(&self, site: &str) -> Result<Vec<Evaluation>, RegistryError> {
        let rows = sqlx::query("SELECT * FROM evaluations WHERE site_id = $1 ORDER BY checkpoint_id, horizon_steps")
            .bind(site)
            .fetch_all(self.pool())
            .await?;
        rows.iter()
            .map(|r| {
                Ok(Evaluation {
                    checkpoint_id: r.get("checkpoint_id"),
                    site_id: r.get("site_id"),
                    horizon_steps: r.get::<i64, _>("horizon_steps") as u32,
                    metrics: serde_json::from_str(r.get("metrics_json")).map_err(|e| RegistryError::Corrupt(e.to_string()))?,
                    windows: r.get::<i64, _>("windows") as u64,
                    source: r.get("source"),
                    evaluated_unix_s: r.get("evaluated_unix_s"),
                })
            })
            .collect()
    }

    // ------------------------------------------------------------------ routing

    /// Stores a routing decision.
    pub async fn put_decision(&self, decision: &Decision) -> Result<(), RegistryError> {
        let evidence = serde_json::to_string(&decision.candidates).map_err(|e| RegistryError::Corrupt(e.to_string()))?;
        sqlx::query(
            "INSERT INTO routing_decisions (site_id, horizon_steps, checkpoint_id, objective, reason, domain_flag, evidence_json, decided_unix_s,
               basis, live_min_outcomes)
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10)",
        )
        .bind(&decision.site_id)
        .bind(decision.horizon_steps as i64)
        .bind(&decision.checkpoint_id)
        .bind(decision.objective.as_str())
        .bind(&decision.reason)
        .bind(i64::from(decision.domain_flag))
        .bind(evidence)
        .bind(decision.decided_unix_s)
        .bind(decision.basis.as_str())
        .bind(decision.live_min_outcomes as i64)
        .execute(self.pool())
        .await?;
        Ok(())
    }

    /// The latest stored decision of `site` per horizon.
    pub async fn decisions(&self, site: &str) -> Result<Vec<Decision>, RegistryError> {
        let rows = sqlx::query(
            "SELECT d.* FROM routing_decisions d JOIN
               (SELECT horizon_steps, MAX(id) AS id FROM routing_decisions WHERE site_id = $1 GROUP BY horizon_steps) latest
             ON d.id = latest.id ORDER BY d.horizon_steps",
        )
        .bind(site)
        .fetch_all(self.pool())
        .await?;
        rows.iter()
            .map(|r| {
                Ok(Decision::with_residual(Decision {
                    site_id: r.get("site_id"),
                    horizon_steps: r.get::<i64, _>("horizon_steps") as u32,
                    checkpoint_id: r.get("checkpoint_id"),
                    objective: r.get::<String, _>("objective").parse().map_err(RegistryError::Corrupt)?,
                    basis: r.get::<String, _>("basis").parse().map_err(RegistryError::Corrupt)?,
                    live_min_outcomes: r.get::<i64, _>("live_min_outcomes") as u64,
                    reason: r.get("reason"),
                    domain_flag: r.get::<i64, _>("domain_flag") != 0,
                    residual: None,
                    candidates: serde_json::from_str(r.get("evidence_json")).map_err(|e| RegistryError::Corrupt(e.to_string()))?,
                    decided_unix_s: r.get("decided_unix_s"),
                }))
            })
            .collect()
    }

    /// Recomputes `site`'s routing at every horizon of `policy` from the registered checkpoints
    /// (the physics candidates among them, IDM only where the site's calibration kept posterior
    /// draws) and stored evaluations, stores the decisions and returns them.
    pub async fn reroute(&self, site: &str, policy: &RoutingPolicy) -> Result<Vec<Decision>, RegistryError> {
        let mut out = Vec::new();
        for &h in &policy.horizons_steps {
            if let Some(decision) = self.decide(site, h, policy).await? {
                self.put_decision(&decision).await?;
                out.push(decision);
            }
        }
        Ok(out)
    }

    /// Decides `site` at `horizon_steps` on its validation and live evidence, without storing.
    async fn decide(&self, site: &str, horizon_steps: u32, policy: &RoutingPolicy) -> Result<Option<Decision>, RegistryError> {
        let checkpoints = self.checkpoints().await?;
        let mut evaluations = self.evaluations(site).await?;
        evaluations.extend(self.live_evaluations(site).await?);
        let idm = self.idm_calibration(site).await?.is_some_and(|c| !c.posterior_draws.is_empty());
        Ok(routing::decide(site, horizon_steps, &checkpoints, &evaluations, idm, policy, now_unix_s()))
    }

    /// Re-decides `site` at `horizon_steps` after new live evidence: a decision that keeps the
    /// serving checkpoint and basis refreshes the latest stored one in place (its evidence and
    /// reason), a changed one is stored as new, so the history holds changes, not every outcome.
    /// Returns the decision and whether it changed.
    pub async fn reroute_on_live(
        &self,
        site: &str,
        horizon_steps: u32,
        policy: &RoutingPolicy,
    ) -> Result<Option<(Decision, bool)>, RegistryError> {
        let Some(decision) = self.decide(site, horizon_steps, policy).await? else { return Ok(None) };
        let latest = self.decisions(site).await?.into_iter().find(|d| d.horizon_steps == horizon_steps);
        let same = latest.as_ref().is_some_and(|l| l.checkpoint_id == decision.checkpoint_id && l.basis == decision.basis);
        if same {
            let evidence = serde_json::to_string(&decision.candidates).map_err(|e| RegistryError::Corrupt(e.to_string()))?;
            sqlx::query(
                "UPDATE routing_decisions SET reason = $1, domain_flag = $2, evidence_json = $3, decided_unix_s = $4, live_min_outcomes = $5
                 WHERE id = (SELECT MAX(id) FROM routing_decisions WHERE site_id = $6 AND horizon_steps = $7)",
            )
            .bind(&decision.reason)
            .bind(i64::from(decision.domain_flag))
            .bind(evidence)
            .bind(decision.decided_unix_s)
            .bind(decision.live_min_outcomes as i64)
            .bind(site)
            .bind(horizon_steps as i64)
            .execute(self.pool())
            .await?;
        } else {
            self.put_decision(&decision).await?;
        }
        Ok(Some((decision, !same)))
    }
}

async fn insert_evaluation<'e, E: sqlx::Executor<'e, Database = sqlx::Any>>(executor: E, e: &Evaluation) -> Result<(), RegistryError> {
    sqlx::query(
        "INSERT INTO evaluations (checkpoint_id, site_id, horizon_steps, metrics_json, windows, source, evaluated_unix_s)
         VALUES ($1, $2, $3, $4, $5, $6, $7)
         ON CONFLICT(checkpoint_id, site_id, horizon_steps) DO UPDATE SET metrics_json = excluded.metrics_json,
         windows = excluded.windows, source = excluded.source, evaluated_unix_s = excluded.evaluated_unix_s",
    )
    .bind(&e.checkpoint_id)
    .bind(&e.site_id)
    .bind(e.horizon_steps as i64)
    .bind(serde_json::to_string(&e.metrics).map_err(|e| RegistryError::Corrupt(e.to_string()))?)
    .bind(e.windows as i64)
    .bind(&e.source)
    .bind(e.evaluated_unix_s)
    .execute(executor)
    .await?;
    Ok(())
}

fn checkpoint_from_row(row: &AnyRow) -> Result<CheckpointRecord, RegistryError> {
    let id: String = row.get("id");
    if row.get::<String, _>("regime") == Regime::Physics.as_str() {
        let meta = serde_json::from_str(row.get("meta_json")).map_err(|e| RegistryError::Corrupt(format!("checkpoint {id}: {e}")))?;
        return Ok(physics::record(&id, meta));
    }
    let meta: CheckpointMeta =
        serde_json::from_str(row.get("meta_json")).map_err(|e| RegistryError::Corrupt(format!("checkpoint {id}: {e}")))?;
    let extra: CheckpointExtra =
        serde_json::from_value(meta.extra.clone()).map_err(|e| RegistryError::Corrupt(format!("checkpoint {id}: {e}")))?;
    Ok(CheckpointRecord {
        preset: meta.preset.clone(),
        regime: extra.regime.ok_or_else(|| RegistryError::Corrupt(format!("checkpoint {id}: no regime")))?,
        target_site: extra.target_site,
        source_sites: extra.source_sites,
        window_counts: extra.window_counts,
        val_nll: extra.val_nll,
        val_metrics: extra.val_metrics,
        code_version: meta.code_version.clone(),
        created_unix_s: meta.created_unix_s as i64,
        meta: serde_json::to_value(&meta).unwrap_or_default(),
        base_path: row.get("base_path"),
        weights_sha256: row
            .get::<Option<String>, _>("weights_sha256")
            .ok_or_else(|| RegistryError::Corrupt(format!("checkpoint {id}: no weights hash")))?,
        id,
    })
}

fn site_from_row(row: &AnyRow) -> Result<SiteRecord, RegistryError> {
    let id: String = row.get("id");
    let geometry = row
        .get::<Option<String>, _>("geometry_json")
        .map(|g| serde_json::from_str(&g).map_err(|e| RegistryError::Corrupt(format!("site {id}: {e}"))))
        .transpose()?;
    let idm = row
        .get::<Option<String>, _>("idm_json")
        .map(|c| {
            let calibration: Calibration =
                serde_json::from_str(&c).map_err(|e| RegistryError::Corrupt(format!("site {id}: IDM calibration: {e}")))?;
            Ok::<_, RegistryError>(SiteIdm::new(&calibration, &row.get::<String, _>("idm_job_id"), row.get("idm_unix_s")))
        })
        .transpose()?;
    let origin = match (row.get::<Option<f64>, _>("origin_lat_deg"), row.get::<Option<f64>, _>("origin_lon_deg")) {
        (Some(lat_deg), Some(lon_deg)) => Some(GeoOrigin { lat_deg, lon_deg }),
        _ => None,
    };
    let recording_path: Option<String> = row.get("recording_path");
    Ok(SiteRecord {
        has_recording: recording_path.is_some(),
        idm,
        origin,
        status: SiteStatus::parse(row.get("status"))?,
        source: row.get("source"),
        geometry,
        error: row.get("error"),
        created_unix_s: row.get("created_unix_s"),
        updated_unix_s: row.get("updated_unix_s"),
        recording_path,
        id,
    })
}

fn sorted_files(dir: &Path, ext: &str) -> Result<Vec<PathBuf>, RegistryError> {
    let Ok(entries) = std::fs::read_dir(dir) else { return Ok(Vec::new()) };
    let mut out: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && p.extension().and_then(|e| e.to_str()) == Some(ext))
        .collect();
    out.sort();
    Ok(out)
}

#[cfg(test)]
mod tests;
