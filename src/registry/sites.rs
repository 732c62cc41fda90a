//! Sites in the registry: status, record and IDM calibration, registration, origin and stored recording.

use serde::{Deserialize, Serialize};
use sqlx::Row;
use sqlx::any::AnyRow;
use utoipa::ToSchema;

use super::{Registry, RegistryError, now_unix_s};
use crate::baselines::calibrate::Calibration;
use crate::baselines::idm::IdmParams;
use crate::data::Recording;
use crate::geometry::SiteGeometry;
use crate::geometry::geo::GeoOrigin;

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

/// Sites with their IDM calibration (`site_from_row`'s columns), as a literal for `concat!`.
macro_rules! site_select {
    () => {
        "SELECT s.*, c.calibration_json AS idm_json, c.job_id AS idm_job_id, c.calibrated_unix_s AS idm_unix_s
         FROM sites s LEFT JOIN idm_calibrations c ON c.site_id = s.id"
    };
}

impl Registry {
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
    /// without tracks, and its geometry refined by them
    /// ([`refine::confirm_movements`](super::refine::confirm_movements)). Returns false, storing
    /// nothing, when the site is not a map site or already has tracks.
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
