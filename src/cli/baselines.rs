//! `phaseshift baselines`: calibrate a site's IDM from a benchmark directory and, optionally,
//! score both baselines on a few test windows.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use serde::Serialize;

use crate::baselines::calibrate::{Calibration, CalibrationConfig, calibrate};
use crate::baselines::{Scene, cv, idm};
use crate::data::partition::Split;
use crate::data::windows::{BalancedPool, EVAL_HORIZON_STEPS, eligible_windows};
use crate::data::{DT_S, store};
use crate::dataset::SiteData;

/// The `baselines` subcommands.
#[derive(Debug, clap::Subcommand)]
pub enum BaselinesCommand {
    /// Calibrate IDM on a site's training split: posterior means and sampler diagnostics.
    Calibrate {
        /// Directory written by `bench generate` (one sub-directory per site).
        #[arg(long)]
        data: PathBuf,
        /// Site id (its sub-directory).
        #[arg(long)]
        site: String,
        /// Seed of the window subsample and the chains.
        #[arg(long, default_value_t = CalibrationConfig::default().seed)]
        seed: u64,
        /// Adaptation iterations per chain.
        #[arg(long, default_value_t = CalibrationConfig::default().warmup_iterations)]
        warmup: usize,
        /// Kept iterations per chain.
        #[arg(long, default_value_t = CalibrationConfig::default().sample_iterations)]
        samples: usize,
        /// Also score CV and the calibrated IDM on this many test windows per horizon.
        #[arg(long, default_value_t = 0)]
        test_scenarios: usize,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
}

/// Split R-hat above which the table warns that the chains have not converged.
const R_HAT_WARNING: f64 = 1.05;

/// Mean displacement errors of one method at one horizon.
#[derive(Debug, Clone, Serialize)]
struct Score {
    method: &'static str,
    horizon_s: f64,
    scenarios: usize,
    ade_m: f64,
    fde_m: f64,
}

#[derive(Debug, Serialize)]
struct Report {
    calibration: Calibration,
    /// Seconds spent reading the recording, partitioning it and inducing its geometry and map,
    /// and calibrating.
    load_s: f64,
    geometry_s: f64,
    calibrate_s: f64,
    test: Vec<Score>,
}

/// Runs one subcommand, printing to stdout.
pub fn run(command: BaselinesCommand) -> anyhow::Result<()> {
    let BaselinesCommand::Calibrate { data, site, seed, warmup, samples, test_scenarios, json } = command;
    let site_dir = data.join(&site);
    let started = Instant::now();
    let recording = store::read_dir(&site_dir).with_context(|| format!("reading {}", site_dir.display()))?;
    let load_s = started.elapsed().as_secs_f64();
    let started = Instant::now();
    let site = SiteData::new(&recording, None);
    let geometry_s = started.elapsed().as_secs_f64();
    let config = CalibrationConfig { seed, warmup_iterations: warmup, sample_iterations: samples, ..CalibrationConfig::default() };
    let started = Instant::now();
    let calibration = calibrate(site.recording(Split::Train), &site.geometry, &config)?;
    let calibrate_s = started.elapsed().as_secs_f64();
    let test = score(&site, &calibration, seed, test_scenarios);
    let report = Report { calibration, load_s, geometry_s, calibrate_s, test };
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", to_markdown(&report));
    }
    Ok(())
}

/// ADE and FDE of CV and the calibrated IDM on the first `scenarios` test windows (seeded
/// balanced order) that give a scene from their history ([`Scene::from_past`]), at every
/// evaluation horizon.
fn score(site: &SiteData, calibration: &Calibration, seed: u64, scenarios: usize) -> Vec<Score> {
    if scenarios == 0 {
        return Vec::new();
    }
    let (test, geometry) = (site.recording(Split::Test), &site.geometry);
    let harmonizer = site.harmonizer(Split::Test);
    let mut out = Vec::new();
    for horizon in EVAL_HORIZON_STEPS {
        let pool = BalancedPool::new(&test.site_id, eligible_windows(test, horizon), seed);
        let scenes: Vec<Scene> = pool
            .draw(pool.len())
            .expect("the whole pool")
            .iter()
            .filter_map(|w| Scene::from_past(test, geometry, &harmonizer, w.track as usize, w.anchor as usize).ok())
            .take(scenarios)
            .collect();
        let methods: [(&'static str, &dyn Fn(&Scene) -> Vec<crate::harmonize::Pose>); 2] =
            [("cv", &|s| cv::predict(s, horizon)), ("idm", &|s| idm::predict(s, &calibration.posterior_mean, horizon))];
        for (method, predict) in methods {
            let (mut ade, mut fde) = (0.0, 0.0);
            for scene in &scenes {
                let truth = &test.tracks[scene.track].samples[scene.anchor + 1..=scene.anchor + horizon];
                let errors: Vec<f64> = predict(scene).iter().zip(truth).map(|(p, s)| (p.x_m - s.x_m).hypot(p.y_m - s.y_m)).collect();
                ade += errors.iter().sum::<f64>() / errors.len() as f64;
                fde += errors.last().copied().unwrap_or(0.0);
            }
            let n = scenes.len().max(1) as f64;
            out.push(Score { method, horizon_s: horizon as f64 * DT_S, scenarios: scenes.len(), ade_m: ade / n, fde_m: fde / n });
        }
    }
    out
}

fn to_markdown(report: &Report) -> String {
    let c = &report.calibration;
    let d = &c.diagnostics;
    let mut s = format!(
        "site {}: {} windows, {} residuals, {} chains × ({} warm-up + {} kept); load {:.1} s, geometry {:.1} s, calibration {:.1} s\n\n",
        c.site_id,
        d.windows,
        d.observations,
        d.chains,
        d.warmup_iterations,
        d.sample_iterations,
        report.load_s,
        report.geometry_s,
        report.calibrate_s
    );
    s += "| parameter | mean | sd | 5 % | 50 % | 95 % | split R-hat | ESS |\n| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n";
    for p in &d.parameters {
        s += &format!(
            "| {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.0} |\n",
            p.name, p.mean, p.sd, p.q05, p.q50, p.q95, p.r_hat, p.ess
        );
    }
    let rates: Vec<String> = d.acceptance_rate.iter().map(|a| format!("{a:.3}")).collect();
    s += &format!("\nacceptance rate per chain: {}\n", rates.join(", "));
    let unconverged: Vec<&str> = d.parameters.iter().filter(|p| p.r_hat > R_HAT_WARNING).map(|p| p.name.as_str()).collect();
    if !unconverged.is_empty() {
        s += &format!(
            "\nwarning: split R-hat above {R_HAT_WARNING} for {}: the chains disagree; rerun with a longer --warmup and --samples\n",
            unconverged.join(", ")
        );
    }
    if !report.test.is_empty() {
        s += "\n| method | horizon (s) | scenarios | ADE (m) | FDE (m) |\n| --- | ---: | ---: | ---: | ---: |\n";
        for t in &report.test {
            s += &format!("| {} | {:.0} | {} | {:.2} | {:.2} |\n", t.method, t.horizon_s, t.scenarios, t.ade_m, t.fde_m);
        }
    }
    s
}
