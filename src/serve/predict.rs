//! Prediction for the service, without HTTP: a request (ego histories, replayed context, horizon,
//! samples) is validated and turned into [`Recording`]s, harmonized with the site's
//! [`SceneMap`], and rolled out by [`model::rollout`](mod@crate::model::rollout); several prepared requests for one
//! checkpoint roll out together in [`run_batch`].
//!
//! * Each sample's log-likelihood is the sum, over its generated steps, of the log-density of
//!   its own displacement under the mixture it was drawn from (nats).
//! * The observed-future NLL is the teacher-forced mean per-step NLL of the observed
//!   displacements (nats per step), the model's training loss on that window.
//! * Target j of a request with seed s draws from its own generator seeded by
//!   [`target_seed`]`(s, j)`, so a request's trajectories do not depend on which other requests
//!   share its batch.

use std::collections::HashSet;
use std::sync::Arc;

use candle_core::DType;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::data::hints::{self, HintTolerance, HintWarning};
use crate::data::{AgentClass, DT_S, Recording, Sample, SignalLog, SignalMapping, Track};
use crate::harmonize::map::SceneMap;
use crate::harmonize::{HarmonizeConfig, Harmonizer, Pose, SceneTokens};
use crate::model::{self, Batch, Mode, PhaseShift, RolloutConfig, Scenario, Window};

pub use crate::data::windows::MAX_HORIZON_STEPS;
/// Most samples per target.
pub const MAX_SAMPLES: u32 = 64;
/// Most targets per request.
pub const MAX_TARGETS: usize = 16;
/// Most context tracks per request.
pub const MAX_CONTEXT_TRACKS: usize = 256;
/// Longest accepted history, samples.
pub const MAX_HISTORY_SAMPLES: usize = 600;
/// Largest accepted coordinate magnitude, metres (a site frame, not a planet).
pub const MAX_COORDINATE_M: f64 = 1.0e6;

/// One target to predict.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TargetInput {
    /// The target's id (unique in the request, distinct from context track ids).
    pub id: String,
    /// Road-user class; a vehicle class (default `car`; `pedestrian` is refused: pedestrians
    /// are context only).
    #[serde(default = "default_class")]
    pub class: AgentClass,
    /// Observed states at 10 Hz, oldest first, site frame; at least 20, the last 20 on
    /// consecutive steps. The last one is the current state. Each of the last 20 needs a
    /// heading: `heading_rad`, or one derived from earlier positions (the backward chord of
    /// `data::kinematics`; without `heading_rad`, send at least 21).
    #[schema(min_items = 20, max_items = 600)]
    pub history: Vec<Sample>,
    /// The observed future after the history (consecutive steps from one step after the last
    /// history sample, at most the horizon): when given, its teacher-forced NLL is returned.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(min_items = 1, max_items = 100)]
    pub observed_future: Option<Vec<Sample>>,
}

fn default_class() -> AgentClass {
    AgentClass::Car
}

/// The replayed context: other road users and the signal log, site frame, over the history
/// and horizon.
#[derive(Debug, Clone, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ContextInput {
    /// Neighbour and pedestrian tracks (at most 256; ids distinct from each other and from
    /// the targets', samples strictly increasing in time).
    #[serde(default)]
    #[schema(max_items = 256)]
    pub tracks: Vec<Track>,
    /// Signal groups' state changes (the controller's raw labels; the site maps them), in
    /// increasing time.
    #[serde(default)]
    pub signals: Vec<SignalLog>,
}

/// `POST /v1/predict`'s body.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PredictRequest {
    /// A registered, ready site.
    pub site_id: String,
    /// Steps to generate at 10 Hz, 1–100 (≤ 10 s).
    #[schema(minimum = 1, maximum = 100)]
    pub horizon_steps: u32,
    /// Samples per target, 1–64.
    #[schema(minimum = 1, maximum = 64)]
    pub samples: u32,
    /// Sampling seed; the same seed gives the same trajectories. Drawn when absent (and
    /// returned).
    #[serde(default)]
    pub seed: Option<u64>,
    /// The targets (1–16).
    #[schema(min_items = 1, max_items = 16)]
    pub targets: Vec<TargetInput>,
    /// Replayed context.
    #[serde(default)]
    pub context: ContextInput,
    /// Answer format: `json` (default) or `geojson` (RFC 7946 in WGS84, for a site with an
    /// origin); `Accept: application/geo+json` asks for GeoJSON too.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub format: Option<AnswerFormat>,
}

/// The shape of a prediction answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum AnswerFormat {
    /// The JSON answer, site frame.
    Json,
    /// A GeoJSON FeatureCollection, WGS84.
    Geojson,
}

/// A request that failed validation: the offending field (a JSON path) and why.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct FieldError {
    /// JSON path of the field.
    pub field: String,
    /// What is wrong.
    pub message: String,
}

pub(super) fn field_err(field: impl Into<String>, message: impl Into<String>) -> FieldError {
    FieldError { field: field.into(), message: message.into() }
}

/// One generated pose.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct PosePoint {
    /// Time, seconds, on the request's clock.
    pub t_s: f64,
    /// Position, metres, site frame.
    pub x_m: f64,
    /// Position, metres, site frame.
    pub y_m: f64,
    /// Heading, radians, counter-clockwise from +x.
    pub heading_rad: f64,
}

/// One sampled future.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SampleOutput {
    /// The poses after each generated step.
    pub trajectory: Vec<PosePoint>,
    /// Sum of the per-step log-densities of this sample's own displacements, nats.
    pub log_likelihood: f64,
}

/// The prediction of one target.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct TargetOutput {
    /// The target's id.
    pub id: String,
    /// The seed its samples were drawn with.
    pub seed: u64,
    /// The samples.
    pub samples: Vec<SampleOutput>,
    /// Teacher-forced mean per-step NLL of the observed future (nats), when one was given.
    pub observed_future_nll: Option<f64>,
    /// Observed steps that NLL covers.
    pub observed_future_steps: Option<usize>,
}

/// A validated request, ready to roll out.
#[derive(Debug, Clone)]
pub struct Prepared {
    /// The rollout scene: targets' histories and the context.
    pub(super) recording: Arc<Recording>,
    /// As `recording`, with the observed futures appended (teacher forcing only).
    pub(super) observed: Option<Arc<Recording>>,
    /// The site's scene map.
    pub(super) map: Arc<SceneMap>,
    /// Track index of each target in both recordings.
    pub(super) targets: Vec<usize>,
    /// Target ids, in request order.
    pub(super) ids: Vec<String>,
    /// Each target's generator seed ([`target_seed`]).
    pub(super) seeds: Vec<u64>,
    /// Number of observed future samples per target.
    pub(super) future_len: Vec<usize>,
    /// Generated steps.
    pub horizon_steps: usize,
    /// Samples per target.
    pub samples: usize,
    /// The request's seed.
    pub seed: u64,
    /// Speed or heading hints of the request that disagreed with their positions and were
    /// ignored ([`crate::data::hints`]).
    pub warnings: Vec<HintWarning>,
}

impl Prepared {
    /// Targets of the request.
    pub fn target_count(&self) -> usize {
        self.targets.len()
    }
}

/// The seed of target `index` of a request seeded `seed` (SplitMix64 of their combination).
pub fn target_seed(seed: u64, index: usize) -> u64 {
    let mut z = seed ^ (index as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(0xD1B5_4A32_D192_ED03);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A number a client sent (a coordinate, a time, a speed) must be finite and within
/// ±[`MAX_COORDINATE_M`]; `field` names it.
pub(super) fn check_finite(field: impl FnOnce() -> String, v: f64) -> Result<(), FieldError> {
    if !v.is_finite() || v.abs() > MAX_COORDINATE_M {
        return Err(field_err(field(), format!("must be finite and within ±{MAX_COORDINATE_M} ({v})")));
    }
    Ok(())
}

/// Every value of `samples` finite and in range ([`check_finite`]), speeds not negative; errors
/// name `field[i].name`.
pub(super) fn check_samples(field: &str, samples: &[Sample]) -> Result<(), FieldError> {
    for (i, s) in samples.iter().enumerate() {
        for (name, v) in
            [("t_s", Some(s.t_s)), ("x_m", Some(s.x_m)), ("y_m", Some(s.y_m)), ("heading_rad", s.heading_rad), ("speed_mps", s.speed_mps)]
        {
            if let Some(v) = v {
                check_finite(|| format!("{field}[{i}].{name}"), v)?;
            }
        }
        if s.speed_mps.is_some_and(|v| v < 0.0) {
            return Err(field_err(format!("{field}[{i}].speed_mps"), "must not be negative"));
        }
    }
    Ok(())
}

/// Steps between consecutive samples (from index `from` on) must be exactly one (within 1 % of
/// Δt); errors name `field[i].t_s`.
pub(super) fn check_consecutive(field: &str, samples: &[Sample], from: usize) -> Result<(), FieldError> {
    for i in from.max(1)..samples.len() {
        let dt = samples[i].t_s - samples[i - 1].t_s;
        if (dt - DT_S).abs() > 0.01 * DT_S {
            return Err(field_err(
                format!("{field}[{i}].t_s"),
                format!("samples must be consecutive 10 Hz steps (Δt = {dt:.4} s, expected 0.1 s)"),
            ));
        }
    }
    Ok(())
}

/// Validates `request` against the site's map and signal mapping and builds its recordings.
/// `history_steps` is the model's history T_h (the minimum history length).
pub fn prepare(
    request: PredictRequest,
    map: Arc<SceneMap>,
    signal_mapping: &SignalMapping,
    history_steps: usize,
    drawn_seed: u64,
) -> Result<Prepared, FieldError> {
    if request.horizon_steps == 0 || request.horizon_steps > MAX_HORIZON_STEPS {
        return Err(field_err("horizon_steps", format!("must be 1–{MAX_HORIZON_STEPS} (got {})", request.horizon_steps)));
    }
    if request.samples == 0 || request.samples > MAX_SAMPLES {
        return Err(field_err("samples", format!("must be 1–{MAX_SAMPLES} (got {})", request.samples)));
    }
    if request.targets.is_empty() || request.targets.len() > MAX_TARGETS {
        return Err(field_err("targets", format!("needs 1–{MAX_TARGETS} targets (got {})", request.targets.len())));
    }
    if request.context.tracks.len() > MAX_CONTEXT_TRACKS {
        return Err(field_err("context.tracks", format!("at most {MAX_CONTEXT_TRACKS} tracks")));
    }
    let min_history = history_steps.max(crate::data::windows::HISTORY_STEPS);
    let mut ids = HashSet::new();
    for t in &request.context.tracks {
        ids.insert(t.id.as_str());
    }
    for (i, t) in request.targets.iter().enumerate() {
        let field = format!("targets[{i}]");
        if t.id.trim().is_empty() {
            return Err(field_err(format!("{field}.id"), "is empty"));
        }
        if !ids.insert(t.id.as_str()) {
            return Err(field_err(
                format!("{field}.id"),
                format!("duplicate id {:?} (targets and context tracks share one id space)", t.id),
            ));
        }
        if !t.class.is_vehicle() {
            return Err(field_err(format!("{field}.class"), "pedestrians are context only: a target must be a vehicle"));
        }
        if t.history.len() < min_history || t.history.len() > MAX_HISTORY_SAMPLES {
            return Err(field_err(
                format!("{field}.history"),
                format!("needs {min_history}–{MAX_HISTORY_SAMPLES} samples at 10 Hz (got {})", t.history.len()),
            ));
        }
        check_samples(&format!("{field}.history"), &t.history)?;
        check_consecutive(&format!("{field}.history"), &t.history, t.history.len() - min_history + 1)?;
        if let Some(future) = &t.observed_future {
            let f = format!("{field}.observed_future");
            if future.is_empty() || future.len() > request.horizon_steps as usize {
                return Err(field_err(f, format!("needs 1–{} samples (the horizon)", request.horizon_steps)));
            }
            check_samples(&f, future)?;
            let last = t.history[t.history.len() - 1];
            if (future[0].t_s - last.t_s - DT_S).abs() > 0.01 * DT_S {
                return Err(field_err(format!("{f}[0].t_s"), "must be one 10 Hz step after the last history sample"));
            }
            check_consecutive(&f, future, 1)?;
        }
    }
    for (i, t) in request.context.tracks.iter().enumerate() {
        check_samples(&format!("context.tracks[{i}].samples"), &t.samples)?;
    }
    let mut tracks: Vec<Track> =
        request.targets.iter().map(|t| Track { id: t.id.clone(), class: t.class, samples: t.history.clone() }).collect();
    tracks.extend(request.context.tracks.iter().cloned());
    let mut recording = Recording {
        site_id: request.site_id.clone(),
        tracks,
        signals: request.context.signals.clone(),
        signal_mapping: signal_mapping.clone(),
    };
    recording.validate("request").map_err(|e| {
        let loc = e.location();
        let field = match (&loc.track, loc.row) {
            (Some(track), Some(row)) => format!("{}[{row}]", locate_track(&request, track)),
            (Some(track), None) => locate_track(&request, track),
            _ => "context".to_string(),
        };
        field_err(field, e.to_string())
    })?;
    // Hints are checked against positions up to the present (the targets' earliest last history
    // step): the context's replayed future must not decide what the history's tokens hold. A
    // dropped hint stays dropped over the observed future too.
    let present_step = request.targets.iter().filter_map(|t| t.history.last()).map(Sample::step).min().unwrap_or(i64::MAX);
    let dropped = hints::check_tracks_through_step(&mut recording.tracks, &HintTolerance::default(), present_step).verdicts;
    let observed = request.targets.iter().any(|t| t.observed_future.is_some()).then(|| {
        let mut with_future = recording.clone();
        for (i, t) in request.targets.iter().enumerate() {
            if let Some(f) = &t.observed_future {
                with_future.tracks[i].samples.extend(f.iter().copied());
            }
        }
        for v in &dropped {
            if let Some(track) = with_future.tracks.iter_mut().find(|t| t.id == v.track_id) {
                hints::drop_hint(track, v.field);
            }
        }
        Arc::new(with_future)
    });
    let seed = request.seed.unwrap_or(drawn_seed);
    let n = request.targets.len();
    let prepared = Prepared {
        recording: Arc::new(recording),
        observed,
        map,
        targets: (0..n).collect(),
        ids: request.targets.iter().map(|t| t.id.clone()).collect(),
        seeds: (0..n).map(|j| target_seed(seed, j)).collect(),
        future_len: request.targets.iter().map(|t| t.observed_future.as_ref().map_or(0, Vec::len)).collect(),
        horizon_steps: request.horizon_steps as usize,
        samples: request.samples as usize,
        seed,
        warnings: dropped.iter().map(HintWarning::from).collect(),
    };
    // Every target needs a heading at each of its last T_h history steps.
    let h = Harmonizer::new(&prepared.recording, &prepared.map, HarmonizeConfig::default());
    for (j, &track) in prepared.targets.iter().enumerate() {
        let len = prepared.recording.tracks[track].samples.len();
        if let Some(s) = (len - min_history..len).find(|&s| h.pose(track, s).is_none()) {
            return Err(field_err(
                format!("targets[{j}].history[{s}]"),
                "no heading can be derived here: give heading_rad, or a moving history with a sample before this one (a heading is derived from a past position only)",
            ));
        }
    }
    if let Some(obs) = &prepared.observed {
        let h = Harmonizer::new(obs, &prepared.map, HarmonizeConfig::default());
        for (j, &track) in prepared.targets.iter().enumerate() {
            let len = obs.tracks[track].samples.len();
            if let Some(s) = (len - prepared.future_len[j]..len).find(|&s| h.pose(track, s).is_none()) {
                let hist = len - prepared.future_len[j];
                return Err(field_err(format!("targets[{j}].observed_future[{}]", s - hist), "no heading can be derived here"));
            }
        }
    }
    Ok(prepared)
}

fn locate_track(request: &PredictRequest, track: &str) -> String {
    if let Some(i) = request.targets.iter().position(|t| t.id == track) {
        return format!("targets[{i}].history");
    }
    if let Some(i) = request.context.tracks.iter().position(|t| t.id == track) {
        return format!("context.tracks[{i}].samples");
    }
    match request.context.signals.iter().position(|s| s.group_id == track) {
        Some(i) => format!("context.signals[{i}].changes"),
        None => "context".to_string(),
    }
}

/// The observed tokens and poses of one target's last `steps` samples of `h`'s recording.
fn observed_window(h: &Harmonizer, track: usize, first: usize, len: usize) -> candle_core::Result<(Vec<SceneTokens>, Vec<Pose>)> {
    let mut tokens = Vec::with_capacity(len);
    let mut poses = Vec::with_capacity(len);
    for s in first..first + len {
        let (Some(t), Some(p)) = (h.tokens(track, s), h.pose(track, s)) else {
            candle_core::bail!("no pose for sample {s} (validated in prepare)");
        };
        tokens.push(t);
        poses.push(p);
    }
    Ok((tokens, poses))
}

/// Rolls out every prepared request of `items` together on `model` (requests with the same
/// samples and horizon share one rollout) and scores observed futures. Results are in order.
pub fn run_batch(model: &PhaseShift, items: &[&Prepared]) -> Vec<candle_core::Result<Vec<TargetOutput>>> {
    let mut out: Vec<Option<candle_core::Result<Vec<TargetOutput>>>> = (0..items.len()).map(|_| None).collect();
    let mut groups: Vec<((usize, usize), Vec<usize>)> = Vec::new();
    for (i, p) in items.iter().enumerate() {
        let key = (p.samples, p.horizon_steps);
        match groups.iter_mut().find(|(k, _)| *k == key) {
            Some((_, members)) => members.push(i),
            None => groups.push((key, vec![i])),
        }
    }
    for ((samples, horizon), members) in groups {
        let picked: Vec<&Prepared> = members.iter().map(|&i| items[i]).collect();
        match run_group(model, &picked, samples, horizon) {
            Ok(results) => {
                for (i, r) in members.into_iter().zip(results) {
                    out[i] = Some(Ok(r));
                }
            }
            Err(e) => {
                for i in members {
                    out[i] = Some(Err(candle_core::Error::Msg(e.to_string())));
                }
            }
        }
    }
    out.into_iter().map(|r| r.expect("every item belongs to a group")).collect()
}

fn run_group(model: &PhaseShift, items: &[&Prepared], samples: usize, horizon: usize) -> candle_core::Result<Vec<Vec<TargetOutput>>> {
    let w = model.config.history_steps;
    let harmonizers: Vec<Harmonizer> = items.iter().map(|p| Harmonizer::new(&p.recording, &p.map, HarmonizeConfig::default())).collect();
    // (item, target) of every scenario, with its owned history.
    let mut owners = Vec::new();
    let mut histories = Vec::new();
    let mut seeds = Vec::new();
    for (i, p) in items.iter().enumerate() {
        for (j, &track) in p.targets.iter().enumerate() {
            let len = p.recording.tracks[track].samples.len();
            histories.push(observed_window(&harmonizers[i], track, len - w, w)?);
            let last = p.recording.tracks[track].samples[len - 1];
            owners.push((i, track, last.step(), last.t_s, j));
            seeds.push(p.seeds[j]);
        }
    }
    let scenarios: Vec<Scenario> =
        histories.iter().zip(&owners).map(|((tokens, poses), &(_, _, step, _, _))| Scenario { tokens, poses, step }).collect();
    let source = |scenario: usize, pose: Pose, step: i64, out: &mut SceneTokens| {
        let (i, track, ..) = owners[scenario];
        harmonizers[i].tokens_at_pose(pose, step, Some(track), out)
    };
    let cfg = RolloutConfig { samples, horizon, scenario_seeds: seeds, record_mixtures: true, ..RolloutConfig::default() };
    let rollouts = model::rollout(model, &scenarios, &cfg, &source)?;
    let mut results: Vec<Vec<TargetOutput>> = items.iter().map(|p| Vec::with_capacity(p.targets.len())).collect();
    for (s, &(i, _, _, t0, j)) in owners.iter().enumerate() {
        let start = *histories[s].1.last().expect("a full history");
        let samples_out = rollouts.trajectories[s]
            .iter()
            .enumerate()
            .map(|(k, traj)| {
                let row = s * samples + k;
                let mut prev = start;
                let mut ll = 0.0;
                let trajectory = traj
                    .iter()
                    .enumerate()
                    .map(|(step, pose)| {
                        let d = model::batch::displacement(&prev, pose);
                        ll += rollouts.mixtures[step].log_prob(row, [d[0] as f64, d[1] as f64]);
                        prev = *pose;
                        PosePoint { t_s: t0 + (step + 1) as f64 * DT_S, x_m: pose.x_m, y_m: pose.y_m, heading_rad: pose.heading_rad }
                    })
                    .collect();
                SampleOutput { trajectory, log_likelihood: ll }
            })
            .collect();
        let p = items[i];
        let (nll, steps) = match (&p.observed, p.future_len[j]) {
            (Some(obs), f) if f > 0 => (Some(observed_nll(model, obs, &p.map, p.targets[j], f)?), Some(f)),
            _ => (None, None),
        };
        results[i].push(TargetOutput {
            id: p.ids[j].clone(),
            seed: p.seeds[j],
            samples: samples_out,
            observed_future_nll: nll,
            observed_future_steps: steps,
        });
    }
    Ok(results)
}

/// Teacher-forced mean per-step NLL of the last `future` samples of `track` in `recording`.
fn observed_nll(model: &PhaseShift, recording: &Recording, map: &SceneMap, track: usize, future: usize) -> candle_core::Result<f64> {
    let w = model.config.history_steps;
    let h = Harmonizer::new(recording, map, HarmonizeConfig::default());
    let len = recording.tracks[track].samples.len();
    let (tokens, poses) = observed_window(&h, track, len - future - w, w + future)?;
    let batch = Batch::new(&[Window { tokens: &tokens, poses: &poses, valid: None }], &model.config, model.dtype(), model.device())?;
    model.loss(&batch, &mut Mode::Infer)?.to_dtype(DType::F64)?.to_scalar::<f64>()
}
