//! A site's live feed, without HTTP: the observations a dashboard posts as they arrive (track
//! samples and signal changes) held in a bounded rolling buffer, and the [`PredictRequest`] for
//! the vehicles the buffer currently sees, which the service predicts at a stream's rate.
//!
//! * The buffer's clock is the newest time posted (a sample or a signal change), on the
//!   client's own clock like `/v1/predict`'s; samples older than [`LIVE_WINDOW_S`] before it
//!   fall off, and a track with no sample left goes. A signal group keeps the change in force
//!   at the window's start and every later one.
//! * A post is checked whole before anything is buffered (values as `/v1/predict` checks them,
//!   each track's and group's times increasing across posts): a refused post changes nothing.
//! * A vehicle is *current* when its last sample is within [`CURRENT_WITHIN_S`] of the newest
//!   track sample and its last [`MIN_LIVE_HISTORY_SAMPLES`] samples lie on consecutive 10 Hz
//!   steps; the [`MAX_TARGETS`] current vehicles nearest the site's [`anchor_of`] (ties by id)
//!   are the targets, every other buffered track is context.

use std::collections::{BTreeMap, HashSet};

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::predict::{
    ContextInput, FieldError, MAX_CONTEXT_TRACKS, MAX_TARGETS, PredictRequest, TargetInput, check_consecutive, check_finite, check_samples,
    field_err,
};
use crate::data::{DT_S, SignalChange, SignalLog, Track};
use crate::geometry::SiteGeometry;

/// Seconds of samples the buffer keeps before its newest time.
pub const LIVE_WINDOW_S: f64 = 30.0;
/// Most tracks a site's buffer holds (a prediction's context bound); a new track beyond it
/// evicts the track seen longest ago.
pub const MAX_LIVE_TRACKS: usize = MAX_CONTEXT_TRACKS;
/// Most signal groups a site's buffer holds; a post naming another one is refused.
pub const MAX_LIVE_SIGNAL_GROUPS: usize = 64;
/// Most changes a signal group keeps (and a post may carry for one group); older ones go first.
pub const MAX_LIVE_SIGNAL_CHANGES: usize = 300;
/// Most samples one track may carry in one post: the window at 10 Hz.
pub const MAX_POSTED_SAMPLES: usize = 301;
/// Longest track or signal group id, characters.
pub const MAX_LIVE_ID_CHARS: usize = 128;
/// Longest raw signal label, characters.
pub const MAX_RAW_STATE_CHARS: usize = 64;
/// A vehicle whose last sample is this close to the newest track sample is current, seconds.
pub const CURRENT_WITHIN_S: f64 = 0.5;
/// Consecutive 10 Hz samples a current vehicle needs: the model's 20 history steps and the one
/// before, from which the first heading is derived.
pub const MIN_LIVE_HISTORY_SAMPLES: usize = crate::data::windows::HISTORY_STEPS + 1;

/// Successive samples of a track must be at least one 10 Hz step apart (within 1 %).
const MIN_STEP_S: f64 = 0.99 * DT_S;

/// `POST /v1/sites/{id}/live`'s body: what arrived since the last post.
#[derive(Debug, Clone, Default, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Observations {
    /// New samples per track (at most 256 tracks, each 1–301 samples at least 0.1 s apart and
    /// after the track's buffered ones; a track's class must stay the same).
    #[serde(default)]
    #[schema(max_items = 256)]
    pub tracks: Vec<Track>,
    /// New signal changes per group (at most 64 groups, each 1–300 changes in increasing time
    /// and after the group's buffered ones; the site's signal mapping reads the raw labels).
    #[serde(default)]
    #[schema(max_items = 64)]
    pub signals: Vec<SignalLog>,
}

/// The buffer after a post.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct FeedState {
    /// The site.
    pub site_id: String,
    /// The buffer's clock: the newest time posted, seconds (absent while nothing was posted).
    pub buffer_end_s: Option<f64>,
    /// Seconds kept before `buffer_end_s`.
    pub window_s: f64,
    /// Tracks buffered.
    pub tracks: usize,
    /// Samples buffered.
    pub samples: usize,
    /// Signal groups buffered.
    pub signal_groups: usize,
    /// Vehicles a stream would predict now (current, with enough consecutive history), before
    /// the cap of 16 targets.
    pub current_vehicles: usize,
    /// Samples this post added.
    pub samples_added: usize,
    /// Samples that fell off the window with this post (posted ones older than the window
    /// included).
    pub samples_expired: usize,
    /// Tracks evicted by this post to keep the buffer at 256 tracks.
    pub tracks_evicted: usize,
}

/// One site's rolling buffer.
#[derive(Debug, Clone, Default)]
pub struct SiteFeed {
    tracks: BTreeMap<String, Track>,
    signals: BTreeMap<String, Vec<SignalChange>>,
    end_s: Option<f64>,
    version: u64,
}

/// What the buffer asks to predict now.
#[derive(Debug, Clone)]
pub struct LiveScene {
    /// The buffer's clock when the scene was taken, seconds.
    pub buffer_end_s: Option<f64>,
    /// The buffer's version (it grows with every accepted post).
    pub version: u64,
    /// The request: the targets, every other track as context, the signal log.
    pub request: PredictRequest,
    /// Current vehicles left out by the cap of 16 targets (they are context).
    pub omitted_targets: Vec<String>,
}

fn check_id(field: impl FnOnce() -> String, id: &str) -> Result<(), FieldError> {
    if id.trim().is_empty() || id.chars().count() > MAX_LIVE_ID_CHARS {
        return Err(field_err(field(), format!("must be 1–{MAX_LIVE_ID_CHARS} characters, not blank")));
    }
    Ok(())
}

impl SiteFeed {
    /// The buffer's version: 0 while empty, one more with every accepted post.
    pub fn version(&self) -> u64 {
        self.version
    }

    /// The buffer's clock: the newest time posted, seconds.
    pub fn buffer_end_s(&self) -> Option<f64> {
        self.end_s
    }

    /// Checks `posted` whole, then adds it to the buffer and lets what is older than the window
    /// fall off. An error names the offending field (`tracks[2].samples[0].t_s`) and leaves the
    /// buffer as it was.
    pub fn accept(&mut self, site_id: &str, posted: Observations) -> Result<FeedState, FieldError> {
        self.check(&posted)?;
        let mut samples_added = 0;
        let mut tracks_evicted = 0;
        let mut newest = self.end_s.unwrap_or(f64::NEG_INFINITY);
        for track in posted.tracks {
            samples_added += track.samples.len();
            newest = newest.max(track.samples.last().map_or(newest, |s| s.t_s));
            if let Some(buffered) = self.tracks.get_mut(&track.id) {
                buffered.samples.extend(track.samples);
                continue;
            }
            if self.tracks.len() >= MAX_LIVE_TRACKS {
                let stalest = self.tracks.values().min_by(|a, b| last_t(a).total_cmp(&last_t(b))).map(|t| t.id.clone());
                if let Some(id) = stalest {
                    self.tracks.remove(&id);
                    tracks_evicted += 1;
                }
            }
            self.tracks.insert(track.id.clone(), track);
        }
        for log in posted.signals {
            newest = newest.max(log.changes.last().map_or(newest, |c| c.t_s));
            self.signals.entry(log.group_id).or_default().extend(log.changes);
        }
        if newest.is_finite() {
            self.end_s = Some(newest);
        }
        let samples_expired = self.fall_off();
        self.version += 1;
        Ok(FeedState { samples_added, samples_expired, tracks_evicted, ..self.state(site_id) })
    }

    /// The buffer as it is (nothing added, expired or evicted).
    pub fn state(&self, site_id: &str) -> FeedState {
        FeedState {
            site_id: site_id.to_string(),
            buffer_end_s: self.end_s,
            window_s: LIVE_WINDOW_S,
            tracks: self.tracks.len(),
            samples: self.tracks.values().map(|t| t.samples.len()).sum(),
            signal_groups: self.signals.len(),
            current_vehicles: self.current().len(),
            samples_added: 0,
            samples_expired: 0,
            tracks_evicted: 0,
        }
    }

    fn check(&self, posted: &Observations) -> Result<(), FieldError> {
        if posted.tracks.len() > MAX_LIVE_TRACKS {
            return Err(field_err("tracks", format!("at most {MAX_LIVE_TRACKS} tracks per post (got {})", posted.tracks.len())));
        }
        if posted.signals.len() > MAX_LIVE_SIGNAL_GROUPS {
            return Err(field_err("signals", format!("at most {MAX_LIVE_SIGNAL_GROUPS} groups per post (got {})", posted.signals.len())));
        }
        let mut ids = HashSet::new();
        for (i, track) in posted.tracks.iter().enumerate() {
            let field = format!("tracks[{i}]");
            check_id(|| format!("{field}.id"), &track.id)?;
            if !ids.insert(track.id.as_str()) {
                return Err(field_err(format!("{field}.id"), format!("duplicate id {:?} in this post", track.id)));
            }
            if track.samples.is_empty() || track.samples.len() > MAX_POSTED_SAMPLES {
                return Err(field_err(
                    format!("{field}.samples"),
                    format!("needs 1–{MAX_POSTED_SAMPLES} samples (got {})", track.samples.len()),
                ));
            }
            check_samples(&format!("{field}.samples"), &track.samples)?;
            let buffered = self.tracks.get(&track.id);
            if let Some(b) = buffered
                && b.class != track.class
            {
                return Err(field_err(
                    format!("{field}.class"),
                    format!("track {:?} is buffered as {}, not {}", track.id, b.class.as_str(), track.class.as_str()),
                ));
            }
            let mut previous = buffered.map(last_t);
            for (j, s) in track.samples.iter().enumerate() {
                if let Some(p) = previous
                    && s.t_s - p < MIN_STEP_S
                {
                    return Err(field_err(
                        format!("{field}.samples[{j}].t_s"),
                        format!("must be at least one 10 Hz step (0.1 s) after the track's previous sample at {p} s (got {} s)", s.t_s),
                    ));
                }
                previous = Some(s.t_s);
            }
        }
        let mut groups = HashSet::new();
        let mut new_groups = 0;
        for (i, log) in posted.signals.iter().enumerate() {
            let field = format!("signals[{i}]");
            check_id(|| format!("{field}.group_id"), &log.group_id)?;
            if !groups.insert(log.group_id.as_str()) {
                return Err(field_err(format!("{field}.group_id"), format!("duplicate group {:?} in this post", log.group_id)));
            }
            let buffered = self.signals.get(&log.group_id);
            if buffered.is_none() {
                new_groups += 1;
                if self.signals.len() + new_groups > MAX_LIVE_SIGNAL_GROUPS {
                    return Err(field_err(
                        format!("{field}.group_id"),
                        format!("the buffer holds {MAX_LIVE_SIGNAL_GROUPS} signal groups already"),
                    ));
                }
            }
            if log.changes.is_empty() || log.changes.len() > MAX_LIVE_SIGNAL_CHANGES {
                return Err(field_err(
                    format!("{field}.changes"),
                    format!("needs 1–{MAX_LIVE_SIGNAL_CHANGES} changes (got {})", log.changes.len()),
                ));
            }
            let mut previous = buffered.and_then(|c| c.last()).map(|c| c.t_s);
            for (j, change) in log.changes.iter().enumerate() {
                check_finite(|| format!("{field}.changes[{j}].t_s"), change.t_s)?;
                if let Some(p) = previous
                    && change.t_s <= p
                {
                    return Err(field_err(
                        format!("{field}.changes[{j}].t_s"),
                        format!("must be after the group's previous change at {p} s (got {} s)", change.t_s),
                    ));
                }
                if change.raw_state.trim().is_empty() || change.raw_state.chars().count() > MAX_RAW_STATE_CHARS {
                    return Err(field_err(
                        format!("{field}.changes[{j}].raw_state"),
                        format!("must be 1–{MAX_RAW_STATE_CHARS} characters"),
                    ));
                }
                previous = Some(change.t_s);
            }
        }
        Ok(())
    }

    /// Drops what is older than the window: samples (returning how many), empty tracks, and
    /// signal changes before the one in force at the window's start (and beyond a group's cap).
    fn fall_off(&mut self) -> usize {
        let Some(end) = self.end_s else { return 0 };
        let start = end - LIVE_WINDOW_S;
        let mut expired = 0;
        for track in self.tracks.values_mut() {
            let old = track.samples.partition_point(|s| s.t_s < start);
            expired += old;
            track.samples.drain(..old);
        }
        self.tracks.retain(|_, t| !t.samples.is_empty());
        for changes in self.signals.values_mut() {
            let in_force = changes.partition_point(|c| c.t_s <= start).saturating_sub(1);
            let over = changes.len().saturating_sub(MAX_LIVE_SIGNAL_CHANGES);
            changes.drain(..in_force.max(over));
        }
        expired
    }

    /// The current vehicles: (track, last position).
    fn current(&self) -> Vec<&Track> {
        let Some(newest) = self.tracks.values().map(last_t).max_by(f64::total_cmp) else { return Vec::new() };
        self.tracks
            .values()
            .filter(|t| t.class.is_vehicle() && last_t(t) >= newest - CURRENT_WITHIN_S - 1e-9)
            .filter(|t| {
                let n = t.samples.len();
                n >= MIN_LIVE_HISTORY_SAMPLES && check_consecutive("", &t.samples[n - MIN_LIVE_HISTORY_SAMPLES..], 1).is_ok()
            })
            .collect()
    }

    /// The scene to predict now with `horizon_steps` and `samples` at `site_id`: the
    /// [`MAX_TARGETS`] current vehicles nearest `anchor` (ties by id) as targets, with their
    /// buffered samples as history; `None` when no vehicle is current.
    pub fn scene(&self, site_id: &str, horizon_steps: u32, samples: u32, anchor: [f64; 2]) -> Option<LiveScene> {
        let mut current = self.current();
        if current.is_empty() {
            return None;
        }
        let distance = |t: &Track| t.samples.last().map_or(f64::INFINITY, |s| (s.x_m - anchor[0]).hypot(s.y_m - anchor[1]));
        current.sort_by(|a, b| distance(a).total_cmp(&distance(b)).then_with(|| a.id.cmp(&b.id)));
        let omitted_targets = current.iter().skip(MAX_TARGETS).map(|t| t.id.clone()).collect();
        current.truncate(MAX_TARGETS);
        let targets: Vec<TargetInput> = current
            .iter()
            .map(|t| TargetInput { id: t.id.clone(), class: t.class, history: t.samples.clone(), observed_future: None })
            .collect();
        let chosen: HashSet<&str> = current.iter().map(|t| t.id.as_str()).collect();
        let tracks = self.tracks.values().filter(|t| !chosen.contains(t.id.as_str())).cloned().collect();
        let signals =
            self.signals.iter().map(|(group_id, changes)| SignalLog { group_id: group_id.clone(), changes: changes.clone() }).collect();
        Some(LiveScene {
            buffer_end_s: self.end_s,
            version: self.version,
            request: PredictRequest {
                site_id: site_id.to_string(),
                horizon_steps,
                samples,
                seed: None,
                targets,
                context: ContextInput { tracks, signals },
                format: None,
            },
            omitted_targets,
        })
    }
}

impl LiveScene {
    /// Moves the target that `field` (a prediction error's field, `targets[3].history[20]`)
    /// names into the context and returns its id: a target the prediction refuses (a stopped
    /// car whose heading cannot be derived) must not keep the others from being predicted.
    /// `None` when the field names no target.
    pub fn demote(&mut self, field: &str) -> Option<String> {
        let index: usize = field.strip_prefix("targets[")?.split(']').next()?.parse().ok()?;
        if index >= self.request.targets.len() {
            return None;
        }
        let target = self.request.targets.remove(index);
        self.request.context.tracks.push(Track { id: target.id.clone(), class: target.class, samples: target.history });
        Some(target.id)
    }
}

/// The time of a track's last sample (−∞ for an empty one).
fn last_t(track: &Track) -> f64 {
    track.samples.last().map_or(f64::NEG_INFINITY, |s| s.t_s)
}

/// The point a site's targets are ranked by distance from: the mean of its stop lines' midpoints,
/// else of its movement paths' vertices, else the frame's origin.
pub fn anchor_of(geometry: &SiteGeometry) -> [f64; 2] {
    let mean = |points: &mut dyn Iterator<Item = [f64; 2]>| {
        let (mut sum, mut n) = ([0.0, 0.0], 0usize);
        for p in points {
            sum = [sum[0] + p[0], sum[1] + p[1]];
            n += 1;
        }
        (n > 0).then(|| [sum[0] / n as f64, sum[1] / n as f64])
    };
    let mut midpoints =
        geometry.stop_lines.iter().map(|l| [(l.segment[0][0] + l.segment[1][0]) / 2.0, (l.segment[0][1] + l.segment[1][1]) / 2.0]);
    let mut vertices = geometry.movements.iter().flat_map(|m| m.polyline.iter().copied());
    mean(&mut midpoints).or_else(|| mean(&mut vertices)).unwrap_or([0.0, 0.0])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::{AgentClass, Sample};

    fn car(id: &str, from_step: i64, n: i64, x0: f64) -> Track {
        let samples = (from_step..from_step + n)
            .map(|k| Sample { t_s: k as f64 * DT_S, x_m: x0 + 0.8 * k as f64, y_m: 0.0, heading_rad: None, speed_mps: None })
            .collect();
        Track { id: id.into(), class: AgentClass::Car, samples }
    }

    fn post(tracks: Vec<Track>) -> Observations {
        Observations { tracks, signals: Vec::new() }
    }

    #[test]
    fn samples_fall_off_the_window_and_times_must_increase() {
        let mut feed = SiteFeed::default();
        let state = feed.accept("s", post(vec![car("a", 0, 25, 0.0)])).unwrap();
        assert_eq!((state.samples_added, state.current_vehicles), (25, 1));
        assert!((state.buffer_end_s.unwrap() - 2.4).abs() < 1e-9);
        // 40 s later: the old samples fall off, the new ones stay.
        let state = feed.accept("s", post(vec![car("a", 400, 5, 0.0)])).unwrap();
        assert_eq!((state.samples, state.samples_expired, state.current_vehicles), (5, 25, 0));
        // Not after the buffered sample: refused, naming the field, and nothing changes.
        let err = feed.accept("s", post(vec![car("b", 0, 3, 0.0), car("a", 404, 2, 0.0)])).unwrap_err();
        assert_eq!(err.field, "tracks[1].samples[0].t_s");
        assert_eq!(feed.state("s").tracks, 1);
        let mut nan = car("c", 500, 2, 0.0);
        nan.samples[1].y_m = f64::NAN;
        assert_eq!(feed.accept("s", post(vec![nan])).unwrap_err().field, "tracks[0].samples[1].y_m");
    }

    #[test]
    fn the_nearest_current_vehicles_are_the_targets() {
        let mut feed = SiteFeed::default();
        let mut tracks: Vec<Track> = (0..20).map(|i| car(&format!("v{i:02}"), 0, 30, -10.0 * i as f64)).collect();
        tracks.push(car("short", 20, 10, 0.0));
        tracks.push(car("gone", 0, 22, 0.0));
        let state = feed.accept("s", post(tracks)).unwrap();
        assert_eq!(state.current_vehicles, 20);
        let mut scene = feed.scene("s", 10, 2, [23.2, 0.0]).unwrap();
        let ids: Vec<&str> = scene.request.targets.iter().map(|t| t.id.as_str()).collect();
        assert_eq!(ids.len(), MAX_TARGETS);
        assert_eq!(ids[0], "v00");
        assert_eq!(scene.omitted_targets, ["v16", "v17", "v18", "v19"]);
        assert_eq!(scene.request.context.tracks.len(), 6);
        assert_eq!(scene.demote("targets[0].history[3]").as_deref(), Some("v00"));
        assert_eq!(scene.request.targets.len(), MAX_TARGETS - 1);
        assert_eq!(scene.demote("context.tracks[0]"), None);
    }
}
