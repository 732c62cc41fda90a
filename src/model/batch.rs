//! Windows of scene tokens and ego poses → tensors, once per batch.
//!
//! A [`WindowView`] borrows one ego's consecutive scene-steps: its tokens and its pose in the
//! site frame at every step. Teacher forcing queries every step `t ≥ T_h − 1` that has a
//! successor: the query is the embedding of step t, the keys/values the embeddings of steps
//! t−T_h+1..=t with their poses relative to pose t, and the target the displacement from pose t
//! to pose t+1, in the frame of pose t, metres.

use candle_core::{DType, Device, Result, Tensor};

use crate::dataset::TokenWindow;
use crate::harmonize::map::VECTORS_PER_POLYLINE;
use crate::harmonize::{
    AGENT_FEATURES, LANE_TOKEN, MAX_NEIGHBORS, MAX_PEDESTRIANS, MAX_POLYLINES, MAX_STOP_LINES, NEIGHBOR_TOKEN, Pose, STOP_TOKEN,
    SceneTokens,
};

use super::ModelConfig;

/// Lane segment tokens per scene-step.
pub const LANE_SLOTS: usize = MAX_POLYLINES * VECTORS_PER_POLYLINE;
/// Key slots of the spatial attention: the ego itself, then neighbours, pedestrians, lane
/// segments and stop lines.
pub const SCENE_KEYS: usize = 1 + MAX_NEIGHBORS + MAX_PEDESTRIANS + LANE_SLOTS + MAX_STOP_LINES;
/// Features of the relative-position embedding: Δx, Δy, sin Δθ, cos Δθ, Δt.
pub const RPE_FEATURES: usize = 5;
/// Additive attention bias of a masked key.
pub const MASKED: f32 = -1e9;

/// One ego's consecutive scene-steps, borrowed: what a [`Batch`] is built from (a
/// [`TokenWindow`] lends its own by [`TokenWindow::view`]). Not the data room's
/// [`crate::data::windows::Window`], which only names a window (track and anchor).
#[derive(Debug, Clone, Copy)]
pub struct WindowView<'a> {
    /// Tokens at every step.
    pub tokens: &'a [SceneTokens],
    /// The ego's pose at every step, site frame.
    pub poses: &'a [Pose],
    /// Which steps were observed; `None` means all. An unobserved step is neither a key, a
    /// query nor a target.
    pub valid: Option<&'a [bool]>,
}

impl TokenWindow {
    /// The model's view of it (teacher forcing).
    pub fn view(&self) -> WindowView<'_> {
        WindowView { tokens: &self.tokens, poses: &self.poses, valid: None }
    }
}

impl WindowView<'_> {
    fn is_valid(&self, t: usize) -> bool {
        self.valid.is_none_or(|v| v[t])
    }
}

/// The tokens of M scene-steps as tensors.
#[derive(Debug, Clone)]
pub struct SceneTensors {
    /// (M, AGENT_FEATURES).
    pub ego: Tensor,
    /// (M, MAX_NEIGHBORS, NEIGHBOR_TOKEN).
    pub neighbors: Tensor,
    /// (M, MAX_PEDESTRIANS, NEIGHBOR_TOKEN).
    pub pedestrians: Tensor,
    /// (M, LANE_SLOTS, LANE_TOKEN).
    pub lanes: Tensor,
    /// (M, MAX_STOP_LINES, STOP_TOKEN).
    pub stop_lines: Tensor,
    /// (M, SCENE_KEYS): 0 for a present token, [`MASKED`] for an absent one.
    pub key_bias: Tensor,
}

impl SceneTensors {
    /// Stacks `steps` (M of them) into tensors of `dtype` on `device`: one host buffer and
    /// one tensor per field.
    pub fn new<'t>(steps: impl ExactSizeIterator<Item = &'t SceneTokens>, dtype: DType, device: &Device) -> Result<Self> {
        let m = steps.len();
        let mut ego = Vec::with_capacity(m * AGENT_FEATURES);
        let mut neighbors = Vec::with_capacity(m * MAX_NEIGHBORS * NEIGHBOR_TOKEN);
        let mut pedestrians = Vec::with_capacity(m * MAX_PEDESTRIANS * NEIGHBOR_TOKEN);
        let mut lanes = Vec::with_capacity(m * LANE_SLOTS * LANE_TOKEN);
        let mut stops = Vec::with_capacity(m * MAX_STOP_LINES * STOP_TOKEN);
        let mut bias = Vec::with_capacity(m * SCENE_KEYS);
        let b = |present: bool| if present { 0.0 } else { MASKED };
        for s in steps {
            ego.extend_from_slice(&s.ego);
            neighbors.extend(s.neighbors.iter().flatten());
            pedestrians.extend(s.pedestrians.iter().flatten());
            lanes.extend(s.lanes.iter().flatten().flatten());
            stops.extend(s.stop_lines.iter().flatten());
            bias.push(0.0);
            bias.extend(s.neighbor_mask.iter().map(|&p| b(p)));
            bias.extend(s.pedestrian_mask.iter().map(|&p| b(p)));
            bias.extend(s.lane_mask.iter().flatten().map(|&p| b(p)));
            bias.extend(s.stop_line_mask.iter().map(|&p| b(p)));
        }
        let t = |v: Vec<f32>, shape: &[usize]| Tensor::from_vec(v, shape, device)?.to_dtype(dtype);
        Ok(SceneTensors {
            ego: t(ego, &[m, AGENT_FEATURES])?,
            neighbors: t(neighbors, &[m, MAX_NEIGHBORS, NEIGHBOR_TOKEN])?,
            pedestrians: t(pedestrians, &[m, MAX_PEDESTRIANS, NEIGHBOR_TOKEN])?,
            lanes: t(lanes, &[m, LANE_SLOTS, LANE_TOKEN])?,
            stop_lines: t(stops, &[m, MAX_STOP_LINES, STOP_TOKEN])?,
            key_bias: t(bias, &[m, SCENE_KEYS])?,
        })
    }

    /// Scene-steps M.
    pub fn len(&self) -> usize {
        self.ego.dims()[0]
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// (Δx, Δy, sin Δθ, cos Δθ, Δt) of `key` relative to `query`, `steps_back` steps earlier.
pub fn relative_pose(query: &Pose, key: &Pose, steps_back: usize, cfg: &ModelConfig) -> [f32; RPE_FEATURES] {
    let (lx, ly) = query.to_local(key.x_m, key.y_m);
    let (s, c) = (key.heading_rad - query.heading_rad).sin_cos();
    let scale = cfg.rpe_position_scale_m;
    [(lx / scale) as f32, (ly / scale) as f32, s as f32, c as f32, (-(steps_back as f64) * cfg.dt_s) as f32]
}

/// The displacement from `from` to `to` in the frame of `from`, metres.
pub fn displacement(from: &Pose, to: &Pose) -> [f32; 2] {
    let (x, y) = from.to_local(to.x_m, to.y_m);
    [x as f32, y as f32]
}

/// A teacher-forced batch.
#[derive(Debug, Clone)]
pub struct Batch {
    /// Windows B.
    pub windows: usize,
    /// Queries per window Q.
    pub queries: usize,
    /// The encoded scene-steps: steps 0..n−1 of every window, window-major (B·(n−1)).
    pub scene: SceneTensors,
    /// (B·Q) indices into the scene-steps: each query's own step.
    pub query_index: Tensor,
    /// (B·Q·W) indices into the scene-steps: each query's history, newest first.
    pub key_index: Tensor,
    /// (B·Q, W, RPE_FEATURES).
    pub relative: Tensor,
    /// (B·Q, W): 0 for a key, [`MASKED`] for a step before the window or unobserved.
    pub key_bias: Tensor,
    /// (B·Q, 2) ground-truth next displacement, metres, ego frame.
    pub targets: Tensor,
    /// (B·Q) 1 where the target is valid, else 0.
    pub target_mask: Tensor,
}

impl Batch {
    /// Builds the teacher-forced batch of `windows`, which must all have the same length
    /// n ≥ T_h + 1 (so that there is at least one query).
    pub fn new(windows: &[WindowView<'_>], cfg: &ModelConfig, dtype: DType, device: &Device) -> Result<Self> {
        let Some(first) = windows.first() else { candle_core::bail!("empty batch") };
        let n = first.poses.len();
        let h = cfg.history_steps;
        if n < h + 1 {
            candle_core::bail!("windows of {n} steps are shorter than the history {h} + 1");
        }
        for w in windows {
            if w.poses.len() != n || w.tokens.len() < n - 1 || w.valid.is_some_and(|v| v.len() != n) {
                candle_core::bail!("windows of a batch must all have {n} poses and tokens");
            }
        }
        let steps = n - 1;
        let q = n - h;
        let b = windows.len();
        let scene =
            SceneTensors::new(windows.iter().flat_map(|w| w.tokens[..steps].iter()).collect::<Vec<_>>().into_iter(), dtype, device)?;
        let mut query_index = Vec::with_capacity(b * q);
        let mut key_index = Vec::with_capacity(b * q * h);
        let mut relative = Vec::with_capacity(b * q * h * RPE_FEATURES);
        let mut key_bias = Vec::with_capacity(b * q * h);
        let mut targets = Vec::with_capacity(b * q * 2);
        let mut target_mask = Vec::with_capacity(b * q);
        for (wi, w) in windows.iter().enumerate() {
            let base = (wi * steps) as u32;
            for t in h - 1..steps {
                query_index.push(base + t as u32);
                let query = &w.poses[t];
                for back in 0..h {
                    let present = back <= t && w.is_valid(t - back);
                    let tau = t.saturating_sub(back);
                    key_index.push(base + tau as u32);
                    relative.extend(relative_pose(query, &w.poses[tau], back, cfg));
                    key_bias.push(if present { 0.0 } else { MASKED });
                }
                targets.extend(displacement(query, &w.poses[t + 1]));
                let valid = w.is_valid(t) && w.is_valid(t + 1);
                target_mask.push(if valid { 1.0f32 } else { 0.0 });
            }
        }
        let f = |v: Vec<f32>, shape: &[usize]| Tensor::from_vec(v, shape, device)?.to_dtype(dtype);
        Ok(Batch {
            windows: b,
            queries: q,
            scene,
            query_index: Tensor::from_vec(query_index, b * q, device)?,
            key_index: Tensor::from_vec(key_index, b * q * h, device)?,
            relative: f(relative, &[b * q, h, RPE_FEATURES])?,
            key_bias: f(key_bias, &[b * q, h])?,
            targets: f(targets, &[b * q, 2])?,
            target_mask: f(target_mask, &[b * q])?,
        })
    }
}
