//! Training tests: the schedule, the protocol's runs and draws, and exact resumption.

use candle_core::{DType, Device};

use super::regimes::{Budget, ExtraSites, Regime, protocol, sweep_shares};
use super::{RolloutValidation, Selection, TrainConfig, fit, fit_selecting};
use crate::data::partition::Split;
use crate::data::windows::TRAIN_FUTURE_STEPS;
use crate::dataset::{SiteData, TokenWindow, draw_tokenized};
use crate::model::{ModelConfig, PhaseShift};

#[test]
fn schedule_warms_up_linearly_then_decays_as_inverse_square_root() {
    let cfg = TrainConfig { learning_rate: 1e-3, warmup_steps: 100, ..TrainConfig::pretrain() };
    assert!((cfg.learning_rate_at(50) - 5e-4).abs() < 1e-12);
    assert!((cfg.learning_rate_at(100) - 1e-3).abs() < 1e-12);
    assert!((cfg.learning_rate_at(400) - 5e-4).abs() < 1e-12);
    assert_eq!(TrainConfig::fine_tune().learning_rate, 1e-5);
    assert_eq!(TrainConfig::fine_tune().batch_size, 64);
    assert_eq!(TrainConfig::pretrain().warmup_steps, 4000);
}

#[test]
fn protocol_has_every_regime_with_nested_disjoint_roles() {
    let sites: Vec<String> = ["s10", "s22", "s7", "s8", "s9"].iter().map(|s| s.to_string()).collect();
    let budget = Budget::cpu();
    let runs = protocol(&sites, &Default::default(), &budget).unwrap();
    let count = |r: Regime| runs.iter().filter(|x| x.regime == r).count();
    assert_eq!((count(Regime::Local), count(Regime::Pooled), count(Regime::ZeroShot)), (5, 1, 5));
    assert_eq!((count(Regime::FineTuned), count(Regime::Scratch), count(Regime::Mixture)), (5, 5, 4));
    for (i, run) in runs.iter().enumerate() {
        if let Some(init) = &run.init_from {
            assert!(runs[..i].iter().any(|r| &r.name == init), "{} starts from a later run", run.name);
        }
        if run.regime == Regime::ZeroShot {
            let target = run.target_site.as_ref().unwrap();
            assert!(!run.train_counts.contains_key(target), "zero-shot {} trains on its target", run.name);
            assert_eq!(run.validation_sites, vec![target.clone()]);
        }
        if run.regime == Regime::Mixture {
            assert_eq!(run.train_counts.values().sum::<usize>(), budget.windows_per_site);
        }
    }
    let shares = sweep_shares(&sites, "s7", 0.8);
    assert!((shares["s7"] - 0.8).abs() < 1e-12 && (shares["s9"] - 0.05).abs() < 1e-12);
}

#[test]
fn held_out_sites_are_seen_by_no_pretraining_run_and_fine_tune_from_pooled() {
    let sites: Vec<String> = ["s7", "s8"].iter().map(|s| s.to_string()).collect();
    let extra = ExtraSites { pooled_only: vec!["r1-001".into()], held_out: vec!["r1-002".into()] };
    let budget = Budget::cpu();
    let runs = protocol(&sites, &extra, &budget).unwrap();
    let pooled = runs.iter().find(|r| r.regime == Regime::Pooled).unwrap();
    assert_eq!(pooled.train_counts.keys().collect::<Vec<_>>(), ["r1-001", "s7", "s8"]);
    assert!(runs.iter().filter(|r| r.regime != Regime::FineTuned).all(|r| !r.train_counts.contains_key("r1-002")));
    assert!(runs.iter().filter(|r| r.regime != Regime::Pooled).all(|r| !r.train_counts.contains_key("r1-001")));
    let tuned = runs.iter().find(|r| r.name == "fine_tuned-r1-002").unwrap();
    assert_eq!((tuned.init_from.as_deref(), tuned.train_counts["r1-002"]), (Some("pooled"), budget.fine_tune_windows));
    assert_eq!(tuned.validation_sites, ["r1-002"]);
}

fn fixture_site() -> SiteData {
    let f = crate::benchmark::fixture::four_leg(3, 12.0, 0.4, [250.0, -90.0], (0, 1), 3);
    SiteData::new(&f.recording, None)
}

fn draws(site: &SiteData, split: Split, n: usize) -> Vec<TokenWindow> {
    draw_tokenized(&site.harmonizer(split), &site.pool(split, TRAIN_FUTURE_STEPS, 1), n, TRAIN_FUTURE_STEPS)
}

#[test]
fn smaller_draws_are_prefixes_of_larger_ones() {
    let site = fixture_site();
    let small = draws(&site, Split::Train, 10);
    let large = draws(&site, Split::Train, 40);
    assert_eq!(small.len(), 10);
    assert_eq!(large.len(), 40);
    let key = |w: &TokenWindow| w.window;
    assert_eq!(small.iter().map(key).collect::<Vec<_>>(), large[..10].iter().map(key).collect::<Vec<_>>());
}

fn weights(varmap: &candle_nn::VarMap) -> Vec<(String, Vec<f32>)> {
    let data = varmap.data().lock().unwrap();
    let mut out: Vec<_> = data.iter().map(|(n, v)| (n.clone(), v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap())).collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

#[test]
fn a_resumed_run_repeats_the_uninterrupted_one_and_selects_by_validation() {
    let site = fixture_site();
    let train = draws(&site, Split::Train, 24);
    let val = draws(&site, Split::Validation, 8);
    let (train, val): (Vec<&TokenWindow>, Vec<&TokenWindow>) = (train.iter().collect(), val.iter().collect());
    let cfg = TrainConfig {
        learning_rate: 3e-3,
        batch_size: 8,
        warmup_steps: 3,
        max_epochs: 3,
        patience_epochs: 3,
        seed: 5,
        selection: Selection::TeacherForcedNll,
    };
    let model_cfg = ModelConfig::tiny();
    let run = |dir: &std::path::Path, epochs_first: Option<usize>| {
        let (model, varmap) = PhaseShift::init(&model_cfg, 1, DType::F32, &Device::Cpu).unwrap();
        if let Some(e) = epochs_first {
            let first = TrainConfig { max_epochs: e, ..cfg.clone() };
            fit(&model, &varmap, &train, &val, &first, Some(dir), false, &mut |_| true).unwrap();
            // A fresh process: new model object, same run directory.
            let (model, varmap) = PhaseShift::init(&model_cfg, 1, DType::F32, &Device::Cpu).unwrap();
            let outcome = fit(&model, &varmap, &train, &val, &cfg, Some(dir), true, &mut |_| true).unwrap();
            (outcome, weights(&varmap))
        } else {
            let outcome = fit(&model, &varmap, &train, &val, &cfg, Some(dir), false, &mut |_| true).unwrap();
            (outcome, weights(&varmap))
        }
    };
    let (a_dir, b_dir) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let (whole, whole_weights) = run(a_dir.path(), None);
    let (resumed, resumed_weights) = run(b_dir.path(), Some(1));
    assert_eq!(whole.history.len(), 3);
    let nlls = |o: &super::FitOutcome| o.history.iter().map(|e| (e.train_nll, e.val_nll, e.learning_rate)).collect::<Vec<_>>();
    assert_eq!(nlls(&whole), nlls(&resumed), "a resumed run must repeat the uninterrupted one");
    assert_eq!(whole_weights, resumed_weights);
    let best = whole.history.iter().map(|e| e.val_nll).fold(whole.initial_val_nll, f64::min);
    assert_eq!(whole.best_val_nll, best, "the selected weights are the lowest-validation-NLL ones");
    assert!(whole.best_val_nll < whole.initial_val_nll, "training lowered the validation NLL");
}

#[test]
fn cancelling_keeps_the_best_weights_so_far() {
    let site = fixture_site();
    let train = draws(&site, Split::Train, 16);
    let val = draws(&site, Split::Validation, 4);
    let (train, val): (Vec<&TokenWindow>, Vec<&TokenWindow>) = (train.iter().collect(), val.iter().collect());
    let cfg = TrainConfig {
        learning_rate: 1e-3,
        batch_size: 8,
        warmup_steps: 2,
        max_epochs: 5,
        patience_epochs: 5,
        seed: 1,
        selection: Selection::TeacherForcedNll,
    };
    let (model, varmap) = PhaseShift::init(&ModelConfig::tiny(), 1, DType::F32, &Device::Cpu).unwrap();
    let before = weights(&varmap);
    let outcome = fit(&model, &varmap, &train, &val, &cfg, None, false, &mut |p| p.step < 1).unwrap();
    assert!(outcome.cancelled);
    assert_eq!(outcome.best_epoch, 0, "no epoch finished, so the initial weights are kept");
    assert_eq!(weights(&varmap), before);
}

#[test]
fn rollout_selection_keeps_the_epoch_with_the_lowest_rollout_nll_and_resumes_exactly() {
    let site = fixture_site();
    let train = draws(&site, Split::Train, 24);
    let val = draws(&site, Split::Validation, 8);
    let (train, val): (Vec<&TokenWindow>, Vec<&TokenWindow>) = (train.iter().collect(), val.iter().collect());
    let selection = Selection::rollout(12, 3);
    let cfg = TrainConfig { learning_rate: 3e-3, batch_size: 8, warmup_steps: 3, max_epochs: 3, patience_epochs: 3, seed: 5, selection };
    let rollout = RolloutValidation::for_selection(selection, &[&site], cfg.seed).unwrap();
    assert_eq!((rollout.scenarios_per_site(), rollout.horizon_steps), (3, 12));
    let model_cfg = ModelConfig::tiny();

    // Without its scenarios a rollout criterion cannot select.
    let (model, varmap) = PhaseShift::init(&model_cfg, 1, DType::F32, &Device::Cpu).unwrap();
    assert!(fit(&model, &varmap, &train, &val, &cfg, None, false, &mut |_| true).is_err());

    let run = |dir: &std::path::Path, epochs_first: Option<usize>| {
        let (model, varmap) = PhaseShift::init(&model_cfg, 1, DType::F32, &Device::Cpu).unwrap();
        if let Some(e) = epochs_first {
            let first = TrainConfig { max_epochs: e, ..cfg.clone() };
            fit_selecting(&model, &varmap, &train, &val, Some(&rollout), &first, Some(dir), false, &mut |_| true).unwrap();
            // Resuming under another criterion is refused.
            let tf = TrainConfig { selection: Selection::TeacherForcedNll, ..cfg.clone() };
            assert!(fit_selecting(&model, &varmap, &train, &val, Some(&rollout), &tf, Some(dir), true, &mut |_| true).is_err());
        }
        let (model, varmap) = PhaseShift::init(&model_cfg, 1, DType::F32, &Device::Cpu).unwrap();
        let outcome =
            fit_selecting(&model, &varmap, &train, &val, Some(&rollout), &cfg, Some(dir), epochs_first.is_some(), &mut |_| true).unwrap();
        // The kept weights score what the record says they score.
        let rescored = rollout.score(&model).unwrap();
        (outcome, weights(&varmap), rescored)
    };
    let (a_dir, b_dir) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let (whole, whole_weights, rescored) = run(a_dir.path(), None);
    let (resumed, resumed_weights, _) = run(b_dir.path(), Some(1));
    assert_eq!(whole.history.len(), 3);
    let record = |o: &super::FitOutcome| {
        let epochs: Vec<_> =
            o.history.iter().map(|e| (e.train_nll, e.val_nll, e.val_rollout.clone(), e.selection_value, e.learning_rate)).collect();
        (epochs, o.best_epoch, o.best_selection_value, o.initial_rollout.clone(), o.steps)
    };
    assert_eq!(record(&whole), record(&resumed), "a resumed run must repeat the uninterrupted one");
    assert_eq!(whole_weights, resumed_weights);

    assert_eq!(whole.selection, selection);
    let initial = whole.initial_rollout.as_ref().expect("the initial weights are scored");
    let mut values = vec![initial.nll];
    for e in &whole.history {
        let r = e.val_rollout.as_ref().expect("every epoch records its rollout metrics");
        assert_eq!((r.horizon_steps, r.scenarios), (12, 3));
        assert!(r.nll.is_finite() && r.min_ade_m.is_finite() && e.val_nll.is_finite());
        assert_eq!(e.selection(), r.nll, "the criterion is the rollout NLL, not the teacher-forced one");
        values.push(r.nll);
    }
    let best = (0..values.len()).min_by(|&a, &b| values[a].total_cmp(&values[b])).unwrap();
    assert_eq!(whole.best_epoch, best, "the kept epoch has the lowest rollout NLL of epochs 0..=3: {values:?}");
    assert_eq!(whole.best_selection(), values[best]);
    let teacher_forced = if best == 0 { whole.initial_val_nll } else { whole.history[best - 1].val_nll };
    assert_eq!(whole.best_val_nll, teacher_forced, "best_val_nll is the kept weights' teacher-forced NLL");
    assert_eq!(whole.best_rollout().unwrap().nll, values[best]);
    assert!((rescored.nll - values[best]).abs() < 1e-9, "restored weights rescore {} vs {}", rescored.nll, values[best]);
}

#[test]
fn the_budgets_select_on_the_teacher_forced_nll_unless_told_the_rollout_one() {
    for (mut budget, per_site) in [(Budget::cpu(), 32), (Budget::paper(), 1_000)] {
        assert_eq!((budget.pretrain.selection, budget.fine_tune.selection), (Selection::TeacherForcedNll, Selection::TeacherForcedNll));
        budget.select_on_rollout(per_site);
        for cfg in [&budget.pretrain, &budget.fine_tune] {
            assert_eq!(cfg.selection, Selection::rollout(100, per_site), "{cfg:?}");
        }
    }
    assert_eq!(TrainConfig::fine_tune().selection, Selection::TeacherForcedNll, "the bare tables stay teacher-forced");
    // Records written before the setting existed read as teacher-forced.
    let old = r#"{"learning_rate":0.001,"batch_size":32,"warmup_steps":10,"max_epochs":5,"patience_epochs":2,"seed":0}"#;
    assert_eq!(serde_json::from_str::<TrainConfig>(old).unwrap().selection, Selection::TeacherForcedNll);
}
