//! Serving a physics candidate ([`crate::registry::physics`]): the prepared request's targets
//! are sampled by [`crate::baselines::sampled`] instead of the learned rollout, with the same
//! answer: per target its seed, the samples with their log-likelihoods (nats, the sum of each
//! step displacement's log-density) and, given an observed future, its mean per-step NLL.
//!
//! A target's movement comes from its 20 history samples alone; one whose history runs along
//! none, or moved less than a heading chord (a queued car), takes the movement under its last
//! position, and a car off every mapped lane drives along a straight lane ahead of it
//! ([`Scene::from_past`]). Target j samples from its own generator seeded
//! [`super::predict::target_seed`]`(seed, j)`, as with the learned model.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::predict::{FieldError, PosePoint, Prepared, SampleOutput, TargetOutput, field_err};
use crate::baselines::Scene;
use crate::baselines::sampled::{self, PhysicsModel};
use crate::data::DT_S;
use crate::geometry::SiteGeometry;
use crate::harmonize::{HarmonizeConfig, Harmonizer, Pose};

/// Samples every target of `prepared` with `model` over the site's `geometry` (the geometry
/// its map was built from).
pub fn run(prepared: &Prepared, geometry: &SiteGeometry, model: PhysicsModel<'_>) -> Result<Vec<TargetOutput>, FieldError> {
    let h = Harmonizer::new(&prepared.recording, &prepared.map, HarmonizeConfig::default());
    let observed = prepared.observed.as_ref().map(|obs| Harmonizer::new(obs, &prepared.map, HarmonizeConfig::default()));
    let mut out = Vec::with_capacity(prepared.targets.len());
    for (j, &track) in prepared.targets.iter().enumerate() {
        let samples = &prepared.recording.tracks[track].samples;
        let anchor = samples.len() - 1;
        let scene = Scene::from_past(&prepared.recording, geometry, &h, track, anchor)
            .map_err(|e| field_err(format!("targets[{j}].history"), e.to_string()))?;
        let mut rng = ChaCha8Rng::seed_from_u64(prepared.seeds[j]);
        let rollout = sampled::sample(&scene, model, prepared.horizon_steps, prepared.samples, &mut rng);
        let t0 = samples[anchor].t_s;
        let samples_out = rollout
            .trajectories
            .iter()
            .zip(&rollout.log_likelihood)
            .map(|(traj, &log_likelihood)| SampleOutput {
                trajectory: traj
                    .iter()
                    .enumerate()
                    .map(|(k, p)| PosePoint { t_s: t0 + (k + 1) as f64 * DT_S, x_m: p.x_m, y_m: p.y_m, heading_rad: p.heading_rad })
                    .collect(),
                log_likelihood,
            })
            .collect();
        let future = prepared.future_len[j];
        let nll = match &observed {
            Some(obs) if future > 0 => {
                let poses: Option<Vec<Pose>> = (anchor + 1..=anchor + future).map(|s| obs.pose(track, s)).collect();
                let poses = poses.ok_or_else(|| field_err(format!("targets[{j}].observed_future"), "no heading can be derived"))?;
                Some(rollout.nll(&scene.current().pose, &poses))
            }
            _ => None,
        };
        out.push(TargetOutput {
            id: prepared.ids[j].clone(),
            seed: prepared.seeds[j],
            samples: samples_out,
            observed_future_nll: nll,
            observed_future_steps: nll.map(|_| future),
        });
    }
    Ok(out)
}
