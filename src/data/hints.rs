//! A source's `speed_mps` and `heading_rad` are hints: they are checked against the speed and
//! direction of motion that the track's own positions give, and dropped from a track where they
//! disagree (the harmonizer then derives both from positions).
//!
//! The position-derived value at sample i is the backward chord over samples i−k … i
//! ([`HintTolerance::chord_steps`] k = 5, 0.5 s) when they are consecutive 10-Hz steps: it uses
//! only positions at or before sample i (causal). A 0.5-s chord rather than one step because
//! one step amplifies position noise tenfold (0.25 m of sensing noise is ±3.5 m/s over 0.1 s,
//! ±0.7 m/s over 0.5 s). Per track, over the samples where both exist:
//!
//! - **speed**: the chord's speed is compared with the mean stated speed over the same samples
//!   (so steady acceleration does not bias it); the hint is dropped when the median of
//!   |stated − derived| exceeds max([`HintTolerance::speed_abs_mps`],
//!   [`HintTolerance::speed_rel`] · median derived speed), by default max(1 m/s, 25 %);
//! - **heading**: over the samples whose chord speed exceeds [`HintTolerance::moving_mps`]
//!   (2 m/s), the stated heading at i is compared with the chord's direction; the hint is dropped
//!   when the median angle exceeds [`HintTolerance::heading_rad`] (30°; a turn at 0.5 rad/s puts
//!   the chord 7° behind). A standing road user's heading cannot be checked and is kept.
//!
//! A track with fewer than [`HintTolerance::min_pairs`] comparable samples is not judged. The
//! same [`check_tracks`] runs at registration (its counts go into the ingest report) and at
//! prediction (its verdicts become the answer's warnings).

use serde::Serialize;
use utoipa::ToSchema;

use super::{DT_S, Sample, Track};

/// When a hint counts as disagreeing with the positions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HintTolerance {
    /// Absolute speed tolerance on the median error, m/s.
    pub speed_abs_mps: f64,
    /// Relative speed tolerance, as a share of the median derived speed.
    pub speed_rel: f64,
    /// Heading tolerance on the median error, radians.
    pub heading_rad: f64,
    /// Samples slower than this (derived) are not used to judge the heading, m/s.
    pub moving_mps: f64,
    /// Fewest comparable samples for a verdict.
    pub min_pairs: usize,
    /// Length of the backward chord, 10-Hz steps.
    pub chord_steps: usize,
}

impl Default for HintTolerance {
    fn default() -> Self {
        HintTolerance {
            speed_abs_mps: 1.0,
            speed_rel: 0.25,
            heading_rad: 30f64.to_radians(),
            moving_mps: 2.0,
            min_pairs: 5,
            chord_steps: super::kinematics::CHORD_STEPS,
        }
    }
}

/// Which hint a verdict is about.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum HintField {
    /// `speed_mps`.
    SpeedMps,
    /// `heading_rad`.
    HeadingRad,
}

impl HintField {
    /// The field's name in samples.
    pub fn as_str(self) -> &'static str {
        match self {
            HintField::SpeedMps => "speed_mps",
            HintField::HeadingRad => "heading_rad",
        }
    }
}

/// A hint dropped from one track because it disagrees with the positions.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct HintVerdict {
    /// The track.
    pub track_id: String,
    /// The dropped field.
    pub field: HintField,
    /// Median |stated − position-derived| over the compared samples (m/s for the speed, rad
    /// for the heading).
    pub median_error: f64,
    /// The tolerance it exceeded (same unit).
    pub tolerance: f64,
    /// Samples compared.
    pub compared: usize,
    /// For the speed: median stated speed / median position-derived speed.
    pub speed_ratio: Option<f64>,
}

impl HintVerdict {
    /// One sentence for people: what disagreed, by how much, and what happens instead.
    pub fn message(&self) -> String {
        match self.field {
            HintField::SpeedMps => format!(
                "speed_mps disagrees with the positions (stated {}× the position-derived speed; \
                 median error {:.2} m/s > {:.2} m/s over {} samples): ignored, speed derived from \
                 positions",
                self.speed_ratio.map_or("?".to_string(), |r| format!("{r:.2}")),
                self.median_error,
                self.tolerance,
                self.compared
            ),
            HintField::HeadingRad => format!(
                "heading_rad disagrees with the direction of motion (median error {:.0}° > {:.0}° \
                 over {} moving samples): ignored, heading derived from positions",
                self.median_error.to_degrees(),
                self.tolerance.to_degrees(),
                self.compared
            ),
        }
    }
}

/// A dropped hint as the prediction answer reports it.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct HintWarning {
    /// The target's (or context track's) id.
    pub track_id: String,
    /// The ignored field.
    pub field: HintField,
    /// What disagreed and what was used instead.
    pub message: String,
}

impl From<&HintVerdict> for HintWarning {
    fn from(v: &HintVerdict) -> Self {
        HintWarning { track_id: v.track_id.clone(), field: v.field, message: v.message() }
    }
}

/// Removes `field` from every sample of `track`.
pub fn drop_hint(track: &mut Track, field: HintField) {
    for s in &mut track.samples {
        match field {
            HintField::SpeedMps => s.speed_mps = None,
            HintField::HeadingRad => s.heading_rad = None,
        }
    }
}

/// What checking the hints of a set of tracks found.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct HintCheck {
    /// Tracks with enough comparable samples to judge at least one hint.
    pub tracks_checked: usize,
    /// Every hint dropped, in track order (speed before heading).
    pub verdicts: Vec<HintVerdict>,
    /// Per judged track with a median derived speed of at least 0.5 m/s: median stated speed /
    /// median derived speed.
    pub speed_ratios: Vec<f64>,
}

/// The median of `values` (mean of the two middle ones); `None` when empty.
pub(crate) fn median(values: &mut [f64]) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    values.sort_by(f64::total_cmp);
    let n = values.len();
    Some(if n % 2 == 1 { values[n / 2] } else { 0.5 * (values[n / 2 - 1] + values[n / 2]) })
}

/// `a` wrapped into (-π, π].
fn wrap(a: f64) -> f64 {
    let w = a.rem_euclid(std::f64::consts::TAU);
    if w > std::f64::consts::PI { w - std::f64::consts::TAU } else { w }
}

/// The comparisons of a track's hints with its backward chords: `(stated mean speed, chord
/// speed)` pairs and heading errors (rad, moving samples only). Each uses samples at or before
/// its own index only.
fn comparisons(samples: &[Sample], tol: &HintTolerance) -> (Vec<(f64, f64)>, Vec<f64>) {
    let (mut speeds, mut heading_errs) = (Vec::new(), Vec::new());
    let k = tol.chord_steps.max(1);
    for i in k..samples.len() {
        let (a, b) = (&samples[i - k], &samples[i]);
        let dt = b.t_s - a.t_s;
        if b.step() - a.step() != k as i64 || dt <= 0.5 * k as f64 * DT_S {
            continue;
        }
        let (dx, dy) = (b.x_m - a.x_m, b.y_m - a.y_m);
        let chord_mps = dx.hypot(dy) / dt;
        let stated: Option<Vec<f64>> = samples[i - k..=i].iter().map(|s| s.speed_mps).collect();
        if let Some(stated) = stated {
            speeds.push((stated.iter().sum::<f64>() / stated.len() as f64, chord_mps));
        }
        if let Some(stated) = b.heading_rad
            && chord_mps > tol.moving_mps
        {
            heading_errs.push(wrap(stated - dy.atan2(dx)).abs());
        }
    }
    (speeds, heading_errs)
}

/// Checks every track's speed and heading hints against its positions and removes a
/// disagreeing field from all samples of that track. Samples must be in increasing time.
pub fn check_tracks(tracks: &mut [Track], tol: &HintTolerance) -> HintCheck {
    check_tracks_through_step(tracks, tol, i64::MAX)
}

/// [`check_tracks`] judging each track on its samples at or before the 10-Hz step `last_step`
/// only; a verdict still removes the field from the whole track. A prediction request's replayed
/// context runs past the present: judged this way, where the context goes after the present
/// cannot change what the model is given at or before it.
pub fn check_tracks_through_step(tracks: &mut [Track], tol: &HintTolerance, last_step: i64) -> HintCheck {
    let mut out = HintCheck::default();
    for track in tracks.iter_mut() {
        let judged = track.samples.partition_point(|s| s.step() <= last_step);
        let (speeds, mut heading_errs) = comparisons(&track.samples[..judged], tol);
        let judge_speed = speeds.len() >= tol.min_pairs;
        let judge_heading = heading_errs.len() >= tol.min_pairs;
        if !(judge_speed || judge_heading) {
            continue;
        }
        out.tracks_checked += 1;
        if judge_speed {
            let mut stated: Vec<f64> = speeds.iter().map(|p| p.0).collect();
            let mut derived: Vec<f64> = speeds.iter().map(|p| p.1).collect();
            let mut errors: Vec<f64> = speeds.iter().map(|p| (p.0 - p.1).abs()).collect();
            let (stated, derived) = (median(&mut stated).unwrap(), median(&mut derived).unwrap());
            let ratio = (derived >= 0.5).then(|| stated / derived);
            out.speed_ratios.extend(ratio);
            let (error, tolerance) = (median(&mut errors).unwrap(), tol.speed_abs_mps.max(tol.speed_rel * derived));
            if error > tolerance {
                drop_hint(track, HintField::SpeedMps);
                out.verdicts.push(HintVerdict {
                    track_id: track.id.clone(),
                    field: HintField::SpeedMps,
                    median_error: error,
                    tolerance,
                    compared: speeds.len(),
                    speed_ratio: ratio,
                });
            }
        }
        if judge_heading {
            let compared = heading_errs.len();
            let error = median(&mut heading_errs).unwrap();
            if error > tol.heading_rad {
                drop_hint(track, HintField::HeadingRad);
                out.verdicts.push(HintVerdict {
                    track_id: track.id.clone(),
                    field: HintField::HeadingRad,
                    median_error: error,
                    tolerance: tol.heading_rad,
                    compared,
                    speed_ratio: None,
                });
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::AgentClass;

    /// 30 samples at 8 m/s along +x, stating `factor` × the true speed and heading `heading`.
    fn track(factor: f64, heading: f64) -> Track {
        let samples = (0..30)
            .map(|k| Sample {
                t_s: k as f64 * DT_S,
                x_m: 0.8 * k as f64,
                y_m: 0.0,
                heading_rad: Some(heading),
                speed_mps: Some(8.0 * factor),
            })
            .collect();
        Track { id: "a".into(), class: AgentClass::Car, samples }
    }

    #[test]
    fn agreeing_hints_are_kept() {
        let mut tracks = vec![track(1.1, 0.3)];
        let check = check_tracks(&mut tracks, &HintTolerance::default());
        assert_eq!(check.tracks_checked, 1);
        assert!(check.verdicts.is_empty(), "{:?}", check.verdicts);
        assert!(tracks[0].samples.iter().all(|s| s.speed_mps == Some(8.8) && s.heading_rad == Some(0.3)));
        assert!((check.speed_ratios[0] - 1.1).abs() < 1e-9);
    }

    #[test]
    fn disagreeing_speed_and_heading_are_dropped_from_the_track() {
        let mut tracks = vec![track(1.8, 1.0)];
        let check = check_tracks(&mut tracks, &HintTolerance::default());
        let fields: Vec<HintField> = check.verdicts.iter().map(|v| v.field).collect();
        assert_eq!(fields, vec![HintField::SpeedMps, HintField::HeadingRad]);
        assert!((check.verdicts[0].median_error - 6.4).abs() < 1e-9);
        assert!((check.verdicts[0].tolerance - 2.0).abs() < 1e-9);
        assert!((check.verdicts[0].speed_ratio.unwrap() - 1.8).abs() < 1e-9);
        assert!((check.verdicts[1].median_error - 1.0).abs() < 1e-9);
        assert!(tracks[0].samples.iter().all(|s| s.speed_mps.is_none() && s.heading_rad.is_none()));
        assert!(check.verdicts[0].message().contains("1.80×"), "{}", check.verdicts[0].message());
    }

    #[test]
    fn comparisons_never_look_ahead() {
        // Accelerating at 10 m/s², stating the instantaneous speed: the chord's mean speed
        // equals the mean stated speed over its samples, so steady acceleration is no error.
        let mut t = track(1.0, 0.0);
        for (k, s) in t.samples.iter_mut().enumerate() {
            s.x_m = 0.05 * (k * k) as f64;
            s.speed_mps = Some(k as f64);
        }
        let tol = HintTolerance::default();
        let (speeds, _) = comparisons(&t.samples, &tol);
        assert_eq!(speeds.len(), 25);
        assert!(speeds.iter().all(|(stated, chord)| (stated - chord).abs() < 1e-9), "{speeds:?}");
        // What comes after sample n changes nothing of the comparisons up to n.
        let (prefix, _) = comparisons(&t.samples[..15], &tol);
        for s in &mut t.samples[15..] {
            s.x_m += 100.0;
            s.speed_mps = Some(99.0);
        }
        let (changed, _) = comparisons(&t.samples, &tol);
        assert_eq!(prefix[..], changed[..prefix.len()]);
        assert_ne!(prefix.len(), changed.len());
    }

    #[test]
    fn position_noise_alone_does_not_drop_a_true_speed() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let noise = Normal::new(0.0, 0.25).unwrap();
        let mut tracks: Vec<Track> = (0..20).map(|_| track(1.0, 0.0)).collect();
        for s in tracks.iter_mut().flat_map(|t| t.samples.iter_mut()) {
            s.x_m += noise.sample(&mut rng);
            s.y_m += noise.sample(&mut rng);
        }
        let check = check_tracks(&mut tracks, &HintTolerance::default());
        assert_eq!(check.tracks_checked, 20);
        assert!(check.verdicts.is_empty(), "{:?}", check.verdicts);
    }

    #[test]
    fn short_or_standing_tracks_are_not_judged() {
        let mut t = track(3.0, 2.0);
        t.samples.truncate(4);
        let check = check_tracks(std::slice::from_mut(&mut t), &HintTolerance::default());
        assert_eq!(check.tracks_checked, 0);
        let mut standing = track(0.0, 2.0);
        standing.samples.iter_mut().for_each(|s| s.x_m = 1.0);
        let check = check_tracks(std::slice::from_mut(&mut standing), &HintTolerance::default());
        assert_eq!(check.tracks_checked, 1);
        assert!(check.verdicts.is_empty() && standing.samples[0].heading_rad == Some(2.0));
    }
}
