//! The experiment report: the paper's main table for every site and the macro average, the
//! composition sweep, the scratch control, intervals, the targets, and the relative-to-Local
//! heatmap (PNG, drawn without text so that no system font is needed; the values are in the
//! tables).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use plotters::prelude::*;
use serde::{Deserialize, Serialize};

use super::CellMetrics;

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

/// One target of the issue, measured.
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

    /// Computes the issue's targets from the main table.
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

    /// The report as Markdown; `heatmap` is the PNG's file name beside it.
    pub fn to_markdown(&self, heatmap: &str) -> String {
        let mut md = String::new();
        let horizons = self.horizons();
        let _ = writeln!(md, "# PhaseShift experiment report\n");
        let _ = writeln!(md, "Setup:\n\n```json\n{}\n```\n", serde_json::to_string_pretty(&self.setup).unwrap_or_default());
        let _ = writeln!(
            md,
            "## Main table\n\nNLL in nats; minADE/minFDE in metres over N = 6 rollouts; lower is better. `scratch` is the control beyond the paper: the fine-tune windows trained from random weights.\n"
        );
        let mut header = "| site | method |".to_string();
        let mut rule = "| --- | --- |".to_string();
        for h in &horizons {
            let _ = write!(header, " NLL ({h} s) | minADE ({h} s) | minFDE ({h} s) |");
            rule.push_str(" ---: | ---: | ---: |");
        }
        let _ = writeln!(md, "{header}\n{rule}");
        let fmt_nll = |x: Option<f64>| x.map(|v| format!("{v:.3}")).unwrap_or_else(|| "–".into());
        for site in self.sites() {
            for method in METHODS {
                if self.cell(&site, method, horizons[0]).is_none() {
                    continue;
                }
                let mut line = format!("| {site} | {method} |");
                for &h in &horizons {
                    match self.cell(&site, method, h) {
                        Some(r) => {
                            let _ = write!(line, " {} | {:.3} | {:.3} |", fmt_nll(r.nll), r.min_ade, r.min_fde);
                        }
                        None => line.push_str(" – | – | – |"),
                    }
                }
                let _ = writeln!(md, "{line}");
            }
        }
        for method in METHODS {
            let mut line = format!("| macro | {method} |");
            let mut any = false;
            for &h in &horizons {
                if let Some((nll, ade, fde)) = self.macro_average(method, h) {
                    any = true;
                    let _ = write!(line, " {} | {ade:.3} | {fde:.3} |", fmt_nll(nll));
                } else {
                    line.push_str(" – | – | – |");
                }
            }
            if any {
                let _ = writeln!(md, "{line}");
            }
        }
        let _ = writeln!(md, "\n## Targets\n\n| target | measured | threshold | met |\n| --- | ---: | ---: | --- |");
        for t in &self.targets {
            let _ = writeln!(md, "| {} | {:.3} | {:.2} | {} |", t.name, t.value, t.threshold, if t.met { "yes" } else { "no" });
        }
        let _ = writeln!(
            md,
            "\n## Relative to Local\n\n![relative to Local]({heatmap})\n\nThree panels, top to bottom: Zero-Shot, Fine-Tuned, Pooled. Columns: sites in table order; rows: minADE then minFDE at each horizon, shortest first. Blue: lower error than Local (better), red: higher; full colour at ±50 %.\n"
        );
        let _ = writeln!(
            md,
            "## Composition sweep\n\nFixed budget at the sweep site, the rest split evenly over the other sites; nested prefix draws.\n"
        );
        let mut sweep_header = "| windows per site |".to_string();
        let mut sweep_rule = "| --- |".to_string();
        for h in &horizons {
            let _ = write!(sweep_header, " minADE ({h} s) | minFDE ({h} s) |");
            sweep_rule.push_str(" ---: | ---: |");
        }
        let _ = writeln!(md, "{sweep_header}\n{sweep_rule}");
        let mut mixes: Vec<&BTreeMap<String, usize>> = Vec::new();
        for r in &self.sweep {
            if !mixes.contains(&&r.counts) {
                mixes.push(&r.counts);
            }
        }
        for counts in mixes {
            let label = counts.iter().map(|(s, n)| format!("{s}:{n}")).collect::<Vec<_>>().join(" ");
            let mut line = format!("| {label} |");
            for &h in &horizons {
                match self.sweep.iter().find(|r| &r.counts == counts && r.horizon_s == h) {
                    Some(r) => {
                        let _ = write!(line, " {:.3} | {:.3} |", r.metrics.min_ade, r.metrics.min_fde);
                    }
                    None => line.push_str(" – | – |"),
                }
            }
            let _ = writeln!(md, "{line}");
        }
        let _ = writeln!(
            md,
            "\n## Beyond the paper: intervals, top-1, expected ADE, calibration\n\nBootstrap 95 % intervals over scenarios (1,000 resamples). Coverage: share of ground-truth next displacements inside the model's 50 % / 90 % highest-density region (teacher forced on the 2-s scenarios; calibrated = 0.50 / 0.90).\n"
        );
        let _ = writeln!(
            md,
            "| site | method | horizon (s) | minADE [95 % CI] | minFDE [95 % CI] | top-1 ADE | expected ADE | coverage 50 / 90 |\n| --- | --- | ---: | --- | --- | ---: | ---: | --- |"
        );
        for r in &self.main {
            let m = &r.metrics;
            let cov = match (m.coverage_50, m.coverage_90) {
                (Some(a), Some(b)) => format!("{a:.2} / {b:.2}"),
                _ => "–".into(),
            };
            let _ = writeln!(
                md,
                "| {} | {} | {} | {:.3} [{:.3}, {:.3}] | {:.3} [{:.3}, {:.3}] | {:.3} | {:.3} | {} |",
                r.site,
                r.method,
                r.horizon_s,
                m.min_ade,
                m.min_ade_ci.lo,
                m.min_ade_ci.hi,
                m.min_fde,
                m.min_fde_ci.lo,
                m.min_fde_ci.hi,
                m.top1_ade,
                m.expected_ade,
                cov
            );
        }
        let _ = writeln!(
            md,
            "\n## Training runs\n\nSelection criterion: {}. Teacher-forced (2-s windows) and rollout validation NLL, nats; \
             rollout minADE on the same validation scenarios, metres; per epoch: the criterion's value from epoch 0 (the initial weights).\n\n\
             | run | windows | epochs | selected epoch | teacher-forced val NLL initial → selected | rollout val NLL initial → selected | rollout val minADE initial → selected | criterion per epoch | seconds | windows/s |\n\
             | --- | ---: | ---: | ---: | --- | --- | --- | --- | ---: | ---: |",
            self.runs.iter().find_map(|r| r.selection.clone()).unwrap_or_else(|| "teacher-forced NLL".into())
        );
        for r in &self.runs {
            let pair = |f: &dyn Fn(&crate::train::RolloutScore) -> f64| match (&r.val_rollout_initial, &r.val_rollout) {
                (Some(a), Some(b)) => format!("{:.3} → {:.3}", f(a), f(b)),
                _ => "–".into(),
            };
            let initial =
                r.val_rollout_initial.as_ref().map(|x| x.nll).filter(|_| r.selection.as_deref().is_some_and(|s| s.starts_with("rollout")));
            let per_epoch: Vec<String> = initial
                .or(Some(r.val_nll_initial))
                .into_iter()
                .chain(r.history.iter().map(|e| e.selection()))
                .map(|v| format!("{v:.2}"))
                .collect();
            let _ = writeln!(
                md,
                "| {} | {} | {} | {} | {:.3} → {:.3} | {} | {} | {} | {:.0} | {:.0} |",
                r.name,
                r.windows,
                r.epochs,
                r.best_epoch,
                r.val_nll_initial,
                r.val_nll,
                pair(&|x| x.nll),
                pair(&|x| x.min_ade_m),
                if r.history.is_empty() { "–".into() } else { per_epoch.join(", ") },
                r.seconds,
                r.windows_per_s
            );
        }
        md
    }

    /// Draws the relative-to-Local heatmap of Zero-Shot, Fine-Tuned and Pooled to `path`.
    pub fn draw_heatmap(&self, path: &Path) -> anyhow::Result<()> {
        let err = |e: &dyn std::fmt::Display| anyhow::anyhow!("drawing the heatmap: {e}");
        let sites = self.sites();
        let horizons = self.horizons();
        let rows: Vec<(usize, f64)> = [0usize, 1].iter().flat_map(|&m| horizons.iter().map(move |&h| (m, h))).collect();
        let cell = 40i32;
        let gap = 20i32;
        let panel_h = rows.len() as i32 * cell;
        let width = (sites.len() as i32 * cell + 2 * gap) as u32;
        let height = (3 * panel_h + 4 * gap) as u32;
        let root = BitMapBackend::new(path, (width.max(1), height.max(1))).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(&e))?;
        for (p, method) in ["zero_shot", "fine_tuned", "pooled"].iter().enumerate() {
            let top = gap + p as i32 * (panel_h + gap);
            for (ri, &(metric, h)) in rows.iter().enumerate() {
                for (ci, site) in sites.iter().enumerate() {
                    let value = match (self.cell(site, method, h), self.cell(site, "local", h)) {
                        (Some(a), Some(l)) => {
                            let (x, y) = if metric == 0 { (a.min_ade, l.min_ade) } else { (a.min_fde, l.min_fde) };
                            Some(x / y - 1.0)
                        }
                        _ => None,
                    };
                    let color = match value {
                        None => RGBColor(200, 200, 200),
                        Some(v) => diverging(v),
                    };
                    let x0 = gap + ci as i32 * cell;
                    let y0 = top + ri as i32 * cell;
                    root.draw(&Rectangle::new([(x0, y0), (x0 + cell - 2, y0 + cell - 2)], color.filled())).map_err(|e| err(&e))?;
                }
            }
        }
        root.present().map_err(|e| err(&e))?;
        Ok(())
    }
}

/// Blue for a negative relative change (better than Local), red for positive; saturating at ±50 %.
fn diverging(v: f64) -> RGBColor {
    let t = (v / 0.5).clamp(-1.0, 1.0);
    let fade = |c: f64| (255.0 - (255.0 - c) * t.abs()) as u8;
    if t < 0.0 { RGBColor(fade(33.0), fade(102.0), fade(172.0)) } else { RGBColor(fade(178.0), fade(24.0), fade(43.0)) }
}
