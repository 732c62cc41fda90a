//! Entry and exit zones found from the data: the observed region's centre and edge are
//! estimated from the tracks, track end points lying at the edge are clustered by their angle
//! around the centre (starts give entry zones, ends exit zones), and each cluster becomes an
//! oriented box. Entry and exit zones that face each other across the same approach form a leg.

use std::f64::consts::TAU;

use super::path::{P, dist, wrap};
use super::{Zone, ZoneKind};

/// Angular resolution of the edge profile.
const BINS: usize = 180;

/// The observed region as seen from its centre: the farthest observed sample per direction.
#[derive(Debug, Clone)]
pub struct ObservedRegion {
    /// Estimated centre of the observed region (site frame).
    pub center: P,
    r_max: Vec<f64>,
    radius: f64,
}

impl ObservedRegion {
    /// Estimates the region from all vehicle sample positions and the track end points: the
    /// centre is a least-squares circle through the outermost end points (exact for a circular
    /// field of view, a fair centre otherwise), the edge the farthest sample in each direction.
    pub fn estimate(samples: &[P], endpoints: &[P]) -> ObservedRegion {
        let mean = mean_point(samples).unwrap_or([0.0, 0.0]);
        let mut center = mean;
        for _ in 0..3 {
            let mut radii: Vec<f64> = endpoints.iter().map(|p| dist(*p, center)).collect();
            if radii.len() < 3 {
                break;
            }
            radii.sort_by(f64::total_cmp);
            let cut = radii[radii.len() / 2] * 0.95;
            let outer: Vec<P> = endpoints.iter().copied().filter(|p| dist(*p, center) >= cut).collect();
            match fit_circle(&outer) {
                Some((c, r)) if r.is_finite() && dist(c, mean) < r => center = c,
                _ => break,
            }
        }
        let mut r_max = vec![0.0f64; BINS];
        for p in samples {
            let b = bin_of(angle(center, *p));
            r_max[b] = r_max[b].max(dist(*p, center));
        }
        // A direction with no samples inherits the larger of its neighbours' edges.
        let raw = r_max.clone();
        for b in 0..BINS {
            let l = raw[(b + BINS - 1) % BINS];
            let r = raw[(b + 1) % BINS];
            r_max[b] = raw[b].max(l.min(r));
        }
        let mut sorted: Vec<f64> = r_max.iter().copied().filter(|r| *r > 0.0).collect();
        sorted.sort_by(f64::total_cmp);
        let radius = if sorted.is_empty() { 0.0 } else { sorted[(sorted.len() * 9 / 10).min(sorted.len() - 1)] };
        ObservedRegion { center, r_max, radius }
    }

    /// The edge distance in the direction of `p`.
    pub fn edge_radius(&self, p: P) -> f64 {
        let b = bin_of(angle(self.center, p));
        self.r_max[b].max(self.r_max[(b + 1) % BINS]).max(self.r_max[(b + BINS - 1) % BINS])
    }

    /// Whether `p` lies within `margin_m` of the observed edge.
    /// Only directions in which the observed region reaches at least 80 % of its overall radius
    /// have an edge that roads cross; between the legs the farthest sample is near the junction.
    pub fn at_edge(&self, p: P, margin_m: f64) -> bool {
        let edge = self.edge_radius(p);
        edge >= 0.8 * self.radius && dist(p, self.center) >= edge - margin_m
    }

    /// The overall radius (the 90th percentile of the per-direction edge distance).
    pub fn radius(&self) -> f64 {
        self.radius
    }
}

fn bin_of(a: f64) -> usize {
    (((a + std::f64::consts::PI) / TAU * BINS as f64).floor() as usize).min(BINS - 1)
}

/// Angle of `p` seen from `c`.
pub fn angle(c: P, p: P) -> f64 {
    (p[1] - c[1]).atan2(p[0] - c[0])
}

fn mean_point(points: &[P]) -> Option<P> {
    if points.is_empty() {
        return None;
    }
    let n = points.len() as f64;
    let (x, y) = points.iter().fold((0.0, 0.0), |(x, y), p| (x + p[0], y + p[1]));
    Some([x / n, y / n])
}

/// Kåsa least-squares circle fit: (centre, radius).
pub fn fit_circle(points: &[P]) -> Option<(P, f64)> {
    if points.len() < 3 {
        return None;
    }
    // Centre the data for conditioning.
    let m = mean_point(points)?;
    let (mut suu, mut suv, mut svv, mut suuu, mut svvv, mut suvv, mut svuu) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    for p in points {
        let (u, v) = (p[0] - m[0], p[1] - m[1]);
        suu += u * u;
        suv += u * v;
        svv += v * v;
        suuu += u * u * u;
        svvv += v * v * v;
        suvv += u * v * v;
        svuu += v * u * u;
    }
    let det = suu * svv - suv * suv;
    if det.abs() < 1e-9 {
        return None;
    }
    let b1 = 0.5 * (suuu + suvv);
    let b2 = 0.5 * (svvv + svuu);
    let uc = (b1 * svv - b2 * suv) / det;
    let vc = (suu * b2 - suv * b1) / det;
    let n = points.len() as f64;
    let r = (uc * uc + vc * vc + (suu + svv) / n).sqrt();
    Some(([uc + m[0], vc + m[1]], r))
}

/// Clusters the angles (seen from `center`) of `points` into contiguous groups separated by
/// more than `gap_m` of arc at the points' radius; groups smaller than `min_points` are dropped.
/// Returns the member indices of each group.
pub fn cluster_angles(center: P, points: &[P], gap_m: f64, min_points: usize) -> Vec<Vec<usize>> {
    if points.is_empty() {
        return Vec::new();
    }
    let mut order: Vec<(f64, f64, usize)> = points.iter().enumerate().map(|(i, p)| (angle(center, *p), dist(center, *p), i)).collect();
    order.sort_by(|a, b| a.0.total_cmp(&b.0));
    let n = order.len();
    let gap_after = |k: usize| {
        let (a0, r0, _) = order[k];
        let (a1, r1, _) = order[(k + 1) % n];
        let da = if k + 1 == n { a1 + TAU - a0 } else { a1 - a0 };
        da * 0.5 * (r0 + r1)
    };
    // Start after the largest gap so no cluster wraps.
    let start = (0..n).max_by(|&a, &b| gap_after(a).total_cmp(&gap_after(b))).unwrap_or(0);
    let mut clusters = Vec::new();
    let mut current = Vec::new();
    for step in 0..n {
        let k = (start + 1 + step) % n;
        current.push(order[k].2);
        if gap_after(k) > gap_m || step == n - 1 {
            clusters.push(std::mem::take(&mut current));
        }
    }
    clusters.retain(|c| c.len() >= min_points);
    clusters
}

/// An oriented box around `points`, its long axis radial from `center`, grown by `margin_m`.
pub fn zone_box(center: P, points: &[P], margin_m: f64) -> Vec<P> {
    let (mut sx, mut sy) = (0.0, 0.0);
    for p in points {
        let a = angle(center, *p);
        sx += a.cos();
        sy += a.sin();
    }
    let a = sy.atan2(sx);
    let u = [a.cos(), a.sin()];
    let v = [-a.sin(), a.cos()];
    // Robust extent: the 3rd to 97th percentile of the points along and across the leg.
    let mut us = Vec::with_capacity(points.len());
    let mut vs = Vec::with_capacity(points.len());
    for p in points {
        let d = [p[0] - center[0], p[1] - center[1]];
        us.push(d[0] * u[0] + d[1] * u[1]);
        vs.push(d[0] * v[0] + d[1] * v[1]);
    }
    let range = |x: &mut Vec<f64>| {
        x.sort_by(f64::total_cmp);
        let n = x.len();
        let lo = if n >= 30 { x[n * 3 / 100] } else { x[0] };
        let hi = if n >= 30 { x[n - 1 - n * 3 / 100] } else { x[n - 1] };
        (lo, hi)
    };
    let ((u0, u1), (v0, v1)) = (range(&mut us), range(&mut vs));
    let (u0, u1, v0, v1) = (u0 - margin_m, u1 + margin_m, v0 - margin_m, v1 + margin_m);
    let at = |pu: f64, pv: f64| [center[0] + pu * u[0] + pv * v[0], center[1] + pu * u[1] + pv * v[1]];
    vec![at(u0, v0), at(u1, v0), at(u1, v1), at(u0, v1)]
}

/// Builds the entry zones from track start points and the exit zones from track end points
/// (both already filtered to the edge), then pairs entries and exits into legs named `L0`, `L1`,
/// … by angle.
pub fn find_zones(center: P, starts: &[P], ends: &[P], gap_m: f64, min_points: usize) -> Vec<Zone> {
    struct Raw {
        kind: ZoneKind,
        angle: f64,
        radius: f64,
        polygon: Vec<P>,
    }
    let mut raw = Vec::new();
    for (kind, pts) in [(ZoneKind::Entry, starts), (ZoneKind::Exit, ends)] {
        for members in cluster_angles(center, pts, gap_m, min_points) {
            let cluster: Vec<P> = members.iter().map(|&i| pts[i]).collect();
            let (sx, sy) = cluster.iter().fold((0.0, 0.0), |(x, y), p| {
                let a = angle(center, *p);
                (x + a.cos(), y + a.sin())
            });
            let radius = cluster.iter().map(|p| dist(center, *p)).sum::<f64>() / cluster.len() as f64;
            raw.push(Raw { kind, angle: sy.atan2(sx), radius, polygon: zone_box(center, &cluster, 2.5) });
        }
    }
    // Pair each entry with its nearest exit when they are mutual nearest and close in arc.
    let arc = |a: &Raw, b: &Raw| wrap(a.angle - b.angle).abs() * 0.5 * (a.radius + b.radius);
    let entries: Vec<usize> = (0..raw.len()).filter(|&i| raw[i].kind == ZoneKind::Entry).collect();
    let exits: Vec<usize> = (0..raw.len()).filter(|&i| raw[i].kind == ZoneKind::Exit).collect();
    let nearest =
        |i: usize, among: &[usize]| among.iter().copied().min_by(|&a, &b| arc(&raw[i], &raw[a]).total_cmp(&arc(&raw[i], &raw[b])));
    let mut legs: Vec<(f64, Vec<usize>)> = Vec::new();
    let mut used = vec![false; raw.len()];
    for &e in &entries {
        if let Some(x) = nearest(e, &exits)
            && nearest(x, &entries) == Some(e)
            && arc(&raw[e], &raw[x]) < 35.0
        {
            let mean = raw[e].angle + 0.5 * wrap(raw[x].angle - raw[e].angle);
            legs.push((wrap(mean), vec![e, x]));
            used[e] = true;
            used[x] = true;
        }
    }
    for i in 0..raw.len() {
        if !used[i] {
            legs.push((raw[i].angle, vec![i]));
        }
    }
    legs.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut zones = Vec::new();
    for (k, (_, members)) in legs.iter().enumerate() {
        let leg = format!("L{k}");
        for &i in members {
            let suffix = if raw[i].kind == ZoneKind::Entry { "in" } else { "out" };
            zones.push(Zone { id: format!("{leg}.{suffix}"), kind: raw[i].kind, leg: leg.clone(), polygon: raw[i].polygon.clone() });
        }
    }
    zones
}

/// The zone of `kind` containing `p` (the first, in order).
pub fn zone_of(zones: &[Zone], kind: ZoneKind, p: P) -> Option<&Zone> {
    zones.iter().find(|z| z.kind == kind && z.contains(p))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn circle_fit_recovers_centre() {
        let pts: Vec<P> = (0..40)
            .map(|k| {
                let a = k as f64 * 0.3;
                [100.0 + 50.0 * a.cos(), -20.0 + 50.0 * a.sin()]
            })
            .collect();
        let (c, r) = fit_circle(&pts).unwrap();
        assert!(dist(c, [100.0, -20.0]) < 1e-6 && (r - 50.0).abs() < 1e-6);
    }

    #[test]
    fn angles_cluster_across_the_wrap() {
        let c = [0.0, 0.0];
        let pts: Vec<P> = [179.0f64, -179.0, 178.0, 90.0, 91.0, 92.0]
            .iter()
            .map(|d| [50.0 * d.to_radians().cos(), 50.0 * d.to_radians().sin()])
            .collect();
        let clusters = cluster_angles(c, &pts, 6.0, 2);
        assert_eq!(clusters.len(), 2);
        assert!(clusters.iter().any(|c| c.len() == 3 && c.contains(&0) && c.contains(&1)));
    }
}
