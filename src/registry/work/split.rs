//! The service's chronological split of a site's registered recording, and the validation
//! metrics that `evaluate` and `fine_tune` store for routing.
//!
//! The recording is split by [`partition`] with [`SERVICE_SPLIT`]: the first 80 % of its time
//! trains, the last 20 % validates, and a track crossing the boundary is dropped, so no
//! validation window overlaps a training one. There is no geometry interval (the site's geometry
//! is given or was induced already) and no test interval (the service reports no test figures).

use crate::data::Recording;
use crate::data::partition::{PartitionSpec, partition};
use crate::dataset::SiteData;
use crate::geometry::SiteGeometry;
use crate::harmonize::HarmonizeConfig;
use crate::harmonize::map::SceneMap;

/// Train on the first 80 % of a registered recording, validate on the last 20 %.
pub const SERVICE_SPLIT: PartitionSpec = PartitionSpec { geometry_fraction: 0.0, train: 0.8, validation: 0.2, test: 0.0 };

/// Seed of the validation scenarios, so that every checkpoint is scored on the same ones.
pub const SCENARIO_SEED: u64 = 0;

/// Validation scenarios per horizon scored by default (by `evaluate`, and for a fine-tuned
/// checkpoint's own `val_metrics`), so that both kinds of evidence rest on the same scenarios.
pub const DEFAULT_SCENARIOS: usize = 64;

/// `recording` split by [`SERVICE_SPLIT`] over `geometry`.
pub fn service_site(recording: &Recording, geometry: SiteGeometry) -> SiteData {
    let parts = partition(recording, &SERVICE_SPLIT);
    let harmonize = HarmonizeConfig::default();
    let map = SceneMap::from_geometry(&geometry, harmonize.map_radius_m);
    SiteData { site_id: recording.site_id.clone(), parts, geometry, map, harmonize }
}
