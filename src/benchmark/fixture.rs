//! A synthetic four-leg signalised intersection for tests: vehicles follow known lane paths
//! (one lane per approach, queues at red), observed through a circular field of view with
//! position noise, missed detections and fragmented tracks, in a rotated and offset frame.

use std::collections::BTreeMap;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::benchmark::truth::{FieldOfView, SiteTruth, TruthLanePath, TruthMovement, Turn};
use crate::data::{AgentClass, Recording, Sample, SignalChange, SignalLog, SignalMapping, Track};
use crate::geometry::path::{self, P};

/// Field-of-view radius, metres.
pub const FOV_R: f64 = 50.0;
/// Distance of the stop line from the centre, metres.
pub const STOP_R: f64 = 14.0;
const START_R: f64 = 60.0;
const CYCLE_S: f64 = 60.0;

/// A synthetic site and its truth.
pub struct Fixture {
    /// The sensed recording.
    pub recording: Recording,
    /// What was simulated.
    pub truth: SiteTruth,
}

fn leg_dir(k: usize) -> P {
    // Not axis-aligned and not quite orthogonal.
    let a = (k as f64 * 90.0 + if k == 1 { 7.0 } else { 0.0 }).to_radians();
    [a.cos(), a.sin()]
}

fn inbound(k: usize, r: f64) -> P {
    let d = leg_dir(k);
    // Travel direction is -d; its right-hand normal is (-d.y, d.x)·… : right of u=(ux,uy) is (uy,-ux).
    let u = [-d[0], -d[1]];
    [r * d[0] + 1.75 * u[1], r * d[1] - 1.75 * u[0]]
}

fn outbound(k: usize, r: f64) -> P {
    let d = leg_dir(k);
    [r * d[0] + 1.75 * d[1], r * d[1] - 1.75 * d[0]]
}

/// The local-frame path of entering by leg `k` and leaving by leg `j`.
fn local_path(k: usize, j: usize) -> Vec<P> {
    let mut pts = Vec::new();
    let mut r = START_R;
    while r > 12.0 {
        pts.push(inbound(k, r));
        r -= 1.0;
    }
    let p0 = inbound(k, 12.0);
    let q0 = outbound(j, 12.0);
    let u = [-leg_dir(k)[0], -leg_dir(k)[1]];
    let dj = leg_dir(j);
    let c = 7.0;
    let p1 = [p0[0] + c * u[0], p0[1] + c * u[1]];
    let p2 = [q0[0] - c * dj[0], q0[1] - c * dj[1]];
    for i in 0..=40 {
        let t = i as f64 / 40.0;
        let b = |a: f64, b: f64, cc: f64, d: f64| {
            (1.0 - t).powi(3) * a + 3.0 * (1.0 - t).powi(2) * t * b + 3.0 * (1.0 - t) * t * t * cc + t.powi(3) * d
        };
        pts.push([b(p0[0], p1[0], p2[0], q0[0]), b(p0[1], p1[1], p2[1], q0[1])]);
    }
    let mut r = 13.0;
    while r <= START_R {
        pts.push(outbound(j, r));
        r += 1.0;
    }
    path::resample(&pts, 0.5).unwrap()
}

fn turn_of(k: usize, j: usize) -> Turn {
    match (j + 4 - k) % 4 {
        2 => Turn::Through,
        1 => Turn::Right,
        3 => Turn::Left,
        _ => Turn::UTurn,
    }
}

fn group_of(k: usize) -> &'static str {
    if k.is_multiple_of(2) { "A" } else { "B" }
}

/// Whether `group` is green (0), yellow (1) or red (2) at `t`.
fn phase(group: &str, t: f64) -> u8 {
    let c = t.rem_euclid(CYCLE_S);
    let c = if group == "A" { c } else { (c + 30.0).rem_euclid(CYCLE_S) };
    if c < 24.0 {
        0
    } else if c < 27.0 {
        1
    } else {
        2
    }
}

/// Builds the fixture. `rate_per_leg_s` is the mean headway of arrivals per leg; movement
/// `rare` (entry, exit) gets exactly `rare_count` vehicles.
pub fn four_leg(seed: u64, minutes: f64, rotation: f64, offset: P, rare: (usize, usize), rare_count: usize) -> Fixture {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let noise = Normal::new(0.0, 0.25).unwrap();
    let tf = |p: P| {
        let (s, c) = rotation.sin_cos();
        [c * p[0] - s * p[1] + offset[0], s * p[0] + c * p[1] + offset[1]]
    };
    let duration = minutes * 60.0;
    let mut paths: BTreeMap<(usize, usize), Vec<P>> = BTreeMap::new();
    for k in 0..4 {
        for j in 0..4 {
            if j != k {
                paths.insert((k, j), local_path(k, j));
            }
        }
    }
    // Arrivals per leg.
    struct Veh {
        k: usize,
        j: usize,
        t_arrive: f64,
        s: f64,
        samples: Vec<Sample>,
        done: bool,
    }
    let mut vehicles: Vec<Veh> = Vec::new();
    let mut rare_left = rare_count;
    for k in 0..4 {
        let mut t = rng.random_range(0.0..5.0);
        while t < duration - 60.0 {
            let u: f64 = rng.random();
            let through = (k + 2) % 4;
            let right = (k + 1) % 4;
            let left = (k + 3) % 4;
            let mut j = if u < 0.5 {
                through
            } else if u < 0.75 {
                left
            } else {
                right
            };
            if (k, j) == rare {
                j = through;
            }
            if k == rare.0 && rare_left > 0 && rng.random::<f64>() < 0.2 {
                j = rare.1;
                rare_left -= 1;
            }
            vehicles.push(Veh { k, j, t_arrive: t, s: 0.0, samples: Vec::new(), done: false });
            t += 4.0 + rng.random_range(0.0..8.0);
        }
    }
    let s_stop = START_R - STOP_R;
    let steps = (duration / 0.1) as usize;
    for step in 0..steps {
        let t = step as f64 * 0.1;
        for k in 0..4 {
            let g = phase(group_of(k), t);
            // Vehicles of this leg in order of arrival (FIFO lane).
            let mut leader_s = f64::INFINITY;
            let mut leader_in_lane = true;
            for v in vehicles.iter_mut().filter(|v| v.k == k) {
                if v.done || v.t_arrive > t {
                    if v.t_arrive > t {
                        break;
                    }
                    continue;
                }
                let len = path::length(&paths[&(v.k, v.j)]);
                let mut next = v.s + 12.0 * 0.1;
                if leader_in_lane {
                    next = next.min(leader_s - 7.0);
                }
                let front = v.s + 2.5;
                let hold = g == 2 || (g == 1 && front < s_stop - 12.0);
                if hold && front <= s_stop + 1e-9 {
                    next = next.min(s_stop - 2.5);
                }
                v.s = next.max(v.s);
                // After the stop line the vehicle leaves the shared lane.
                leader_s = v.s;
                leader_in_lane = v.s < s_stop + 2.0;
                if v.s >= len {
                    v.done = true;
                    continue;
                }
                let poly = &paths[&(v.k, v.j)];
                let cum = path::cumulative(poly);
                let p = tf(path::point_at(poly, &cum, v.s));
                let local = path::point_at(poly, &cum, v.s);
                if path::dist(local, [0.0, 0.0]) <= FOV_R && rng.random::<f64>() > 0.05 {
                    v.samples.push(Sample {
                        t_s: t,
                        x_m: p[0] + noise.sample(&mut rng),
                        y_m: p[1] + noise.sample(&mut rng),
                        heading_rad: None,
                        speed_mps: None,
                    });
                }
            }
        }
    }
    let mut tracks = Vec::new();
    let mut counts: BTreeMap<(usize, usize), usize> = BTreeMap::new();
    for (n, v) in vehicles.into_iter().enumerate() {
        if v.samples.len() < 2 || !v.done {
            continue;
        }
        *counts.entry((v.k, v.j)).or_default() += 1;
        if rng.random::<f64>() < 0.05 {
            let cut = rng.random_range(1..v.samples.len());
            tracks.push(Track { id: format!("v{n}a"), class: AgentClass::Car, samples: v.samples[..cut].to_vec() });
            tracks.push(Track { id: format!("v{n}b"), class: AgentClass::Car, samples: v.samples[cut..].to_vec() });
        } else {
            tracks.push(Track { id: format!("v{n}"), class: AgentClass::Car, samples: v.samples });
        }
    }
    let mut signals = Vec::new();
    for group in ["A", "B"] {
        let mut changes = Vec::new();
        let mut last = u8::MAX;
        for step in 0..steps {
            let t = step as f64 * 0.1;
            let ph = phase(group, t);
            if ph != last {
                changes.push(SignalChange { t_s: t, raw_state: ["G", "y", "r"][ph as usize].into() });
                last = ph;
            }
        }
        signals.push(SignalLog { group_id: group.into(), changes });
    }
    let leg = |k: usize| format!("N{k}");
    let movements = paths
        .iter()
        .filter(|(kj, _)| counts.get(kj).copied().unwrap_or(0) > 0)
        .map(|(&(k, j), poly)| TruthMovement {
            id: format!("{}-{}", leg(k), leg(j)),
            entry_leg: leg(k),
            exit_leg: leg(j),
            turn: turn_of(k, j),
            lanes: vec![TruthLanePath {
                lane_ids: vec![format!("in{k}"), format!("out{j}")],
                shape: poly.iter().map(|p| tf(*p)).collect(),
                vehicles: counts[&(k, j)],
            }],
            stop_points: vec![tf(inbound(k, STOP_R))],
        })
        .collect::<Vec<_>>();
    let mut signal_groups: BTreeMap<String, Vec<String>> = BTreeMap::new();
    for m in &movements {
        let k: usize = m.entry_leg[1..].parse().unwrap();
        signal_groups.entry(group_of(k).to_string()).or_default().push(m.id.clone());
    }
    let recording = Recording { site_id: "fx".into(), tracks, signals, signal_mapping: SignalMapping::sumo_letters() };
    let truth = SiteTruth {
        site_id: "fx".into(),
        region: "R1".into(),
        field_of_view: FieldOfView { center: tf([0.0, 0.0]), radius_m: FOV_R },
        movements,
        signal_groups,
        track_ids: BTreeMap::new(),
        nominal_cycle_s: CYCLE_S,
        frame_rotation_rad: rotation,
        frame_offset_m: offset,
    };
    Fixture { recording, truth }
}
