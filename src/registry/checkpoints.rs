//! Checkpoints in the registry: the metadata contract, the record, registration and verified loading.

use std::collections::BTreeMap;
use std::path::PathBuf;

use serde::{Deserialize, Serialize};
use sqlx::Row;
use sqlx::any::AnyRow;
use utoipa::ToSchema;

use super::decisions::insert_evaluation;
use super::{Evaluation, Regime, Registry, RegistryError, SCENARIOS_METRIC, blobs, now_unix_s, physics, valid_id, write_file_atomically};
use crate::checkpoint::CheckpointMeta;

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

impl Registry {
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
        let sha = blobs::sha256_hex(weights);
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
