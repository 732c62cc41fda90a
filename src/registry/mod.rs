//! The persistent registry: sites, checkpoints, evaluations, routing decisions and jobs in a
//! database ([`db`]: embedded SQLite under the data directory by default, PostgreSQL for several
//! replicas), with checkpoint weights and registered recordings in an object store ([`blobs`]: the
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

pub mod admission;
pub mod blobs;
pub mod db;
pub mod jobs;
pub mod live;
pub mod physics;
pub mod refine;
pub mod routing;
pub mod work;

mod checkpoints;
mod decisions;
mod sites;

use std::path::{Path, PathBuf};

use serde::Serialize;
use sqlx::AnyPool;
use sqlx::Row;

use crate::checkpoint::CheckpointMeta;
use crate::geometry::SiteGeometry;

pub use blobs::BlobStore;
pub use checkpoints::{CheckpointExtra, CheckpointRecord};
pub use db::{Backend, Db};
pub use decisions::Evaluation;
pub use jobs::{JobKind, JobRecord, JobState};
pub use routing::{Candidate, Decision, Objective, RoutingPolicy};
pub use sites::{SiteIdm, SiteRecord, SiteStatus};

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

impl RegistryError {
    /// Whether the database does not answer (down, unreachable, pool exhausted): a retry, or
    /// another replica, may succeed.
    pub fn is_unavailable(&self) -> bool {
        matches!(self, RegistryError::Db(sqlx::Error::PoolTimedOut | sqlx::Error::PoolClosed | sqlx::Error::Io(_)))
    }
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
    crate::util::atomic::replace_with(path, write).map_err(|e| io_err(path, e))
}

/// The training regime a checkpoint came from: the training side's own enum.
pub use crate::train::regimes::Regime;

pub use crate::eval::SCENARIOS_METRIC;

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
            let sha = blobs::sha256_hex(&self.blobs.get(&format!("{base}.safetensors")).await?);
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
