//! The one causal kinematics rule: the speed and heading of a position from positions at or
//! before it, never after.
//!
//! The estimate at a position is its **backward chord**: the straight line from the earliest
//! position at most [`CHORD_S`] (0.5 s) older to it. Speed is the chord's length over the time
//! it spans; heading is its direction once it is at least [`min_heading_chord_m`] long (1 m for
//! vehicles, 0.5 m for pedestrians), and the previous heading is kept through stops (at a run's
//! start, before it has moved that far, the short chord's direction is all there is). The
//! estimate lags the true speed by half the chord (0.25 s: under 3 m/s² braking it reads
//! 0.75 m/s fast). A single 0.1-s step would turn 0.25 m of position noise into ±3.5 m/s of
//! speed noise; over 0.5 s it is ±0.7 m/s.
//!
//! Every layer that derives kinematics uses this rule: the benchmark's sensing
//! (`bench::sensing`, and `bench::camera` without a tracker), the harmonizer where a source gave
//! no speed or heading, the baselines' histories, the service's hint check ([`super::hints`])
//! and the rollout's fed-back state (`model::rollout`). A model therefore sees at step t the
//! same quantity in training, in evaluation, in its own rollout and in the service.

use super::{AgentClass, Sample};

/// Length of the backward chord, 10-Hz steps.
pub const CHORD_STEPS: usize = 5;

/// Length of the backward chord, s.
pub const CHORD_S: f64 = CHORD_STEPS as f64 * super::DT_S;

/// The shortest chord whose direction is taken as a heading, m: shorter ones (a standing or
/// creeping road user) are mostly position noise, and the previous heading is kept.
pub fn min_heading_chord_m(class: AgentClass) -> f64 {
    if class.is_vehicle() { 1.0 } else { 0.5 }
}

/// A displacement between two timed positions, the later one being the estimate's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Chord {
    /// East displacement, m.
    pub dx_m: f64,
    /// North displacement, m.
    pub dy_m: f64,
    /// Time spanned, s (positive).
    pub dt_s: f64,
}

impl Chord {
    /// The chord from `from` to `to` (time s, position m); `None` unless `to` is later.
    pub fn between(from: (f64, [f64; 2]), to: (f64, [f64; 2])) -> Option<Chord> {
        let dt_s = to.0 - from.0;
        (dt_s > 1e-9).then(|| Chord { dx_m: to.1[0] - from.1[0], dy_m: to.1[1] - from.1[1], dt_s })
    }

    /// Length, m.
    pub fn length_m(&self) -> f64 {
        self.dx_m.hypot(self.dy_m)
    }

    /// Speed, m/s.
    pub fn speed_mps(&self) -> f64 {
        self.length_m() / self.dt_s
    }

    /// Velocity, m/s east and north.
    pub fn velocity_mps(&self) -> [f64; 2] {
        [self.dx_m / self.dt_s, self.dy_m / self.dt_s]
    }

    /// Direction, rad, where the chord is at least `min_length_m` long.
    pub fn heading_rad(&self, min_length_m: f64) -> Option<f64> {
        (self.length_m() >= min_length_m && self.length_m() > 0.0).then(|| self.dy_m.atan2(self.dx_m))
    }
}

/// The heading at a position whose backward chord is `chord`, where the previous position's
/// heading was `previous` (`None` at a run's start): the chord's direction when it is at least
/// `min_length_m` long, else `previous`, kept through stops. Where nothing precedes it (a road
/// user that has not yet moved that far since its run began), the direction of whatever chord
/// there is: mostly noise for a standing one, but the best its positions give, so that a
/// standing road user still has a frame. `None` without a chord (a run's first position).
pub fn heading_rad(chord: Option<Chord>, previous: Option<f64>, min_length_m: f64) -> Option<f64> {
    let chord = chord?;
    chord.heading_rad(min_length_m).or(previous).or_else(|| chord.heading_rad(0.0))
}

/// The backward chord of the last of `points` (time s, position m, increasing in time): from
/// the earliest point at most [`CHORD_S`] older. `None` when no earlier point lies that close
/// (a single point, or the first after a gap longer than the chord: the estimate starts over);
/// shorter gaps between points are spanned.
pub fn chord_of_last(points: &[(f64, [f64; 2])]) -> Option<Chord> {
    let &last = points.last()?;
    let from = points.iter().rev().take_while(|p| p.0 >= last.0 - CHORD_S - 1e-9).last()?;
    Chord::between(*from, last)
}

/// The backward chord of sample `i` of a track: from the earliest of the up to
/// [`CHORD_STEPS`] samples before it that lie in the same gap-free run of 10-Hz steps. `None`
/// at a run's first sample, which has no past position.
pub fn sample_chord(samples: &[Sample], i: usize) -> Option<Chord> {
    let consecutive = |a: usize| samples[i].step() - samples[a].step() == (i - a) as i64;
    let from = (i.saturating_sub(CHORD_STEPS)..i).find(|&a| consecutive(a))?;
    let at = |s: &Sample| (s.t_s, [s.x_m, s.y_m]);
    Chord::between(at(&samples[from]), at(&samples[i]))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(step: i64, x_m: f64) -> Sample {
        Sample { t_s: step as f64 * 0.1, x_m, y_m: 0.0, heading_rad: None, speed_mps: None }
    }

    #[test]
    fn a_sample_s_chord_reaches_half_a_second_back_within_its_run_only() {
        // Steps 0..=7 at 10 m/s, a gap, then steps 10..=12.
        let mut s: Vec<Sample> = (0..=7).map(|k| sample(k, k as f64)).collect();
        s.extend((10..=12).map(|k| sample(k, k as f64)));
        assert_eq!(sample_chord(&s, 0), None, "a run's first sample has no past");
        let c = sample_chord(&s, 2).unwrap();
        assert!((c.dt_s - 0.2).abs() < 1e-9 && (c.speed_mps() - 10.0).abs() < 1e-9, "{c:?}");
        let c = sample_chord(&s, 7).unwrap();
        assert!((c.dt_s - 0.5).abs() < 1e-9 && (c.length_m() - 5.0).abs() < 1e-9, "{c:?}");
        assert_eq!(sample_chord(&s, 8), None, "the first sample after the gap starts a run");
        assert!((sample_chord(&s, 10).unwrap().dt_s - 0.2).abs() < 1e-9);
    }

    #[test]
    fn a_braking_road_user_reads_the_speed_a_quarter_second_back() {
        // x = 10 t − 1.5 t² (braking at 3 m/s²): the chord's speed is the true speed at t − 0.25 s.
        let x = |t: f64| 10.0 * t - 1.5 * t * t;
        let points: Vec<(f64, [f64; 2])> = (0..=20).map(|k| (k as f64 * 0.1, [x(k as f64 * 0.1), 0.0])).collect();
        let c = chord_of_last(&points).unwrap();
        let lagged = 10.0 - 3.0 * (2.0 - 0.25);
        assert!((c.speed_mps() - lagged).abs() < 1e-9, "{} vs {lagged}", c.speed_mps());
        assert!((c.speed_mps() - (10.0 - 3.0 * 2.0) - 0.75).abs() < 1e-9);
        assert_eq!(chord_of_last(&points[..1]), None);
    }

    #[test]
    fn a_heading_is_kept_through_stops_and_taken_from_a_short_chord_only_at_a_run_s_start() {
        let east = Chord::between((0.0, [0.0, 0.0]), (0.5, [5.0, 0.0]));
        let creep_north = Chord::between((0.0, [0.0, 0.0]), (0.5, [0.0, 0.2]));
        assert_eq!(heading_rad(east, Some(1.0), 1.0), Some(0.0));
        assert_eq!(heading_rad(creep_north, Some(0.3), 1.0), Some(0.3), "kept through a stop");
        let start = heading_rad(creep_north, None, 1.0).unwrap();
        assert!((start - std::f64::consts::FRAC_PI_2).abs() < 1e-12, "the short chord at a run's start");
        assert_eq!(heading_rad(None, Some(0.3), 1.0), None, "a run's first position has no past");
        assert_eq!(heading_rad(Chord::between((0.0, [1.0, 1.0]), (0.1, [1.0, 1.0])), None, 1.0), None);
    }

    #[test]
    fn a_short_chord_gives_no_heading() {
        let c = Chord::between((0.0, [0.0, 0.0]), (0.5, [0.0, 0.8])).unwrap();
        assert_eq!(c.heading_rad(min_heading_chord_m(AgentClass::Car)), None);
        let h = c.heading_rad(min_heading_chord_m(AgentClass::Pedestrian)).unwrap();
        assert!((h - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert_eq!(Chord::between((1.0, [0.0, 0.0]), (1.0, [1.0, 0.0])), None);
    }
}
