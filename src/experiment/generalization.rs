//! The generalization report (`generalization.json` and `.md`): the learned checkpoints and the
//! physics baselines on every site group, against the recorded future and, where the site has
//! clean tracks, the clean one, split by how far the ego truly went.
//!
//! Groups: the paper's five sites (`paper`, in every pre-training run but their own Zero-Shot),
//! randomized sites whose windows Pooled trained on (`random_train`), randomized sites no
//! pre-training run saw (`random_heldout`: for them Pooled *is* the zero-shot model, and
//! `fine_tuned` starts from it), and real recordings (`real`, never trained on).

use serde::{Deserialize, Serialize};

use super::report::{budget_rows, duration, setup_section, setup_value};
use crate::eval::{ScenarioResult, by_displacement_at};

/// Which kind of site a row is about.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Group {
    /// The paper's five benchmark sites.
    Paper,
    /// Randomized sites in Pooled's training data.
    RandomTrain,
    /// Randomized sites no pre-training run saw.
    RandomHeldout,
    /// Real recordings, never trained on.
    Real,
}

impl Group {
    /// The snake-case name.
    pub fn as_str(self) -> &'static str {
        match self {
            Group::Paper => "paper",
            Group::RandomTrain => "random_train",
            Group::RandomHeldout => "random_heldout",
            Group::Real => "real",
        }
    }
}

/// What a row's errors are measured against.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Truth {
    /// The recorded (sensed) future.
    Recorded,
    /// The simulator's clean positions at the recorded future's times.
    Clean,
}

/// Upper edges, m, of the displacement classes of every row: under 1 m the ego stood, 1–10 m
/// it crept, started or stopped, beyond 10 m it drove.
pub const CLASS_EDGES_M: [f64; 2] = [1.0, 10.0];

/// One displacement class of a row.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClassRow {
    /// Lower edge, m.
    pub from_m: f64,
    /// Upper edge, m; `None` for the open last class.
    pub to_m: Option<f64>,
    /// Scenarios in the class.
    pub scenarios: usize,
    /// Mean minADE, m (`null` when empty).
    pub min_ade: Option<f64>,
    /// Mean minFDE, m (`null` when empty).
    pub min_fde: Option<f64>,
}

/// One (site, method, horizon, truth) cell.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Row {
    /// Site id.
    pub site: String,
    /// Its group.
    pub group: Group,
    /// `pooled`, `zero_shot`, `fine_tuned`, `cv` or `idm`.
    pub method: String,
    /// Horizon, s.
    pub horizon_s: f64,
    /// What the errors are measured against.
    pub truth: Truth,
    /// Mean minADE over the scenarios, m (one sample for the baselines).
    pub min_ade: f64,
    /// Mean minFDE, m.
    pub min_fde: f64,
    /// Mean NLL of the recorded future, nats (learned methods, recorded truth).
    pub nll: Option<f64>,
    /// Scenarios scored.
    pub scenarios: usize,
    /// The same by true displacement ([`CLASS_EDGES_M`]).
    pub classes: Vec<ClassRow>,
}

/// The mean of `values`; `None` when there are none.
pub(super) fn mean(values: impl Iterator<Item = f64>) -> Option<f64> {
    let (s, n) = values.fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    (n > 0).then(|| s / n as f64)
}

/// The rows of one method's `results` on one cell: recorded truth, and clean truth when every
/// scenario has it. `displacements_m[i]` is how far scenario i's ego truly went.
pub fn rows(site: &str, group: Group, method: &str, horizon_s: f64, displacements_m: &[f64], results: &[ScenarioResult]) -> Vec<Row> {
    let row = |truth: Truth, results: &[ScenarioResult]| {
        let best = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
        Row {
            site: site.to_string(),
            group,
            method: method.to_string(),
            horizon_s,
            truth,
            min_ade: mean(results.iter().map(|r| best(&r.ade_m))).unwrap_or(f64::NAN),
            min_fde: mean(results.iter().map(|r| best(&r.fde_m))).unwrap_or(f64::NAN),
            nll: mean(results.iter().filter_map(|r| r.nll)),
            scenarios: results.len(),
            classes: by_displacement_at(&CLASS_EDGES_M, displacements_m, results)
                .into_iter()
                .map(|c| ClassRow {
                    from_m: c.from_m,
                    to_m: c.to_m,
                    scenarios: c.scenarios,
                    min_ade: (c.scenarios > 0).then_some(c.min_ade),
                    min_fde: (c.scenarios > 0).then_some(c.min_fde),
                })
                .collect(),
        }
    };
    let mut out = vec![row(Truth::Recorded, results)];
    if let Some(clean) = ScenarioResult::all_against_clean(results) {
        out.push(row(Truth::Clean, &clean));
    }
    out
}

/// One target of the generalization report (`docs/experiment.md`), checked on the rows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Target {
    /// What is compared.
    pub name: String,
    /// The measured value (`null` when the rows lack a cell it needs).
    pub value: Option<f64>,
    /// The threshold it must not exceed.
    pub threshold: f64,
    /// Whether it was met.
    pub met: bool,
}

/// The whole report.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct GeneralizationReport {
    /// Set-up: budget, groups and sites, scenario counts, wall time.
    pub setup: serde_json::Value,
    /// Every cell.
    pub rows: Vec<Row>,
    /// The targets, checked.
    pub targets: Vec<Target>,
}

/// Which rows a macro average runs over.
struct Cell<'a> {
    group: Group,
    method: &'a str,
    horizon_s: f64,
    truth: Truth,
}

impl GeneralizationReport {
    /// The macro average (over the sites of the cell's group) of `metric`, over rows with
    /// at least one scenario; `None` without such rows.
    fn macro_of(&self, cell: &Cell<'_>, metric: impl Fn(&Row) -> Option<f64>) -> Option<f64> {
        mean(
            self.rows
                .iter()
                .filter(|r| {
                    r.group == cell.group
                        && r.method == cell.method
                        && (r.horizon_s - cell.horizon_s).abs() < 1e-9
                        && r.truth == cell.truth
                        && r.scenarios > 0
                })
                .filter_map(metric),
        )
    }

    /// The ratio of two methods' macro minADE (or minFDE) on the same cell.
    fn ratio(&self, group: Group, methods: (&str, &str), horizon_s: f64, truth: Truth, fde: bool) -> Option<f64> {
        let metric = |r: &Row| Some(if fde { r.min_fde } else { r.min_ade });
        let of = |method| self.macro_of(&Cell { group, method, horizon_s, truth }, metric);
        Some(of(methods.0)? / of(methods.1)?)
    }

    /// Fills [`GeneralizationReport::targets`] with the report's thresholds.
    pub fn check_targets(&mut self) {
        use Group::*;
        use Truth::*;
        let mut targets = Vec::new();
        let mut push = |name: String, value: Option<f64>, threshold: f64| {
            targets.push(Target { name, value, threshold, met: value.is_some_and(|v| v <= threshold) });
        };
        for (h, t) in [(2.0, 0.70), (5.0, 0.60), (10.0, 0.50)] {
            push(
                format!("held-out: pooled minADE / CV ADE, recorded, {h} s"),
                self.ratio(RandomHeldout, ("pooled", "cv"), h, Recorded, false),
                t,
            );
        }
        push(
            "held-out: pooled / IDM minADE, recorded, 10 s".into(),
            self.ratio(RandomHeldout, ("pooled", "idm"), 10.0, Recorded, false),
            0.60,
        );
        for (h, t) in [(2.0, 0.80), (5.0, 0.70)] {
            push(format!("real: pooled / CV minADE, {h} s"), self.ratio(Real, ("pooled", "cv"), h, Recorded, false), t);
        }
        let standing = |r: &Row| r.classes.first().and_then(|c| c.min_ade);
        push(
            "held-out: stationary egos (< 1 m), pooled minADE, clean, 2 s (m)".into(),
            self.macro_of(&Cell { group: RandomHeldout, method: "pooled", horizon_s: 2.0, truth: Clean }, standing),
            0.15,
        );
        push("paper: pooled / IDM minADE, 10 s".into(), self.ratio(Paper, ("pooled", "idm"), 10.0, Recorded, false), 0.60);
        push("paper: pooled / IDM minFDE, 10 s".into(), self.ratio(Paper, ("pooled", "idm"), 10.0, Recorded, true), 0.71);
        push("paper: pooled / IDM minADE, clean, 2 s".into(), self.ratio(Paper, ("pooled", "idm"), 2.0, Clean, false), 0.25);
        self.targets = targets;
    }

    /// The report as Markdown: the targets, macro tables per group, then every site's rows.
    pub fn to_markdown(&self) -> String {
        let mut md = String::from("# Generalization\n\n");
        md.push_str(
            "Pooled trained on the paper's sites and the `random_train` ones; `random_heldout` and `real` sites were seen by no \
             pre-training run (there Pooled is the zero-shot model, and `fine_tuned` starts from it). minADE / minFDE in m over \
             N = 6 samples (one for CV and IDM); `clean` rows score the same predictions against the simulator's clean future. \
             Classes: how far the ego truly went over the horizon.\n\n## Targets\n\n| target | value | threshold | met |\n| --- | ---: | ---: | --- |\n",
        );
        for t in &self.targets {
            let value = t.value.map_or("–".to_string(), |v| format!("{v:.3}"));
            md.push_str(&format!("| {} | {value} | {:.2} | {} |\n", t.name, t.threshold, if t.met { "yes" } else { "no" }));
        }
        let fmt = |v: Option<f64>| v.map_or("–".to_string(), |v| format!("{v:.3}"));
        let mut groups: Vec<Group> = self.rows.iter().map(|r| r.group).collect();
        groups.sort();
        groups.dedup();
        let mut horizons: Vec<f64> = self.rows.iter().map(|r| r.horizon_s).collect();
        horizons.sort_by(f64::total_cmp);
        horizons.dedup();
        md.push_str("\n## Macro averages per group\n\n");
        md.push_str("minADE / minFDE; classes: minADE of egos that went < 1 m / 1–10 m / > 10 m.\n\n");
        md.push_str("| group | sites | method | truth | horizon (s) | minADE | minFDE | NLL | < 1 m | 1–10 m | > 10 m |\n");
        md.push_str("| --- | ---: | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n");
        for &group in &groups {
            let mut methods: Vec<&str> = self.rows.iter().filter(|r| r.group == group).map(|r| r.method.as_str()).collect();
            methods.sort();
            methods.dedup();
            let sites = {
                let mut s: Vec<&str> = self.rows.iter().filter(|r| r.group == group).map(|r| r.site.as_str()).collect();
                s.sort();
                s.dedup();
                s.len()
            };
            for truth in [Truth::Recorded, Truth::Clean] {
                for method in &methods {
                    for &horizon_s in &horizons {
                        let cell = Cell { group, method, horizon_s, truth };
                        let Some(ade) = self.macro_of(&cell, |r| Some(r.min_ade)) else { continue };
                        let class = |k: usize| fmt(self.macro_of(&cell, |r| r.classes.get(k).and_then(|c| c.min_ade)));
                        md.push_str(&format!(
                            "| {} | {sites} | {method} | {truth:?} | {horizon_s} | {ade:.3} | {} | {} | {} | {} | {} |\n",
                            group.as_str(),
                            fmt(self.macro_of(&cell, |r| Some(r.min_fde))),
                            fmt(self.macro_of(&cell, |r| r.nll)),
                            class(0),
                            class(1),
                            class(2),
                        ));
                    }
                }
            }
        }
        md.push_str("\n## Every cell\n\n| site | group | method | truth | horizon (s) | scenarios | minADE | minFDE | NLL | < 1 m (n) | 1–10 m (n) | > 10 m (n) |\n");
        md.push_str("| --- | --- | --- | --- | ---: | ---: | ---: | ---: | ---: | --- | --- | --- |\n");
        for r in &self.rows {
            let class = |k: usize| r.classes.get(k).map_or("–".to_string(), |c| format!("{} ({})", fmt(c.min_ade), c.scenarios));
            md.push_str(&format!(
                "| {} | {} | {} | {:?} | {} | {} | {:.3} | {:.3} | {} | {} | {} | {} |\n",
                r.site,
                r.group.as_str(),
                r.method,
                r.truth,
                r.horizon_s,
                r.scenarios,
                r.min_ade,
                r.min_fde,
                fmt(r.nll),
                class(0),
                class(1),
                class(2)
            ));
        }
        md.push_str(&setup_section(&self.setup_rows(), "The set-up as the run recorded it is in `generalization.json`."));
        md
    }

    /// The set-up in a few lines for the Markdown table, in the experiment report's style:
    /// preset, each group's sites, the budget, scenario counts, seed and wall time. Reads
    /// whatever of `setup` is there.
    fn setup_rows(&self) -> Vec<(String, String)> {
        let s = &self.setup;
        let g = |k: &str| s.get(k).map(setup_value).unwrap_or_else(|| "–".into());
        let mut rows: Vec<(String, String)> = Vec::new();
        if let Some(p) = s.get("preset") {
            rows.push(("preset".into(), format!("`{}`", setup_value(p))));
        }
        for group in [Group::Paper, Group::RandomTrain, Group::RandomHeldout, Group::Real] {
            if let Some(sites) = s.pointer(&format!("/sites/{}", group.as_str())).and_then(|v| v.as_array()) {
                let mut sites: Vec<String> = sites.iter().map(setup_value).collect();
                sites.sort_by_key(|x| (x.len(), x.clone()));
                let listed = if sites.is_empty() { String::new() } else { format!(" ({})", sites.join(", ")) };
                rows.push((format!("`{}` sites", group.as_str()), format!("{}{listed}", sites.len())));
            }
        }
        if let Some(b) = s.get("budget").filter(|b| b.is_object()) {
            rows.extend(budget_rows(b));
        }
        rows.push((
            "test scenarios per site and horizon".into(),
            format!(
                "{} at the paper's sites, {} at the others; N = {} rollouts each",
                g("paper_scenarios_per_site"),
                g("generalization_scenarios_per_site"),
                g("samples")
            ),
        ));
        rows.push(("seed".into(), g("seed")));
        if let Some(w) = s.get("wall_s").and_then(|w| w.as_f64()) {
            rows.push(("wall time until this report".into(), duration(w)));
        }
        rows
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn result(ade: &[f64], clean: Option<&[f64]>) -> ScenarioResult {
        ScenarioResult {
            ade_m: ade.to_vec(),
            fde_m: ade.iter().map(|a| 2.0 * a).collect(),
            sample_log_lik: None,
            nll: Some(1.0),
            clean: clean.map(|c| crate::eval::CleanErrors { ade_m: c.to_vec(), fde_m: c.to_vec(), noise_floor_ade_m: 0.1 }),
        }
    }

    #[test]
    fn rows_split_by_displacement_and_add_clean_only_where_every_scenario_has_it() {
        let results = [result(&[0.2, 0.1], Some(&[0.05])), result(&[3.0], Some(&[2.0])), result(&[5.0], Some(&[4.0]))];
        let rows = rows("r1-001", Group::RandomHeldout, "pooled", 2.0, &[0.5, 4.0, 30.0], &results);
        assert_eq!(rows.len(), 2);
        let (recorded, clean) = (&rows[0], &rows[1]);
        assert!((recorded.min_ade - (0.1 + 3.0 + 5.0) / 3.0).abs() < 1e-12);
        assert_eq!(recorded.classes.iter().map(|c| c.scenarios).collect::<Vec<_>>(), [1, 1, 1]);
        assert_eq!(recorded.classes[0].min_ade, Some(0.1));
        assert_eq!((clean.truth, clean.classes[0].min_ade, clean.nll), (Truth::Clean, Some(0.05), None));
        let partial = [result(&[1.0], None), result(&[1.0], Some(&[1.0]))];
        assert_eq!(super::rows("s", Group::Real, "cv", 2.0, &[0.0, 0.0], &partial).len(), 1);
        let empty_class = &super::rows("s", Group::Real, "cv", 2.0, &[0.0], &partial[..1])[0].classes[2];
        assert_eq!((empty_class.scenarios, empty_class.min_ade), (0, None));
    }

    #[test]
    fn targets_compare_macro_averages_and_a_missing_cell_is_not_met() {
        let row = |group, method: &str, min_ade| Row {
            site: "x".into(),
            group,
            method: method.into(),
            horizon_s: 2.0,
            truth: Truth::Recorded,
            min_ade,
            min_fde: min_ade,
            nll: None,
            scenarios: 10,
            classes: Vec::new(),
        };
        let mut report = GeneralizationReport {
            setup: serde_json::json!({}),
            rows: vec![row(Group::RandomHeldout, "pooled", 0.6), row(Group::RandomHeldout, "cv", 1.0)],
            targets: Vec::new(),
        };
        report.check_targets();
        let t = &report.targets[0];
        assert_eq!((t.value, t.met), (Some(0.6), true));
        assert!(report.targets.iter().skip(1).all(|t| t.value.is_none() && !t.met));
        assert!(report.to_markdown().contains("| held-out: pooled minADE / CV ADE, recorded, 2 s | 0.600 | 0.70 | yes |"));
    }

    #[test]
    fn the_set_up_is_a_short_table_not_a_json_dump() {
        let report = GeneralizationReport {
            setup: serde_json::json!({
                "preset": "cpu", "seed": 0, "samples": 6, "wall_s": 2957.2,
                "paper_scenarios_per_site": 500, "generalization_scenarios_per_site": 200,
                "sites": {"paper": ["s8", "s10", "s7"], "random_train": ["r-001"], "random_heldout": ["r-002"], "real": []},
                "budget": {"windows_per_site": 800, "validation_per_site": 50, "fine_tune_windows": 100,
                           "sweep_site": "s7", "sweep_target_shares": [1.0, 0.5],
                           "pretrain": {"max_epochs": 5, "batch_size": 32, "learning_rate": 0.001, "warmup_steps": 10,
                                        "patience_epochs": 2, "seed": 0, "selection": {"criterion": "teacher_forced_nll"}}}
            }),
            rows: Vec::new(),
            targets: Vec::new(),
        };
        let md = report.to_markdown();
        let setup = &md[md.find("## Set-up").unwrap()..];
        assert!(!md.contains("```"), "the set-up is a table, not a JSON dump");
        for row in [
            "| preset | `cpu` |",
            "| `paper` sites | 3 (s7, s8, s10) |",
            "| `real` sites | 0 |",
            "| windows per site | 800 training, 50 validation, 100 fine-tune |",
            "| composition sweep | at s7, its share of the windows 1.0, 0.5 |",
            "| training targets | the recorded future |",
            "| test scenarios per site and horizon | 500 at the paper's sites, 200 at the others; N = 6 rollouts each |",
            "| wall time until this report | 49 min 17 s |",
        ] {
            assert!(setup.contains(row), "{row} missing from\n{setup}");
        }
        assert!(setup.lines().count() < 20, "the set-up table is short:\n{setup}");
        let mut clean = report;
        clean.setup["budget"]["clean_future"] = serde_json::json!(true);
        let md = clean.to_markdown();
        assert!(md.contains("| training targets | the clean future where a site keeps clean tracks, the history as sensed |"), "{md}");
    }
}
