//! Plane geometry on polylines: arc length, resampling, projection, smoothing, and dynamic time
//! warping (distance, alignment and DTW barycentre averaging).

/// A point in the site frame, metres.
pub type P = [f64; 2];

/// Euclidean distance.
pub fn dist(a: P, b: P) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// Whether some point of `points` lies more than `d_m` from the first one: the track went
/// somewhere. (Its end-to-end distance would not do: a U-turn ends a few metres from its start.)
pub fn travels_beyond(mut points: impl Iterator<Item = P>, d_m: f64) -> bool {
    let Some(first) = points.next() else { return false };
    points.any(|q| dist(first, q) > d_m)
}

/// Whether segments p1–p2 and q1–q2 cross properly (touching does not count).
pub fn segments_cross(p1: P, p2: P, q1: P, q2: P) -> bool {
    let orient = |a: P, b: P, c: P| (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
    let d1 = orient(q1, q2, p1);
    let d2 = orient(q1, q2, p2);
    let d3 = orient(p1, p2, q1);
    let d4 = orient(p1, p2, q2);
    (d1 * d2 < 0.0) && (d3 * d4 < 0.0)
}

/// Even-odd point-in-polygon test.
pub fn point_in_polygon(p: P, poly: &[P]) -> bool {
    let mut inside = false;
    let n = poly.len();
    for i in 0..n {
        let a = poly[i];
        let b = poly[(i + n - 1) % n];
        if (a[1] > p[1]) != (b[1] > p[1]) {
            let x = a[0] + (p[1] - a[1]) * (b[0] - a[0]) / (b[1] - a[1]);
            if p[0] < x {
                inside = !inside;
            }
        }
    }
    inside
}

/// Cumulative arc length at each vertex.
pub fn cumulative(poly: &[P]) -> Vec<f64> {
    let mut out = Vec::with_capacity(poly.len());
    let mut acc = 0.0;
    for (i, p) in poly.iter().enumerate() {
        if i > 0 {
            acc += dist(poly[i - 1], *p);
        }
        out.push(acc);
    }
    out
}

/// Total length.
pub fn length(poly: &[P]) -> f64 {
    poly.windows(2).map(|w| dist(w[0], w[1])).sum()
}

/// The point at arc length `s` (clamped to the ends).
pub fn point_at(poly: &[P], cum: &[f64], s: f64) -> P {
    if poly.len() == 1 || s <= 0.0 {
        return poly[0];
    }
    let last = *cum.last().unwrap();
    if s >= last {
        return *poly.last().unwrap();
    }
    let i = cum.partition_point(|&c| c <= s).clamp(1, poly.len() - 1);
    let (a, b) = (poly[i - 1], poly[i]);
    let seg = cum[i] - cum[i - 1];
    let f = if seg > 0.0 { (s - cum[i - 1]) / seg } else { 0.0 };
    [a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])]
}

/// Unit tangent at arc length `s`, from the points `half` metres either side.
pub fn tangent_at(poly: &[P], cum: &[f64], s: f64, half: f64) -> P {
    let a = point_at(poly, cum, s - half);
    let b = point_at(poly, cum, s + half);
    let d = dist(a, b).max(1e-12);
    [(b[0] - a[0]) / d, (b[1] - a[1]) / d]
}

/// Resamples at (close to) `spacing` metres by arc length, keeping both ends; `None` for a
/// polyline shorter than one spacing.
pub fn resample(poly: &[P], spacing: f64) -> Option<Vec<P>> {
    let cum = cumulative(poly);
    let total = *cum.last()?;
    if total < spacing || !total.is_finite() {
        return None;
    }
    let n = (total / spacing).round().max(1.0) as usize;
    Some((0..=n).map(|k| point_at(poly, &cum, total * k as f64 / n as f64)).collect())
}

/// Resamples to exactly `n` points equally spaced by arc length.
pub fn resample_n(poly: &[P], n: usize) -> Vec<P> {
    let cum = cumulative(poly);
    let total = *cum.last().unwrap_or(&0.0);
    (0..n).map(|k| point_at(poly, &cum, total * k as f64 / (n - 1).max(1) as f64)).collect()
}

/// Projection of `p` onto the polyline: (arc length, signed lateral offset — positive to the
/// left of the driving direction —, distance).
pub fn project(poly: &[P], cum: &[f64], p: P) -> (f64, f64, f64) {
    let mut best = (0.0, 0.0, f64::INFINITY);
    for i in 1..poly.len() {
        let (a, b) = (poly[i - 1], poly[i]);
        let d = [b[0] - a[0], b[1] - a[1]];
        let len2 = d[0] * d[0] + d[1] * d[1];
        let f = if len2 > 0.0 { (((p[0] - a[0]) * d[0] + (p[1] - a[1]) * d[1]) / len2).clamp(0.0, 1.0) } else { 0.0 };
        let q = [a[0] + f * d[0], a[1] + f * d[1]];
        let dd = dist(p, q);
        if dd < best.2 {
            let cross = d[0] * (p[1] - a[1]) - d[1] * (p[0] - a[0]);
            best = (cum[i - 1] + f * len2.sqrt(), dd.copysign(cross), dd);
        }
    }
    best
}

/// Distance from `p` to the polyline.
pub fn distance_to(poly: &[P], p: P) -> f64 {
    let mut best = f64::INFINITY;
    for w in poly.windows(2) {
        best = best.min(segment_distance(p, w[0], w[1]));
    }
    if poly.len() == 1 {
        best = dist(p, poly[0]);
    }
    best
}

/// Distance from `p` to the segment `a`–`b`.
pub fn segment_distance(p: P, a: P, b: P) -> f64 {
    let d = [b[0] - a[0], b[1] - a[1]];
    let len2 = d[0] * d[0] + d[1] * d[1];
    let f = if len2 > 0.0 { (((p[0] - a[0]) * d[0] + (p[1] - a[1]) * d[1]) / len2).clamp(0.0, 1.0) } else { 0.0 };
    dist(p, [a[0] + f * d[0], a[1] + f * d[1]])
}

/// Moving average over `half` vertices either side (ends keep their shorter windows, and the
/// two end points stay fixed).
pub fn smooth(poly: &[P], half: usize) -> Vec<P> {
    let n = poly.len();
    (0..n)
        .map(|i| {
            if i == 0 || i == n - 1 {
                return poly[i];
            }
            let h = half.min(i).min(n - 1 - i);
            let (mut x, mut y) = (0.0, 0.0);
            for p in &poly[i - h..=i + h] {
                x += p[0];
                y += p[1];
            }
            let k = (2 * h + 1) as f64;
            [x / k, y / k]
        })
        .collect()
}

/// Heading of the chord from `a` to `b`.
pub fn heading(a: P, b: P) -> f64 {
    (b[1] - a[1]).atan2(b[0] - a[0])
}

/// Wraps an angle to (-π, π].
pub fn wrap(a: f64) -> f64 {
    let mut a = a % std::f64::consts::TAU;
    if a <= -std::f64::consts::PI {
        a += std::f64::consts::TAU;
    } else if a > std::f64::consts::PI {
        a -= std::f64::consts::TAU;
    }
    a
}

/// Signed heading change from the first `span` metres to the last `span` metres of a path.
pub fn heading_change(poly: &[P], span: f64) -> f64 {
    let cum = cumulative(poly);
    let total = *cum.last().unwrap_or(&0.0);
    let span = span.min(total / 3.0);
    let h0 = heading(point_at(poly, &cum, 0.0), point_at(poly, &cum, span));
    let h1 = heading(point_at(poly, &cum, total - span), point_at(poly, &cum, total));
    wrap(h1 - h0)
}

/// The dynamic-time-warping cost matrix (Euclidean point cost), row-major `a.len() × b.len()`.
fn dtw_matrix(a: &[P], b: &[P]) -> Vec<f64> {
    let (n, m) = (a.len(), b.len());
    let mut d = vec![f64::INFINITY; n * m];
    for i in 0..n {
        for j in 0..m {
            let c = dist(a[i], b[j]);
            let prev = match (i, j) {
                (0, 0) => 0.0,
                (0, _) => d[j - 1],
                (_, 0) => d[(i - 1) * m],
                _ => d[(i - 1) * m + j - 1].min(d[(i - 1) * m + j]).min(d[i * m + j - 1]),
            };
            d[i * m + j] = c + prev;
        }
    }
    d
}

/// DTW distance normalised by the alignment's two lengths (mean matched-point distance, roughly).
pub fn dtw_distance(a: &[P], b: &[P]) -> f64 {
    let d = dtw_matrix(a, b);
    d[a.len() * b.len() - 1] / (a.len() + b.len()) as f64
}

/// The optimal DTW alignment path as (index in `a`, index in `b`) pairs, from the start.
pub fn dtw_path(a: &[P], b: &[P]) -> Vec<(usize, usize)> {
    let (n, m) = (a.len(), b.len());
    let d = dtw_matrix(a, b);
    let (mut i, mut j) = (n - 1, m - 1);
    let mut path = vec![(i, j)];
    while i > 0 || j > 0 {
        if i == 0 {
            j -= 1;
        } else if j == 0 {
            i -= 1;
        } else {
            let diag = d[(i - 1) * m + j - 1];
            let up = d[(i - 1) * m + j];
            let left = d[i * m + j - 1];
            if diag <= up && diag <= left {
                i -= 1;
                j -= 1;
            } else if up <= left {
                i -= 1;
            } else {
                j -= 1;
            }
        }
        path.push((i, j));
    }
    path.reverse();
    path
}

/// The medoid under DTW distance: the index of the sequence with the least summed distance.
pub fn dtw_medoid(seqs: &[Vec<P>]) -> usize {
    let n = seqs.len();
    let mut sums = vec![0.0; n];
    for i in 0..n {
        for j in i + 1..n {
            let d = dtw_distance(&seqs[i], &seqs[j]);
            sums[i] += d;
            sums[j] += d;
        }
    }
    (0..n).min_by(|&a, &b| sums[a].total_cmp(&sums[b])).unwrap_or(0)
}

/// DTW barycentre averaging (Petitjean et al.): starting from `init`, each iteration aligns
/// every sequence to the current average and replaces each average point by the mean of the
/// points aligned to it.
pub fn dba(seqs: &[Vec<P>], init: &[P], iterations: usize) -> Vec<P> {
    let mut avg = init.to_vec();
    for _ in 0..iterations {
        let mut sum = vec![[0.0, 0.0]; avg.len()];
        let mut count = vec![0usize; avg.len()];
        // Each sequence first averages the points it aligns to each average point, so every
        // sequence weighs the same however densely it is sampled.
        let mut own = vec![[0.0, 0.0, 0.0]; avg.len()];
        for s in seqs {
            for o in own.iter_mut() {
                *o = [0.0, 0.0, 0.0];
            }
            for (i, j) in dtw_path(&avg, s) {
                own[i][0] += s[j][0];
                own[i][1] += s[j][1];
                own[i][2] += 1.0;
            }
            for (i, o) in own.iter().enumerate() {
                if o[2] > 0.0 {
                    sum[i][0] += o[0] / o[2];
                    sum[i][1] += o[1] / o[2];
                    count[i] += 1;
                }
            }
        }
        let next: Vec<P> =
            sum.iter().zip(&count).zip(&avg).map(|((s, &c), a)| if c > 0 { [s[0] / c as f64, s[1] / c as f64] } else { *a }).collect();
        let moved = next.iter().zip(&avg).map(|(a, b)| dist(*a, *b)).fold(0.0, f64::max);
        avg = next;
        if moved < 1e-3 {
            break;
        }
    }
    avg
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn projection_is_signed_left_positive() {
        let line = vec![[0.0, 0.0], [10.0, 0.0]];
        let cum = cumulative(&line);
        let (s, lat, d) = project(&line, &cum, [3.0, 2.0]);
        assert!((s - 3.0).abs() < 1e-12 && (lat - 2.0).abs() < 1e-12 && (d - 2.0).abs() < 1e-12);
        assert!(project(&line, &cum, [3.0, -1.0]).1 < 0.0);
    }

    #[test]
    fn dba_of_offset_copies_is_their_mean() {
        let base: Vec<P> = (0..50).map(|i| [i as f64, 0.0]).collect();
        let up: Vec<P> = base.iter().map(|p| [p[0], 1.0]).collect();
        let down: Vec<P> = (0..80).map(|i| [i as f64 * 49.0 / 79.0, -1.0]).collect();
        let avg = dba(&[up, down], &base, 5);
        for p in &avg {
            assert!(p[1].abs() < 1e-9, "{p:?}");
        }
    }

    #[test]
    fn wrap_and_heading_change() {
        assert!((wrap(3.0 * std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12);
        let left: Vec<P> = (0..=90)
            .map(|d| {
                let a = (d as f64).to_radians();
                [10.0 * a.sin(), 10.0 - 10.0 * a.cos()]
            })
            .collect();
        let d = heading_change(&left, 3.0).to_degrees();
        assert!((60.0..=95.0).contains(&d), "{d}");
    }
}
