//! The benchmark generator: `phaseshift bench generate`.
//!
//! For each site: netconvert builds the network from the repository's definitions
//! (`bench/sites/<site>/`, with sidewalks and crossings); the generator reads the link indices
//! back from the net, writes one long static signal program whose per-cycle durations come from
//! the site's seed (so the cycle mean and CoV hit the site's targets), the demand (Poisson
//! flows per entry → exit movement with the region's driver population, pedestrian flows), and
//! runs SUMO at 0.1 s with FCD parquet and TLS switch-state output. The roadside-sensing layer
//! ([`super::sensing`]) then turns SUMO's truth into the site's recording, in the site's own
//! frame, track ids and signal labels; the truth sidecar ([`super::truth`]) goes beside it.
//! SUMO's intermediate files stay under `DIR/<site>/sumo/`. Every site also gets its clean
//! tracks (`truth_tracks.parquet`). Randomized sites ([`super::random`]) bring their own
//! network (written into `sumo/`), population, control (fixed time or SUMO actuated), camera
//! ([`super::camera`]) and signal-log completeness, and declare them in `site.json`.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fmt::Write as _;
use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};
use std::process::Command;

use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use quick_xml::events::Event;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;

use super::camera::{self, Reference, SignalLogMode};
use super::random::{self, ControlDecl, RandomSite};
use super::sensing::{SensingParams, TruthSample, box_centre, sense_track, sense_track_with};
use super::sites::{self, IdStyle, Labels, Region, Release, SiteSpec};
use super::truth::{FieldOfView, SiteTruth, TruthLanePath, TruthMovement, Turn, write_clean_tracks};
use crate::data::sumo::{ClassMap, read_fcd_parquet_data, read_tls_states};
use crate::data::{
    AgentClass, CanonicalSignal, DT_S, ImportError, Recording, Sample, SignalChange, SignalLog, SignalMapping, Track, store,
};

/// What `bench generate` was asked for.
pub struct GenerateOptions {
    /// Output directory; one sub-directory per site.
    pub out: PathBuf,
    /// Site ids to build (of the paper's five).
    pub sites: Vec<String>,
    /// Randomized sites to build besides them ([`super::random`]): `r<seed>-001` ...
    pub random: usize,
    /// Simulated minutes per site.
    pub minutes: f64,
    /// Global seed.
    pub seed: u64,
}

/// Why a benchmark could not be built.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    /// A site id that is not one of the benchmark's.
    #[error("unknown site {0:?} (known: s7, s8, s9, s10, s22)")]
    UnknownSite(String),
    /// Options that cannot produce a recording.
    #[error("invalid options: {0}")]
    InvalidOptions(String),
    /// A file could not be read or written.
    #[error("{path}: {message}")]
    Io { path: String, message: String },
    /// netconvert or sumo failed.
    #[error("{tool} failed for site {site}: {message}")]
    Tool { tool: &'static str, site: String, message: String },
    /// The network netconvert wrote lacks something the generator needs.
    #[error("site {site}: network: {message}")]
    Network { site: String, message: String },
    /// SUMO output that does not import.
    #[error(transparent)]
    Import(#[from] ImportError),
}

pub(super) fn io_err(path: &Path, e: impl std::fmt::Display) -> BenchError {
    BenchError::Io { path: path.display().to_string(), message: e.to_string() }
}

/// Simulated seconds before the recording starts (queues and signal plan settle).
pub const WARMUP_S: f64 = 240.0;

/// What one site's generation produced.
#[derive(Debug, Clone)]
pub struct SiteSummary {
    /// Site id.
    pub site: String,
    /// Sensed tracks (vehicles, pedestrians).
    pub vehicles: usize,
    /// Sensed pedestrian tracks.
    pub pedestrians: usize,
    /// Signal groups logged.
    pub groups: usize,
    /// Wall time, s.
    pub wall_s: f64,
}

/// Builds every requested site under `opts.out`.
pub fn generate(opts: &GenerateOptions) -> Result<Vec<SiteSummary>, BenchError> {
    if !(opts.minutes > 0.0 && opts.minutes.is_finite()) {
        return Err(BenchError::InvalidOptions(format!("--minutes must be positive, got {}", opts.minutes)));
    }
    let mut jobs = opts
        .sites
        .iter()
        .map(|id| sites::site(id).map(Job::Paper).ok_or_else(|| BenchError::UnknownSite(id.clone())))
        .collect::<Result<Vec<_>, _>>()?;
    jobs.extend((1..=opts.random).map(|i| Job::Random(Box::new(random::draw(opts.seed, i)))));
    if jobs.is_empty() {
        return Err(BenchError::InvalidOptions("no sites: give --sites or --random N".into()));
    }
    std::fs::create_dir_all(&opts.out).map_err(|e| io_err(&opts.out, e))?;
    let specs: Vec<&SiteSpec> = jobs.iter().map(Job::spec).collect();
    let multi = MultiProgress::new();
    let style = ProgressStyle::with_template("{prefix:>4} [{elapsed_precise}] {bar:24} {pos}/{len} {msg}").expect("valid template");
    let bars: Vec<ProgressBar> = specs
        .iter()
        .map(|s| {
            let bar = multi.add(ProgressBar::new(STEPS));
            bar.set_style(style.clone());
            bar.set_prefix(s.id.clone());
            bar.set_message("queued");
            bar
        })
        .collect();
    // Biggest sites first, so the longest run starts at once.
    let mut order: Vec<usize> = (0..specs.len()).collect();
    order.sort_by(|&a, &b| specs[b].total_demand().total_cmp(&specs[a].total_demand()));
    let mut results: Vec<(usize, Result<SiteSummary, BenchError>)> = order
        .par_iter()
        .with_max_len(1)
        .map(|&i| {
            let (job, bar) = (&jobs[i], &bars[i]);
            let spec = job.spec();
            let random = match job {
                Job::Paper(_) => None,
                Job::Random(site) => Some(&**site),
            };
            let dir = opts.out.join(&spec.id);
            let r = generate_site(spec, random, &dir, opts.minutes, site_seed(&spec.id, opts.seed), bar);
            match &r {
                Ok(s) => bar.finish_with_message(format!(
                    "done: {} vehicle / {} pedestrian tracks, {} signal groups, {:.0} s",
                    s.vehicles, s.pedestrians, s.groups, s.wall_s
                )),
                Err(e) => bar.abandon_with_message(format!("failed: {e}")),
            }
            (i, r)
        })
        .collect();
    results.sort_by_key(|r| r.0);
    results.into_iter().map(|r| r.1).collect()
}

const STEPS: u64 = 6;

/// One site to build: one of the paper's five, or a randomized one.
enum Job {
    Paper(SiteSpec),
    Random(Box<RandomSite>),
}

impl Job {
    fn spec(&self) -> &SiteSpec {
        match self {
            Job::Paper(spec) => spec,
            Job::Random(site) => &site.spec,
        }
    }
}

/// The site's own seed: FNV-1a of the site id, mixed with the global seed.
pub fn site_seed(site: &str, seed: u64) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in site.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h ^ seed.wrapping_mul(0x9e37_79b9_7f4a_7c15)
}

// ---------------------------------------------------------------------------------------------
// The network as netconvert wrote it.

/// A signal link of the centre junction.
#[derive(Debug, Clone)]
enum LinkKind {
    Vehicle { entry: String, exit: String, turn: Turn, lanes: Vec<String> },
    Crossing { leg: String },
}

#[derive(Debug, Default)]
struct Net {
    lane_shapes: HashMap<String, Vec<[f64; 2]>>,
    crossing_edges: HashMap<String, Vec<String>>,
    center: Option<[f64; 2]>,
    /// foes[i][j]: links i and j conflict.
    foes: Vec<Vec<bool>>,
    links: BTreeMap<usize, LinkKind>,
}

fn leg_of(edge: &str) -> Option<&str> {
    edge.strip_suffix("_in").or_else(|| edge.strip_suffix("_out"))
}

fn parse_shape(s: &str) -> Vec<[f64; 2]> {
    s.split_whitespace()
        .filter_map(|p| {
            let mut it = p.split(',');
            Some([it.next()?.parse().ok()?, it.next()?.parse().ok()?])
        })
        .collect()
}

fn read_net(path: &Path, site: &str) -> Result<Net, BenchError> {
    let file = File::open(path).map_err(|e| io_err(path, e))?;
    let mut reader = quick_xml::Reader::from_reader(BufReader::new(file));
    let mut buf = Vec::new();
    let mut net = Net::default();
    let mut junction: Option<String> = None;
    let mut foe_rows: BTreeMap<usize, String> = BTreeMap::new();
    // internal lane → (next internal lane or None, outgoing normal lane)
    let mut internal: HashMap<String, (Option<String>, String)> = HashMap::new();
    let mut tl_links: Vec<(usize, String, String, String, String, String)> = Vec::new();
    let net_err = |m: String| BenchError::Network { site: site.to_string(), message: m };
    loop {
        let ev = reader.read_event_into(&mut buf).map_err(|e| net_err(format!("{}: malformed XML: {e}", path.display())))?;
        match ev {
            Event::Start(ref e) | Event::Empty(ref e) => {
                let mut attrs: HashMap<String, String> = HashMap::new();
                for a in e.attributes().flatten() {
                    attrs.insert(
                        String::from_utf8_lossy(a.key.as_ref()).into_owned(),
                        a.unescape_value().map(|v| v.into_owned()).unwrap_or_default(),
                    );
                }
                let get = |k: &str| attrs.get(k).cloned().unwrap_or_default();
                match e.name().as_ref() {
                    b"edge" if get("function") == "crossing" => {
                        net.crossing_edges.insert(get("id"), get("crossingEdges").split_whitespace().map(String::from).collect());
                    }
                    b"lane" => {
                        net.lane_shapes.insert(get("id"), parse_shape(&get("shape")));
                    }
                    b"junction" => {
                        junction = Some(get("id"));
                        if get("id") == "C" {
                            let x: f64 = get("x").parse().unwrap_or(0.0);
                            let y: f64 = get("y").parse().unwrap_or(0.0);
                            net.center = Some([x, y]);
                        }
                    }
                    b"request" if junction.as_deref() == Some("C") => {
                        if let Ok(i) = get("index").parse::<usize>() {
                            foe_rows.insert(i, get("foes"));
                        }
                    }
                    b"connection" => {
                        let (from, to) = (get("from"), get("to"));
                        let (fl, tl_lane) = (get("fromLane"), get("toLane"));
                        if from.starts_with(':') {
                            let via = attrs.get("via").cloned();
                            internal.insert(format!("{from}_{fl}"), (via, format!("{to}_{tl_lane}")));
                        } else if get("tl") == "C" {
                            let idx: usize =
                                get("linkIndex").parse().map_err(|_| net_err(format!("connection {from}→{to} without linkIndex")))?;
                            tl_links.push((idx, from.clone(), to.clone(), format!("{from}_{fl}"), get("via"), get("dir")));
                        }
                        // walking-area → crossing links carry tl too
                        if from.starts_with(":C_w")
                            && get("tl") == "C"
                            && let Ok(idx) = get("linkIndex").parse::<usize>()
                        {
                            tl_links.push((idx, from, to, String::new(), String::new(), "crossing".into()));
                        }
                    }
                    _ => {}
                }
            }
            Event::End(ref e) if e.name().as_ref() == b"junction" => junction = None,
            Event::Eof => break,
            _ => {}
        }
        buf.clear();
    }
    if net.center.is_none() {
        return Err(net_err("no junction C".into()));
    }
    for (idx, from, to, from_lane, via, dir) in tl_links {
        let kind = if dir == "crossing" {
            let crossed = net.crossing_edges.get(&to).ok_or_else(|| net_err(format!("crossing link {idx} to unknown crossing {to}")))?;
            let leg = crossed.iter().find_map(|e| leg_of(e)).ok_or_else(|| net_err(format!("crossing {to} crosses no leg")))?;
            LinkKind::Crossing { leg: leg.to_string() }
        } else {
            let entry = leg_of(&from).ok_or_else(|| net_err(format!("edge {from} is not a leg")))?;
            let exit = leg_of(&to).ok_or_else(|| net_err(format!("edge {to} is not a leg")))?;
            let turn = match dir.as_str() {
                "s" => Turn::Through,
                "l" | "L" => Turn::Left,
                "r" | "R" => Turn::Right,
                "t" => Turn::UTurn,
                other => return Err(net_err(format!("link {idx}: unknown direction {other:?}"))),
            };
            let mut lanes = vec![from_lane];
            let mut cur = Some(via);
            let mut guard = 0;
            while let Some(lane) = cur {
                lanes.push(lane.clone());
                guard += 1;
                match internal.get(&lane) {
                    Some((next, out)) if guard < 8 => match next {
                        Some(n) => cur = Some(n.clone()),
                        None => {
                            lanes.push(out.clone());
                            cur = None;
                        }
                    },
                    _ => return Err(net_err(format!("link {idx}: internal lane {lane} leads nowhere"))),
                }
            }
            LinkKind::Vehicle { entry: entry.into(), exit: exit.into(), turn, lanes }
        };
        net.links.insert(idx, kind);
    }
    let n = net.links.len();
    if net.links.keys().copied().ne(0..n) {
        return Err(net_err("signal link indices are not 0..n".into()));
    }
    net.foes = (0..n)
        .map(|i| {
            let row = foe_rows.get(&i).map(String::as_bytes).unwrap_or(&[]);
            // SUMO writes link 0 as the rightmost character.
            (0..n).map(|j| row.len() == n && row[n - 1 - j] == b'1').collect()
        })
        .collect();
    Ok(net)
}

// ---------------------------------------------------------------------------------------------
// Signal program.

fn turn_rank(t: Turn) -> u8 {
    match t {
        Turn::Through => 3,
        Turn::Right => 2,
        Turn::Left => 1,
        Turn::UTurn => 0,
    }
}

/// The link states ('G', 'g', 'r') of every stage; protected links that conflict with a green
/// crossing or a higher-ranked protected link become permissive.
fn stage_states(spec: &SiteSpec, net: &Net) -> Result<Vec<Vec<u8>>, BenchError> {
    let n = net.links.len();
    let mut out = Vec::new();
    for stage in &spec.stages {
        let mut state = vec![b'r'; n];
        for (&i, link) in &net.links {
            match link {
                LinkKind::Vehicle { entry, exit, .. } => {
                    if let Some(m) = stage.movements.iter().find(|m| m.0 == entry && m.1 == exit) {
                        state[i] = if m.2 == Release::Protected { b'G' } else { b'g' };
                    }
                }
                LinkKind::Crossing { leg } => {
                    if stage.crossings.contains(&leg.as_str()) {
                        state[i] = b'G';
                    }
                }
            }
        }
        let mut result = state.clone();
        for (&i, link) in &net.links {
            let LinkKind::Vehicle { turn, .. } = link else { continue };
            if state[i] != b'G' {
                continue;
            }
            let yields = (0..n).any(|j| {
                j != i
                    && net.foes[i][j]
                    && state[j] != b'r'
                    && match &net.links[&j] {
                        LinkKind::Crossing { .. } => true,
                        LinkKind::Vehicle { turn: tj, .. } => {
                            state[j] == b'G' && (turn_rank(*tj) > turn_rank(*turn) || (turn_rank(*tj) == turn_rank(*turn) && j < i))
                        }
                    }
            });
            if yields {
                result[i] = b'g';
            }
        }
        out.push(result);
    }
    // every movement with demand must be served by some link
    for &(a, b, _) in &spec.demand {
        let served = net.links.values().any(|l| matches!(l, LinkKind::Vehicle { entry, exit, .. } if entry == a && exit == b));
        if !served {
            return Err(BenchError::Network {
                site: spec.id.to_string(),
                message: format!("movement {a}-{b} has demand but no connection"),
            });
        }
    }
    Ok(out)
}

/// One phase: duration (s) and state.
type Phase = (f64, Vec<u8>);

/// Seconds of pedestrian clearance at the end of a stage's green (crossings red, vehicles on).
const PED_CLEARANCE_S: f64 = 6.0;
/// Shortest stage green, s.
const MIN_GREEN_S: f64 = 5.0;

/// Draws the per-cycle lengths: the site's plan changes every `plan_block` cycles; block
/// deviations are standardised so their mean is 0 and their standard deviation 1, then scaled.
fn cycle_deviations(spec: &SiteSpec, n_cycles: usize, rng: &mut ChaCha8Rng) -> Vec<f64> {
    let blocks = n_cycles.div_ceil(spec.plan_block.max(1));
    let normal = Normal::new(0.0, 1.0).expect("valid normal");
    let mut z: Vec<f64> = (0..blocks)
        .map(|_| {
            let v: f64 = normal.sample(rng);
            v.clamp(-2.0, 2.0)
        })
        .collect();
    let mean = z.iter().sum::<f64>() / blocks as f64;
    let std = (z.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / blocks as f64).sqrt();
    for v in z.iter_mut() {
        *v = if std > 1e-9 { (*v - mean) / std } else { 0.0 };
    }
    (0..n_cycles).map(|k| z[k / spec.plan_block.max(1)]).collect()
}

fn build_program(spec: &SiteSpec, states: &[Vec<u8>], net: &Net, cycles: &[f64]) -> Vec<Phase> {
    let transition = spec.yellow_s + spec.all_red_s;
    let lost = transition * spec.stages.len() as f64;
    let total_w: f64 = spec.stages.iter().map(|s| s.weight).sum();
    let is_crossing: Vec<bool> = (0..states[0].len()).map(|i| matches!(net.links[&i], LinkKind::Crossing { .. })).collect();
    let round = |v: f64| (v * 10.0).round() / 10.0;
    let mut phases = Vec::new();
    for &cycle in cycles {
        for (s, stage) in spec.stages.iter().enumerate() {
            let green = round(((cycle - lost) * stage.weight / total_w).max(MIN_GREEN_S));
            let cur = &states[s];
            let next = &states[(s + 1) % states.len()];
            let has_crossing = cur.iter().zip(&is_crossing).any(|(&c, &x)| x && c != b'r');
            if has_crossing && green > 2.0 * PED_CLEARANCE_S {
                phases.push((round(green - PED_CLEARANCE_S), cur.clone()));
                let clear: Vec<u8> = cur.iter().zip(&is_crossing).map(|(&c, &x)| if x { b'r' } else { c }).collect();
                phases.push((PED_CLEARANCE_S, clear));
            } else {
                phases.push((green, cur.clone()));
            }
            let keep = |i: usize| cur[i] != b'r' && next[i] != b'r' && !is_crossing[i];
            let yellow: Vec<u8> = (0..cur.len())
                .map(|i| {
                    if keep(i) {
                        cur[i]
                    } else if cur[i] != b'r' && !is_crossing[i] {
                        b'y'
                    } else {
                        b'r'
                    }
                })
                .collect();
            let red: Vec<u8> = (0..cur.len()).map(|i| if keep(i) { cur[i] } else { b'r' }).collect();
            phases.push((spec.yellow_s, yellow));
            phases.push((spec.all_red_s, red));
        }
    }
    phases
}

/// The program as a `tlLogic` (inside `<additional>`, with the switch-state output, for SUMO;
/// inside `<tlLogics>` for netconvert). With `bounds` (the same program at its minimum and
/// maximum greens) it is SUMO `actuated`: each phase runs between the two, gapping out on the
/// detectors SUMO places itself.
fn tl_logic_xml(program: &[Phase], program_id: &str, for_sumo: bool, bounds: Option<(&[Phase], &[Phase])>) -> String {
    let root = if for_sumo { "additional" } else { "tlLogics" };
    let kind = if bounds.is_some() { "actuated" } else { "static" };
    let mut x = format!("<{root}>\n    <tlLogic id=\"C\" type=\"{kind}\" programID=\"{program_id}\" offset=\"0\">\n");
    for (k, (dur, state)) in program.iter().enumerate() {
        let range = bounds.map(|(lo, hi)| format!(" minDur=\"{:.1}\" maxDur=\"{:.1}\"", lo[k].0, hi[k].0)).unwrap_or_default();
        let _ = writeln!(x, "        <phase duration=\"{dur:.1}\"{range} state=\"{}\"/>", String::from_utf8_lossy(state));
    }
    x.push_str("    </tlLogic>\n");
    if for_sumo {
        x.push_str("    <timedEvent type=\"SaveTLSSwitchStates\" source=\"C\" dest=\"tls.xml\"/>\n");
    }
    let _ = writeln!(x, "</{root}>");
    x
}

/// Per-link change logs (sim time) of a program, like SUMO's switch-state output.
fn program_link_logs(phases: &[Phase]) -> Vec<SignalLog> {
    let n = phases.first().map(|p| p.1.len()).unwrap_or(0);
    let mut logs: Vec<SignalLog> = (0..n).map(|i| SignalLog { group_id: i.to_string(), changes: Vec::new() }).collect();
    let mut t = 0.0f64;
    for (dur, state) in phases {
        for (log, &c) in logs.iter_mut().zip(state) {
            let letter = (c as char).to_string();
            if log.changes.last().map(|l| l.raw_state != letter).unwrap_or(true) {
                log.changes.push(SignalChange { t_s: (t * 10.0).round() / 10.0, raw_state: letter });
            }
        }
        t += dur;
    }
    logs
}

// ---------------------------------------------------------------------------------------------
// Signal heads and labels.

struct HeadDef {
    group: String,
    links: Vec<usize>,
    protected: bool,
    fya: bool,
}

fn heads(spec: &SiteSpec, net: &Net) -> Vec<HeadDef> {
    let mut out: Vec<HeadDef> = spec
        .heads
        .iter()
        .map(|h| {
            let links: Vec<usize> = net
                .links
                .iter()
                .filter_map(|(&i, l)| match l {
                    LinkKind::Vehicle { entry, exit, .. } if h.movements.iter().any(|m| m.0 == entry && m.1 == exit) => Some(i),
                    _ => None,
                })
                .collect();
            let group = match spec.labels {
                Labels::SumoLetters => links.first().map(|i| i.to_string()).unwrap_or_default(),
                _ => h.group.to_string(),
            };
            HeadDef { group, links, protected: h.protected, fya: h.fya }
        })
        .filter(|h| !h.links.is_empty())
        .collect();
    out.sort_by_key(|h| (h.group.parse::<usize>().unwrap_or(usize::MAX), h.group.clone()));
    out
}

fn head_label(labels: Labels, head: &HeadDef, letters: &[u8]) -> &'static str {
    let any = |c: u8| head.links.iter().any(|&i| letters[i] == c);
    let state = if any(b'G') {
        CanonicalSignal::ProtectedGreen
    } else if any(b'g') {
        CanonicalSignal::PermissiveGreen
    } else if any(b'y') {
        CanonicalSignal::Yellow
    } else {
        CanonicalSignal::Red
    };
    match (labels, state) {
        (Labels::SumoLetters, CanonicalSignal::ProtectedGreen) => "G",
        (Labels::SumoLetters, CanonicalSignal::PermissiveGreen) => "g",
        (Labels::SumoLetters, CanonicalSignal::Yellow) => "y",
        (Labels::SumoLetters, _) => "r",
        (Labels::SindCodes, CanonicalSignal::ProtectedGreen | CanonicalSignal::PermissiveGreen) => "1",
        (Labels::SindCodes, CanonicalSignal::Yellow) => "3",
        (Labels::SindCodes, _) => "0",
        (Labels::Nema, CanonicalSignal::ProtectedGreen) => "G",
        (Labels::Nema, CanonicalSignal::PermissiveGreen) => {
            if head.fya {
                "FYA"
            } else {
                "G"
            }
        }
        (Labels::Nema, CanonicalSignal::Yellow) => "Y",
        (Labels::Nema, _) => "R",
    }
}

fn mapping_for(labels: Labels, heads: &[HeadDef]) -> SignalMapping {
    use CanonicalSignal::*;
    match labels {
        Labels::SumoLetters => SignalMapping::sumo_letters(),
        Labels::SindCodes => {
            let mut m = SignalMapping::sind_codes();
            for h in heads.iter().filter(|h| h.protected) {
                m.groups.insert(h.group.clone(), [("1".to_string(), ProtectedGreen)].into_iter().collect());
            }
            m
        }
        Labels::Nema => {
            let mut m = SignalMapping {
                default: [("R", Red), ("Y", Yellow), ("G", ProtectedGreen), ("FYA", PermissiveGreen)]
                    .into_iter()
                    .map(|(k, v)| (k.to_string(), v))
                    .collect(),
                groups: BTreeMap::new(),
            };
            for h in heads.iter().filter(|h| !h.protected) {
                m.groups.insert(h.group.clone(), [("G".to_string(), PermissiveGreen)].into_iter().collect());
            }
            m
        }
    }
}

/// Head logs on the recording clock (`t - start`), over `[start, end)`; the state in force at
/// `start` is the first change, at 0.
fn head_logs(labels: Labels, heads: &[HeadDef], links: &[SignalLog], start: f64, end: f64) -> Vec<SignalLog> {
    let times: BTreeSet<i64> = links
        .iter()
        .flat_map(|l| l.changes.iter().map(|c| (c.t_s * 10.0).round() as i64))
        .filter(|&t| (t as f64) / 10.0 > start && (t as f64) / 10.0 < end)
        .chain(std::iter::once((start * 10.0).round() as i64))
        .collect();
    let mut out: Vec<SignalLog> = heads.iter().map(|h| SignalLog { group_id: h.group.clone(), changes: Vec::new() }).collect();
    for &t10 in &times {
        let t = t10 as f64 / 10.0;
        let letters: Vec<u8> = links.iter().map(|l| l.raw_state_at(t + 1e-6).and_then(|s| s.bytes().next()).unwrap_or(b'r')).collect();
        for (log, h) in out.iter_mut().zip(heads) {
            let label = head_label(labels, h, &letters);
            if log.changes.last().map(|c| c.raw_state != label).unwrap_or(true) {
                let rt = ((t - start) * 10.0).round() / 10.0;
                log.changes.push(SignalChange { t_s: rt, raw_state: label.to_string() });
            }
        }
    }
    out
}

// ---------------------------------------------------------------------------------------------
// Demand.

/// One simulated vehicle or pedestrian type: SUMO id, class, body length (m, `None` for
/// pedestrians, whose SUMO position is their centre) and the remaining SUMO attributes.
struct VType {
    id: &'static str,
    class: AgentClass,
    length_m: Option<f64>,
    attrs: &'static str,
}

/// The demand's road-user types of a region, each class once (so a sensed track's class names
/// its body length), and the vehicle mix.
fn vtype_table(region: Region) -> (&'static [VType], &'static str) {
    use AgentClass::*;
    match region {
        Region::R1 => (
            &[
                VType {
                    id: "r1_car",
                    class: Car,
                    length_m: Some(4.6),
                    attrs: r#"vClass="passenger" carFollowModel="Krauss" accel="2.6" decel="4.5" emergencyDecel="9" sigma="0.5" tau="1.0" minGap="2.5" speedFactor="normc(1.0,0.1,0.6,1.5)" jmTimegapMinor="1.2" impatience="0.2" lcStrategic="1.0" lcCooperative="1.0""#,
                },
                VType {
                    id: "r1_truck",
                    class: Truck,
                    length_m: Some(10.5),
                    attrs: r#"vClass="truck" carFollowModel="Krauss" accel="1.3" decel="4.0" emergencyDecel="7" sigma="0.5" tau="1.4" minGap="3.0" speedFactor="normc(0.9,0.05,0.6,1.2)" jmTimegapMinor="1.8" impatience="0.1""#,
                },
                VType {
                    id: "r1_bus",
                    class: Bus,
                    length_m: Some(12.0),
                    attrs: r#"vClass="bus" carFollowModel="Krauss" accel="1.2" decel="4.0" emergencyDecel="7" sigma="0.4" tau="1.5" minGap="3.0" speedFactor="normc(0.9,0.05,0.6,1.2)" jmTimegapMinor="1.8""#,
                },
                VType {
                    id: "r1_moto",
                    class: Motorcycle,
                    length_m: Some(2.2),
                    attrs: r#"vClass="motorcycle" carFollowModel="Krauss" accel="4.0" decel="6.0" emergencyDecel="9" sigma="0.6" tau="0.8" minGap="1.5" speedFactor="normc(1.05,0.1,0.6,1.5)" jmTimegapMinor="0.9" impatience="0.4""#,
                },
                VType {
                    id: "r1_ped",
                    class: Pedestrian,
                    length_m: None,
                    attrs: r#"vClass="pedestrian" speedFactor="normc(1.0,0.12,0.6,1.5)""#,
                },
            ],
            r#"<vTypeDistribution id="r1_mix" vTypes="r1_car r1_truck r1_bus r1_moto" probabilities="0.90 0.05 0.02 0.03"/>"#,
        ),
        Region::R2 => (
            &[
                VType {
                    id: "r2_car",
                    class: Car,
                    length_m: Some(4.8),
                    attrs: r#"vClass="passenger" carFollowModel="W99" cc1="0.9" cc2="6.0" cc3="-8.0" cc4="-0.35" cc5="0.35" cc6="11.44" cc7="0.25" cc8="3.0" cc9="1.5" accel="3.0" decel="5.0" emergencyDecel="9" minGap="2.0" speedFactor="normc(1.12,0.12,0.6,1.6)" jmTimegapMinor="0.7" impatience="0.6" lcAssertive="1.5" lcSpeedGain="1.5""#,
                },
                VType {
                    id: "r2_truck",
                    class: Truck,
                    length_m: Some(12.0),
                    attrs: r#"vClass="truck" carFollowModel="W99" cc1="1.4" cc2="8.0" accel="1.4" decel="4.0" emergencyDecel="7" minGap="3.0" speedFactor="normc(0.95,0.06,0.6,1.2)" jmTimegapMinor="1.4" impatience="0.3""#,
                },
                VType {
                    id: "r2_bus",
                    class: Bus,
                    length_m: Some(12.5),
                    attrs: r#"vClass="bus" carFollowModel="W99" cc1="1.5" cc2="8.0" accel="1.2" decel="4.0" emergencyDecel="7" minGap="3.0" speedFactor="normc(0.9,0.05,0.6,1.2)" jmTimegapMinor="1.5""#,
                },
                VType {
                    id: "r2_moto",
                    class: Motorcycle,
                    length_m: Some(2.2),
                    attrs: r#"vClass="motorcycle" carFollowModel="W99" cc1="0.7" cc2="4.0" accel="4.5" decel="6.5" emergencyDecel="9" minGap="1.5" speedFactor="normc(1.2,0.12,0.6,1.7)" jmTimegapMinor="0.6" impatience="0.7""#,
                },
                VType {
                    id: "r2_ped",
                    class: Pedestrian,
                    length_m: None,
                    attrs: r#"vClass="pedestrian" speedFactor="normc(1.05,0.15,0.6,1.6)""#,
                },
            ],
            r#"<vTypeDistribution id="r2_mix" vTypes="r2_car r2_truck r2_bus r2_moto" probabilities="0.84 0.09 0.03 0.04"/>"#,
        ),
    }
}

/// A site's road users as SUMO types: the vType XML (with a vehicle distribution and a
/// pedestrian type), the type → class map and the class → body length.
pub struct Population {
    /// `<vType>` and `<vTypeDistribution>` elements.
    pub xml: String,
    /// Id of the vehicle distribution.
    pub mix_id: String,
    /// Id of the pedestrian type.
    pub ped_id: String,
    /// SUMO type → class.
    pub classes: ClassMap,
    /// Class → body length, m.
    pub lengths: BTreeMap<AgentClass, f64>,
}

/// The population of one of the paper's regions.
fn vtypes(region: Region) -> Population {
    let (table, mix) = vtype_table(region);
    let mut xml = String::new();
    for v in table {
        let length = v.length_m.map(|l| format!(r#" length="{l}""#)).unwrap_or_default();
        let _ = writeln!(xml, r#"    <vType id="{}" {}{length}/>"#, v.id, v.attrs);
    }
    let _ = writeln!(xml, "    {mix}");
    let classes = table.iter().map(|v| (v.id.to_string(), v.class)).collect();
    let lengths = table.iter().filter_map(|v| Some((v.class, v.length_m?))).collect();
    let prefix = if region == Region::R1 { "r1" } else { "r2" };
    Population { xml, mix_id: format!("{prefix}_mix"), ped_id: format!("{prefix}_ped"), classes, lengths }
}

/// The demand file of a site.
fn routes_xml(spec: &SiteSpec, end_s: f64, def_dir: &Path, population: &Population) -> Result<String, BenchError> {
    let edg_path = def_dir.join(format!("{}.edg.xml", spec.id));
    let edges = std::fs::read_to_string(&edg_path).map_err(|e| io_err(&edg_path, e))?;
    let entry_edge = |leg: &str| {
        if edges.contains(&format!("id=\"{leg}_up\"")) { format!("{leg}_up") } else { format!("{leg}_in") }
    };
    let (mix, ped) = (&population.mix_id, &population.ped_id);
    let mut x = String::from("<routes>\n");
    x.push_str(&population.xml);
    for &(a, b, flow) in &spec.demand {
        let rate = flow * spec.demand_scale / 3600.0;
        let _ = writeln!(
            x,
            r#"    <flow id="{a}-{b}" type="{mix}" begin="0" end="{end_s:.1}" period="exp({rate:.6})" from="{}" to="{b}_out" departLane="best" departSpeed="desired"/>"#,
            entry_edge(a)
        );
    }
    for &(a, b, flow) in &spec.pedestrians {
        let rate = flow / 3600.0;
        let _ = writeln!(
            x,
            r#"    <personFlow id="p{a}-{b}" type="{ped}" begin="0" end="{end_s:.1}" period="exp({rate:.6})" departPos="random"><walk from="{a}_out" to="{b}_out" arrivalPos="random"/></personFlow>"#
        );
    }
    x.push_str("</routes>\n");
    Ok(x)
}

// ---------------------------------------------------------------------------------------------
// One site.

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

fn generate_site(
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
        let measured = super::stats::signal_cycles(&logs, &mapping);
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

/// The clean counterpart of a sensed piece: for each sensed sample, SUMO's reference point
/// (`truth`, SUMO frame) at the same step, SUMO's heading and speed (`fcd`), in the site frame.
fn clean_piece(piece: &[Sample], truth: &[TruthSample], fcd: &[&Sample], params: &SensingParams) -> Vec<Sample> {
    let step = |t: f64| (t / DT_S).round() as i64;
    piece
        .iter()
        .filter_map(|s| {
            let i = truth.partition_point(|tr| step(tr.t_s) < step(s.t_s));
            let tr = truth.get(i).filter(|tr| step(tr.t_s) == step(s.t_s))?;
            let p = params.to_site(tr.p);
            Some(Sample {
                t_s: s.t_s,
                x_m: p[0],
                y_m: p[1],
                heading_rad: fcd[i].heading_rad.map(|h| camera::rotate_heading(h, params.rotation_rad)),
                speed_mps: fcd[i].speed_mps,
            })
        })
        .collect()
}

/// The label a site's convention shows while its signal log has an outage.
fn dark_label(labels: Labels) -> &'static str {
    match labels {
        Labels::SumoLetters => "o",
        Labels::SindCodes => "-1",
        Labels::Nema => "DARK",
    }
}

/// `log` with every change inside an outage window removed: the dark label from the window's
/// start, the state in force at its end from its end.
fn with_outages(log: &SignalLog, windows: &[(f64, f64)], dark: &str) -> SignalLog {
    let inside = |t: f64| windows.iter().any(|&(a, b)| t >= a && t < b);
    let mut events: Vec<SignalChange> = log.changes.iter().filter(|c| !inside(c.t_s)).cloned().collect();
    for &(a, b) in windows {
        events.push(SignalChange { t_s: a, raw_state: dark.to_string() });
        if !inside(b)
            && let Some(state) = log.raw_state_at(b)
            && !log.changes.iter().any(|c| c.t_s == b)
        {
            events.push(SignalChange { t_s: b, raw_state: state.to_string() });
        }
    }
    events.sort_by(|x, y| x.t_s.total_cmp(&y.t_s));
    events.dedup_by(|later, earlier| later.t_s == earlier.t_s || later.raw_state == earlier.raw_state);
    SignalLog { group_id: log.group_id.clone(), changes: events }
}

fn track_ids(style: IdStyle, pieces: &[(f64, String, AgentClass, Vec<Sample>, Vec<Sample>)], rng: &mut ChaCha8Rng) -> Vec<String> {
    let base: u64 = rng.random_range(100..9000);
    let mut used = BTreeSet::new();
    pieces
        .iter()
        .enumerate()
        .map(|(n, p)| match style {
            IdStyle::Integer => (base + n as u64).to_string(),
            IdStyle::Prefixed => format!("trk_{:06}", n + 1),
            IdStyle::ClassSuffixed => {
                format!("T-{:05}-{}", n + 1, if p.2.is_vehicle() { "v" } else { "p" })
            }
            IdStyle::Hex => loop {
                let id = format!("{:08x}", rng.random::<u32>());
                if used.insert(id.clone()) {
                    break id;
                }
            },
        })
        .collect()
}

fn site_truth(
    spec: &SiteSpec,
    net: &Net,
    internal_lanes: &HashMap<String, Vec<String>>,
    heads: &[HeadDef],
    params: &SensingParams,
    track_ids: BTreeMap<String, String>,
    randomized: bool,
) -> SiteTruth {
    // vehicles per link, by the first junction-internal lane they drove
    let mut via_to_link: HashMap<&str, usize> = HashMap::new();
    for (&i, l) in &net.links {
        if let LinkKind::Vehicle { lanes, .. } = l {
            via_to_link.insert(lanes[1].as_str(), i);
        }
    }
    let mut counts: HashMap<usize, usize> = HashMap::new();
    for lanes in internal_lanes.values() {
        if let Some(i) = lanes.iter().find_map(|l| via_to_link.get(l.as_str())) {
            *counts.entry(*i).or_default() += 1;
        }
    }
    let to_site = |p: [f64; 2]| {
        let q = params.to_site(p);
        [(q[0] * 1000.0).round() / 1000.0, (q[1] * 1000.0).round() / 1000.0]
    };
    let mut movements = Vec::new();
    for &(a, b, _) in &spec.demand {
        let mut lanes = Vec::new();
        let mut stops: Vec<[f64; 2]> = Vec::new();
        let mut turn = Turn::Through;
        for (&i, l) in &net.links {
            let LinkKind::Vehicle { entry, exit, turn: t, lanes: ids } = l else { continue };
            if entry != a || exit != b {
                continue;
            }
            turn = *t;
            let shape: Vec<[f64; 2]> =
                ids.iter().flat_map(|lane| net.lane_shapes.get(lane).cloned().unwrap_or_default()).map(to_site).collect();
            if let Some(stop) = net.lane_shapes.get(&ids[0]).and_then(|s| s.last()).copied().map(to_site)
                && !stops.contains(&stop)
            {
                stops.push(stop);
            }
            lanes.push(TruthLanePath { lane_ids: ids.clone(), shape, vehicles: counts.get(&i).copied().unwrap_or(0) });
        }
        movements.push(TruthMovement {
            id: format!("{a}-{b}"),
            entry_leg: a.to_string(),
            exit_leg: b.to_string(),
            turn,
            lanes,
            stop_points: stops,
        });
    }
    let signal_groups = heads
        .iter()
        .map(|h| {
            let mut ms: Vec<String> = h
                .links
                .iter()
                .filter_map(|i| match &net.links[i] {
                    LinkKind::Vehicle { entry, exit, .. } => Some(format!("{entry}-{exit}")),
                    _ => None,
                })
                .collect();
            ms.sort();
            ms.dedup();
            (h.group.clone(), ms)
        })
        .collect();
    SiteTruth {
        site_id: spec.id.to_string(),
        region: match (randomized, spec.region) {
            (false, Some(region)) => region.as_str().to_string(),
            _ => "random".to_string(),
        },
        field_of_view: FieldOfView { center: params.to_site(params.center), radius_m: params.radius_m },
        movements,
        signal_groups,
        track_ids,
        nominal_cycle_s: spec.cycle_s,
        frame_rotation_rad: params.rotation_rad,
        frame_offset_m: params.offset_m,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn outages_replace_changes_with_the_dark_label_and_restore_the_state() {
        let log = SignalLog {
            group_id: "1".into(),
            changes: [(0.0, "G"), (30.0, "y"), (34.0, "r"), (80.0, "G"), (110.0, "y")]
                .iter()
                .map(|&(t, s)| SignalChange { t_s: t, raw_state: s.into() })
                .collect(),
        };
        let out = with_outages(&log, &[(20.0, 50.0), (100.0, 105.0)], "o");
        let got: Vec<(f64, &str)> = out.changes.iter().map(|c| (c.t_s, c.raw_state.as_str())).collect();
        assert_eq!(got, vec![(0.0, "G"), (20.0, "o"), (50.0, "r"), (80.0, "G"), (100.0, "o"), (105.0, "G"), (110.0, "y")]);
    }

    #[test]
    fn site_seeds_differ_and_repeat() {
        assert_eq!(site_seed("s7", 7), site_seed("s7", 7));
        assert_ne!(site_seed("s7", 7), site_seed("s8", 7));
        assert_ne!(site_seed("s7", 7), site_seed("s7", 8));
    }

    #[test]
    fn unknown_site_and_bad_minutes_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let opts = |sites: &[&str], minutes| GenerateOptions {
            out: dir.path().to_path_buf(),
            sites: sites.iter().map(|s| s.to_string()).collect(),
            random: 0,
            minutes,
            seed: 1,
        };
        assert!(matches!(generate(&opts(&["s99"], 1.0)), Err(BenchError::UnknownSite(_))));
        assert!(matches!(generate(&opts(&[], 1.0)), Err(BenchError::InvalidOptions(_))));
        assert!(matches!(generate(&opts(&["s7"], 0.0)), Err(BenchError::InvalidOptions(_))));
        assert!(matches!(generate(&opts(&["s7"], f64::NAN)), Err(BenchError::InvalidOptions(_))));
    }
}
