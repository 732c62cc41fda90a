//! The registry's database: one sqlx `Any` pool over embedded SQLite (the default: one process)
//! or PostgreSQL (several replicas sharing state and the job queue), chosen by URL, each with its
//! own migrations (`migrations/sqlite/`, `migrations/postgres/`). Queries are written once, with
//! `$N` placeholders, which both drivers accept.

use std::borrow::Cow;

use sqlx::AnyPool;
use sqlx::any::AnyPoolOptions;
use sqlx::migrate::{Migration, MigrationType, Migrator};
use sqlx::{Executor, SqlSafeStr};

use super::RegistryError;

/// Which database a URL names.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    /// Embedded SQLite file (`sqlite://path`): a single process.
    Sqlite,
    /// PostgreSQL server (`postgres://…`): any number of replicas.
    Postgres,
}

impl Backend {
    /// The backend of `url`, or why it is not supported.
    pub fn of_url(url: &str) -> Result<Backend, RegistryError> {
        if url.starts_with("sqlite:") {
            Ok(Backend::Sqlite)
        } else if url.starts_with("postgres://") || url.starts_with("postgresql://") {
            Ok(Backend::Postgres)
        } else {
            Err(RegistryError::Config(format!("--database-url {url:?}: use sqlite://PATH or postgres://USER@HOST/DB")))
        }
    }

    /// The clause that makes a claiming sub-select skip rows other transactions hold (SQLite
    /// serialises writers, so it needs none).
    pub fn skip_locked(self) -> &'static str {
        match self {
            Backend::Sqlite => "",
            Backend::Postgres => " FOR UPDATE SKIP LOCKED",
        }
    }

    fn migrator(self) -> Migrator {
        let migration = |version: i64, name: &'static str, sql: &'static str| {
            Migration::new(version, Cow::Borrowed(name), MigrationType::Simple, sql.into_sql_str(), false)
        };
        Migrator::with_migrations(match self {
            Backend::Sqlite => vec![
                migration(1, "registry", include_str!("../../migrations/sqlite/0001_registry.sql")),
                migration(2, "idm_calibrations", include_str!("../../migrations/sqlite/0002_idm_calibrations.sql")),
                migration(3, "leases_and_hashes", include_str!("../../migrations/sqlite/0003_leases_and_hashes.sql")),
                migration(4, "site_origin", include_str!("../../migrations/sqlite/0004_site_origin.sql")),
                migration(5, "live_outcomes", include_str!("../../migrations/sqlite/0005_live_outcomes.sql")),
            ],
            Backend::Postgres => vec![
                migration(1, "registry", include_str!("../../migrations/postgres/0001_registry.sql")),
                migration(2, "site_origin", include_str!("../../migrations/postgres/0002_site_origin.sql")),
                migration(3, "live_outcomes", include_str!("../../migrations/postgres/0003_live_outcomes.sql")),
            ],
        })
    }
}

/// A migrated pool and its backend.
#[derive(Debug, Clone)]
pub struct Db {
    /// The pool.
    pub pool: AnyPool,
    /// Which database it is.
    pub backend: Backend,
}

impl Db {
    /// Connects to `url` (an SQLite file is created if missing) and applies pending migrations.
    pub async fn connect(url: &str) -> Result<Db, RegistryError> {
        sqlx::any::install_default_drivers();
        let backend = Backend::of_url(url)?;
        let (url, max_connections) = match backend {
            // Create the file when missing unless the URL says otherwise.
            Backend::Sqlite if !url.contains("mode=") => (format!("{url}{}mode=rwc", if url.contains('?') { '&' } else { '?' }), 4),
            Backend::Sqlite => (url.to_string(), 4),
            Backend::Postgres => (url.to_string(), 8),
        };
        let pool = AnyPoolOptions::new()
            .max_connections(max_connections)
            // Fail a request fast (503 via the server) when the database is unreachable.
            .acquire_timeout(std::time::Duration::from_secs(5))
            .after_connect(move |conn, _| {
                Box::pin(async move {
                    if backend == Backend::Sqlite {
                        // Durable, concurrent-reader settings; foreign keys as the schema declares.
                        for pragma in [
                            "PRAGMA journal_mode = WAL",
                            "PRAGMA synchronous = FULL",
                            "PRAGMA foreign_keys = ON",
                            "PRAGMA busy_timeout = 5000",
                        ] {
                            conn.execute(pragma).await?;
                        }
                    }
                    Ok(())
                })
            })
            .connect(&url)
            .await?;
        backend.migrator().run(&pool).await?;
        Ok(Db { pool, backend })
    }
}
