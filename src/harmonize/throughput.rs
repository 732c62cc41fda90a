//! `phaseshift bench harmonize`: how many scene-steps one core tokenizes per second.

use std::time::Instant;

use serde::Serialize;

use super::map::SceneMap;
use super::{HarmonizeConfig, Harmonizer};
use crate::data::Recording;

/// The throughput of one site.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Throughput {
    /// Site id.
    pub site: String,
    /// Scene-steps tokenized (every vehicle sample of the recording with a known heading).
    pub scene_steps: usize,
    /// Wall time of the timed pass, seconds.
    pub seconds: f64,
    /// Scene-steps per second on one core.
    pub scene_steps_per_s: f64,
    /// Mean valid tokens per scene-step (neighbours + pedestrians + lane segments + stop lines).
    pub mean_tokens: f64,
}

/// Tokenizes every vehicle sample of `recording` once on the calling thread and times it
/// (index building is excluded: it happens once per recording, not per step).
pub fn measure(recording: &Recording, map: &SceneMap) -> Throughput {
    let harmonizer = Harmonizer::new(recording, map, HarmonizeConfig::default());
    let start = Instant::now();
    let (mut steps, mut tokens) = (0usize, 0usize);
    let mut t = super::SceneTokens::default();
    for (ti, track) in recording.tracks.iter().enumerate() {
        if !track.class.is_vehicle() {
            continue;
        }
        for si in 0..track.samples.len() {
            if harmonizer.tokens_into(ti, si, &mut t) {
                steps += 1;
                tokens += t.neighbor_mask.iter().filter(|m| **m).count()
                    + t.pedestrian_mask.iter().filter(|m| **m).count()
                    + t.lane_mask.iter().flatten().filter(|m| **m).count()
                    + t.stop_line_mask.iter().filter(|m| **m).count();
            }
        }
    }
    let seconds = start.elapsed().as_secs_f64();
    Throughput {
        site: recording.site_id.clone(),
        scene_steps: steps,
        seconds,
        scene_steps_per_s: steps as f64 / seconds.max(1e-9),
        mean_tokens: tokens as f64 / steps.max(1) as f64,
    }
}
