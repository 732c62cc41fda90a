//! The roadside-sensing layer: what a fixed camera with a tracker delivers instead of SUMO's
//! ground truth.
//!
//! Applied per simulated road user, starting from its box centre ([`box_centre`]; SUMO reports
//! vehicles' front bumpers): only samples inside a circular field of view are kept;
//! positions get temporally correlated (AR(1)) noise; some detections are missed (gaps); some
//! tracks are picked up late or lost early (they start or end inside the view); some vehicles
//! are fragmented into two ids; heading is derived from the noisy positions up to each sample (never SUMO's
//! angle) and speed is derived or dropped. Everything is drawn from the caller's seeded RNG, so
//! a seed reproduces the same recording.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::data::{AgentClass, DT_S, Sample, kinematics};

/// Sensing parameters of one site.
#[derive(Debug, Clone, Copy)]
pub struct SensingParams {
    /// Field-of-view centre, SUMO frame, m.
    pub center: [f64; 2],
    /// Field-of-view radius, m.
    pub radius_m: f64,
    /// Position noise σ for vehicles, m (pedestrians get 60 %).
    pub noise_sigma_m: f64,
    /// Correlation time of the noise, s.
    pub noise_tau_s: f64,
    /// Probability per sample of starting a missed-detection gap.
    pub miss_rate: f64,
    /// Longest missed-detection gap, samples.
    pub max_miss_len: usize,
    /// Probability that a track is picked up late.
    pub late_start_prob: f64,
    /// Probability that a track is lost early.
    pub early_end_prob: f64,
    /// Probability that a vehicle track is split into two ids.
    pub fragment_prob: f64,
    /// Whether speed is reported.
    pub reports_speed: bool,
    /// Rotation applied to SUMO's frame, rad.
    pub rotation_rad: f64,
    /// Offset added after the rotation, m.
    pub offset_m: [f64; 2],
}

impl SensingParams {
    /// SUMO frame → site frame.
    pub fn to_site(&self, p: [f64; 2]) -> [f64; 2] {
        let (s, c) = self.rotation_rad.sin_cos();
        [c * p[0] - s * p[1] + self.offset_m[0], s * p[0] + c * p[1] + self.offset_m[1]]
    }
}

/// One sample of simulated truth: time (recording clock, s) and the road user's box centre in
/// the SUMO frame (see [`box_centre`]).
#[derive(Debug, Clone, Copy)]
pub struct TruthSample {
    /// Time, s.
    pub t_s: f64,
    /// Box centre, m, SUMO frame.
    pub p: [f64; 2],
}

/// The centre of a road user's box from SUMO's reported position, which for vehicles is the
/// middle of the front bumper: half the body length back along the heading. A camera tracker
/// reports box centres, so that is what sensing starts from. Without a heading (or with a zero
/// length, as for pedestrians, whose SUMO position is already their centre) the position is
/// returned unchanged.
pub fn box_centre(front_m: [f64; 2], heading_rad: Option<f64>, length_m: f64) -> [f64; 2] {
    match heading_rad {
        Some(h) if length_m > 0.0 => {
            let (s, c) = h.sin_cos();
            [front_m[0] - 0.5 * length_m * c, front_m[1] - 0.5 * length_m * s]
        }
        _ => front_m,
    }
}

/// Shortest sensed track kept, samples.
pub const MIN_TRACK_SAMPLES: usize = 10;

/// Senses one simulated road user with the paper sites' camera (`observe`: AR(1) noise on
/// 10-Hz samples, heading and speed from the causal backward chord): returns zero or more
/// tracks (samples in the site frame). The five sites' recordings, and the checkpoints trained
/// on them, depend on this exact output; randomized sites use [`super::camera`] instead.
pub fn sense_track(class: AgentClass, truth: &[TruthSample], params: &SensingParams, rng: &mut ChaCha8Rng) -> Vec<Vec<Sample>> {
    sense_track_with(class, truth, params, rng, |piece, rng| observe(class, piece, params, rng))
}

/// Senses one simulated road user: field of view, late pick-up, early loss and fragmentation
/// cut its truth into contiguous pieces, and `observe` turns each piece into a track. Random
/// draws happen in one fixed order per piece, so a seed reproduces the same recording.
pub fn sense_track_with(
    class: AgentClass,
    truth: &[TruthSample],
    params: &SensingParams,
    rng: &mut ChaCha8Rng,
    mut observe: impl FnMut(&[TruthSample], &mut ChaCha8Rng) -> Vec<Sample>,
) -> Vec<Vec<Sample>> {
    // 1. Field of view: contiguous runs of in-view, consecutive-step samples.
    let inside = |p: [f64; 2]| {
        let (dx, dy) = (p[0] - params.center[0], p[1] - params.center[1]);
        dx * dx + dy * dy <= params.radius_m * params.radius_m
    };
    let mut runs: Vec<Vec<TruthSample>> = Vec::new();
    let mut current: Vec<TruthSample> = Vec::new();
    for s in truth {
        let contiguous = current.last().is_some_and(|l| ((s.t_s - l.t_s) / DT_S).round() as i64 == 1);
        if inside(s.p) && (current.is_empty() || contiguous) {
            current.push(*s);
        } else {
            if current.len() >= MIN_TRACK_SAMPLES {
                runs.push(std::mem::take(&mut current));
            }
            current.clear();
            if inside(s.p) {
                current.push(*s);
            }
        }
    }
    if current.len() >= MIN_TRACK_SAMPLES {
        runs.push(current);
    }

    let mut out = Vec::new();
    for mut run in runs {
        // 2. Late pick-up and early loss.
        if rng.random_bool(params.late_start_prob) {
            let k = rng.random_range(10..40usize);
            if run.len() > k + 3 * MIN_TRACK_SAMPLES {
                run.drain(..k);
            }
        }
        if rng.random_bool(params.early_end_prob) {
            let k = rng.random_range(10..40usize);
            if run.len() > k + 3 * MIN_TRACK_SAMPLES {
                run.truncate(run.len() - k);
            }
        }
        // 3. Fragmentation: one vehicle, two ids, a short gap between them.
        let mut pieces = vec![run];
        if class.is_vehicle() && pieces[0].len() >= 80 && rng.random_bool(params.fragment_prob) {
            let run = pieces.pop().expect("one piece");
            let n = run.len();
            let cut = rng.random_range(n * 3 / 10..n * 7 / 10);
            let gap = rng.random_range(3..10usize);
            pieces.push(run[..cut].to_vec());
            pieces.push(run[(cut + gap).min(n)..].to_vec());
        }
        for piece in pieces {
            if piece.len() >= MIN_TRACK_SAMPLES {
                let track = observe(&piece, rng);
                if !track.is_empty() {
                    out.push(track);
                }
            }
        }
    }
    out
}

/// Noise, misses, frame change, derived heading and speed for one contiguous piece.
fn observe(class: AgentClass, piece: &[TruthSample], params: &SensingParams, rng: &mut ChaCha8Rng) -> Vec<Sample> {
    let sigma = if class.is_vehicle() { params.noise_sigma_m } else { 0.6 * params.noise_sigma_m };
    let rho = (-DT_S / params.noise_tau_s).exp();
    let std_normal = Normal::new(0.0, 1.0).expect("valid normal");
    let innovation = sigma * (1.0 - rho * rho).sqrt();
    let mut e = [sigma * std_normal.sample(rng), sigma * std_normal.sample(rng)];
    let mut observed: Vec<(f64, [f64; 2])> = Vec::with_capacity(piece.len());
    let mut miss_left = 0usize;
    let last = piece.len() - 1;
    for (i, s) in piece.iter().enumerate() {
        e[0] = rho * e[0] + innovation * std_normal.sample(rng);
        e[1] = rho * e[1] + innovation * std_normal.sample(rng);
        if i > 0 && i < last {
            if miss_left > 0 {
                miss_left -= 1;
                continue;
            }
            if rng.random_bool(params.miss_rate) {
                miss_left = rng.random_range(1..=params.max_miss_len) - 1;
                continue;
            }
        }
        let p = params.to_site([s.p[0] + e[0], s.p[1] + e[1]]);
        observed.push((s.t_s, p));
    }
    derive_kinematics(class, &observed, params.reports_speed)
}

/// Heading and speed from positions at or before each sample ([`crate::data::kinematics`]: the
/// backward chord over 0.5 s, spanning missed detections shorter than that; the heading by
/// [`kinematics::heading_rad`], kept through stops). The first sample, and the first after a
/// missed-detection gap longer than the chord, have neither.
fn derive_kinematics(class: AgentClass, observed: &[(f64, [f64; 2])], reports_speed: bool) -> Vec<Sample> {
    let min_chord_m = kinematics::min_heading_chord_m(class);
    let mut heading: Option<f64> = None;
    (0..observed.len())
        .map(|i| {
            let (t, p) = observed[i];
            let chord = kinematics::chord_of_last(&observed[..=i]);
            heading = kinematics::heading_rad(chord, heading, min_chord_m);
            let speed = chord.map(|c| c.speed_mps()).filter(|_| reports_speed);
            Sample { t_s: t, x_m: p[0], y_m: p[1], heading_rad: heading, speed_mps: speed }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn params() -> SensingParams {
        SensingParams {
            center: [0.0, 0.0],
            radius_m: 50.0,
            noise_sigma_m: 0.3,
            noise_tau_s: 0.8,
            miss_rate: 0.01,
            max_miss_len: 8,
            late_start_prob: 0.0,
            early_end_prob: 0.0,
            fragment_prob: 0.0,
            reports_speed: true,
            rotation_rad: 1.0,
            offset_m: [3000.0, -2000.0],
        }
    }

    #[test]
    fn straight_drive_is_clipped_noisy_and_headed() {
        // 10 m/s eastwards from x = -100 to x = 100 along y = 0.
        let truth: Vec<TruthSample> = (0..=200).map(|i| TruthSample { t_s: i as f64 * 0.1, p: [-100.0 + i as f64, 0.0] }).collect();
        let p = params();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let tracks = sense_track(AgentClass::Car, &truth, &p, &mut rng);
        assert_eq!(tracks.len(), 1);
        let t = &tracks[0];
        assert!(t.len() < 101 && t.len() > 70, "{}", t.len());
        // Nothing is known of the motion before the first sample.
        assert_eq!((t[0].heading_rad, t[0].speed_mps), (None, None));
        // A speed wherever an earlier detection lies within the chord's 0.5 s, none after a
        // longer missed-detection gap (the estimate starts over, as at a track's start).
        assert!(t.windows(2).all(|w| w[1].speed_mps.is_some() == (w[1].t_s - w[0].t_s <= 0.5 + 1e-9)));
        // Where the chord spans a full 0.5 s without a gap, heading and speed are the motion's.
        let full_chord = |i: usize| i >= 5 && (t[i].t_s - t[i - 5].t_s - 0.5).abs() < 1e-9;
        for s in (0..t.len()).filter(|&i| full_chord(i)).map(|i| &t[i]) {
            let back = [s.x_m - 3000.0, s.y_m + 2000.0];
            assert!(back[0].hypot(back[1]) < 52.0);
            // 5 m of chord against 0.29 m of noise per axis over 0.5 s: σ ≈ 0.06 rad and
            // 0.6 m/s; the bounds are about 3.4 σ.
            let h = s.heading_rad.unwrap();
            assert!((h - 1.0).abs() < 0.2, "{h}");
            assert!((s.speed_mps.unwrap() - 10.0).abs() < 2.0);
        }
        // the first and last in-view samples are kept
        assert!((t[0].t_s - 5.0).abs() < 1e-9);
        // strictly increasing time with gaps allowed
        assert!(t.windows(2).all(|w| w[1].t_s > w[0].t_s));
    }

    #[test]
    fn no_sensed_sample_depends_on_positions_after_it() {
        // A car braking to a stop; a second truth whose positions after 6 s differ (it turns
        // north instead). Sensed with the same seed, every sample up to 6 s is the same.
        let x = |t: f64| if t < 5.0 { 10.0 * t - t * t } else { 25.0 };
        let truth: Vec<TruthSample> = (0..=120).map(|i| TruthSample { t_s: i as f64 * 0.1, p: [x(i as f64 * 0.1) - 20.0, 0.0] }).collect();
        let mut other = truth.clone();
        for s in other.iter_mut().filter(|s| s.t_s > 6.0 + 1e-9) {
            s.p[1] += 2.0 * (s.t_s - 6.0);
        }
        let mut p = params();
        p.late_start_prob = 0.0;
        let sense = |truth: &[TruthSample]| sense_track(AgentClass::Car, truth, &p, &mut ChaCha8Rng::seed_from_u64(5));
        let (a, b) = (sense(&truth), sense(&other));
        assert_eq!(a.len(), 1);
        let upto = |tracks: &[Vec<Sample>]| tracks[0].iter().filter(|s| s.t_s <= 6.0 + 1e-9).copied().collect::<Vec<_>>();
        assert!(upto(&a).len() > 50);
        assert_eq!(upto(&a), upto(&b));
        assert_ne!(a, b, "the changed future is sensed");
    }

    #[test]
    fn box_centre_is_half_a_length_behind_the_front_bumper() {
        // Heading north (π/2): the centre lies 2.3 m south of the bumper.
        let c = box_centre([10.0, 20.0], Some(std::f64::consts::FRAC_PI_2), 4.6);
        assert!((c[0] - 10.0).abs() < 1e-12 && (c[1] - 17.7).abs() < 1e-12, "{c:?}");
        // Heading west: 6 m east of the bumper.
        let c = box_centre([0.0, 0.0], Some(std::f64::consts::PI), 12.0);
        assert!((c[0] - 6.0).abs() < 1e-12 && c[1].abs() < 1e-12, "{c:?}");
        assert_eq!(box_centre([1.0, 2.0], None, 4.6), [1.0, 2.0]);
        assert_eq!(box_centre([1.0, 2.0], Some(0.3), 0.0), [1.0, 2.0]);
    }

    #[test]
    fn fragmentation_gives_two_pieces() {
        let truth: Vec<TruthSample> = (0..=200).map(|i| TruthSample { t_s: i as f64 * 0.1, p: [-40.0 + i as f64 * 0.4, 1.0] }).collect();
        let mut p = params();
        p.fragment_prob = 1.0;
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        assert_eq!(sense_track(AgentClass::Car, &truth, &p, &mut rng).len(), 2);
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        assert_eq!(sense_track(AgentClass::Pedestrian, &truth, &p, &mut rng).len(), 1);
    }
}
