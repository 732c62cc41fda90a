//! Training windows whose future follows the simulator's clean track (`phaseshift train
//! --clean-future`), for sites that keep one (a benchmark site's `truth_tracks.parquet`).
//!
//! The history stays as sensed: what the model sees up to the anchor is what a live client
//! sends. Every step after it is rebuilt as a rollout builds a generated state
//! ([`crate::model::rollout`]), at the clean position instead of a sampled one: the heading and
//! the ego descriptor's speed and yaw rate from the chord back into the window (sensed history,
//! then clean future), the replayed scene around that pose. So the targets become the clean
//! motion from the observed anchor, the teacher-forced inputs are what a rollout feeds itself,
//! and the model learns not to reproduce the sensing noise in what it generates.

use std::collections::VecDeque;

use anyhow::Context;

use crate::data::Track;
use crate::data::windows::HISTORY_STEPS;
use crate::dataset::TokenWindow;
use crate::harmonize::{Harmonizer, Pose};
use crate::model::RolloutConfig;
use crate::model::rollout::generated_state;

/// `window` (of `recorded`'s recording, whose track is `track`) with every step after its
/// history moved onto `clean`, the same road user's clean track (the sample at each sensed
/// step). An error names a step the clean track lacks.
pub fn with_clean_future(
    window: &TokenWindow,
    recorded: &Harmonizer<'_>,
    track: &Track,
    clean: &Track,
    rollout: &RolloutConfig,
    dt_s: f64,
) -> anyhow::Result<TokenWindow> {
    let first = window.window.history().start;
    let mut out = window.clone();
    let mut recent: VecDeque<Pose> = out.poses[..HISTORY_STEPS].iter().rev().copied().collect();
    let mut ego = out.tokens[HISTORY_STEPS - 1].ego;
    for k in HISTORY_STEPS..out.poses.len() {
        let step = track.samples[first + k].step();
        let c = clean.sample_at_step(step).with_context(|| format!("clean track {} has no sample at step {step}", clean.id))?;
        let pose = generated_state(&recent, [c.x_m, c.y_m], &mut ego, rollout, dt_s);
        out.poses[k] = pose;
        if let Some(tokens) = out.tokens.get_mut(k) {
            recorded.tokens_at_pose(pose, step, Some(window.window.track as usize), tokens);
            tokens.ego = ego;
        }
        recent.push_front(pose);
        recent.truncate(HISTORY_STEPS);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::partition::Split;
    use crate::data::windows::TRAIN_FUTURE_STEPS;
    use crate::data::{AgentClass, DT_S, Recording};
    use crate::dataset::tests::car;
    use crate::dataset::{SiteData, draw_tokenized};

    #[test]
    fn a_clean_future_moves_the_targets_and_leaves_the_history_as_observed() {
        let clean: Vec<Track> = (0..40).map(|i| car(&format!("car-{i}"), 10.0 * i as f64, None, 0.0)).collect();
        let recorded = (0..40).map(|i| car(&format!("car-{i}"), 10.0 * i as f64, None, 0.3)).collect();
        let recording = Recording { site_id: "wobble".into(), tracks: recorded, signals: Vec::new(), signal_mapping: Default::default() };
        let site = SiteData::new(&recording, None);
        let split = Split::Train;
        let harmonizer = site.harmonizer(split);
        let windows = draw_tokenized(&harmonizer, &site.pool(split, TRAIN_FUTURE_STEPS, 1), 20, TRAIN_FUTURE_STEPS);
        assert!(windows.len() >= 10, "{} windows", windows.len());
        let rollout = RolloutConfig::default();
        let tracks = &site.recording(split).tracks;
        let clean_of = |t: &Track| clean.iter().find(|c| c.id == t.id).unwrap();
        for w in &windows {
            let track = &tracks[w.window.track as usize];
            let moved = with_clean_future(w, &harmonizer, track, clean_of(track), &rollout, DT_S).unwrap();
            assert_eq!(moved.history(), w.history(), "the history is as observed");
            for k in HISTORY_STEPS..moved.poses.len() {
                let pose = moved.poses[k];
                assert_eq!(pose.x_m, 0.0, "step {k} is on the clean track");
                assert!((pose.heading_rad - std::f64::consts::FRAC_PI_2).abs() < 0.1, "the chord's heading: {}", pose.heading_rad);
                if k < moved.tokens.len() {
                    // The generated speed is the chord's, 8 m/s (20 m/s speed scale).
                    assert!((moved.tokens[k].ego[AgentClass::ALL.len()] - 0.4).abs() < 0.02, "{:?}", moved.tokens[k].ego);
                }
            }
            assert!((HISTORY_STEPS..moved.poses.len()).any(|k| moved.poses[k] != w.poses[k]), "the targets moved");
        }
        let track = &tracks[windows[0].window.track as usize];
        let mut holed = clean_of(track).clone();
        holed.samples.retain(|s| s.step() != track.samples[windows[0].window.anchor as usize + 1].step());
        let err = with_clean_future(&windows[0], &harmonizer, track, &holed, &rollout, DT_S).unwrap_err();
        assert!(err.to_string().contains("has no sample at step"), "{err:#}");
    }
}
