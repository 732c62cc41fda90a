//! The routing policy (paper: "Specialization signal", "Operational consolidation"): per site
//! and horizon, choose among the pooled backbone, the leave-this-site-out (zero-shot) model,
//! the site's fine-tuned specialists and the physics baselines ([`super::physics`]: sampled
//! constant velocity/acceleration everywhere, the sampled IDM where the site is calibrated) by
//! one fixed validation objective, and flag the site for inspection when the best candidate's
//! residual against the pooled model is large.
//!
//! A candidate competes only with validation evidence *at this site and horizon* (an
//! [`Evaluation`]); without any, the site is served zero-shot by the newest pooled checkpoint.
//! The physics candidates follow the same rule: before evidence, pooled serves. Where the
//! objective picks a learned model that a physics candidate beats on both minADE and minFDE
//! (on the same evidence), the physics candidate serves instead ([`distance_guard`]).
//!
//! Live evidence ([`super::live`]: every candidate scored on the outcomes clients report) takes
//! over once it is enough: when at least two candidates each have
//! [`RoutingPolicy::live_min_outcomes`] scored outcomes at this site and horizon, the decision is
//! made among those on their live objective alone, with the outcome count beside each figure.

use std::str::FromStr;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::live::LIVE_SOURCE;
use super::{CheckpointRecord, Evaluation, Regime, physics};

/// The validation objective routing minimises.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Objective {
    /// Mean per-step negative log-likelihood (nats); the default.
    Nll,
    /// minADE over the samples, metres.
    MinAde,
    /// minFDE over the samples, metres.
    MinFde,
}

impl Objective {
    /// The name used in the API and the database.
    pub fn as_str(self) -> &'static str {
        match self {
            Objective::Nll => "nll",
            Objective::MinAde => "min_ade",
            Objective::MinFde => "min_fde",
        }
    }

    /// The metric key holding this objective in an evaluation (`nll`, `min_ade_m`,
    /// `min_fde_m`).
    pub fn metric_key(self) -> &'static str {
        match self {
            Objective::Nll => "nll",
            Objective::MinAde => "min_ade_m",
            Objective::MinFde => "min_fde_m",
        }
    }
}

impl FromStr for Objective {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "nll" => Ok(Objective::Nll),
            "min_ade" => Ok(Objective::MinAde),
            "min_fde" => Ok(Objective::MinFde),
            other => Err(format!("unknown objective {other:?} (nll, min_ade, min_fde)")),
        }
    }
}

/// How to route.
#[derive(Debug, Clone, PartialEq)]
pub struct RoutingPolicy {
    /// The objective to minimise.
    pub objective: Objective,
    /// Flag the site when pooled − best exceeds this (objective units).
    pub domain_threshold: f64,
    /// The horizons (steps) decided separately.
    pub horizons_steps: Vec<u32>,
    /// Scored live outcomes a candidate needs at a site and horizon before its live evidence
    /// counts (at least 1).
    pub live_min_outcomes: u64,
}

impl Default for RoutingPolicy {
    fn default() -> Self {
        RoutingPolicy {
            objective: Objective::Nll,
            domain_threshold: 0.5,
            horizons_steps: crate::data::windows::EVAL_HORIZON_STEPS.iter().map(|&h| h as u32).collect(),
            live_min_outcomes: 30,
        }
    }
}

/// One candidate of a decision with its evidence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Candidate {
    /// The checkpoint.
    pub checkpoint_id: String,
    /// Its regime.
    pub regime: Regime,
    /// The objective's value at this site and horizon, when evaluated.
    pub objective_value: Option<f64>,
    /// Every stored metric of that evaluation.
    pub metrics: std::collections::BTreeMap<String, f64>,
    /// Validation windows behind it.
    pub windows: u64,
    /// Training windows per site of the checkpoint.
    pub window_counts: std::collections::BTreeMap<String, u64>,
    /// Where the evidence came from (`checkpoint_meta`, `evaluate_job`), if any.
    pub evidence_source: Option<String>,
    /// Live outcomes scored for it at this site and horizon.
    #[serde(default)]
    pub live_outcomes: u64,
    /// The objective's mean over those outcomes.
    #[serde(default)]
    pub live_objective_value: Option<f64>,
    /// Every live metric's mean (`nll`, `min_ade_m`, `min_fde_m`).
    #[serde(default)]
    pub live_metrics: std::collections::BTreeMap<String, f64>,
}

impl Candidate {
    /// Its objective value on `basis`'s evidence (live only with at least `min_outcomes`).
    fn value(&self, basis: Basis, min_outcomes: u64) -> Option<f64> {
        match basis {
            Basis::Validation => self.objective_value,
            Basis::Live => self.live_objective_value.filter(|_| self.live_outcomes >= min_outcomes),
        }
    }
}

/// The evidence a decision was made on.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Basis {
    /// Validation windows (evaluate jobs, the checkpoints' own validation).
    #[default]
    Validation,
    /// Outcomes reported by clients after live predictions, every candidate scored on each.
    Live,
}

impl Basis {
    /// The name used in the API and the database.
    pub fn as_str(self) -> &'static str {
        match self {
            Basis::Validation => "validation",
            Basis::Live => "live",
        }
    }
}

impl FromStr for Basis {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "validation" => Ok(Basis::Validation),
            "live" => Ok(Basis::Live),
            other => Err(format!("unknown routing basis {other:?}")),
        }
    }
}

/// Which checkpoint serves a site at a horizon, and why.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Decision {
    /// The site.
    pub site_id: String,
    /// Horizon, steps at 10 Hz.
    pub horizon_steps: u32,
    /// The serving checkpoint.
    pub checkpoint_id: String,
    /// The objective it was chosen by.
    pub objective: Objective,
    /// The evidence it was chosen on.
    #[serde(default)]
    pub basis: Basis,
    /// Live outcomes a candidate needed for its live evidence to count.
    #[serde(default)]
    pub live_min_outcomes: u64,
    /// Why, in words.
    pub reason: String,
    /// Domain diagnosis: the best candidate beats the pooled model by more than the threshold.
    pub domain_flag: bool,
    /// pooled − best objective, when both are evaluated.
    pub residual: Option<f64>,
    /// Every candidate with its evidence.
    pub candidates: Vec<Candidate>,
    /// When, seconds since the Unix epoch.
    pub decided_unix_s: i64,
}

impl Decision {
    /// Fills `residual` from the stored candidates (pooled − chosen, on the decision's basis).
    pub fn with_residual(mut self) -> Self {
        let (basis, min) = (self.basis, self.live_min_outcomes);
        let value = |c: &Candidate| c.value(basis, min);
        let pooled = self.candidates.iter().find(|c| c.regime == Regime::Pooled).and_then(value);
        let chosen = self.candidates.iter().find(|c| c.checkpoint_id == self.checkpoint_id).and_then(value);
        self.residual = pooled.zip(chosen).map(|(p, c)| p - c);
        self
    }
}

/// A physics candidate that serves instead of the objective's learned winner.
struct Guarded {
    checkpoint_id: String,
    reason: String,
}

/// The service does not serve a learned model that physics beats on distance: when the
/// objective's winner `best` is learned and a physics candidate, on the same `basis`'s evidence,
/// has both a lower minADE and a lower minFDE, that physics candidate serves (the one with the
/// lowest minADE when several do: the guard is a rule about distance). A better likelihood
/// alone does not keep a model whose samples all land farther from the truth than a straight
/// line's.
fn distance_guard(candidates: &[Candidate], best: &Candidate, basis: Basis, min_live: u64) -> Option<Guarded> {
    if best.regime == Regime::Physics {
        return None;
    }
    let distances = |c: &Candidate| {
        let metrics = match basis {
            Basis::Validation => &c.metrics,
            Basis::Live => &c.live_metrics,
        };
        c.value(basis, min_live)?;
        let metric = |o: Objective| metrics.get(o.metric_key()).copied().filter(|v| v.is_finite());
        Some((metric(Objective::MinAde)?, metric(Objective::MinFde)?))
    };
    let (ade, fde) = distances(best)?;
    let (physics, (p_ade, p_fde)) = candidates
        .iter()
        .filter(|c| c.regime == Regime::Physics)
        .filter_map(|c| distances(c).filter(|&(a, f)| a < ade && f < fde).map(|d| (c, d)))
        .min_by(|a, b| {
            a.1.0.total_cmp(&b.1.0).then_with(|| a.1.1.total_cmp(&b.1.1)).then_with(|| a.0.checkpoint_id.cmp(&b.0.checkpoint_id))
        })?;
    Some(Guarded {
        checkpoint_id: physics.checkpoint_id.clone(),
        reason: format!(
            "served by the physics baseline {} instead: on the same {} evidence it beats {} on both minADE ({p_ade:.4} < {ade:.4} m) and minFDE ({p_fde:.4} < {fde:.4} m)",
            physics.checkpoint_id,
            basis.as_str(),
            best.checkpoint_id
        ),
    })
}

/// The checkpoints that compete to serve `site`: the newest pooled one, the site's zero-shot and
/// fine-tuned specialists, and the physics baselines (IDM only when `idm_calibrated`).
pub fn candidate_checkpoints<'a>(site: &str, checkpoints: &'a [CheckpointRecord], idm_calibrated: bool) -> Vec<&'a CheckpointRecord> {
    let pooled =
        checkpoints.iter().filter(|c| c.regime == Regime::Pooled).max_by(|a, b| (a.created_unix_s, &a.id).cmp(&(b.created_unix_s, &b.id)));
    let specialists =
        checkpoints.iter().filter(|c| matches!(c.regime, Regime::ZeroShot | Regime::FineTuned) && c.target_site.as_deref() == Some(site));
    let physics_ok = |c: &&CheckpointRecord| c.regime == Regime::Physics && (c.id != physics::IDM_ID || idm_calibrated);
    pooled.into_iter().chain(specialists).chain(checkpoints.iter().filter(physics_ok)).collect()
}

/// Decides which checkpoint serves `site` at `horizon_steps`; `idm_calibrated` says whether
/// the site's IDM calibration kept posterior draws (without, [`physics::IDM_ID`] is no
/// candidate and the reason says so). `evaluations` may hold both validation evidence and live
/// aggregates (source [`LIVE_SOURCE`]). `None` when no checkpoint can serve it (no pooled
/// checkpoint and no evaluated candidate).
pub fn decide(
    site: &str,
    horizon_steps: u32,
    checkpoints: &[CheckpointRecord],
    evaluations: &[Evaluation],
    idm_calibrated: bool,
    policy: &RoutingPolicy,
    now_unix_s: i64,
) -> Option<Decision> {
    let competing = candidate_checkpoints(site, checkpoints, idm_calibrated);
    let pooled = competing.first().copied().filter(|c| c.regime == Regime::Pooled);
    let key = policy.objective.metric_key();
    let candidates: Vec<Candidate> = competing
        .iter()
        .map(|c| {
            let found = |live: bool| {
                evaluations.iter().find(|e| {
                    e.checkpoint_id == c.id && e.site_id == site && e.horizon_steps == horizon_steps && (e.source == LIVE_SOURCE) == live
                })
            };
            let (eval, live) = (found(false), found(true));
            Candidate {
                checkpoint_id: c.id.clone(),
                regime: c.regime,
                objective_value: eval.and_then(|e| e.metrics.get(key).copied()).filter(|v| v.is_finite()),
                metrics: eval.map(|e| e.metrics.clone()).unwrap_or_default(),
                windows: eval.map_or(0, |e| e.windows),
                window_counts: c.window_counts.clone(),
                evidence_source: eval.map(|e| e.source.clone()),
                live_outcomes: live.map_or(0, |e| e.windows),
                live_objective_value: live.and_then(|e| e.metrics.get(key).copied()).filter(|v| v.is_finite()),
                live_metrics: live.map(|e| e.metrics.clone()).unwrap_or_default(),
            }
        })
        .collect();
    let min_live = policy.live_min_outcomes.max(1);
    let basis =
        if candidates.iter().filter(|c| c.value(Basis::Live, min_live).is_some()).count() >= 2 { Basis::Live } else { Basis::Validation };
    let value = |c: &Candidate| c.value(basis, min_live);
    let best = candidates
        .iter()
        .filter_map(|c| value(c).map(|v| (v, c)))
        .min_by(|a, b| a.0.total_cmp(&b.0).then_with(|| a.1.checkpoint_id.cmp(&b.1.checkpoint_id)));
    let objective = policy.objective.as_str();
    let (chosen, mut reason) = match (best, pooled) {
        (Some((v, c)), _) => {
            let evaluated = candidates.iter().filter(|c| value(c).is_some()).count();
            let mut reason = match basis {
                Basis::Validation => format!(
                    "lowest validation {objective} ({v:.4}) among {evaluated} evaluated candidate(s) of {} at {horizon_steps} steps",
                    candidates.len()
                ),
                Basis::Live => format!(
                    "lowest live {objective} ({v:.4} over {} outcomes) among {evaluated} candidate(s) of {} with at least {min_live} live outcomes at {horizon_steps} steps",
                    c.live_outcomes,
                    candidates.len()
                ),
            };
            if c.regime == Regime::Physics {
                let learned = candidates
                    .iter()
                    .filter(|c| c.regime != Regime::Physics)
                    .filter_map(|c| value(c).map(|v| (v, &c.checkpoint_id)))
                    .min_by(|a, b| a.0.total_cmp(&b.0));
                reason += &match learned {
                    Some((v, id)) => {
                        format!("; the physics baseline {} beats every learned candidate (best: {id}, {v:.4})", c.checkpoint_id)
                    }
                    None => format!("; the physics baseline {} is the only evaluated candidate", c.checkpoint_id),
                };
            }
            match distance_guard(&candidates, c, basis, min_live) {
                Some(guard) => (guard.checkpoint_id, format!("{reason}; {}", guard.reason)),
                None => (c.checkpoint_id.clone(), reason),
            }
        }
        (None, Some(p)) => (
            p.id.clone(),
            format!("no validation evidence at this site for {horizon_steps} steps: served zero-shot by the pooled backbone"),
        ),
        (None, None) => return None,
    };
    if !idm_calibrated && checkpoints.iter().any(|c| c.regime == Regime::Physics && c.id == physics::IDM_ID) {
        reason += &format!("; {} is no candidate: the site has no IDM calibration with posterior draws", physics::IDM_ID);
    }
    let decision = Decision {
        site_id: site.to_string(),
        horizon_steps,
        checkpoint_id: chosen,
        objective: policy.objective,
        basis,
        live_min_outcomes: min_live,
        reason,
        domain_flag: false,
        residual: None,
        candidates,
        decided_unix_s: now_unix_s,
    }
    .with_residual();
    let domain_flag = decision.residual.is_some_and(|r| r > policy.domain_threshold);
    let reason = if domain_flag {
        format!(
            "{}; domain diagnosis: beats the pooled model by {:.4} > threshold {}",
            decision.reason,
            decision.residual.unwrap_or_default(),
            policy.domain_threshold
        )
    } else {
        decision.reason.clone()
    };
    Some(Decision { domain_flag, reason, ..decision })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    fn ckpt(id: &str, regime: Regime, target: Option<&str>, created: i64) -> CheckpointRecord {
        CheckpointRecord {
            id: id.into(),
            preset: "tiny".into(),
            regime,
            target_site: target.map(str::to_string),
            source_sites: vec![],
            window_counts: BTreeMap::new(),
            val_nll: None,
            val_metrics: BTreeMap::new(),
            code_version: "0".into(),
            created_unix_s: created,
            meta: serde_json::Value::Null,
            base_path: String::new(),
            weights_sha256: String::new(),
        }
    }

    fn eval(id: &str, site: &str, h: u32, nll: f64) -> Evaluation {
        Evaluation {
            checkpoint_id: id.into(),
            site_id: site.into(),
            horizon_steps: h,
            metrics: [("nll".to_string(), nll), ("min_ade_m".to_string(), nll * 0.1)].into(),
            windows: 100,
            source: "evaluate_job".into(),
            evaluated_unix_s: 0,
        }
    }

    fn zoo() -> Vec<CheckpointRecord> {
        vec![
            ckpt("pool-old", Regime::Pooled, None, 1),
            ckpt("pool", Regime::Pooled, None, 2),
            ckpt("loso-a", Regime::ZeroShot, Some("a"), 3),
            ckpt("ft-a", Regime::FineTuned, Some("a"), 4),
            ckpt("ft-b", Regime::FineTuned, Some("b"), 5),
            ckpt("local-a", Regime::Local, Some("a"), 6),
        ]
    }

    #[test]
    fn an_unseen_site_is_served_by_the_newest_pooled_model() {
        let d = decide("new", 50, &zoo(), &[], false, &RoutingPolicy::default(), 9).unwrap();
        assert_eq!(d.checkpoint_id, "pool");
        assert!(d.reason.contains("zero-shot"), "{}", d.reason);
        assert!(!d.domain_flag);
        assert_eq!(d.candidates.len(), 1);
        assert!(decide("new", 50, &[], &[], false, &RoutingPolicy::default(), 9).is_none());
    }

    #[test]
    fn the_lowest_validation_objective_wins_per_horizon_among_the_sites_candidates() {
        let evals = vec![
            eval("pool", "a", 20, 1.0),
            eval("ft-a", "a", 20, 0.8),
            eval("loso-a", "a", 20, 1.1),
            eval("pool", "a", 100, 2.0),
            eval("ft-a", "a", 100, 2.2),
            // A better model of another site or regime never competes.
            eval("ft-b", "a", 20, 0.1),
            eval("local-a", "a", 20, 0.1),
        ];
        let policy = RoutingPolicy::default();
        let d20 = decide("a", 20, &zoo(), &evals, false, &policy, 0).unwrap();
        assert_eq!(d20.checkpoint_id, "ft-a");
        assert_eq!(d20.candidates.iter().map(|c| c.checkpoint_id.as_str()).collect::<Vec<_>>(), ["pool", "loso-a", "ft-a"]);
        assert!((d20.residual.unwrap() - 0.2).abs() < 1e-12);
        assert!(!d20.domain_flag);
        let d100 = decide("a", 100, &zoo(), &evals, false, &policy, 0).unwrap();
        assert_eq!(d100.checkpoint_id, "pool");
        assert_eq!(d100.residual, Some(0.0));
        // Another objective picks by its own metric.
        let ade = RoutingPolicy { objective: Objective::MinAde, ..policy.clone() };
        assert_eq!(decide("a", 20, &zoo(), &evals, false, &ade, 0).unwrap().objective, Objective::MinAde);
    }

    #[test]
    fn a_large_residual_against_pooled_flags_the_site() {
        let evals = vec![eval("pool", "a", 50, 3.0), eval("loso-a", "a", 50, 2.9), eval("ft-a", "a", 50, 2.0)];
        let policy = RoutingPolicy { domain_threshold: 0.5, ..RoutingPolicy::default() };
        let d = decide("a", 50, &zoo(), &evals, false, &policy, 0).unwrap();
        assert_eq!(d.checkpoint_id, "ft-a");
        assert!(d.domain_flag, "{d:?}");
        assert!(d.reason.contains("domain diagnosis"));
        let lax = RoutingPolicy { domain_threshold: 1.5, ..policy };
        assert!(!decide("a", 50, &zoo(), &evals, false, &lax, 0).unwrap().domain_flag);
    }

    #[test]
    fn a_physics_baseline_that_beats_the_learned_candidates_serves_and_keeps_its_evidence() {
        let mut zoo = zoo();
        zoo.push(crate::registry::physics::record(physics::CV_ID, serde_json::Value::Null));
        zoo.push(crate::registry::physics::record(physics::IDM_ID, serde_json::Value::Null));
        let evals = vec![
            eval("pool", "a", 20, 1.0),
            eval("ft-a", "a", 20, 0.8),
            eval(physics::CV_ID, "a", 20, 0.3),
            eval(physics::IDM_ID, "a", 20, 0.1),
            eval("pool", "a", 50, 1.0),
            eval(physics::CV_ID, "a", 50, 1.5),
        ];
        let policy = RoutingPolicy::default();
        // Calibrated: IDM competes and wins at 20 steps; at 50 the pooled model beats CV.
        let d = decide("a", 20, &zoo, &evals, true, &policy, 7).unwrap();
        assert_eq!(d.checkpoint_id, physics::IDM_ID);
        assert!(d.reason.contains("physics baseline physics-idm beats every learned candidate (best: ft-a, 0.8000)"), "{}", d.reason);
        let idm = d.candidates.iter().find(|c| c.checkpoint_id == physics::IDM_ID).unwrap();
        assert_eq!((idm.regime, idm.objective_value, idm.windows), (Regime::Physics, Some(0.1), 100));
        assert_eq!(idm.evidence_source.as_deref(), Some("evaluate_job"));
        assert!((d.residual.unwrap() - 0.9).abs() < 1e-12 && d.domain_flag, "{d:?}");
        assert_eq!(d.decided_unix_s, 7);
        assert_eq!(decide("a", 50, &zoo, &evals, true, &policy, 0).unwrap().checkpoint_id, "pool");
        // Not calibrated: IDM is no candidate, whatever its stale evidence says; CV wins.
        let d = decide("a", 20, &zoo, &evals, false, &policy, 0).unwrap();
        assert_eq!(d.checkpoint_id, physics::CV_ID);
        assert!(d.candidates.iter().all(|c| c.checkpoint_id != physics::IDM_ID));
        assert!(d.reason.contains("physics-idm is no candidate: the site has no IDM calibration"), "{}", d.reason);
        // minADE picks by its own metric (0.1 × nll here): still CV.
        let ade = RoutingPolicy { objective: Objective::MinAde, ..policy.clone() };
        assert_eq!(decide("a", 20, &zoo, &evals, false, &ade, 0).unwrap().checkpoint_id, physics::CV_ID);
        // Without evidence at the site, the pooled model serves: physics is not the default.
        let d = decide("new", 20, &zoo, &evals, true, &policy, 0).unwrap();
        assert_eq!(d.checkpoint_id, "pool");
        assert!(d.reason.contains("zero-shot"), "{}", d.reason);
        assert_eq!(d.candidates.len(), 3, "pooled and both physics candidates, none evaluated");
    }

    fn scored(id: &str, site: &str, h: u32, nll: f64, min_ade_m: f64, min_fde_m: f64) -> Evaluation {
        let metrics = [("nll".to_string(), nll), ("min_ade_m".to_string(), min_ade_m), ("min_fde_m".to_string(), min_fde_m)].into();
        Evaluation { metrics, ..eval(id, site, h, nll) }
    }

    #[test]
    fn a_learned_winner_by_likelihood_that_physics_beats_on_both_distances_does_not_serve() {
        let mut zoo = zoo();
        zoo.push(crate::registry::physics::record(physics::CV_ID, serde_json::Value::Null));
        zoo.push(crate::registry::physics::record(physics::IDM_ID, serde_json::Value::Null));
        let policy = RoutingPolicy::default();
        // As at a held-out randomized site at 2 s: pooled has the better NLL, CV both distances.
        let evals = vec![scored("pool", "a", 20, -3.88, 0.245, 0.367), scored(physics::CV_ID, "a", 20, -3.41, 0.174, 0.196)];
        let d = decide("a", 20, &zoo, &evals, false, &policy, 0).unwrap();
        assert_eq!(d.checkpoint_id, physics::CV_ID);
        assert!(d.reason.starts_with("lowest validation nll (-3.8800)"), "{}", d.reason);
        assert!(
            d.reason.contains("served by the physics baseline physics-cv instead: on the same validation evidence it beats pool on both minADE (0.1740 < 0.2450 m) and minFDE (0.1960 < 0.3670 m)"),
            "{}",
            d.reason
        );
        assert!(d.residual.unwrap() < 0.0 && !d.domain_flag, "{d:?}");
        // Better on one distance only: the likelihood's winner stays.
        let one = vec![scored("pool", "a", 20, -3.88, 0.245, 0.367), scored(physics::CV_ID, "a", 20, -3.41, 0.174, 0.400)];
        assert_eq!(decide("a", 20, &zoo, &one, false, &policy, 0).unwrap().checkpoint_id, "pool");
        // Several dominate: the one with the lower minADE serves, whatever its objective.
        let both = [evals.clone(), vec![scored(physics::IDM_ID, "a", 20, -2.0, 0.1, 0.3)]].concat();
        assert_eq!(decide("a", 20, &zoo, &both, true, &policy, 0).unwrap().checkpoint_id, physics::IDM_ID);
        let worse = [evals.clone(), vec![scored(physics::IDM_ID, "a", 20, -2.0, 0.2, 0.1)]].concat();
        assert_eq!(decide("a", 20, &zoo, &worse, true, &policy, 0).unwrap().checkpoint_id, physics::CV_ID);
        // On live evidence the live distances decide, and a physics candidate without enough
        // outcomes is no replacement.
        let live_policy = RoutingPolicy { live_min_outcomes: 30, ..policy.clone() };
        let lived = |outcomes| {
            vec![
                Evaluation { source: LIVE_SOURCE.into(), windows: 40, ..scored("pool", "a", 20, -3.8, 0.42, 0.71) },
                Evaluation { source: LIVE_SOURCE.into(), windows: 40, ..scored("ft-a", "a", 20, -3.0, 0.5, 0.8) },
                Evaluation { source: LIVE_SOURCE.into(), windows: outcomes, ..scored(physics::CV_ID, "a", 20, -3.2, 0.31, 0.59) },
            ]
        };
        let d = decide("a", 20, &zoo, &lived(40), false, &live_policy, 0).unwrap();
        assert_eq!((d.checkpoint_id.as_str(), d.basis), (physics::CV_ID, Basis::Live));
        assert!(d.reason.contains("on the same live evidence it beats pool"), "{}", d.reason);
        assert_eq!(decide("a", 20, &zoo, &lived(10), false, &live_policy, 0).unwrap().checkpoint_id, "pool");
    }

    fn live(id: &str, site: &str, h: u32, nll: f64, outcomes: u64) -> Evaluation {
        Evaluation { source: LIVE_SOURCE.into(), windows: outcomes, ..eval(id, site, h, nll) }
    }

    #[test]
    fn live_evidence_decides_once_two_candidates_have_enough_outcomes() {
        let policy = RoutingPolicy { live_min_outcomes: 30, ..RoutingPolicy::default() };
        let validation = vec![eval("pool", "a", 20, 1.0), eval("ft-a", "a", 20, 0.8)];
        // Too few outcomes: validation decides, the live figures are shown with their counts.
        let few = [validation.clone(), vec![live("pool", "a", 20, 0.5, 29), live("ft-a", "a", 20, 0.9, 29)]].concat();
        let d = decide("a", 20, &zoo(), &few, false, &policy, 0).unwrap();
        assert_eq!((d.checkpoint_id.as_str(), d.basis), ("ft-a", Basis::Validation));
        let pool = d.candidates.iter().find(|c| c.checkpoint_id == "pool").unwrap();
        assert_eq!((pool.live_outcomes, pool.live_objective_value, pool.objective_value), (29, Some(0.5), Some(1.0)));
        // Enough for two candidates: live decides among them, and the residual is on live values.
        let enough = [validation.clone(), vec![live("pool", "a", 20, 0.5, 30), live("ft-a", "a", 20, 0.9, 31)]].concat();
        let d = decide("a", 20, &zoo(), &enough, false, &policy, 0).unwrap();
        assert_eq!((d.checkpoint_id.as_str(), d.basis), ("pool", Basis::Live));
        assert!(d.reason.contains("lowest live nll (0.5000 over 30 outcomes) among 2 candidate(s)"), "{}", d.reason);
        assert_eq!(d.residual, Some(0.0));
        // A candidate without enough outcomes does not compete on live evidence, however good.
        let mixed = [enough.clone(), vec![live("loso-a", "a", 20, 0.1, 5)]].concat();
        assert_eq!(decide("a", 20, &zoo(), &mixed, false, &policy, 0).unwrap().checkpoint_id, "pool");
        // One candidate with enough live outcomes is no comparison: validation decides.
        let lone = [validation, vec![live("pool", "a", 20, 0.5, 100)]].concat();
        assert_eq!(decide("a", 20, &zoo(), &lone, false, &policy, 0).unwrap().basis, Basis::Validation);
        // Live evidence at another horizon or site does not count here.
        assert_eq!(decide("a", 50, &zoo(), &enough, false, &policy, 0).unwrap().basis, Basis::Validation);
        assert_eq!(decide("b", 20, &zoo(), &enough, false, &policy, 0).unwrap().basis, Basis::Validation);
    }
}
