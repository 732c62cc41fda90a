//! Stop lines from stopped vehicles: the first stopped vehicle of a queue (nothing stopped
//! directly ahead of it in its lane) places the line half a vehicle length ahead of its centre.
//! One line per approach lane group: movements entering by the same zone and held by the same
//! signal group share a line.

use std::collections::BTreeMap;

use super::path::{self, P};
use super::tracks::{Grouping, InduceConfig, SmoothedTrack};
use super::{Movement, StopLine};
use crate::data::AgentClass;

/// Nominal half length of a vehicle of `class` (SUMO's default vehicle lengths), metres.
pub fn half_length_m(class: AgentClass) -> f64 {
    0.5 * match class {
        AgentClass::Car => 5.0,
        AgentClass::Truck => 7.1,
        AgentClass::Bus => 12.0,
        AgentClass::Motorcycle => 2.2,
        AgentClass::Bicycle => 1.6,
        AgentClass::Pedestrian => 0.5,
    }
}

/// A stop of one vehicle: a run of samples below the stop speed.
#[derive(Debug, Clone, Copy)]
pub struct Episode {
    /// Index into the grouping's prepared tracks.
    pub track: usize,
    /// Start and end of the stop, seconds.
    pub t0: f64,
    /// End of the stop, seconds.
    pub t1: f64,
    /// Mean position while stopped.
    pub pos: P,
}

/// The stops of one prepared track.
pub fn episodes(track_idx: usize, p: &SmoothedTrack, cfg: &InduceConfig) -> Vec<Episode> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < p.t.len() {
        if p.speed[i] >= cfg.stop_speed_mps {
            i += 1;
            continue;
        }
        let mut j = i;
        while j + 1 < p.t.len() && p.speed[j + 1] < 1.5 * cfg.stop_speed_mps && p.t[j + 1] - p.t[j] < 1.0 {
            j += 1;
        }
        if p.t[j] - p.t[i] >= cfg.min_stop_s {
            let n = (j - i + 1) as f64;
            let (x, y) = p.pts[i..=j].iter().fold((0.0, 0.0), |(x, y), q| (x + q[0], y + q[1]));
            out.push(Episode { track: track_idx, t0: p.t[i], t1: p.t[j], pos: [x / n, y / n] });
        }
        i = j + 1;
    }
    out
}

/// A queue head on a movement: where it puts the stop line and when it was stopped.
#[derive(Debug, Clone, Copy)]
pub struct Head {
    /// Arc length of the implied stop line on the movement polyline (centre + half length).
    pub s: f64,
    /// Stop start, seconds.
    pub t0: f64,
    /// Stop end, seconds.
    pub t1: f64,
}

/// A movement's stop-line estimate.
#[derive(Debug, Clone)]
pub struct StopEstimate {
    /// Arc length of the stop line on the movement's polyline.
    pub s: f64,
    /// The queue heads seen on the movement.
    pub heads: Vec<Head>,
}

/// Per movement: its queue heads and a first stop-line position (the densest cluster of head
/// positions); `None` where no vehicle of the movement ever led a queue.
pub fn stop_estimates(
    grouping: &Grouping,
    movements: &[Movement],
    members: &[Vec<usize>],
    cfg: &InduceConfig,
) -> Vec<Option<StopEstimate>> {
    // Every stop of every lane vehicle, indexed on a coarse grid, for the "vehicle ahead" test.
    let all: Vec<Episode> = grouping.prepared.iter().enumerate().flat_map(|(i, p)| episodes(i, p, cfg)).collect();
    const CELL: f64 = 20.0;
    let key = |p: P| ((p[0] / CELL).floor() as i64, (p[1] / CELL).floor() as i64);
    let mut grid: BTreeMap<(i64, i64), Vec<usize>> = BTreeMap::new();
    for (k, e) in all.iter().enumerate() {
        grid.entry(key(e.pos)).or_default().push(k);
    }
    let mut by_track: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
    for (k, e) in all.iter().enumerate() {
        by_track.entry(e.track).or_default().push(k);
    }
    movements
        .iter()
        .zip(members)
        .map(|(m, idx)| {
            let cum = path::cumulative(&m.polyline);
            let mut heads = Vec::new();
            for &ti in idx {
                let class = grouping.prepared[ti].class;
                for &k in by_track.get(&ti).map(Vec::as_slice).unwrap_or(&[]) {
                    let e = all[k];
                    let (s, lat, d) = path::project(&m.polyline, &cum, e.pos);
                    if d > 2.5 {
                        continue;
                    }
                    let (cx, cy) = key(e.pos);
                    let blocked = (cx - 1..=cx + 1).flat_map(|x| (cy - 1..=cy + 1).map(move |y| (x, y))).any(|c| {
                        grid.get(&c).is_some_and(|list| {
                            list.iter().any(|&o| {
                                let f = all[o];
                                if f.track == ti || f.t1.min(e.t1) - f.t0.max(e.t0) < 0.5 {
                                    return false;
                                }
                                if path::dist(f.pos, e.pos) > 16.0 {
                                    return false;
                                }
                                let (s2, lat2, _) = path::project(&m.polyline, &cum, f.pos);
                                (lat2 - lat).abs() < 1.6 && s2 - s > 1.0 && s2 - s < 16.0
                            })
                        })
                    });
                    if !blocked {
                        heads.push(Head { s: s + half_length_m(class), t0: e.t0, t1: e.t1 });
                    }
                }
            }
            let s = densest(&heads.iter().map(|h| h.s).collect::<Vec<_>>())?;
            Some(StopEstimate { s, heads })
        })
        .collect()
}

/// A movement that crosses no line of its entry zone joins the nearest one within this
/// distance of its path, metres.
pub const NEAREST_LINE_M: f64 = 10.0;

/// Queue heads within this distance of a movement's stop estimate count as held there, metres.
pub const NEAR_LINE_M: f64 = 3.0;

/// A movement's own estimate lying more than this beyond its approach's line is a yield point
/// inside the junction, not a stop line, metres.
const DEEP_M: f64 = 4.0;

/// The crossing of an approach's line with a movement's path is searched this far to either
/// side of the line's reference point, metres (a wide approach with dual turn lanes).
const APPROACH_HALF_WIDTH_M: f64 = 15.0;

/// An approach's line lies at most this far before the first point where one of its paths
/// crosses another approach's, metres. On the benchmark's 17 sites the truth lines lie 4.8 to
/// 14.3 m before it; heads further back queue behind something else (the entry of a full turn
/// bay).
const LINE_BAND_M: f64 = 25.0;

/// Where movement `i`'s path first crosses the path of a movement from another entry zone to
/// another exit zone (`None` where it crosses none).
fn first_conflict(movements: &[Movement], i: usize) -> Option<P> {
    let m = &movements[i];
    m.polyline.windows(2).find_map(|s| {
        movements
            .iter()
            .filter(|o| o.entry_zone != m.entry_zone && o.exit_zone != m.exit_zone)
            .flat_map(|o| o.polyline.windows(2))
            .filter_map(|t| intersect(s[0], s[1], t[0], t[1]))
            .min_by(|a, b| path::dist(*a, s[0]).total_cmp(&path::dist(*b, s[0])))
    })
}

/// An approach's reference movement needs at least this many heads held at its own estimate
/// (or as many as the best-held movement of the approach has, where that is fewer).
const MIN_REFERENCE_HELD: usize = 3;

/// Puts every movement of an entry zone on its approach's stop line.
///
/// An approach's line is taken from the most upstream of its movements whose queue heads are
/// held at their own estimate at least a third as often as the best-held movement's, and at
/// least [`MIN_REFERENCE_HELD`] times (as often as the best-held one, where that is fewer):
/// the point and the driving direction there. "Upstream" is measured along the approach's
/// entry direction, so movements whose polylines start at different points compare alike. A
/// signal holds its queue at the line, so no approach's line lies beyond one that red holds;
/// the best-held movement alone can be a turn that waits for gaps inside the junction more
/// often than red holds it (at the randomized site r11-010 a right turn's heads stood 33 m past
/// its approach's line 11 times, at the line 4 times, and the approach's line followed it).
///
/// Where the approach's paths cross another approach's, only estimates in the band of
/// [`LINE_BAND_M`] before the first crossing are candidates (all are where none is): a queue
/// head further back waits behind something else, such as the entry of a full turn bay (at
/// r11-008 a left turn's heads stood there 41 m before the line, and the whole approach's line
/// followed them).
///
/// A movement whose own estimate lies deeper than that line (a turn waiting for a gap inside
/// the junction) or before the band, and a movement with no queue of its own, get the arc length
/// where their path crosses the line instead. Heads are kept, so a yield stop stays visible as a
/// head beyond the line.
pub fn align_to_approaches(movements: &[Movement], stops: &mut [Option<StopEstimate>]) {
    let held = |stop: &StopEstimate| stop.heads.iter().filter(|h| (h.s - stop.s).abs() <= NEAR_LINE_M).count();
    let mut zones: Vec<&str> = movements.iter().map(|m| m.entry_zone.as_str()).collect();
    zones.sort_unstable();
    zones.dedup();
    for zone in zones {
        let members: Vec<usize> = (0..movements.len()).filter(|&i| movements[i].entry_zone == zone).collect();
        // "Upstream" is measured along the approach's entry direction (its movements' mean
        // direction where their polylines begin): each movement's arc length runs along its own
        // polyline, from its own first point. Candidates: (movement, heads held, metres along the entry).
        let entry = members.iter().map(|&i| line_at(&movements[i].polyline, 0.0).1).fold([0.0, 0.0], |a, t| [a[0] + t[0], a[1] + t[1]]);
        let norm = entry[0].hypot(entry[1]).max(1e-12);
        let along_entry_m = |p: P| (p[0] * entry[0] + p[1] * entry[1]) / norm;
        // The band before the junction where the approach's line can lie (None where no path of
        // the approach crosses another approach's).
        let band = members
            .iter()
            .filter_map(|&i| first_conflict(movements, i))
            .map(along_entry_m)
            .min_by(f64::total_cmp)
            .map(|conflict| conflict - LINE_BAND_M..=conflict);
        let all: Vec<(usize, usize, f64)> = members
            .iter()
            .filter_map(|&i| {
                let stop = stops[i].as_ref()?;
                Some((i, held(stop), along_entry_m(line_at(&movements[i].polyline, stop.s).0)))
            })
            .collect();
        let (in_band, before_band): (Vec<(usize, usize, f64)>, Vec<usize>) = match &band {
            Some(b) => {
                (all.iter().copied().filter(|c| b.contains(&c.2)).collect(), all.iter().filter(|c| c.2 < *b.start()).map(|c| c.0).collect())
            }
            None => (Vec::new(), Vec::new()),
        };
        let candidates = if in_band.is_empty() { all } else { in_band };
        let Some(most) = candidates.iter().map(|c| c.1).max() else { continue };
        let needed = most.min(MIN_REFERENCE_HELD.max(most.div_ceil(3)));
        let Some(reference) =
            candidates.iter().filter(|c| c.1 >= needed).min_by(|a, b| a.2.total_cmp(&b.2).then(a.0.cmp(&b.0))).map(|c| c.0)
        else {
            continue;
        };
        let (at, along) = line_at(&movements[reference].polyline, stops[reference].as_ref().expect("reference has an estimate").s);
        for &i in &members {
            let Some(s_line) = crossing_s(&movements[i].polyline, at, along) else { continue };
            match &mut stops[i] {
                Some(stop) if stop.s > s_line + DEEP_M || before_band.contains(&i) => stop.s = s_line,
                Some(_) => {}
                None => stops[i] = Some(StopEstimate { s: s_line, heads: Vec::new() }),
            }
        }
    }
}

/// The point at arc length `s` of `poly` and the driving direction there (a unit vector).
fn line_at(poly: &[P], s: f64) -> (P, P) {
    let cum = path::cumulative(poly);
    (path::point_at(poly, &cum, s), path::tangent_at(poly, &cum, s, 3.0))
}

/// Arc length at which `poly` first crosses, in direction `along`, the line through `at`
/// perpendicular to `along`, within [`APPROACH_HALF_WIDTH_M`] of `at`.
fn crossing_s(poly: &[P], at: P, along: P) -> Option<f64> {
    let f = |q: P| (q[0] - at[0]) * along[0] + (q[1] - at[1]) * along[1];
    let lateral = |q: P| ((q[0] - at[0]) * along[1] - (q[1] - at[1]) * along[0]).abs();
    let mut s = 0.0;
    for w in poly.windows(2) {
        let (fa, fb) = (f(w[0]), f(w[1]));
        let len = path::dist(w[0], w[1]);
        if fa <= 0.0 && fb > 0.0 {
            let u = fa / (fa - fb);
            let q = [w[0][0] + u * (w[1][0] - w[0][0]), w[0][1] + u * (w[1][1] - w[0][1])];
            if lateral(q) <= APPROACH_HALF_WIDTH_M {
                return Some(s + u * len);
            }
        }
        s += len;
    }
    None
}

/// The centre of the densest cluster of `values` (1-m histogram smoothed over ±2 m, then the
/// median of the values within 2.5 m of its peak).
pub fn densest(values: &[f64]) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    let lo = values.iter().copied().fold(f64::INFINITY, f64::min).floor() - 3.0;
    let hi = values.iter().copied().fold(f64::NEG_INFINITY, f64::max).ceil() + 3.0;
    let n = (hi - lo) as usize + 1;
    let mut hist = vec![0.0f64; n];
    for v in values {
        let b = (v - lo) as usize;
        for (o, w) in [(-2i64, 1.0), (-1, 2.0), (0, 3.0), (1, 2.0), (2, 1.0)] {
            let k = b as i64 + o;
            if k >= 0 && (k as usize) < n {
                hist[k as usize] += w;
            }
        }
    }
    let peak = (0..n).max_by(|&a, &b| hist[a].total_cmp(&hist[b]))? as f64 + lo + 0.5;
    let mut near: Vec<f64> = values.iter().copied().filter(|v| (v - peak).abs() <= 2.5).collect();
    near.sort_by(f64::total_cmp);
    near.get(near.len() / 2).copied().or(Some(peak))
}

/// Builds the stop lines: movements with a stop estimate are grouped by (entry zone, signal
/// group); each group's line crosses its members' stop points, perpendicular to their mean
/// direction, wide enough to span them plus half a lane. A movement with no queue of its own
/// joins the line of its entry zone that its path crosses, or else the nearest one within
/// [`NEAREST_LINE_M`].
pub fn build(movements: &[Movement], stops: &[Option<StopEstimate>], groups: &[Option<String>]) -> Vec<StopLine> {
    let mut keyed: BTreeMap<(String, Option<String>), Vec<usize>> = BTreeMap::new();
    for (i, m) in movements.iter().enumerate() {
        if stops[i].is_some() {
            keyed.entry((m.entry_zone.clone(), groups[i].clone())).or_default().push(i);
        }
    }
    let mut lines: Vec<(String, StopLine)> = Vec::new();
    for ((entry, group), idx) in keyed {
        let (mut c, mut t, mut w) = ([0.0, 0.0], [0.0, 0.0], 0.0);
        let mut points = Vec::new();
        for &i in &idx {
            let poly = &movements[i].polyline;
            let cum = path::cumulative(poly);
            let s = stops[i].as_ref().unwrap().s;
            let p = path::point_at(poly, &cum, s);
            let d = path::tangent_at(poly, &cum, s, 3.0);
            let weight = stops[i].as_ref().unwrap().heads.len().max(1) as f64;
            c = [c[0] + weight * p[0], c[1] + weight * p[1]];
            t = [t[0] + weight * d[0], t[1] + weight * d[1]];
            w += weight;
            points.push(p);
        }
        let c = [c[0] / w, c[1] / w];
        let tl = t[0].hypot(t[1]).max(1e-12);
        let n = [-t[1] / tl, t[0] / tl];
        let spread = points.iter().map(|p| ((p[0] - c[0]) * n[0] + (p[1] - c[1]) * n[1]).abs()).fold(0.0, f64::max);
        let half = spread + 1.75;
        lines.push((
            entry,
            StopLine {
                segment: [[c[0] - half * n[0], c[1] - half * n[1]], [c[0] + half * n[0], c[1] + half * n[1]]],
                movement_ids: idx.iter().map(|&i| movements[i].id.clone()).collect(),
                signal_group: group,
            },
        ));
    }
    for (i, m) in movements.iter().enumerate() {
        if stops[i].is_some() {
            continue;
        }
        // A line the path crosses first (nearest crossing to its centre), else the nearest
        // line of the zone within a lane group's reach.
        let crossing = lines
            .iter_mut()
            .filter(|(entry, _)| *entry == m.entry_zone)
            .filter_map(|(_, line)| {
                if let Some(off) = crossing_offset(&m.polyline, line.segment) {
                    return Some(((0, off), line));
                }
                let [a, b] = line.segment;
                let gap = path::distance_to(&m.polyline, [(a[0] + b[0]) / 2.0, (a[1] + b[1]) / 2.0]);
                (gap <= NEAREST_LINE_M).then_some(((1, gap), line))
            })
            .min_by(|a, b| a.0.0.cmp(&b.0.0).then(a.0.1.total_cmp(&b.0.1)));
        if let Some((_, line)) = crossing {
            line.movement_ids.push(m.id.clone());
        }
    }
    lines.into_iter().map(|(_, l)| l).collect()
}

/// Where `poly` crosses `seg` (extended by a metre each side): the distance of the crossing from
/// the segment's centre, or `None` when it does not cross.
fn crossing_offset(poly: &[P], seg: [P; 2]) -> Option<f64> {
    let (a, b) = (seg[0], seg[1]);
    let len = path::dist(a, b);
    let u = [(b[0] - a[0]) / len, (b[1] - a[1]) / len];
    let (a, b) = ([a[0] - u[0], a[1] - u[1]], [b[0] + u[0], b[1] + u[1]]);
    let mid = [(a[0] + b[0]) / 2.0, (a[1] + b[1]) / 2.0];
    for w in poly.windows(2) {
        if let Some(x) = intersect(w[0], w[1], a, b) {
            return Some(path::dist(x, mid));
        }
    }
    None
}

/// Intersection point of segments p1–p2 and q1–q2.
pub fn intersect(p1: P, p2: P, q1: P, q2: P) -> Option<P> {
    let r = [p2[0] - p1[0], p2[1] - p1[1]];
    let s = [q2[0] - q1[0], q2[1] - q1[1]];
    let den = r[0] * s[1] - r[1] * s[0];
    if den.abs() < 1e-12 {
        return None;
    }
    let qp = [q1[0] - p1[0], q1[1] - p1[1]];
    let t = (qp[0] * s[1] - qp[1] * s[0]) / den;
    let v = (qp[0] * r[1] - qp[1] * r[0]) / den;
    ((0.0..=1.0).contains(&t) && (0.0..=1.0).contains(&v)).then(|| [p1[0] + t * r[0], p1[1] + t * r[1]])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Turn;

    /// A movement of entry zone `L0.in` driving along +x from x = 0 to 100 m, then bending.
    fn movement(id: &str, turn: Turn, bend_y_m: f64) -> Movement {
        let mut polyline: Vec<P> = (0..=50).map(|k| [2.0 * k as f64, 0.0]).collect();
        polyline.extend((1..=10).map(|k| [100.0 + 2.0 * k as f64, bend_y_m * k as f64 / 10.0]));
        Movement { id: id.into(), entry_zone: "L0.in".into(), exit_zone: format!("{id}.out"), turn, polyline, support: 20 }
    }

    fn estimate(at_m: &[f64]) -> Option<StopEstimate> {
        let heads: Vec<Head> = at_m.iter().enumerate().map(|(k, &s)| Head { s, t0: 10.0 * k as f64, t1: 10.0 * k as f64 + 5.0 }).collect();
        Some(StopEstimate { s: densest(at_m)?, heads })
    }

    #[test]
    fn an_approach_line_is_where_red_holds_the_queue_not_where_a_turn_waits_for_gaps() {
        // As at r11-010: the through is held at 57 m five times; a right turn waits at 90 m
        // eleven times (and at 57 m four times); a left turn only ever waited at 68 m.
        let movements =
            [movement("through", Turn::Through, 0.0), movement("right", Turn::Right, -20.0), movement("left", Turn::Left, 20.0)];
        let mut right = vec![57.0; 4];
        right.extend([90.0; 11]);
        let mut stops = vec![estimate(&[57.0; 5]), estimate(&right), estimate(&[68.0; 5])];
        assert_eq!(stops[1].as_ref().unwrap().s, 90.0, "the right turn's own densest cluster is its gap wait");
        align_to_approaches(&movements, &mut stops);
        for (m, stop) in movements.iter().zip(&stops) {
            let s = stop.as_ref().unwrap().s;
            assert!((s - 57.0).abs() < 0.5, "{}: {s}", m.id);
        }
        // A movement held at its line less than a third as often as the best-held one does not
        // set the approach's line, even when it lies upstream (a stop-and-go wave's heads).
        let mut through = vec![36.0; 24];
        through.extend([5.0; 4]);
        let mut stops = vec![estimate(&through), estimate(&[5.0, 5.0, 5.0, 36.0]), estimate(&[36.0; 3])];
        stops[1].as_mut().unwrap().s = 5.0;
        align_to_approaches(&movements, &mut stops);
        assert!((stops[2].as_ref().unwrap().s - 36.0).abs() < 0.5, "{:?}", stops[2].as_ref().unwrap().s);
        assert_eq!(stops[1].as_ref().unwrap().s, 5.0, "a movement short of the line keeps its own estimate");
        // Upstream is a place, not an arc length: the left turn's polyline starts 20 m earlier,
        // so its line at 75 m of its own path lies 2 m before the through's at 57 m.
        let mut movements = movements;
        movements[2].polyline.splice(0..0, (1..=10).rev().map(|k| [-2.0 * k as f64, 0.0]));
        let mut stops = vec![estimate(&[57.0; 5]), estimate(&[90.0; 11]), estimate(&[75.0; 5])];
        align_to_approaches(&movements, &mut stops);
        let s: Vec<f64> = stops.iter().map(|stop| stop.as_ref().unwrap().s).collect();
        assert!((s[1] - 55.0).abs() < 0.5 && s[0] == 57.0 && s[2] == 75.0, "{s:?}");
    }

    #[test]
    fn an_approach_line_lies_before_the_junction_not_at_a_full_bay_entry() {
        // As at r11-008: the through is held at 95 m five times; the left turn's heads queue at
        // its bay's entry at 50 m four times (the bay full), and at the line once. A road from
        // another approach crosses the paths at x = 105 m, so the line lies within 25 m before it.
        let mut movements = vec![movement("through", Turn::Through, 0.0), movement("left", Turn::Left, 20.0)];
        let mut left = vec![50.0; 4];
        left.push(95.0);
        let stops = vec![estimate(&[95.0; 5]), estimate(&left)];
        let crossing = Movement {
            id: "cross".into(),
            entry_zone: "L1.in".into(),
            exit_zone: "L1.out".into(),
            turn: Turn::Through,
            polyline: (0..=20).map(|k| [105.0, -50.0 + 5.0 * k as f64]).collect(),
            support: 20,
        };
        let mut without = stops.clone();
        align_to_approaches(&movements, &mut without);
        assert!((without[0].as_ref().unwrap().s - 50.0).abs() < 0.5, "without the crossing road the bay entry sets the line");
        movements.push(crossing);
        let mut stops = stops;
        stops.push(None);
        align_to_approaches(&movements, &mut stops);
        for (m, stop) in movements.iter().zip(&stops).take(2) {
            let s = stop.as_ref().unwrap().s;
            assert!((s - 95.0).abs() < 0.5, "{}: {s}", m.id);
        }
    }
}
