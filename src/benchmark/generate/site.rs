//! One site end to end: netconvert, the signal plan and demand files, the SUMO run, sensing, and writing its recording.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

use indicatif::ProgressBar;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::demand::{routes_xml, vtypes};
use super::heads::{head_logs, heads, mapping_for};
use super::net::read_net;
use super::recording::{clean_piece, dark_label, site_truth, track_ids, with_outages};
use super::signals::{MIN_GREEN_S, build_program, cycle_deviations, program_link_logs, stage_states, tl_logic_xml};
use super::{BenchError, SiteSummary, WARMUP_S, io_err};
use crate::benchmark::camera::{self, Reference, SignalLogMode};
use crate::benchmark::random::{self, ControlDecl, RandomSite};
use crate::benchmark::sensing::{SensingParams, TruthSample, box_centre, sense_track, sense_track_with};
use crate::benchmark::sites::SiteSpec;
use crate::benchmark::truth::write_clean_tracks;
use crate::data::sumo::{read_fcd_parquet_data, read_tls_states};
use crate::data::{AgentClass, CanonicalSignal, DT_S, Recording, Sample, Track, store};

fn run_tool(tool: &'static str, site: &str, cmd: &mut Command) -> Result<(), BenchError> {
    let out = cmd.output().map_err(|e| BenchError::Tool {
        tool,
        site: site.to_string(),
        message: format!("cannot start {tool} (is SUMO installed and on PATH?): {e}"),
    })?;
    if !out.status.success() {
        let stderr = String::from_utf8_lossy(&out.stderr);
        let tail: String = stderr.lines().rev().take(8).collect::<Vec<_>>().into_iter().rev().collect::<Vec<_>>().join("\n");
        return Err(BenchError::Tool { tool, site: site.to_string(), message: format!("{}: {tail}", out.status) });
    }
    Ok(())
}

fn write_file(path: &Path, text: &str) -> Result<(), BenchError> {
    std::fs::write(path, text).map_err(|e| io_err(path, e))
}

pub(super) fn generate_site(
    spec: &SiteSpec,
    random: Option<&RandomSite>,
    dir: &Path,
    minutes: f64,
    seed: u64,
    bar: &ProgressBar,
) -> Result<SiteSummary, BenchError> {
    let started = std::time::Instant::now();
    let sumo_dir = dir.join("sumo");
    std::fs::create_dir_all(&sumo_dir).map_err(|e| io_err(&sumo_dir, e))?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let id = spec.id.as_str();
    let def = match random {
        None => spec.definition_dir(),
        Some(r) => {
            r.write_definitions(&sumo_dir)?;
            let json = serde_json::to_vec_pretty(&r.declaration).expect("declaration serialises");
            std::fs::create_dir_all(dir).map_err(|e| io_err(dir, e))?;
            crate::data::store::write_atomically(&dir.join(random::DECLARATION_FILE), |file| {
                use std::io::Write;
                file.write_all(&json).map_err(|e| e.to_string())
            })?;
            sumo_dir.clone()
        }
    };

    bar.set_message("netconvert");
    let net_path = sumo_dir.join("net.net.xml");
    let netconvert = |tll: Option<&Path>| {
        let mut cmd = Command::new("netconvert");
        cmd.arg("--node-files")
            .arg(def.join(format!("{id}.nod.xml")))
            .arg("--edge-files")
            .arg(def.join(format!("{id}.edg.xml")))
            .arg("--connection-files")
            .arg(def.join(format!("{id}.con.xml")))
            .args(["--crossings.guess", "true", "--no-turnarounds", "true", "--offset.disable-normalization", "true"])
            .args(["--tls.guess", "false", "--junctions.corner-detail", "5", "--no-warnings", "true"])
            .arg("--output-file")
            .arg(&net_path);
        if let Some(tll) = tll {
            cmd.arg("--tllogic-files").arg(tll);
        }
        if random.is_some_and(|r| r.declaration.lefthand) {
            cmd.args(["--lefthand", "true"]);
        }
        run_tool("netconvert", id, &mut cmd)
    };
    netconvert(None)?;
    let first = read_net(&net_path, id)?;
    // Rebuild with one nominal cycle of the plan so that the junction's right-of-way logic is
    // computed for the states the plan uses (no mutual conflicts between permissive links).
    let base = build_program(spec, &stage_states(spec, &first)?, &first, &[spec.cycle_s]);
    let tll_path = sumo_dir.join("base.tll.xml");
    write_file(&tll_path, &tl_logic_xml(&base, "0", false, None))?;
    netconvert(Some(&tll_path))?;
    let net = read_net(&net_path, id)?;
    if net.links.len() != first.links.len() {
        return Err(BenchError::Network { site: id.to_string(), message: "signal links changed between netconvert passes".into() });
    }
    bar.inc(1);

    bar.set_message("signal plan");
    let start = WARMUP_S;
    let end = WARMUP_S + minutes * 60.0;
    let states = stage_states(spec, &net)?;
    let heads = heads(spec, &net);
    let mapping = mapping_for(spec.labels, &heads);
    let n_cycles = ((end / (spec.cycle_s * 0.5)).ceil() as usize) + 2;
    let z = cycle_deviations(spec, n_cycles, &mut rng);
    // Tune amplitude and mean so that the measured (not just the drawn) cycle hits the target.
    let (mut amp, mut mean_c) = (spec.cycle_cov, spec.cycle_s);
    let mut program = Vec::new();
    for _ in 0..5 {
        let min_c = (spec.yellow_s + spec.all_red_s + MIN_GREEN_S) * spec.stages.len() as f64;
        let cycles: Vec<f64> = z.iter().map(|v| (mean_c * (1.0 + amp * v)).clamp(min_c, 2.5 * mean_c)).collect();
        program = build_program(spec, &states, &net, &cycles);
        let logs = head_logs(spec.labels, &heads, &program_link_logs(&program), start, end);
        let measured = crate::benchmark::stats::signal_cycles(&logs, &mapping);
        let (m, cov) = (measured.mean_s, measured.cov);
        let measured_cycles = ((end - start) / spec.cycle_s) as usize;
        tracing::debug!(site = spec.id, mean_c, amp, measured_mean = m, measured_cov = cov, "signal plan tuning");
        if m <= 0.0 || measured_cycles < 8 {
            break;
        }
        mean_c = (mean_c * spec.cycle_s / m).clamp(0.8 * spec.cycle_s, 1.2 * spec.cycle_s);
        if spec.cycle_cov > 0.0 && cov > 1e-6 {
            amp = (amp * spec.cycle_cov / cov).clamp(0.5 * spec.cycle_cov, 2.0 * spec.cycle_cov);
        }
    }
    let actuated = random.and_then(|r| match r.control {
        ControlDecl::Actuated { cycle_min_s, cycle_max_s, .. } => Some((cycle_min_s, cycle_max_s)),
        ControlDecl::FixedTime { .. } => None,
    });
    let signals_xml = match actuated {
        None => tl_logic_xml(&program, "bench", true, None),
        Some((min_c, max_c)) => {
            program = build_program(spec, &states, &net, &[spec.cycle_s]);
            let lo = build_program(spec, &states, &net, &[min_c]);
            let hi = build_program(spec, &states, &net, &[max_c]);
            if lo.len() != program.len() || hi.len() != program.len() {
                return Err(BenchError::Network { site: id.to_string(), message: "actuated bounds change the phase sequence".into() });
            }
            tl_logic_xml(&program, "bench", true, Some((&lo, &hi)))
        }
    };
    write_file(&sumo_dir.join("signals.add.xml"), &signals_xml)?;
    let paper_population;
    let population = match (random, spec.region) {
        (Some(r), _) => &r.population,
        (None, Some(region)) => {
            paper_population = vtypes(region);
            &paper_population
        }
        (None, None) => {
            return Err(BenchError::InvalidOptions(format!("site {id} has neither a region nor a drawn population")));
        }
    };
    let routes = routes_xml(spec, end, &def, population)?;
    write_file(&sumo_dir.join("demand.rou.xml"), &routes)?;
    bar.inc(1);

    bar.set_message(format!("sumo ({minutes} min)"));
    let sumo_seed = rng.random_range(1..i32::MAX as i64);
    run_tool(
        "sumo",
        id,
        Command::new("sumo")
            .current_dir(&sumo_dir)
            .args(["--net-file", "net.net.xml", "--route-files", "demand.rou.xml", "--additional-files", "signals.add.xml"])
            .args(["--step-length", "0.1", "--begin", "0", "--end", &format!("{end:.1}")])
            .args(["--seed", &sumo_seed.to_string(), "--fcd-output", "fcd.parquet"])
            .args(["--no-step-log", "true", "--log", "sumo.log", "--time-to-teleport", "300"])
            .args(["--collision.action", "warn", "--pedestrian.model", "striping", "--threads", "1"]),
    )?;
    bar.inc(1);

    bar.set_message("reading FCD");
    let fcd = read_fcd_parquet_data(&sumo_dir.join("fcd.parquet"), &population.classes)?;
    let link_logs = read_tls_states(&sumo_dir.join("tls.xml"), Some("C"))?;
    bar.inc(1);

    bar.set_message("sensing");
    let center = net.center.expect("checked in read_net");
    let rotation = rng.random_range(0.0..std::f64::consts::TAU);
    let sign = |b: bool| if b { 1.0 } else { -1.0 };
    let offset =
        [sign(rng.random_bool(0.5)) * rng.random_range(1000.0..8000.0), sign(rng.random_bool(0.5)) * rng.random_range(1000.0..8000.0)];
    let sensor = random.map(|r| r.declaration.sensing);
    let params = match sensor {
        None => SensingParams {
            center,
            radius_m: spec.fov_radius_m,
            noise_sigma_m: spec.noise_sigma_m,
            noise_tau_s: 0.8,
            miss_rate: 0.004,
            max_miss_len: 12,
            late_start_prob: 0.03,
            early_end_prob: 0.03,
            fragment_prob: 0.03,
            reports_speed: spec.reports_speed,
            rotation_rad: rotation,
            offset_m: offset,
        },
        Some(c) => SensingParams {
            center,
            radius_m: c.fov_radius_m,
            noise_sigma_m: c.noise_sigma_m,
            noise_tau_s: c.noise_tau_s,
            miss_rate: c.miss_rate,
            max_miss_len: c.max_miss_frames,
            late_start_prob: c.late_start_prob,
            early_end_prob: c.early_end_prob,
            fragment_prob: c.fragment_prob,
            reports_speed: spec.reports_speed,
            rotation_rad: rotation,
            offset_m: offset,
        },
    };
    let front_bumper = sensor.is_some_and(|c| c.reference == Reference::FrontBumper);
    // (start time, sumo id, class, piece, clean piece) of every sensed piece.
    let mut pieces: Vec<(f64, String, AgentClass, Vec<Sample>, Vec<Sample>)> = Vec::new();
    for track in &fcd.tracks {
        let length_m = population.lengths.get(&track.class).copied().unwrap_or(0.0);
        let kept: Vec<&Sample> = track.samples.iter().filter(|s| s.t_s >= start - 1e-9 && s.t_s < end - 1e-9).collect();
        let truth: Vec<TruthSample> = kept
            .iter()
            .map(|s| TruthSample {
                t_s: ((s.t_s - start) / DT_S).round() * DT_S,
                p: if front_bumper { [s.x_m, s.y_m] } else { box_centre([s.x_m, s.y_m], s.heading_rad, length_m) },
            })
            .collect();
        let sensed = match sensor {
            None => sense_track(track.class, &truth, &params, &mut rng),
            Some(c) => {
                sense_track_with(track.class, &truth, &params, &mut rng, |piece, rng| camera::observe(track.class, piece, &params, &c, rng))
            }
        };
        for piece in sensed {
            let clean = clean_piece(&piece, &truth, &kept, &params);
            pieces.push((piece[0].t_s, track.id.clone(), track.class, piece, clean));
        }
    }
    pieces.sort_by(|a, b| a.0.total_cmp(&b.0).then_with(|| a.1.cmp(&b.1)));
    let ids = track_ids(spec.id_style, &pieces, &mut rng);
    let mut track_map = BTreeMap::new();
    let mut tracks = Vec::with_capacity(pieces.len());
    let mut clean_tracks = Vec::with_capacity(pieces.len());
    for ((_, sumo_id, class, samples, clean), sensed) in pieces.into_iter().zip(ids) {
        track_map.insert(sensed.clone(), sumo_id);
        clean_tracks.push(Track { id: sensed.clone(), class, samples: clean });
        tracks.push(Track { id: sensed, class, samples });
    }
    let mut signals = head_logs(spec.labels, &heads, &link_logs, start, end);
    let mut mapping = mapping;
    match sensor.map(|c| c.signal_log) {
        None | Some(SignalLogMode::Complete) => {}
        Some(SignalLogMode::Absent) => signals.clear(),
        Some(SignalLogMode::Gaps { outages, outage_s }) => {
            let dark = dark_label(spec.labels);
            mapping.default.insert(dark.to_string(), CanonicalSignal::Unknown);
            let windows: Vec<(f64, f64)> = (0..outages)
                .map(|_| {
                    let a = (rng.random_range(0.0..(end - start - outage_s).max(1.0)) * 10.0).round() / 10.0;
                    (a, a + outage_s)
                })
                .collect();
            signals = signals.iter().map(|log| with_outages(log, &windows, dark)).collect();
        }
    }
    let recording = Recording { site_id: id.to_string(), tracks, signals, signal_mapping: mapping };
    recording.validate(&format!("{}/{}", dir.display(), store::TRACKS_FILE))?;
    bar.inc(1);

    bar.set_message("writing");
    let truth = site_truth(spec, &net, &fcd.internal_lanes, &heads, &params, track_map, random.is_some());
    store::write_dir(&recording, dir)?;
    truth.write(dir)?;
    write_clean_tracks(dir, &clean_tracks)?;
    bar.inc(1);
    let pedestrians = recording.tracks.iter().filter(|t| !t.class.is_vehicle()).count();
    Ok(SiteSummary {
        site: id.to_string(),
        vehicles: recording.tracks.len() - pedestrians,
        pedestrians,
        groups: recording.signals.len(),
        wall_s: started.elapsed().as_secs_f64(),
    })
}
