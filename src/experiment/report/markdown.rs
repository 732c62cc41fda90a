//! The report as Markdown: the macro average, targets, set-up, per-site, interval and training-run tables.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use super::{METHODS, Report};

impl Report {
    /// The set-up in a few lines for the Markdown table: what ran, on what, how long. Reads
    /// whatever of `setup` is there (older reports lack some keys); a directory is named
    /// relative to where the run started, never by an absolute path.
    fn setup_rows(&self) -> Vec<(String, String)> {
        let s = &self.setup;
        let num = setup_value;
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
            rows.extend(budget_rows(b));
        }
        let mut row = |what: &str, value: String| rows.push((what.to_string(), value));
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
        md.push_str(&setup_section(
            &self.setup_rows(),
            "The whole set-up (model configuration, budget, every IDM calibration with its diagnostics) is in `report.json`.",
        ));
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
}

/// A set-up value as its table shows it: a number, string or boolean as written, anything
/// else `–`.
pub(in crate::experiment) fn setup_value(v: &serde_json::Value) -> String {
    match v {
        serde_json::Value::Number(n) => n.to_string(),
        serde_json::Value::String(x) => x.clone(),
        serde_json::Value::Bool(b) => b.to_string(),
        _ => "–".into(),
    }
}

/// The rows of a set-up table that a training budget (`train::regimes::Budget` as JSON) gives:
/// windows per site, pre-training, fine-tuning and the composition sweep, one line each. A key
/// an older report lacks shows as `–`; a part it lacks gives no row.
pub(in crate::experiment) fn budget_rows(b: &serde_json::Value) -> Vec<(String, String)> {
    let num = setup_value;
    let mut rows: Vec<(String, String)> = Vec::new();
    let mut row = |what: &str, value: String| rows.push((what.to_string(), value));
    let g = |k: &str| b.get(k).map(num).unwrap_or_else(|| "–".into());
    row(
        "windows per site",
        format!("{} training, {} validation, {} fine-tune", g("windows_per_site"), g("validation_per_site"), g("fine_tune_windows")),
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
    let clean = b.get("clean_future").and_then(serde_json::Value::as_bool).unwrap_or(false);
    row(
        "training targets",
        (if clean { "the clean future where a site keeps clean tracks, the history as sensed" } else { "the recorded future" }).into(),
    );
    if let (Some(site), Some(shares)) = (b.get("sweep_site"), b.get("sweep_target_shares").and_then(|x| x.as_array())) {
        let shares: Vec<String> = shares.iter().map(num).collect();
        row("composition sweep", format!("at {}, its share of the windows {}", num(site), shares.join(", ")));
    }
    rows
}

/// A report's `## Set-up` section: `rows` as a two-column table (what → value), then the
/// sentence `whole` (where the whole set-up is).
pub(in crate::experiment) fn setup_section(rows: &[(String, String)], whole: &str) -> String {
    let mut md = String::from("\n## Set-up\n\n| | |\n| --- | --- |\n");
    for (what, value) in rows {
        let _ = writeln!(md, "| {what} | {value} |");
    }
    let _ = writeln!(md, "\n{whole}");
    md
}

/// Seconds as `1 h 2 min 3 s`, `44 min 58 s` or `12 s`.
pub(in crate::experiment) fn duration(seconds: f64) -> String {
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
