//! `phaseshift bench harmonize`: how many scene-steps one core tokenizes per second, and a
//! digest of every token so that a change to the hot path can be shown to leave the tokens
//! bit-for-bit unchanged.

use std::time::Instant;

use serde::Serialize;

use crate::data::Recording;
use crate::harmonize::map::SceneMap;
use crate::harmonize::{HarmonizeConfig, Harmonizer, SceneTokens};

/// The throughput of one site.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Throughput {
    /// Site id.
    pub site: String,
    /// Scene-steps tokenized (every vehicle sample of the recording with a known heading).
    pub scene_steps: usize,
    /// Wall time of the timed pass, seconds.
    pub seconds: f64,
    /// Time the timed pass's thread spent on a core, seconds (Linux: from
    /// `/proc/thread-self/schedstat`; elsewhere the wall time). On a shared machine the wall
    /// time also counts the waits for a core.
    pub cpu_seconds: f64,
    /// Scene-steps per second on one core (per `cpu_seconds`).
    pub scene_steps_per_s: f64,
    /// Mean valid tokens per scene-step (neighbours + pedestrians + lane segments + stop lines).
    pub mean_tokens: f64,
    /// [`digest`] of the same scene-steps, when asked for (an untimed second pass).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tokens_digest: Option<String>,
}

/// Time the calling thread has run on a core, seconds: the first field of
/// `/proc/thread-self/schedstat` (nanoseconds); `None` where that file does not exist.
fn thread_cpu_s() -> Option<f64> {
    let text = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    let ns: f64 = text.split_whitespace().next()?.parse().ok()?;
    Some(ns * 1e-9)
}

/// Calls `f` with the tokens of every vehicle sample of `recording` that has a known heading,
/// in track and sample order, reusing one buffer.
fn for_each_scene_step(harmonizer: &Harmonizer<'_>, recording: &Recording, mut f: impl FnMut(&SceneTokens)) {
    let mut t = SceneTokens::default();
    for (ti, track) in recording.tracks.iter().enumerate() {
        if !track.class.is_vehicle() {
            continue;
        }
        for si in 0..track.samples.len() {
            if harmonizer.tokens_into(ti, si, &mut t) {
                f(&t);
            }
        }
    }
}

/// FNV-1a (64 bit) over the bits of every feature and mask of every scene-step that
/// [`measure`] times, as 16 hex digits: equal digests mean (up to a 2^-64 collision) equal
/// tokens.
pub fn digest(recording: &Recording, map: &SceneMap) -> String {
    let harmonizer = Harmonizer::new(recording, map, HarmonizeConfig::default());
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |bytes: &[u8]| {
        for &b in bytes {
            h = (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
        }
    };
    for_each_scene_step(&harmonizer, recording, |t| {
        let features = t.ego.iter().chain(t.neighbors.iter().flatten()).chain(t.pedestrians.iter().flatten());
        let features = features.chain(t.lanes.iter().flatten().flatten()).chain(t.stop_lines.iter().flatten());
        for v in features {
            eat(&v.to_bits().to_le_bytes());
        }
        let masks = t.neighbor_mask.iter().chain(&t.pedestrian_mask).chain(t.lane_mask.iter().flatten());
        for &m in masks.chain(&t.stop_line_mask) {
            eat(&[u8::from(m)]);
        }
    });
    format!("{h:016x}")
}

/// Tokenizes every vehicle sample of `recording` once on the calling thread and times it
/// (index building is excluded: it happens once per recording, not per step).
pub fn measure(recording: &Recording, map: &SceneMap) -> Throughput {
    let harmonizer = Harmonizer::new(recording, map, HarmonizeConfig::default());
    let start = Instant::now();
    let cpu_start = thread_cpu_s();
    let (mut steps, mut tokens) = (0usize, 0usize);
    for_each_scene_step(&harmonizer, recording, |t| {
        steps += 1;
        tokens += t.neighbor_mask.iter().filter(|m| **m).count()
            + t.pedestrian_mask.iter().filter(|m| **m).count()
            + t.lane_mask.iter().flatten().filter(|m| **m).count()
            + t.stop_line_mask.iter().filter(|m| **m).count();
    });
    let seconds = start.elapsed().as_secs_f64();
    let cpu_seconds = match (cpu_start, thread_cpu_s()) {
        (Some(a), Some(b)) => b - a,
        _ => seconds,
    };
    Throughput {
        site: recording.site_id.clone(),
        scene_steps: steps,
        seconds,
        cpu_seconds,
        scene_steps_per_s: steps as f64 / cpu_seconds.max(1e-9),
        mean_tokens: tokens as f64 / steps.max(1) as f64,
        tokens_digest: None,
    }
}
