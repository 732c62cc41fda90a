//! The experiment report: the paper's main table for every site and the macro average, the
//! composition sweep, the scratch control, intervals, the targets, and the relative-to-Local
//! heatmap (PNG, its text in the font [`crate::util::figure`] embeds).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use plotters::prelude::*;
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

    /// The set-up in a few lines for the Markdown table: what ran, on what, how long. Reads
    /// whatever of `setup` is there (older reports lack some keys); a directory is named
    /// relative to where the run started, never by an absolute path.
    fn setup_rows(&self) -> Vec<(String, String)> {
        let s = &self.setup;
        let num = |v: &serde_json::Value| match v {
            serde_json::Value::Number(n) => n.to_string(),
            serde_json::Value::String(x) => x.clone(),
            serde_json::Value::Bool(b) => b.to_string(),
            _ => "–".into(),
        };
        let mut rows: Vec<(String, String)> = Vec::new();
        let mut row = |what: &str, value: String| rows.push((what.to_string(), value));
        if let Some(p) = s.get("preset") {
            row("preset", format!("`{}`", num(p)));
        }
        if let Some(m) = s.get("model").filter(|m| m.is_object()) {
            let keys = [
                ("d_model", "d_model"),
                ("spatial_layers", "spatial layers"),
                ("temporal_layers", "temporal layers"),
                ("mixtures", "mixture components"),
                ("history_steps", "history steps"),
            ];
            let parts: Vec<String> = keys
                .iter()
                .filter_map(|(k, label)| {
                    m.get(*k).map(|v| if *k == "d_model" { format!("d_model {}", num(v)) } else { format!("{} {label}", num(v)) })
                })
                .collect();
            row("model", parts.join(", "));
        }
        let sites = self.sites();
        let data = s.get("data_dir").and_then(|d| d.as_str()).map(|d| {
            let path = Path::new(d);
            let shown = if path.is_absolute() {
                path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()
            } else {
                d.to_string()
            };
            format!(" from `{shown}`")
        });
        row("sites", format!("{} ({}){}", sites.len(), sites.join(", "), data.unwrap_or_default()));
        if let Some(b) = s.get("budget").filter(|b| b.is_object()) {
            let g = |k: &str| b.get(k).map(num).unwrap_or_else(|| "–".into());
            row(
                "windows per site",
                format!(
                    "{} training, {} validation, {} fine-tune",
                    g("windows_per_site"),
                    g("validation_per_site"),
                    g("fine_tune_windows")
                ),
            );
            for (key, label) in [("pretrain", "pre-training"), ("fine_tune", "fine-tuning")] {
                if let Some(t) = b.get(key) {
                    let f = |k: &str| t.get(k).map(num).unwrap_or_else(|| "–".into());
                    let selection = t
                        .get("selection")
                        .and_then(|v| serde_json::from_value::<crate::train::Selection>(v.clone()).ok())
                        .unwrap_or_default()
                        .label();
                    row(
                        label,
                        format!(
                            "at most {} epochs, batch {}, learning rate {}, {} warm-up steps, patience {}; selected on {selection}; seed {}",
                            f("max_epochs"),
                            f("batch_size"),
                            f("learning_rate"),
                            f("warmup_steps"),
                            f("patience_epochs"),
                            f("seed")
                        ),
                    );
                }
            }
            if let (Some(site), Some(shares)) = (b.get("sweep_site"), b.get("sweep_target_shares").and_then(|x| x.as_array())) {
                let shares: Vec<String> = shares.iter().map(num).collect();
                row("composition sweep", format!("at {}, its share of the windows {}", num(site), shares.join(", ")));
            }
        }
        let steps: Vec<String> =
            s.get("horizons_steps").and_then(|h| h.as_array()).map(|h| h.iter().map(num).collect()).unwrap_or_default();
        let seconds: Vec<String> = self.horizons().iter().map(|h| format!("{h}")).collect();
        row("horizons", format!("{} s ({} steps of 0.1 s)", seconds.join(", "), steps.join(", ")));
        let g = |k: &str| s.get(k).map(num).unwrap_or_else(|| "–".into());
        row(
            "scenarios per site and horizon",
            format!(
                "{} test, {} validation (routing evidence); N = {} rollouts each",
                g("scenarios_per_site"),
                g("validation_scenarios_per_site"),
                g("samples")
            ),
        );
        row("seed", g("seed"));
        if let Some(c) = s.pointer("/idm_calibration/0/config") {
            let f = |k: &str| c.get(k).map(num).unwrap_or_else(|| "–".into());
            row(
                "IDM calibration (per site)",
                format!(
                    "{} chains, {} warm-up + {} kept iterations, {} training windows × {} steps",
                    f("chains"),
                    f("warmup_iterations"),
                    f("sample_iterations"),
                    f("windows"),
                    f("horizon_steps")
                ),
            );
        }
        let trained: Vec<f64> = self.runs.iter().map(|r| r.seconds).filter(|x| x.is_finite()).collect();
        if !trained.is_empty() {
            row("training", format!("{} runs, {} in total", self.runs.len(), duration(trained.iter().sum())));
        }
        if let Some(w) = s.get("wall_s").and_then(|w| w.as_f64()) {
            row("wall time until this report", duration(w));
        }
        if let Some(v) = s.get("code_version") {
            row("code version", num(v));
        }
        rows
    }

    /// The report as Markdown; `heatmap` is the PNG's file name beside it.
    pub fn to_markdown(&self, heatmap: &str) -> String {
        let mut md = String::new();
        let horizons = self.horizons();
        let _ = writeln!(md, "# PhaseShift experiment report\n");
        let fmt_nll = |x: Option<f64>| x.map(|v| format!("{v:.3}")).unwrap_or_else(|| "–".into());
        let mut header = "| method |".to_string();
        let mut rule = "| --- |".to_string();
        for h in &horizons {
            let _ = write!(header, " NLL ({h} s) | minADE ({h} s) | minFDE ({h} s) |");
            rule.push_str(" ---: | ---: | ---: |");
        }
        let sites = self.sites();
        let _ = writeln!(md, "## Macro average over the {} sites\n\n{header}\n{rule}", sites.len());
        for method in METHODS {
            let mut line = format!("| {method} |");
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
        let _ = writeln!(
            md,
            "\nTest split, the mean over sites of each site's figure. NLL in nats (learned models; `cv` and `idm` have none); \
             minADE/minFDE in metres over N = 6 rollouts; lower is better. `cv`: constant acceleration, `idm`: the site's \
             calibrated IDM, `local`: trained on the site alone, `zero_shot`: trained on the other sites, `fine_tuned`: \
             Zero-Shot tuned on the site's fine-tune windows, `pooled`: trained on every site; `scratch` is the control \
             beyond the paper: the fine-tune windows trained from random weights. Per-site rows: [Per site](#per-site).\n"
        );
        let _ = writeln!(md, "## Targets\n\n| target | measured | threshold | met |\n| --- | ---: | ---: | --- |");
        for t in &self.targets {
            let _ = writeln!(md, "| {} | {:.3} | {:.2} | {} |", t.name, t.value, t.threshold, if t.met { "yes" } else { "no" });
        }
        let _ = writeln!(md, "\n## Set-up\n\n| | |\n| --- | --- |");
        for (what, value) in self.setup_rows() {
            let _ = writeln!(md, "| {what} | {value} |");
        }
        let _ = writeln!(
            md,
            "\nThe whole set-up (model configuration, budget, every IDM calibration with its diagnostics) is in `report.json`."
        );
        let _ = writeln!(
            md,
            "\n## Relative to Local\n\n![relative to Local]({heatmap})\n\nEach cell: the method's minADE or minFDE at a site and horizon divided by Local's there, minus one, in per cent. Blue: lower error than Local (better), red: higher; full colour at ±50 %.\n"
        );
        let _ = writeln!(md, "## Per site\n\nThe units and methods are those of the macro table.\n");
        let mut header = "| site | method |".to_string();
        let mut rule = "| --- | --- |".to_string();
        for h in &horizons {
            let _ = write!(header, " NLL ({h} s) | minADE ({h} s) | minFDE ({h} s) |");
            rule.push_str(" ---: | ---: | ---: |");
        }
        let _ = writeln!(md, "{header}\n{rule}");
        for site in &sites {
            for method in METHODS {
                if self.cell(site, method, horizons[0]).is_none() {
                    continue;
                }
                let mut line = format!("| {site} | {method} |");
                for &h in &horizons {
                    match self.cell(site, method, h) {
                        Some(r) => {
                            let _ = write!(line, " {} | {:.3} | {:.3} |", fmt_nll(r.nll), r.min_ade, r.min_fde);
                        }
                        None => line.push_str(" – | – | – |"),
                    }
                }
                let _ = writeln!(md, "{line}");
            }
        }
        let _ = writeln!(md);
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

    /// Draws the relative-to-Local heatmap of Zero-Shot, Fine-Tuned and Pooled to `path`: one
    /// panel per method (rows: minADE then minFDE at each horizon; columns: sites), each cell
    /// coloured by `method / Local − 1` and labelled with it in per cent, with a title, axis
    /// titles and a colour scale.
    pub fn draw_heatmap(&self, path: &Path) -> anyhow::Result<()> {
        use plotters::style::text_anchor::{HPos, Pos, VPos};
        crate::util::figure::register()?;
        let err = |e: &dyn std::fmt::Display| anyhow::anyhow!("drawing the heatmap: {e}");
        let text = crate::util::figure::text;
        let at = |h, v| Pos::new(h, v);
        let sites = self.sites();
        let horizons = self.horizons();
        let rows: Vec<(usize, f64)> = [0usize, 1].iter().flat_map(|&m| horizons.iter().map(move |&h| (m, h))).collect();
        let (cell_w, cell_h) = (86i32, 30i32);
        let (left, right, title_h, heading_h, ticks_h, gap, axis_h) = (150i32, 150i32, 74i32, 30i32, 24i32, 12i32, 34i32);
        let grid_w = sites.len().max(1) as i32 * cell_w;
        let panel_h = heading_h + rows.len() as i32 * cell_h + ticks_h + gap;
        let panels = [("zero_shot", "Zero-Shot"), ("fine_tuned", "Fine-Tuned"), ("pooled", "Pooled")];
        let width = left + grid_w + right;
        let height = title_h + panels.len() as i32 * panel_h + axis_h;
        let root = BitMapBackend::new(path, (width as u32, height as u32)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(&e))?;
        let dark = RGBColor(40, 40, 40);
        let put = |s: &str, xy: (i32, i32), style: TextStyle<'static>| root.draw(&Text::new(s.to_string(), xy, style));
        put("Error relative to Local (test split)", (width / 2, 18), text(22.0, BLACK).pos(at(HPos::Center, VPos::Center)))
            .map_err(|e| err(&e))?;
        put(
            "each cell: method's error / Local's − 1; blue: lower error than Local (better), red: higher",
            (width / 2, 46),
            text(14.0, dark).pos(at(HPos::Center, VPos::Center)),
        )
        .map_err(|e| err(&e))?;
        let mut grid_top = None;
        let mut grid_bottom = 0;
        for (p, (method, name)) in panels.iter().enumerate() {
            let top = title_h + p as i32 * panel_h;
            put(name, (left, top + heading_h / 2), text(17.0, BLACK).pos(at(HPos::Left, VPos::Center))).map_err(|e| err(&e))?;
            let rows_top = top + heading_h;
            grid_top.get_or_insert(rows_top);
            for (ri, &(metric, h)) in rows.iter().enumerate() {
                let y0 = rows_top + ri as i32 * cell_h;
                let label = format!("{} {h} s", if metric == 0 { "minADE" } else { "minFDE" });
                put(&label, (left - 10, y0 + cell_h / 2), text(14.0, dark).pos(at(HPos::Right, VPos::Center))).map_err(|e| err(&e))?;
                for (ci, site) in sites.iter().enumerate() {
                    let value = match (self.cell(site, method, h), self.cell(site, "local", h)) {
                        (Some(a), Some(l)) => {
                            let (x, y) = if metric == 0 { (a.min_ade, l.min_ade) } else { (a.min_fde, l.min_fde) };
                            Some(x / y - 1.0)
                        }
                        _ => None,
                    };
                    let (fill, ink, label) = match value {
                        None => (RGBColor(200, 200, 200), dark, "–".to_string()),
                        Some(v) => (diverging(v), if (v / 0.5).abs() > 0.55 { WHITE } else { BLACK }, percent(v)),
                    };
                    let x0 = left + ci as i32 * cell_w;
                    root.draw(&Rectangle::new([(x0, y0), (x0 + cell_w - 2, y0 + cell_h - 2)], fill.filled())).map_err(|e| err(&e))?;
                    put(&label, (x0 + cell_w / 2 - 1, y0 + cell_h / 2 - 1), text(14.0, ink).pos(at(HPos::Center, VPos::Center)))
                        .map_err(|e| err(&e))?;
                }
            }
            let ticks_y = rows_top + rows.len() as i32 * cell_h + ticks_h / 2;
            grid_bottom = rows_top + rows.len() as i32 * cell_h;
            for (ci, site) in sites.iter().enumerate() {
                put(site, (left + ci as i32 * cell_w + cell_w / 2 - 1, ticks_y), text(14.0, dark).pos(at(HPos::Center, VPos::Center)))
                    .map_err(|e| err(&e))?;
            }
        }
        // Axis titles.
        put("site", (left + grid_w / 2, height - axis_h / 2), text(16.0, BLACK).pos(at(HPos::Center, VPos::Center)))
            .map_err(|e| err(&e))?;
        let grid_top = grid_top.unwrap_or(title_h);
        put(
            "metric and horizon",
            (22, (grid_top + grid_bottom) / 2),
            text(16.0, BLACK).transform(FontTransform::Rotate270).pos(at(HPos::Center, VPos::Center)),
        )
        .map_err(|e| err(&e))?;
        // The colour scale: +50 % at the top to −50 % at the bottom, saturating beyond.
        let bar_x = left + grid_w + 28;
        let (bar_top, bar_bottom) = (grid_top + 24, grid_bottom);
        put("vs Local", (bar_x + 11, grid_top + 8), text(14.0, BLACK).pos(at(HPos::Center, VPos::Center))).map_err(|e| err(&e))?;
        let span = (bar_bottom - bar_top).max(1);
        for y in bar_top..=bar_bottom {
            let v = 0.5 - (y - bar_top) as f64 / span as f64;
            root.draw(&PathElement::new(vec![(bar_x, y), (bar_x + 22, y)], diverging(v))).map_err(|e| err(&e))?;
        }
        root.draw(&Rectangle::new([(bar_x, bar_top), (bar_x + 22, bar_bottom)], dark.stroke_width(1))).map_err(|e| err(&e))?;
        for (v, label) in [(0.5, "≥ +50 %"), (0.25, "+25 %"), (0.0, "0 %"), (-0.25, "−25 %"), (-0.5, "≤ −50 %")] {
            let y = bar_top + ((0.5 - v) * span as f64).round() as i32;
            root.draw(&PathElement::new(vec![(bar_x + 22, y), (bar_x + 28, y)], dark)).map_err(|e| err(&e))?;
            put(label, (bar_x + 32, y), text(14.0, dark).pos(at(HPos::Left, VPos::Center))).map_err(|e| err(&e))?;
        }
        root.present().map_err(|e| err(&e))?;
        Ok(())
    }
}

/// Seconds as `1 h 2 min 3 s`, `44 min 58 s` or `12 s`.
fn duration(seconds: f64) -> String {
    let t = seconds.round() as u64;
    let (h, m, s) = (t / 3600, t / 60 % 60, t % 60);
    if h > 0 {
        format!("{h} h {m} min {s} s")
    } else if m > 0 {
        format!("{m} min {s} s")
    } else {
        format!("{s} s")
    }
}

/// A relative change as a signed whole per cent: `−36 %`, `+4 %`, `0 %`.
fn percent(v: f64) -> String {
    let p = (v * 100.0).round();
    if p == 0.0 { "0 %".into() } else { format!("{p:+.0} %").replace('-', "−") }
}

/// Blue for a negative relative change (better than Local), red for positive; saturating at ±50 %.
fn diverging(v: f64) -> RGBColor {
    let t = (v / 0.5).clamp(-1.0, 1.0);
    let fade = |c: f64| (255.0 - (255.0 - c) * t.abs()) as u8;
    if t < 0.0 { RGBColor(fade(33.0), fade(102.0), fade(172.0)) } else { RGBColor(fade(178.0), fade(24.0), fade(43.0)) }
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
