//! Seeded autoregressive rollout of N samples per scenario, batched together.
//!
//! At every step each sample's mixture is evaluated, a mode is drawn and then a displacement
//! from its Gaussian (so the mode may switch between steps); the generated state is fed back:
//! the new ego pose asks the [`SceneSource`] for the replayed context at that pose and step,
//! the ego descriptor takes the generated speed and yaw rate, and the relative poses of the
//! history are recomputed from the generated states. Embeddings of past steps are cached (a
//! step's spatial embedding does not depend on other steps), so each step encodes one new
//! scene per sample. A large batch's scenarios are split into one group per rayon thread,
//! each rolled out whole on its own thread; a scenario draws from its own generator, so the
//! split never changes a trajectory.

use std::collections::VecDeque;
use std::ops::Range;

use candle_core::{Result, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::data::AgentClass;
use crate::harmonize::{AGENT_FEATURES, Pose, SceneTokens};
use crate::util::wrap_angle;

use super::batch::{MASKED, RPE_FEATURES, SceneTensors, relative_pose};
use super::gmm::HostMixture;
use super::phaseshift::{Mode, PhaseShift};

/// One scenario: the ego's observed history, oldest first; the last element is the current
/// state the rollout starts from. Only the last T_h steps are used.
#[derive(Debug, Clone, Copy)]
pub struct Scenario<'a> {
    /// Observed tokens.
    pub tokens: &'a [SceneTokens],
    /// Observed poses, site frame.
    pub poses: &'a [Pose],
    /// Absolute step of the last observed element.
    pub step: i64,
}

/// Supplies the replayed scene (neighbours, pedestrians, map, signals) around a generated ego
/// pose at an absolute step. The rollout overwrites `out.ego` afterwards. Shared by the threads
/// of a split rollout, each asking only for its own scenarios.
pub trait SceneSource: Sync {
    /// Writes the tokens of `scenario` around `pose` at `step` into `out`.
    fn scene(&self, scenario: usize, pose: Pose, step: i64, out: &mut SceneTokens);
}

impl<F: Fn(usize, Pose, i64, &mut SceneTokens) + Sync> SceneSource for F {
    fn scene(&self, scenario: usize, pose: Pose, step: i64, out: &mut SceneTokens) {
        self(scenario, pose, step, out)
    }
}

/// How to roll out.
#[derive(Debug, Clone, PartialEq)]
pub struct RolloutConfig {
    /// Samples N per scenario.
    pub samples: usize,
    /// Generated steps H.
    pub horizon: usize,
    /// Seed of the sampling generators: the same seed gives the same trajectories. Scenario i
    /// draws from its own ChaCha8 stream i of this seed unless `scenario_seeds` names one.
    pub seed: u64,
    /// Per-scenario seeds overriding `seed` (scenario i uses stream 0 of `scenario_seeds[i]`):
    /// a scenario's samples then do not depend on which other scenarios share its rollout, so
    /// a batched rollout equals the scenario's rollout alone.
    pub scenario_seeds: Vec<u64>,
    /// Divides the generated speed in the ego descriptor (the harmonizer's speed scale).
    pub speed_scale_mps: f64,
    /// Steps k back to the pose whose chord to the generated position gives the generated
    /// heading and speed (see `chord_kinematics`; the data's 0.5 s,
    /// [`crate::data::kinematics::CHORD_STEPS`]).
    pub kinematics_chord_steps: usize,
    /// Below this chord length the heading is kept, as the sensing layer keeps it through
    /// stops (1 m for vehicles).
    pub min_heading_chord_m: f64,
    /// Keep every step's mixtures (for likelihoods).
    pub record_mixtures: bool,
}

impl Default for RolloutConfig {
    fn default() -> Self {
        RolloutConfig {
            samples: 6,
            horizon: 100,
            seed: 0,
            scenario_seeds: Vec::new(),
            speed_scale_mps: 20.0,
            kinematics_chord_steps: crate::data::kinematics::CHORD_STEPS,
            min_heading_chord_m: 1.0,
            record_mixtures: false,
        }
    }
}

/// The generated trajectories.
#[derive(Debug, Clone)]
pub struct Rollouts {
    /// Samples per scenario.
    pub samples: usize,
    /// `trajectories[scenario][sample][k]`: the pose after generated step k + 1.
    pub trajectories: Vec<Vec<Vec<Pose>>>,
    /// Per generated step, when recorded: the mixture each row sampled from, row =
    /// scenario × samples + sample, displacement in the frame of that row's previous pose.
    pub mixtures: Vec<HostMixture>,
}

/// Index of the speed and yaw-rate fields of an agent descriptor.
const SPEED: usize = AgentClass::ALL.len();

/// The heading and speed of a generated position, derived from positions as the data's are
/// (`recent` newest first), by the one causal rule of [`crate::data::kinematics`]: the chord
/// from the pose k = `cfg.kinematics_chord_steps` back (the oldest when fewer) gives the speed,
/// and its direction the heading unless it is shorter than `cfg.min_heading_chord_m`, when the
/// previous heading is kept; the direction of the single sampled step would carry its noise
/// into the ego frame, and so into every later step.
pub(crate) fn chord_kinematics(recent: &VecDeque<Pose>, position_m: [f64; 2], cfg: &RolloutConfig, dt_s: f64) -> (f64, f64) {
    let back = cfg.kinematics_chord_steps.max(1).min(recent.len());
    let from = recent[back - 1];
    let (dx, dy) = (position_m[0] - from.x_m, position_m[1] - from.y_m);
    let chord_m = dx.hypot(dy);
    let heading = if chord_m >= cfg.min_heading_chord_m { dy.atan2(dx) } else { recent[0].heading_rad };
    (heading, chord_m / (back as f64 * dt_s))
}

/// The generated state at `position_m` after `recent` (newest first), as the rollout feeds it
/// back: the pose with the [`chord_kinematics`] heading, and `ego` (the previous step's
/// descriptor) given the chord speed and the heading's change as the yaw rate.
pub(crate) fn generated_state(
    recent: &VecDeque<Pose>,
    position_m: [f64; 2],
    ego: &mut [f32; AGENT_FEATURES],
    cfg: &RolloutConfig,
    dt_s: f64,
) -> Pose {
    let (heading, speed_mps) = chord_kinematics(recent, position_m, cfg, dt_s);
    ego[SPEED] = (speed_mps / cfg.speed_scale_mps) as f32;
    ego[SPEED + 1] = (wrap_angle(heading - recent[0].heading_rad) / dt_s) as f32;
    ego[SPEED + 2] = 1.0;
    ego[SPEED + 3] = 1.0;
    Pose { x_m: position_m[0], y_m: position_m[1], heading_rad: heading }
}

/// Rows per thread below which a rollout is not split across threads: under it the hand-off
/// costs more than the halved work.
const MIN_ROWS_PER_THREAD: usize = 16;

/// Rolls every scenario out `cfg.samples` times for `cfg.horizon` steps, with the inference
/// kernels ([`Mode::Infer`]).
pub fn rollout<S: SceneSource + ?Sized>(
    model: &PhaseShift,
    scenarios: &[Scenario<'_>],
    cfg: &RolloutConfig,
    source: &S,
) -> Result<Rollouts> {
    rollout_in(model, scenarios, cfg, source, true)
}

/// Splits `scenarios` (of `samples` rows each) into contiguous groups of whole scenarios, as
/// many as rayon has threads but at most one per [`MIN_ROWS_PER_THREAD`] rows and one per
/// scenario (so a single group for small batches, and one target's samples never split).
fn scenario_groups(scenarios: usize, samples: usize) -> Vec<Range<usize>> {
    let threads = rayon::current_num_threads().min(scenarios * samples / MIN_ROWS_PER_THREAD).clamp(1, scenarios.max(1));
    let per = scenarios.div_ceil(threads).max(1);
    (0..scenarios).step_by(per).map(|start| start..(start + per).min(scenarios)).collect()
}

/// [`rollout`] with the one-pass inference kernels ([`Mode::Infer`]) when `infer`, else the
/// differentiable [`Mode::Eval`] ones (the tests compare the two).
///
/// A scenario's rows depend on no other scenario's, and each scenario draws from its own
/// generator, so the [`scenario_groups`] roll out whole on their own threads, with no hand-off
/// per step, and the trajectories do not depend on the split.
pub(crate) fn rollout_in<S: SceneSource + ?Sized>(
    model: &PhaseShift,
    scenarios: &[Scenario<'_>],
    cfg: &RolloutConfig,
    source: &S,
    infer: bool,
) -> Result<Rollouts> {
    for s in scenarios {
        if s.tokens.is_empty() || s.tokens.len() != s.poses.len() {
            candle_core::bail!("a scenario needs as many tokens as poses, at least one");
        }
    }
    let groups = scenario_groups(scenarios.len(), cfg.samples);
    let parts: Vec<Rollouts> = match groups.as_slice() {
        [only] => vec![roll_group(model, scenarios, only.clone(), cfg, source, infer)?],
        _ => groups.par_iter().map(|g| roll_group(model, scenarios, g.clone(), cfg, source, infer)).collect::<Result<_>>()?,
    };
    let mut out = Rollouts { samples: cfg.samples, trajectories: Vec::with_capacity(scenarios.len()), mixtures: Vec::new() };
    let mut mixtures: Vec<Vec<HostMixture>> = Vec::new();
    for part in parts {
        out.trajectories.extend(part.trajectories);
        mixtures.resize_with(mixtures.len().max(part.mixtures.len()), Vec::new);
        for (k, m) in part.mixtures.into_iter().enumerate() {
            mixtures[k].push(m);
        }
    }
    out.mixtures = mixtures.into_iter().filter_map(HostMixture::concat).collect();
    Ok(out)
}

/// The rollout of `scenarios[group]` alone: the group's scenario i is scenario
/// `group.start + i` of the whole batch, for its generator and for `source`.
fn roll_group<S: SceneSource + ?Sized>(
    model: &PhaseShift,
    scenarios: &[Scenario<'_>],
    group: Range<usize>,
    cfg: &RolloutConfig,
    source: &S,
    infer: bool,
) -> Result<Rollouts> {
    let mode = || if infer { Mode::Infer } else { Mode::Eval };
    let first = group.start;
    let scenarios = &scenarios[group];
    let mcfg = &model.config;
    let (w, d, n) = (mcfg.history_steps, mcfg.d_model, cfg.samples);
    let rows = scenarios.len() * n;
    let mut out =
        Rollouts { samples: n, trajectories: vec![vec![Vec::with_capacity(cfg.horizon); n]; scenarios.len()], mixtures: Vec::new() };
    if rows == 0 || cfg.horizon == 0 {
        return Ok(out);
    }
    let (device, dtype) = (model.device().clone(), model.dtype());

    // Encode each scenario's observed history once.
    let used: Vec<&[SceneTokens]> = scenarios.iter().map(|s| &s.tokens[s.tokens.len().saturating_sub(w)..]).collect();
    let observed: Vec<&SceneTokens> = used.iter().flat_map(|t| t.iter()).collect();
    let observed = SceneTensors::new(observed.into_iter(), dtype, &device)?;
    let emb = model.spatial.forward(&observed, &mut mode())?.detach();
    let mut offsets = Vec::with_capacity(scenarios.len());
    let mut acc = 0u32;
    for t in &used {
        offsets.push(acc);
        acc += t.len() as u32;
    }
    let mut index = Vec::with_capacity(rows * w);
    let mut bias = vec![MASKED; rows * w];
    let mut poses: Vec<VecDeque<Pose>> = Vec::with_capacity(rows);
    let mut egos = Vec::with_capacity(rows);
    for (si, s) in scenarios.iter().enumerate() {
        let len = used[si].len();
        let p0 = s.poses.len() - len;
        for _ in 0..n {
            let r = poses.len();
            for back in 0..w {
                index.push(if back < len { offsets[si] + (len - 1 - back) as u32 } else { offsets[si] });
                if back < len {
                    bias[r * w + back] = 0.0;
                }
            }
            poses.push(s.poses[p0..].iter().rev().copied().collect());
            egos.push(s.tokens[s.tokens.len() - 1].ego);
        }
    }
    let history = emb.index_select(&Tensor::from_vec(index, rows * w, &device)?, 0)?.reshape((rows, w, d))?;
    let mut rngs: Vec<ChaCha8Rng> = (first..first + scenarios.len())
        .map(|i| match cfg.scenario_seeds.get(i) {
            Some(&seed) => ChaCha8Rng::seed_from_u64(seed),
            None => {
                let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
                rng.set_stream(i as u64);
                rng
            }
        })
        .collect();
    let mut buffer = vec![SceneTokens::default(); rows];
    let mut relative = vec![0f32; rows * w * RPE_FEATURES];
    // Each row's window is a ring: the embedding `back` steps old sits in slot (newest + back)
    // mod W, its relative pose and mask in the same slot (attention does not depend on the
    // order of its keys), so a step writes one slot instead of shifting the window.
    let mut newest = 0;
    for k in 0..cfg.horizon {
        for (r, p) in poses.iter().enumerate() {
            let query = p[0];
            for (back, key) in p.iter().enumerate().take(w) {
                let at = (r * w + (newest + back) % w) * RPE_FEATURES;
                relative[at..at + RPE_FEATURES].copy_from_slice(&relative_pose(&query, key, back, mcfg));
            }
        }
        let rel = Tensor::from_slice(&relative, (rows, w, RPE_FEATURES), &device)?.to_dtype(dtype)?;
        let key_bias = Tensor::from_slice(&bias, (rows, w), &device)?.to_dtype(dtype)?;
        let query = history.narrow(1, newest, 1)?.squeeze(1)?;
        let h = model.temporal.forward(&query, &history, &rel, &key_bias, &mut mode())?;
        let mixture = model.head.forward(&h)?.to_host()?;
        for r in 0..rows {
            let (_, disp) = mixture.sample(r, &mut rngs[r / n]);
            let prev = poses[r][0];
            let (sin, cos) = prev.heading_rad.sin_cos();
            let (x_m, y_m) = (prev.x_m + cos * disp[0] - sin * disp[1], prev.y_m + sin * disp[0] + cos * disp[1]);
            let next = generated_state(&poses[r], [x_m, y_m], &mut egos[r], cfg, mcfg.dt_s);
            poses[r].push_front(next);
            poses[r].truncate(w);
            out.trajectories[r / n][r % n].push(next);
        }
        if cfg.record_mixtures {
            out.mixtures.push(mixture);
        }
        if k + 1 == cfg.horizon {
            break;
        }
        for (r, tokens) in buffer.iter_mut().enumerate() {
            let si = r / n;
            let step = scenarios[si].step + k as i64 + 1;
            tokens.ego = egos[r];
            source.scene(first + si, poses[r][0], step, tokens);
            tokens.ego = egos[r];
        }
        let e = model.spatial.forward(&SceneTensors::new(buffer.iter(), dtype, &device)?, &mut mode())?.detach();
        newest = (newest + w - 1) % w; // the oldest slot
        history.slice_set(&e.unsqueeze(1)?.contiguous()?, 1, newest)?;
        for r in 0..rows {
            bias[r * w + newest] = 0.0;
        }
    }
    Ok(out)
}
