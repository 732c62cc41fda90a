//! The vehicle tracks induction reads, prepared once: the induction's knobs, each track smoothed
//! with speeds from its positions, and the complete tracks grouped by entry and exit zone. The
//! movement paths ([`super::induce`](mod@super::induce)), stop lines ([`super::stop_lines`]) and the signal
//! association ([`super::association`]) all read these, so none of them imports another.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::path::{self, P};
use super::zones::{self, ObservedRegion};
use super::{Zone, ZoneKind};
use crate::data::{AgentClass, Recording, Track};

/// Knobs of the induction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct InduceConfig {
    /// A movement needs at least this many complete tracks to be kept (default 1, the paper's
    /// "a single trajectory belonging to the movement class"; `geometry curve` measures what
    /// more tracks buy).
    pub min_support: usize,
    /// Uploaded zones to group by instead of the induced ones.
    pub zones: Option<Vec<Zone>>,
    /// A track end lies at the edge of the observed region when it is this close to it, metres.
    pub edge_margin_m: f64,
    /// End points further apart than this (arc at the edge, metres) start a new zone.
    pub zone_gap_m: f64,
    /// A zone needs at least this many end points.
    pub min_zone_points: usize,
    /// Arc-length resampling step of the tracks, metres.
    pub resample_m: f64,
    /// Length of the directed segments of the output polylines, metres.
    pub segment_length_m: f64,
    /// At most this many tracks (evenly spread in time) enter a movement's DTW summary.
    pub max_tracks_per_movement: usize,
    /// DTW barycentre-averaging iterations.
    pub dba_iterations: usize,
    /// A vehicle stops below this speed and stays stopped below 1.5 times it, m/s.
    pub stop_speed_mps: f64,
    /// A stop lasts at least this long, seconds.
    pub min_stop_s: f64,
}

impl Default for InduceConfig {
    fn default() -> Self {
        InduceConfig {
            min_support: 1,
            zones: None,
            edge_margin_m: 8.0,
            zone_gap_m: 6.0,
            min_zone_points: 2,
            resample_m: 1.0,
            segment_length_m: 2.0,
            max_tracks_per_movement: 40,
            dba_iterations: 6,
            stop_speed_mps: 0.8,
            min_stop_s: 1.0,
        }
    }
}

/// A vehicle track ready for geometry: positions smoothed over ±0.2 s, speeds from positions.
#[derive(Debug, Clone)]
pub struct SmoothedTrack {
    /// Index of the track in the recording.
    pub index: usize,
    /// Class.
    pub class: AgentClass,
    /// Sample times, seconds.
    pub t: Vec<f64>,
    /// Smoothed positions.
    pub pts: Vec<P>,
    /// Speed from smoothed positions over ±1 s (the sensing noise is correlated over about a
    /// second), m/s.
    pub speed: Vec<f64>,
}

impl SmoothedTrack {
    /// The track's path resampled by arc length, with stationary jitter removed first.
    pub fn path(&self, spacing: f64) -> Option<Vec<P>> {
        let mut kept: Vec<P> = Vec::with_capacity(self.pts.len());
        for p in &self.pts {
            if kept.last().is_none_or(|q| path::dist(*q, *p) >= 0.5 * spacing) {
                kept.push(*p);
            }
        }
        if let (Some(last), Some(end)) = (kept.last().copied(), self.pts.last())
            && last != *end
        {
            kept.push(*end);
        }
        path::resample(&kept, spacing)
    }
}

/// Vehicles whose paths follow lanes (not pedestrians or bicycles).
pub fn is_lane_vehicle(class: AgentClass) -> bool {
    matches!(class, AgentClass::Car | AgentClass::Truck | AgentClass::Bus | AgentClass::Motorcycle)
}

/// Smooths and differentiates one track; `None` for too-short tracks.
pub fn prepare(index: usize, track: &Track) -> Option<SmoothedTrack> {
    let s = &track.samples;
    if s.len() < 5 {
        return None;
    }
    let t: Vec<f64> = s.iter().map(|x| x.t_s).collect();
    let n = s.len();
    let mut pts = Vec::with_capacity(n);
    let (mut lo, mut hi) = (0usize, 0usize);
    for i in 0..n {
        while t[i] - t[lo] > 0.25 {
            lo += 1;
        }
        while hi + 1 < n && t[hi + 1] - t[i] <= 0.25 {
            hi += 1;
        }
        let k = (hi - lo + 1) as f64;
        let (x, y) = s[lo..=hi].iter().fold((0.0, 0.0), |(x, y), q| (x + q.x_m, y + q.y_m));
        pts.push([x / k, y / k]);
    }
    let mut speed = Vec::with_capacity(n);
    let (mut lo, mut hi) = (0usize, 0usize);
    for i in 0..n {
        while t[i] - t[lo] > 1.05 {
            lo += 1;
        }
        while hi + 1 < n && t[hi + 1] - t[i] <= 1.05 {
            hi += 1;
        }
        let dt = t[hi] - t[lo];
        speed.push(if dt > 0.0 { path::dist(pts[lo], pts[hi]) / dt } else { 0.0 });
    }
    Some(SmoothedTrack { index, class: track.class, t, pts, speed })
}

/// The outcome of movement grouping.
#[derive(Debug, Clone)]
pub struct Grouping {
    /// The observed region.
    pub region: ObservedRegion,
    /// Zones (induced or uploaded).
    pub zones: Vec<Zone>,
    /// Every lane-vehicle track, prepared.
    pub prepared: Vec<SmoothedTrack>,
    /// (entry zone, exit zone) → indices into `prepared` of its complete tracks, in time order.
    pub groups: BTreeMap<(String, String), Vec<usize>>,
}

/// Finds the zones (unless `cfg.zones` gives them) and groups the complete tracks.
pub fn group(recording: &Recording, cfg: &InduceConfig) -> Grouping {
    let prepared: Vec<SmoothedTrack> =
        recording.tracks.iter().enumerate().filter(|(_, t)| is_lane_vehicle(t.class)).filter_map(|(i, t)| prepare(i, t)).collect();
    let mut samples = Vec::new();
    let mut endpoints = Vec::new();
    for p in &prepared {
        samples.extend(p.pts.iter().step_by(3).copied());
        endpoints.push(p.pts[0]);
        endpoints.push(*p.pts.last().unwrap());
    }
    let region = ObservedRegion::estimate(&samples, &endpoints);
    let moved = |p: &SmoothedTrack| path::travels_beyond(p.pts.iter().copied(), 10.0);
    let zones = match &cfg.zones {
        Some(z) => z.clone(),
        None => {
            let starts: Vec<P> =
                prepared.iter().filter(|p| moved(p) && region.at_edge(p.pts[0], cfg.edge_margin_m)).map(|p| p.pts[0]).collect();
            let ends: Vec<P> = prepared
                .iter()
                .filter(|p| moved(p) && region.at_edge(*p.pts.last().unwrap(), cfg.edge_margin_m))
                .map(|p| *p.pts.last().unwrap())
                .collect();
            zones::find_zones(region.center, &starts, &ends, cfg.zone_gap_m, cfg.min_zone_points)
        }
    };
    let mut groups: BTreeMap<(String, String), Vec<usize>> = BTreeMap::new();
    let mut order: Vec<usize> = (0..prepared.len()).collect();
    order.sort_by(|&a, &b| prepared[a].t[0].total_cmp(&prepared[b].t[0]));
    for i in order {
        let p = &prepared[i];
        if !moved(p) {
            continue;
        }
        let (Some(entry), Some(exit)) =
            (zones::zone_of(&zones, ZoneKind::Entry, p.pts[0]), zones::zone_of(&zones, ZoneKind::Exit, *p.pts.last().unwrap()))
        else {
            continue;
        };
        groups.entry((entry.id.clone(), exit.id.clone())).or_default().push(i);
    }
    Grouping { region, zones, prepared, groups }
}

/// Picks at most `max` items evenly spread over `items`.
pub fn spread<T: Clone>(items: &[T], max: usize) -> Vec<T> {
    if items.len() <= max {
        return items.to_vec();
    }
    (0..max).map(|k| items[k * items.len() / max].clone()).collect()
}
