//! A site prepared for training and evaluation: its recording partitioned chronologically, its
//! geometry (induced from the geometry-building interval, or uploaded), its scene map, and
//! tokenized windows drawn from each split.

use std::path::Path;

use anyhow::Context;
use rayon::prelude::*;

use crate::data::hints::{self, HintTolerance};
use crate::data::partition::{PartitionSpec, Partitions, Split, partition};
use crate::data::repair::HintSummary;
use crate::data::windows::{BalancedPool, HISTORY_STEPS, Window, eligible_windows};
use crate::data::{Recording, store};
use crate::geometry::{InduceConfig, SiteGeometry, induce};
use crate::harmonize::map::SceneMap;
use crate::harmonize::{HarmonizeConfig, Harmonizer, Pose, SceneTokens};

/// One site: partitions, geometry and map.
pub struct SiteData {
    /// The site id.
    pub site_id: String,
    /// Geometry, train, validation and test parts.
    pub parts: Partitions,
    /// The site geometry the map is built from.
    pub geometry: SiteGeometry,
    /// The harmonizer's map.
    pub map: SceneMap,
    /// The harmonizer's radii and scales.
    pub harmonize: HarmonizeConfig,
}

impl SiteData {
    /// Partitions `recording` with the default 15 % geometry + 80/10/10 split and builds the map
    /// from `geometry`, or, when `None`, from geometry induced on everything before the
    /// validation split (the geometry-building interval and the training split).
    ///
    /// Induction reads trajectories only, never a window's future, and nothing at or after the
    /// validation split's start, so no scored window informs the map. The geometry-building
    /// interval alone is 4.5 minutes of a 30-minute recording: at three 5-leg sites of the
    /// randomized benchmark it associated 23–60 % of the stop lines with the right signal group,
    /// so a model trained there saw red stop lines that vehicles crossed.
    pub fn new(recording: &Recording, geometry: Option<SiteGeometry>) -> SiteData {
        let parts = partition(recording, &PartitionSpec::default());
        let geometry = geometry.unwrap_or_else(|| induce(&before_validation(recording, &parts), &InduceConfig::default()));
        let harmonize = HarmonizeConfig::default();
        let map = SceneMap::from_geometry(&geometry, harmonize.map_radius_m);
        SiteData { site_id: recording.site_id.clone(), parts, geometry, map, harmonize }
    }

    /// Reads a recording directory (`tracks.parquet` + `recording.json`) and prepares it. Its
    /// speed and heading fields are checked against its positions first, as the service checks
    /// a registered recording's ([`hints::check_tracks`]): a field that disagrees is dropped from
    /// its track and re-derived from positions, so no training or evaluation run sees a hint the
    /// service would not trust.
    pub fn load(dir: &Path) -> anyhow::Result<SiteData> {
        let mut recording = store::read_dir(dir).with_context(|| format!("reading {}", dir.display()))?;
        let check = hints::check_tracks(&mut recording.tracks, &HintTolerance::default());
        if !check.verdicts.is_empty() {
            let hints = HintSummary::of(&check);
            tracing::info!(
                site = %recording.site_id,
                tracks_checked = hints.tracks_checked,
                speed_rederived = hints.speed_rederived,
                heading_rederived = hints.heading_rederived,
                median_speed_ratio = hints.median_speed_ratio,
                "hints that disagree with the positions dropped"
            );
        }
        Ok(SiteData::new(&recording, None))
    }

    /// The recording of one split.
    pub fn recording(&self, split: Split) -> &Recording {
        &self.parts.get(split).recording
    }

    /// A harmonizer over one split's recording.
    pub fn harmonizer(&self, split: Split) -> Harmonizer<'_> {
        Harmonizer::new(self.recording(split), &self.map, self.harmonize)
    }

    /// The balanced pool of `split`'s windows with `future_steps` valid future steps, permuted
    /// with this site's seed under `global_seed`.
    pub fn pool(&self, split: Split, future_steps: usize, global_seed: u64) -> BalancedPool {
        BalancedPool::new(&self.site_id, eligible_windows(self.recording(split), future_steps), global_seed)
    }
}

/// `recording` before `parts`' validation split: the geometry-building interval and the
/// training split (a track running into the validation split cut at its start). What
/// [`SiteData::new`] induces a site's geometry from.
pub fn before_validation(recording: &Recording, parts: &Partitions) -> Recording {
    let validation_start_s = parts.get(Split::Validation).interval.start_s;
    let mut before = recording.clone().window(f64::NEG_INFINITY, validation_start_s);
    for track in &mut before.tracks {
        track.samples.retain(|s| s.t_s < validation_start_s);
    }
    before.tracks.retain(|t| !t.samples.is_empty());
    before
}

/// Reads every site directory under `dir` (those holding a recording), sorted by site id;
/// `only` restricts the set.
pub fn load_sites(dir: &Path, only: Option<&[String]>) -> anyhow::Result<Vec<SiteData>> {
    let mut dirs = Vec::new();
    for entry in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let path = entry?.path();
        let Some(name) = path.file_name().and_then(|n| n.to_str()).map(str::to_string) else { continue };
        if path.join(store::META_FILE).exists() && only.is_none_or(|o| o.contains(&name)) {
            dirs.push(path);
        }
    }
    dirs.sort();
    if dirs.is_empty() {
        anyhow::bail!("no site recordings under {}", dir.display());
    }
    dirs.par_iter().map(|d| SiteData::load(d)).collect()
}

/// A window with its tokens and poses materialised: `HISTORY_STEPS + future` poses and one
/// fewer tokens (the last pose is only a target).
#[derive(Debug, Clone)]
pub struct TokenWindow {
    /// The window in its split's recording.
    pub window: Window,
    /// Tokens of every step but the last.
    pub tokens: Vec<SceneTokens>,
    /// The ego's pose at every step, site frame.
    pub poses: Vec<Pose>,
}

impl TokenWindow {
    /// Tokens and poses of the observed history only (a rollout's starting point).
    pub fn history(&self) -> (&[SceneTokens], &[Pose]) {
        (&self.tokens[..HISTORY_STEPS], &self.poses[..HISTORY_STEPS])
    }
}

/// Tokenizes `windows` of `harmonizer`'s recording with `future_steps` future steps, in
/// parallel; a window with an unknown ego heading anywhere is skipped (no frame can be built),
/// so the result may be shorter than the input.
pub fn tokenize(harmonizer: &Harmonizer<'_>, windows: &[Window], future_steps: usize) -> Vec<TokenWindow> {
    let len = HISTORY_STEPS + future_steps;
    windows
        .par_iter()
        .filter_map(|w| {
            let first = w.history().start;
            let track = w.track as usize;
            let poses: Option<Vec<Pose>> = (first..first + len).map(|s| harmonizer.pose(track, s)).collect();
            let tokens: Option<Vec<SceneTokens>> = (first..first + len - 1).map(|s| harmonizer.tokens(track, s)).collect();
            Some(TokenWindow { window: *w, tokens: tokens?, poses: poses? })
        })
        .collect()
}

/// The first `n` windows of `pool` that tokenize, in pool order (so draws stay nested: a
/// smaller draw is a prefix of a larger one).
pub fn draw_tokenized(harmonizer: &Harmonizer<'_>, pool: &BalancedPool, n: usize, future_steps: usize) -> Vec<TokenWindow> {
    let mut out = Vec::with_capacity(n);
    let all = pool.draw(pool.len()).expect("a pool can always give its whole length");
    let mut cursor = 0;
    while out.len() < n && cursor < all.len() {
        let need = n - out.len();
        // Over-ask a little: a few windows fail for unknown headings.
        let chunk = &all[cursor..(cursor + need + need / 8 + 8).min(all.len())];
        cursor += chunk.len();
        let mut got = tokenize(harmonizer, chunk, future_steps);
        got.truncate(need);
        out.extend(got);
    }
    out
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::data::{AgentClass, DT_S, Sample, Track};

    /// A car entering at `t0_s` and driving 8 s at 8 m/s along +y, stating the speed
    /// `stated_mps`, its x wobbling by up to `wobble_m` (a sensing noise's stand-in).
    pub(crate) fn car(id: &str, t0_s: f64, stated_mps: Option<f64>, wobble_m: f64) -> Track {
        let samples = (0..80)
            .map(|k| Sample {
                t_s: t0_s + k as f64 * DT_S,
                x_m: wobble_m * (k as f64 * 0.7).sin(),
                y_m: 0.8 * k as f64,
                heading_rad: None,
                speed_mps: stated_mps,
            })
            .collect();
        Track { id: id.into(), class: AgentClass::Car, samples }
    }

    #[test]
    fn a_stored_speed_field_that_disagrees_with_the_positions_is_not_trained_on() {
        let recording = Recording {
            site_id: "hints".into(),
            // Every 10 s a car (one in two stating 1.8 × its speed), so each split holds both kinds.
            tracks: (0..40)
                .map(|i| {
                    if i % 2 == 0 {
                        car(&format!("scaled-{i}"), 10.0 * i as f64, Some(8.0 * 1.8), 0.0)
                    } else {
                        car(&format!("honest-{i}"), 10.0 * i as f64, Some(8.0), 0.0)
                    }
                })
                .collect(),
            signals: Vec::new(),
            signal_mapping: Default::default(),
        };
        let dir = tempfile::tempdir().unwrap();
        store::write_dir(&recording, dir.path()).unwrap();
        let site = SiteData::load(dir.path()).unwrap();
        let mut seen = 0;
        for split in Split::ALL {
            for track in &site.recording(split).tracks {
                seen += 1;
                let want = if track.id.starts_with("scaled") { None } else { Some(8.0) };
                assert!(track.samples.iter().all(|s| s.speed_mps == want), "{} in {split:?}", track.id);
            }
        }
        assert!(seen >= 30, "most cars lie inside one split ({seen} kept)");
    }

    #[test]
    fn geometry_is_induced_from_everything_before_the_validation_split() {
        use crate::benchmark::fixture::four_leg;
        use crate::benchmark::geometry_check::check_site;
        let fx = four_leg(11, 12.0, 0.7, [3512.0, -1877.0], (3, 0), 2);
        let site = SiteData::new(&fx.recording, None);
        let geometry_interval_only = induce(site.recording(Split::Geometry), &InduceConfig::default());
        let check = check_site(&fx.recording, &site.geometry, &fx.truth);
        assert!(check.spurious.is_empty(), "{check:?}");
        let support = |g: &SiteGeometry| g.movements.iter().map(|m| m.support).sum::<usize>();
        // The training split is 4.5 times the geometry-building interval.
        assert!(
            support(&site.geometry) > 4 * support(&geometry_interval_only),
            "{} vs {}",
            support(&site.geometry),
            support(&geometry_interval_only)
        );
        let validation_start_s = site.parts.get(Split::Validation).interval.start_s;
        let late = before_validation(&fx.recording, &site.parts);
        assert!(late.tracks.iter().flat_map(|t| &t.samples).all(|s| s.t_s < validation_start_s));
    }
}
