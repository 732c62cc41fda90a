//! Model tests: the GMM against hand-computed values, a finite-difference gradient check,
//! seeded rollouts, training on a synthetic site, and checkpoint round trips.
//!
//! Here: the synthetic site and the window, batch and rollout helpers the topic files share.

mod numerics;
mod rollouts;
mod training;

use candle_core::{DType, Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::*;
use crate::data::{AgentClass, Recording, Sample, SignalChange, SignalLog, SignalMapping, Track};
use crate::harmonize::map::{MapMovement, MapStopLine, SceneMap};
use crate::harmonize::{Harmonizer, Pose, SceneTokens};

// ---------------------------------------------------------------- fixture

/// Points along a path of straight runs and arcs, 0.5 m apart.
fn densify(corners: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let mut out = vec![corners[0]];
    for w in corners.windows(2) {
        let (a, b) = (w[0], w[1]);
        let n = ((b[0] - a[0]).hypot(b[1] - a[1]) / 0.5).ceil().max(1.0) as usize;
        for k in 1..=n {
            let f = k as f64 / n as f64;
            out.push([a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])]);
        }
    }
    out
}

/// Three paths: W→E and S→N through, and S→W left turn on a 12 m arc.
fn paths() -> Vec<(usize, Vec<[f64; 2]>)> {
    let mut left = vec![[2.0, -60.0], [2.0, -10.0]];
    for k in 1..=18 {
        let phi = k as f64 / 18.0 * std::f64::consts::FRAC_PI_2;
        left.push([-10.0 + 12.0 * phi.cos(), -10.0 + 12.0 * phi.sin()]);
    }
    left.push([-60.0, 2.0]);
    vec![(1, densify(&[[-60.0, -2.0], [60.0, -2.0]])), (1, densify(&[[2.0, -60.0], [2.0, 60.0]])), (0, densify(&left))]
}

/// Position and tangent heading at arc length `s` along `path`.
fn along(path: &[[f64; 2]], s: f64) -> Option<(f64, f64, f64)> {
    let mut acc = 0.0;
    for w in path.windows(2) {
        let (a, b) = (w[0], w[1]);
        let len = (b[0] - a[0]).hypot(b[1] - a[1]);
        if acc + len >= s {
            let f = (s - acc) / len;
            return Some((a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), (b[1] - a[1]).atan2(b[0] - a[0])));
        }
        acc += len;
    }
    None
}

/// A synthetic site: vehicles at constant speeds (4–11 m/s) along straight and turning lanes,
/// two stop lines with a cycling two-group signal.
struct Site {
    recording: Recording,
    map: SceneMap,
    movements: Vec<MapMovement>,
    stops: Vec<MapStopLine>,
}

impl Site {
    /// The whole site (tracks, headings, lanes, stop lines) rotated by `angle` and moved by
    /// `offset`.
    fn moved(&self, angle: f64, offset: [f64; 2]) -> Site {
        let (sin, cos) = angle.sin_cos();
        let tf = |p: [f64; 2]| [cos * p[0] - sin * p[1] + offset[0], sin * p[0] + cos * p[1] + offset[1]];
        let mut recording = self.recording.clone();
        for s in recording.tracks.iter_mut().flat_map(|t| t.samples.iter_mut()) {
            [s.x_m, s.y_m] = tf([s.x_m, s.y_m]);
            s.heading_rad = s.heading_rad.map(|h| h + angle);
        }
        let movements: Vec<MapMovement> =
            self.movements.iter().map(|m| MapMovement { polyline: m.polyline.iter().map(|&p| tf(p)).collect(), ..m.clone() }).collect();
        let stops: Vec<MapStopLine> = self.stops.iter().map(|l| MapStopLine { segment: l.segment.map(tf), ..l.clone() }).collect();
        let map = SceneMap::new(&movements, &stops, 15.0);
        Site { recording, map, movements, stops }
    }
}

fn site(seed: u64) -> Site {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let paths = paths();
    let mut tracks = Vec::new();
    for id in 0..24 {
        let (_, path) = &paths[id % paths.len()];
        let speed = rng.random_range(4.0..11.0);
        let start = (id / paths.len()) as i64 * 25 + rng.random_range(0..10);
        let mut samples = Vec::new();
        for k in 0..400 {
            let Some((x, y, h)) = along(path, speed * 0.1 * k as f64) else { break };
            samples.push(Sample {
                t_s: (start + k) as f64 * 0.1,
                x_m: x + rng.random_range(-0.01..0.01),
                y_m: y + rng.random_range(-0.01..0.01),
                heading_rad: Some(h),
                speed_mps: Some(speed),
            });
        }
        tracks.push(Track { id: format!("v{id}"), class: AgentClass::Car, samples });
    }
    let movements: Vec<MapMovement> = paths
        .iter()
        .enumerate()
        .map(|(i, (turn, p))| MapMovement {
            id: format!("m{i}"),
            entry_zone: format!("e{i}"),
            exit_zone: format!("x{i}"),
            turn_index: *turn,
            polyline: p.iter().step_by(4).copied().collect(),
        })
        .collect();
    let stops = vec![
        MapStopLine { segment: [[-10.0, -4.0], [-10.0, 0.0]], movements: vec![0], signal_group: "A".into() },
        MapStopLine { segment: [[0.0, -10.0], [4.0, -10.0]], movements: vec![1, 2], signal_group: "B".into() },
    ];
    let log = |g: &str, offset: f64| SignalLog {
        group_id: g.into(),
        changes: (0..10)
            .flat_map(|k| {
                let c = offset + 8.0 * k as f64;
                [SignalChange { t_s: c, raw_state: "1".into() }, SignalChange { t_s: c + 4.0, raw_state: "0".into() }]
            })
            .collect(),
    };
    let recording = Recording {
        site_id: "synthetic".into(),
        tracks,
        signals: vec![log("A", 0.0), log("B", 4.0)],
        signal_mapping: SignalMapping::sind_codes(),
    };
    let map = SceneMap::new(&movements, &stops, 15.0);
    Site { recording, map, movements, stops }
}

/// Owned windows of `len` steps: (track, first sample, tokens, poses).
struct OwnedWindow {
    track: usize,
    /// Absolute step of the last element.
    step: i64,
    tokens: Vec<SceneTokens>,
    poses: Vec<Pose>,
}

impl OwnedWindow {
    fn view(&self) -> WindowView<'_> {
        WindowView { tokens: &self.tokens, poses: &self.poses, valid: None }
    }
}

fn windows(h: &Harmonizer, recording: &Recording, len: usize, stride: usize, keep: impl Fn(usize) -> bool) -> Vec<OwnedWindow> {
    let mut out = Vec::new();
    for (ti, track) in recording.tracks.iter().enumerate().filter(|(ti, _)| keep(*ti)) {
        let mut first = 0;
        while first + len <= track.samples.len() {
            let tokens: Option<Vec<_>> = (first..first + len).map(|s| h.tokens(ti, s)).collect();
            let poses: Option<Vec<_>> = (first..first + len).map(|s| h.pose(ti, s)).collect();
            if let (Some(tokens), Some(poses)) = (tokens, poses) {
                let step = track.samples[first + len - 1].step();
                out.push(OwnedWindow { track: ti, step, tokens, poses });
            }
            first += stride;
        }
    }
    out
}

fn batch(ws: &[OwnedWindow], cfg: &ModelConfig, dtype: DType) -> Batch {
    let views: Vec<WindowView> = ws.iter().map(|w| w.view()).collect();
    Batch::new(&views, cfg, dtype, &Device::Cpu).unwrap()
}

fn scalar(t: &Tensor) -> f64 {
    t.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
}

fn rollouts(model: &PhaseShift, h: &Harmonizer, ws: &[OwnedWindow], seed: u64, horizon: usize) -> Rollouts {
    let scenarios: Vec<Scenario> = ws.iter().map(|w| Scenario { tokens: &w.tokens, poses: &w.poses, step: w.step }).collect();
    let tracks: Vec<usize> = ws.iter().map(|w| w.track).collect();
    let source = |scenario: usize, pose: Pose, step: i64, out: &mut SceneTokens| h.tokens_at_pose(pose, step, Some(tracks[scenario]), out);
    let cfg = RolloutConfig { samples: 3, horizon, seed, record_mixtures: true, ..RolloutConfig::default() };
    rollout(model, &scenarios, &cfg, &source).unwrap()
}
