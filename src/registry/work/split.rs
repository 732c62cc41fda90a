//! The service's chronological split of a site's registered recording, and the validation
//! metrics that `evaluate` and `fine_tune` store for routing.
//!
//! The recording is split by [`partition`] with [`SERVICE_SPLIT`]: the first 80 % of its time
//! trains, the last 20 % validates, and a track crossing the boundary is dropped, so no
//! validation window overlaps a training one. There is no geometry interval (the site's geometry
//! is given or was induced already) and no test interval (the service reports no test figures).

use std::collections::BTreeMap;

use crate::data::Recording;
use crate::data::partition::{PartitionSpec, Split, partition};
use crate::eval::{SAMPLES, ScenarioSet, evaluate_model, summarize};
use crate::geometry::SiteGeometry;
use crate::harmonize::HarmonizeConfig;
use crate::harmonize::map::SceneMap;
use crate::model::PhaseShift;
use crate::train::dataset::SiteData;

/// Train on the first 80 % of a registered recording, validate on the last 20 %.
pub const SERVICE_SPLIT: PartitionSpec = PartitionSpec { geometry_fraction: 0.0, train: 0.8, validation: 0.2, test: 0.0 };

/// Seed of the validation scenarios, so that every checkpoint is scored on the same ones.
pub const SCENARIO_SEED: u64 = 0;

/// Validation scenarios per horizon scored by default (by `evaluate`, and for a fine-tuned
/// checkpoint's own `val_metrics`), so that both kinds of evidence rest on the same scenarios.
pub const DEFAULT_SCENARIOS: usize = 64;

/// Scenarios per batched rollout.
const ROLLOUT_CHUNK: usize = 16;

/// `recording` split by [`SERVICE_SPLIT`] over `geometry`. The test slot holds the validation
/// part as well: [`crate::eval`] draws its scenarios from the test slot, and the service scores
/// checkpoints on validation.
pub fn service_site(recording: &Recording, geometry: SiteGeometry) -> SiteData {
    let mut parts = partition(recording, &SERVICE_SPLIT);
    parts.parts[3] = parts.get(Split::Validation).clone();
    let harmonize = HarmonizeConfig::default();
    let map = SceneMap::from_geometry(&geometry, harmonize.map_radius_m);
    SiteData { site_id: recording.site_id.clone(), parts, geometry, map, harmonize }
}

/// The paper's metrics of `model` on up to `max_windows` validation scenarios of `site` at
/// `horizon_steps` (minADE/minFDE over [`SAMPLES`] rollouts, the rollout NLL, top-1 and expected
/// ADE), keyed as routing reads them (`nll`, `min_ade_m`, `min_fde_m`, ...), with the scenario
/// count; `None` when the validation interval has no scenario at that horizon.
pub fn validation_metrics(
    model: &PhaseShift,
    site: &SiteData,
    horizon_steps: usize,
    max_windows: usize,
) -> candle_core::Result<Option<(BTreeMap<String, f64>, usize)>> {
    let set = ScenarioSet::draw(site, horizon_steps, max_windows, SCENARIO_SEED);
    if set.windows.is_empty() {
        return Ok(None);
    }
    let results = evaluate_model(model, &set, SAMPLES, SCENARIO_SEED, ROLLOUT_CHUNK)?;
    let cell = summarize(&results, None, SCENARIO_SEED);
    let mut metrics = BTreeMap::from([
        ("min_ade_m".to_string(), cell.min_ade),
        ("min_fde_m".to_string(), cell.min_fde),
        ("top1_ade_m".to_string(), cell.top1_ade),
        ("top1_fde_m".to_string(), cell.top1_fde),
        ("expected_ade_m".to_string(), cell.expected_ade),
    ]);
    if let Some(nll) = cell.nll {
        metrics.insert("nll".into(), nll);
    }
    Ok(Some((metrics, cell.scenarios)))
}
