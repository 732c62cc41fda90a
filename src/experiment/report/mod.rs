//! The experiment report: the paper's main table for every site and the macro average, the
//! composition sweep, the scratch control, intervals, the targets, and the relative-to-Local
//! heatmap (PNG, its text in the font [`crate::util::figure`] embeds).

mod heatmap;
mod markdown;

pub(super) use markdown::{budget_rows, duration, setup_section, setup_value};

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::eval::CellMetrics;

/// One (site, method, horizon) row of the main table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MainRow {
    /// Site id.
    pub site: String,
    /// `cv`, `idm`, `local`, `zero_shot`, `fine_tuned`, `pooled` or `scratch`.
    pub method: String,
    /// Horizon, seconds.
    pub horizon_s: f64,
    /// Test NLL, nats (learned models).
    pub nll: Option<f64>,
    /// minADE over N samples, metres.
    pub min_ade: f64,
    /// minFDE over N samples, metres.
    pub min_fde: f64,
    /// Everything else measured.
    pub metrics: CellMetrics,
}

/// One mixture of the composition sweep at one horizon.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SweepRow {
    /// Training windows per site.
    pub counts: BTreeMap<String, usize>,
    /// Horizon, seconds.
    pub horizon_s: f64,
    /// The metrics at the sweep site.
    pub metrics: CellMetrics,
}

/// One training run's record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunRow {
    /// Run name.
    pub name: String,
    /// Training windows.
    pub windows: usize,
    /// Epochs run and the selected one.
    pub epochs: usize,
    /// Selected epoch (0 = initial weights).
    pub best_epoch: usize,
    /// Teacher-forced validation NLL of the initial weights.
    pub val_nll_initial: f64,
    /// Teacher-forced validation NLL of the selected weights.
    pub val_nll: f64,
    /// The selection criterion (older reports: none, teacher-forced).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub selection: Option<String>,
    /// Rollout validation metrics of the initial weights (rollout selection only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub val_rollout_initial: Option<crate::train::RolloutScore>,
    /// Rollout validation metrics of the selected weights (rollout selection only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub val_rollout: Option<crate::train::RolloutScore>,
    /// Every epoch's record: both validation NLLs, the criterion's value.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub history: Vec<crate::train::EpochLog>,
    /// Wall time, seconds.
    pub seconds: f64,
    /// Mean training throughput, windows per second.
    pub windows_per_s: f64,
}

/// One of the report's targets (Pooled against IDM and Local), measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TargetCheck {
    /// What is compared.
    pub name: String,
    /// The measured value (a ratio or a count).
    pub value: f64,
    /// The threshold.
    pub threshold: f64,
    /// Whether it is met.
    pub met: bool,
}

/// The whole report (`report.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// How the run was sized and seeded.
    pub setup: serde_json::Value,
    /// The main table.
    pub main: Vec<MainRow>,
    /// The composition sweep.
    pub sweep: Vec<SweepRow>,
    /// Training runs.
    pub runs: Vec<RunRow>,
    /// The issue's targets.
    pub targets: Vec<TargetCheck>,
}

/// Methods of the main table in display order.
pub const METHODS: [&str; 7] = ["cv", "idm", "local", "scratch", "zero_shot", "fine_tuned", "pooled"];

impl Report {
    fn cell(&self, site: &str, method: &str, horizon_s: f64) -> Option<&MainRow> {
        self.main.iter().find(|r| r.site == site && r.method == method && r.horizon_s == horizon_s)
    }

    fn sites(&self) -> Vec<String> {
        let mut s: Vec<String> = self.main.iter().map(|r| r.site.clone()).collect();
        s.sort_by_key(|x| (x.len(), x.clone()));
        s.dedup();
        s
    }

    fn horizons(&self) -> Vec<f64> {
        let mut h: Vec<f64> = self.main.iter().map(|r| r.horizon_s).collect();
        h.sort_by(f64::total_cmp);
        h.dedup();
        h
    }

    /// The macro average over sites of one method and horizon: (NLL, minADE, minFDE).
    pub fn macro_average(&self, method: &str, horizon_s: f64) -> Option<(Option<f64>, f64, f64)> {
        let rows: Vec<&MainRow> = self.main.iter().filter(|r| r.method == method && r.horizon_s == horizon_s).collect();
        if rows.is_empty() {
            return None;
        }
        let n = rows.len() as f64;
        let nll: Option<Vec<f64>> = rows.iter().map(|r| r.nll).collect();
        Some((
            nll.map(|v| v.iter().sum::<f64>() / n),
            rows.iter().map(|r| r.min_ade).sum::<f64>() / n,
            rows.iter().map(|r| r.min_fde).sum::<f64>() / n,
        ))
    }

    /// Computes the report's targets from the main table.
    pub fn check_targets(&mut self) {
        let mut targets = Vec::new();
        let ratio = |m: &Report, metric: usize, h: f64| -> Option<f64> {
            let p = m.macro_average("pooled", h)?;
            let i = m.macro_average("idm", h)?;
            let pick = |x: (Option<f64>, f64, f64)| if metric == 0 { x.1 } else { x.2 };
            Some(pick(p) / pick(i))
        };
        for (name, metric, h, threshold) in [
            ("Pooled / IDM macro minADE@10s", 0, 10.0, 0.60),
            ("Pooled / IDM macro minFDE@10s", 1, 10.0, 0.71),
            ("Pooled / IDM macro minADE@2s", 0, 2.0, 0.16),
        ] {
            if let Some(v) = ratio(self, metric, h) {
                targets.push(TargetCheck { name: name.into(), value: v, threshold, met: v <= threshold });
            }
        }
        let sites = self.sites();
        let wins = sites
            .iter()
            .filter(|s| match (self.cell(s, "pooled", 10.0), self.cell(s, "local", 10.0)) {
                (Some(p), Some(l)) => p.min_ade < l.min_ade && p.min_fde < l.min_fde,
                _ => false,
            })
            .count();
        if !sites.is_empty() {
            targets.push(TargetCheck {
                name: format!("sites where Pooled beats Local on both 10-s metrics (of {})", sites.len()),
                value: wins as f64,
                threshold: 4.0,
                met: wins >= 4,
            });
        }
        self.targets = targets;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(site: &str, method: &str, horizon_s: f64, min_ade: f64, min_fde: f64) -> MainRow {
        let nll = (!matches!(method, "cv" | "idm")).then_some(-0.5);
        let metrics: CellMetrics = serde_json::from_value(serde_json::json!({
            "scenarios": 10, "min_ade": min_ade, "min_fde": min_fde, "top1_ade": min_ade, "top1_fde": min_fde,
            "expected_ade": min_ade, "nll": nll, "min_ade_ci": {"lo": min_ade, "hi": min_ade},
            "min_fde_ci": {"lo": min_fde, "hi": min_fde}, "coverage_50": null, "coverage_90": null
        }))
        .unwrap();
        MainRow { site: site.into(), method: method.into(), horizon_s, nll, min_ade, min_fde, metrics }
    }

    /// Two sites, two horizons, every method, and a set-up naming an absolute directory.
    fn report() -> Report {
        let mut main = Vec::new();
        for (i, site) in ["s7", "s10"].iter().enumerate() {
            for (j, method) in METHODS.iter().enumerate() {
                for h in [2.0, 10.0] {
                    let ade = h * (1.0 + 0.1 * j as f64 + 0.05 * i as f64);
                    main.push(row(site, method, h, ade, 2.0 * ade));
                }
            }
        }
        let mut report = Report {
            setup: serde_json::json!({
                "preset": "cpu", "seed": 0, "samples": 6, "horizons_steps": [20, 100], "scenarios_per_site": 10,
                "data_dir": "/home/someone/data/bench90", "wall_s": 2698.2,
                "budget": {"windows_per_site": 800, "validation_per_site": 50, "fine_tune_windows": 100,
                           "pretrain": {"max_epochs": 5, "batch_size": 32, "learning_rate": 0.001, "warmup_steps": 10,
                                        "patience_epochs": 2, "seed": 0, "selection": {"criterion": "teacher_forced_nll"}}}
            }),
            main,
            sweep: Vec::new(),
            runs: Vec::new(),
            targets: Vec::new(),
        };
        report.check_targets();
        report
    }

    #[test]
    fn markdown_leads_with_a_result_table_and_names_no_absolute_path() {
        let md = report().to_markdown("heatmap.png");
        let first = md.lines().find(|l| !l.trim().is_empty() && !l.starts_with('#')).unwrap();
        assert!(first.starts_with("| method | NLL (2 s) | minADE (2 s) | minFDE (2 s) |"), "{first}");
        let setup = md.find("## Set-up").unwrap();
        assert!(!md.contains("| macro |") && md.find("| cv | – |").unwrap() < setup, "results before the set-up");
        assert!(!md.contains("```json"), "the set-up is a table, not a JSON dump");
        assert!(!md.contains("/home"), "an absolute path leaked");
        assert!(md.contains("| sites | 2 (s7, s10) from `bench90` |"), "{md}");
        assert!(md.contains("| wall time until this report | 44 min 58 s |"), "{md}");
        let setup_lines = md[setup..].lines().take_while(|l| !l.starts_with("The whole set-up")).count();
        assert!(setup_lines < 20, "the set-up table is short ({setup_lines} lines)");
    }

    #[test]
    fn the_heatmap_has_a_title_values_and_a_colour_scale() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("heatmap.png");
        report().draw_heatmap(&path).unwrap();
        let img = image::open(&path).unwrap().to_rgb8();
        let (w, h) = img.dimensions();
        let dark = |x0: u32, x1: u32, y0: u32, y1: u32| {
            (x0..x1.min(w))
                .flat_map(|x| (y0..y1.min(h)).map(move |y| (x, y)))
                .filter(|&(x, y)| img.get_pixel(x, y).0.iter().all(|&c| c < 90))
                .count()
        };
        assert!(dark(0, w, 0, 30) > 200, "no title");
        assert!(dark(0, 150, 74, h) > 300, "no row labels");
        // Cells: 150 px of labels, then 86-px cells; a pale cell holds its value in black.
        assert!(dark(150, 150 + 2 * 86, 104, 104 + 4 * 30) > 100, "no cell values");
        // The colour scale: strong blue at its foot and strong red at its head, with labels.
        let bar_x = 150 + 2 * 86 + 28 + 11;
        let top = img.get_pixel(bar_x, 74 + 30 + 24 + 2).0;
        assert!(top[0] > 150 && top[2] < 80, "no red at the top of the scale: {top:?}");
        assert!(dark(bar_x + 20, w, 74, h) > 100, "no scale labels");
    }
}
