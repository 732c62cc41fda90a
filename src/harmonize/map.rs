//! The site map as the harmonizer reads it: movement polylines cut into chunks of short
//! directed segments, stop lines with their signal group, and which groups each stop line's
//! movements must yield to — everything precomputed once per site so the per-step hot path only
//! scans flat arrays.

use serde::{Deserialize, Serialize};

use crate::geometry::{Turn, movements_conflict};

/// Turn classes in the model's one-hot order.
pub const TURN_CLASSES: usize = 4;

/// One movement as the harmonizer needs it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapMovement {
    /// Movement id (from the site geometry).
    pub id: String,
    /// Entry zone id.
    pub entry_zone: String,
    /// Exit zone id.
    pub exit_zone: String,
    /// Turn class index: 0 left, 1 through, 2 right, 3 U-turn.
    pub turn_index: usize,
    /// Representative path, metres, site frame.
    pub polyline: Vec<[f64; 2]>,
}

/// One stop line: a segment, the movements it holds and the signal group governing them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapStopLine {
    /// Segment end points, metres, site frame.
    pub segment: [[f64; 2]; 2],
    /// Indices into the map's movements.
    pub movements: Vec<usize>,
    /// The controller's group id.
    pub signal_group: String,
}

/// A run of up to `VECTORS_PER_POLYLINE` directed segments of one movement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct LaneChunk {
    /// Segment end points; `points[k]..points[k+1]` is segment k.
    pub points: [[f64; 2]; VECTORS_PER_POLYLINE + 1],
    /// Segments in use (1..=VECTORS_PER_POLYLINE).
    pub segments: usize,
    /// Unit direction of each segment.
    pub directions: [[f64; 2]; VECTORS_PER_POLYLINE],
    /// Length of each segment, metres.
    pub lengths_m: [f64; VECTORS_PER_POLYLINE],
    /// Turn class of the movement.
    pub turn_index: usize,
    /// Chunk centre, for the radius test.
    pub center: [f64; 2],
    /// Half the chunk's extent: a chunk whose centre is within radius + this may touch it.
    pub reach_m: f64,
}

/// A stop line prepared for the hot path.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct PreparedStopLine {
    /// Centre, metres.
    pub center: [f64; 2],
    /// Direction of travel across the line, radians.
    pub heading_rad: f64,
    /// Unit vector of that direction.
    pub direction: [f64; 2],
    /// Length of the line, metres.
    pub length_m: f64,
    /// Index into [`SceneMap::groups`].
    pub group: usize,
    /// Groups with a conflicting movement of equal or higher priority: while one of them is
    /// green, this line's green is permissive.
    pub yields_to: Vec<usize>,
}

/// Directed segments per lane polyline token (paper: 3).
pub const VECTORS_PER_POLYLINE: usize = 3;
/// Target length of one directed segment, metres.
pub const SEGMENT_LENGTH_M: f64 = 2.0;

/// A uniform grid over the map: each cell lists the chunks that may lie within the map radius
/// of some point in the cell, so a query scans a handful of chunks instead of all of them.
/// Each entry carries a copy of its chunk's centre and reach (the radius test reads one compact
/// array), and each cell's entries are ordered by distance from the cell's centre, so a
/// nearest-N query meets the chunks it keeps first.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct ChunkGrid {
    origin: [f64; 2],
    cell_m: f64,
    nx: usize,
    ny: usize,
    /// `offsets[c]..offsets[c+1]` indexes `items` for cell `c` (row-major).
    offsets: Vec<u32>,
    items: Vec<GridItem>,
}

/// One chunk listed in a grid cell.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct GridItem {
    /// Index into the map's chunks.
    pub chunk: u32,
    /// The chunk's centre (a copy of [`LaneChunk::center`]).
    pub center: [f64; 2],
    /// The chunk's reach (a copy of [`LaneChunk::reach_m`]).
    pub reach_m: f64,
}

impl ChunkGrid {
    fn new(chunks: &[LaneChunk], radius_m: f64, cell_m: f64) -> ChunkGrid {
        let bbox = |c: &LaneChunk| {
            let r = c.reach_m + radius_m;
            [c.center[0] - r, c.center[1] - r, c.center[0] + r, c.center[1] + r]
        };
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for c in chunks {
            let b = bbox(c);
            lo = [lo[0].min(b[0]), lo[1].min(b[1])];
            hi = [hi[0].max(b[2]), hi[1].max(b[3])];
        }
        if chunks.is_empty() {
            return ChunkGrid { origin: [0.0; 2], cell_m, nx: 0, ny: 0, offsets: vec![0], items: vec![] };
        }
        let nx = (((hi[0] - lo[0]) / cell_m).ceil() as usize).max(1);
        let ny = (((hi[1] - lo[1]) / cell_m).ceil() as usize).max(1);
        let mut cells: Vec<Vec<u32>> = vec![Vec::new(); nx * ny];
        for (i, c) in chunks.iter().enumerate() {
            let b = bbox(c);
            let cx0 = ((b[0] - lo[0]) / cell_m).floor() as usize;
            let cy0 = ((b[1] - lo[1]) / cell_m).floor() as usize;
            let cx1 = (((b[2] - lo[0]) / cell_m).floor() as usize).min(nx - 1);
            let cy1 = (((b[3] - lo[1]) / cell_m).floor() as usize).min(ny - 1);
            for cy in cy0..=cy1 {
                for cx in cx0..=cx1 {
                    // A chunk further than radius + reach from the whole cell (with a margin
                    // far above rounding) is outside the radius of every point in it.
                    let (x0, y0) = (lo[0] + cx as f64 * cell_m, lo[1] + cy as f64 * cell_m);
                    let gap_x = (x0 - c.center[0]).max(c.center[0] - (x0 + cell_m)).max(0.0);
                    let gap_y = (y0 - c.center[1]).max(c.center[1] - (y0 + cell_m)).max(0.0);
                    if gap_x.hypot(gap_y) <= radius_m + c.reach_m + 1e-6 {
                        cells[cy * nx + cx].push(i as u32);
                    }
                }
            }
        }
        let mut offsets = Vec::with_capacity(cells.len() + 1);
        offsets.push(0u32);
        let mut items = Vec::new();
        for (c, mut cell) in cells.into_iter().enumerate() {
            let mid = [lo[0] + ((c % nx) as f64 + 0.5) * cell_m, lo[1] + ((c / nx) as f64 + 0.5) * cell_m];
            let d2 = |i: u32| {
                let p = chunks[i as usize].center;
                (p[0] - mid[0]).powi(2) + (p[1] - mid[1]).powi(2)
            };
            cell.sort_by(|&a, &b| d2(a).total_cmp(&d2(b)).then(a.cmp(&b)));
            items.extend(cell.into_iter().map(|i| {
                let chunk = &chunks[i as usize];
                GridItem { chunk: i, center: chunk.center, reach_m: chunk.reach_m }
            }));
            offsets.push(items.len() as u32);
        }
        ChunkGrid { origin: lo, cell_m, nx, ny, offsets, items }
    }

    /// Chunks that may lie within the radius of `p` (a superset; callers test distance),
    /// nearest to the cell's centre first.
    #[inline]
    pub(crate) fn candidates(&self, p: [f64; 2]) -> &[GridItem] {
        let fx = (p[0] - self.origin[0]) / self.cell_m;
        let fy = (p[1] - self.origin[1]) / self.cell_m;
        if !(fx >= 0.0 && fy >= 0.0) || fx as usize >= self.nx || fy as usize >= self.ny {
            return &[];
        }
        let c = fy as usize * self.nx + fx as usize;
        &self.items[self.offsets[c] as usize..self.offsets[c + 1] as usize]
    }
}

/// Grid cell size for chunk look-ups, metres.
const GRID_CELL_M: f64 = 5.0;

/// The precomputed map of one site.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneMap {
    pub(crate) chunks: Vec<LaneChunk>,
    pub(crate) grid: ChunkGrid,
    pub(crate) stop_lines: Vec<PreparedStopLine>,
    /// Signal group ids referenced by stop lines.
    pub groups: Vec<String>,
    /// The map radius the grid was built for, metres.
    pub radius_m: f64,
}

/// The turn of each turn class index, in the model's one-hot order.
const TURN_ORDER: [Turn; TURN_CLASSES] = [Turn::Left, Turn::Through, Turn::Right, Turn::UTurn];

/// Priority of a turn class index when two movements conflict ([`Turn::priority`]).
fn priority(turn_index: usize) -> u8 {
    TURN_ORDER.get(turn_index).map_or(0, |t| t.priority())
}

impl SceneMap {
    /// Cuts every movement polyline into chunks of short directed segments and prepares the
    /// stop lines and their yield relations.
    /// `radius_m` is the map radius of the harmonizer that will query it.
    pub fn new(movements: &[MapMovement], stop_lines: &[MapStopLine], radius_m: f64) -> SceneMap {
        let chunks: Vec<LaneChunk> = movements.iter().flat_map(chunk_movement).collect();
        let grid = ChunkGrid::new(&chunks, radius_m, GRID_CELL_M);
        let mut groups: Vec<String> = Vec::new();
        let group_of = |groups: &mut Vec<String>, id: &str| match groups.iter().position(|g| g == id) {
            Some(i) => i,
            None => {
                groups.push(id.to_string());
                groups.len() - 1
            }
        };
        let line_groups: Vec<usize> = stop_lines.iter().map(|s| group_of(&mut groups, &s.signal_group)).collect();
        let movement_group =
            |m: usize| -> Option<usize> { stop_lines.iter().position(|s| s.movements.contains(&m)).map(|i| line_groups[i]) };
        let prepared = stop_lines
            .iter()
            .zip(&line_groups)
            .map(|(line, &group)| {
                let [a, b] = line.segment;
                let center = [(a[0] + b[0]) / 2.0, (a[1] + b[1]) / 2.0];
                let heading_rad =
                    line.movements.first().and_then(|&m| movements.get(m)).map(|m| heading_near(&m.polyline, center)).unwrap_or(0.0);
                let mut yields_to: Vec<usize> = Vec::new();
                for &mine in &line.movements {
                    let Some(me) = movements.get(mine) else { continue };
                    for (other, them) in movements.iter().enumerate() {
                        let Some(g) = movement_group(other) else { continue };
                        if g == group || yields_to.contains(&g) {
                            continue;
                        }
                        if priority(them.turn_index) >= priority(me.turn_index) && conflict(me, them) {
                            yields_to.push(g);
                        }
                    }
                }
                PreparedStopLine {
                    center,
                    heading_rad,
                    direction: [heading_rad.cos(), heading_rad.sin()],
                    length_m: (b[0] - a[0]).hypot(b[1] - a[1]),
                    group,
                    yields_to,
                }
            })
            .collect();
        SceneMap { chunks, grid, stop_lines: prepared, groups, radius_m }
    }

    /// Number of lane chunks.
    pub fn chunk_count(&self) -> usize {
        self.chunks.len()
    }
}

/// Two movements conflict when their paths cross or merge ([`movements_conflict`]).
fn conflict(a: &MapMovement, b: &MapMovement) -> bool {
    movements_conflict((&a.entry_zone, &a.exit_zone, &a.polyline), (&b.entry_zone, &b.exit_zone, &b.polyline))
}

/// Direction of the polyline segment nearest to `p`.
fn heading_near(polyline: &[[f64; 2]], p: [f64; 2]) -> f64 {
    polyline
        .windows(2)
        .min_by(|s, t| dist_to_segment(p, s[0], s[1]).total_cmp(&dist_to_segment(p, t[0], t[1])))
        .map(|s| (s[1][1] - s[0][1]).atan2(s[1][0] - s[0][0]))
        .unwrap_or(0.0)
}

/// Distance from `p` to the segment `a`–`b`, metres.
pub(crate) fn dist_to_segment(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    dist2_to_segment(p, a, b).sqrt()
}

/// Squared distance from `p` to the segment `a`–`b`, square metres.
#[inline]
pub(crate) fn dist2_to_segment(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let len2 = dx * dx + dy * dy;
    let t = if len2 > 0.0 { (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / len2).clamp(0.0, 1.0) } else { 0.0 };
    let (ex, ey) = (p[0] - (a[0] + t * dx), p[1] - (a[1] + t * dy));
    ex * ex + ey * ey
}

/// Resamples a movement's polyline at [`SEGMENT_LENGTH_M`] and groups the segments in threes.
fn chunk_movement(movement: &MapMovement) -> Vec<LaneChunk> {
    let points = resample(&movement.polyline, SEGMENT_LENGTH_M);
    let segments = points.len().saturating_sub(1);
    (0..segments)
        .step_by(VECTORS_PER_POLYLINE)
        .map(|first| {
            let used = VECTORS_PER_POLYLINE.min(segments - first);
            let mut chunk_points = [[0.0; 2]; VECTORS_PER_POLYLINE + 1];
            chunk_points[..=used].copy_from_slice(&points[first..=first + used]);
            let (a, b) = (chunk_points[0], chunk_points[used]);
            let center = [(a[0] + b[0]) / 2.0, (a[1] + b[1]) / 2.0];
            let reach_m = chunk_points[..=used].iter().map(|p| (p[0] - center[0]).hypot(p[1] - center[1])).fold(0.0, f64::max);
            let mut directions = [[0.0; 2]; VECTORS_PER_POLYLINE];
            let mut lengths_m = [0.0; VECTORS_PER_POLYLINE];
            for k in 0..used {
                let (a, b) = (chunk_points[k], chunk_points[k + 1]);
                let len = (b[0] - a[0]).hypot(b[1] - a[1]);
                lengths_m[k] = len;
                directions[k] = if len > 0.0 { [(b[0] - a[0]) / len, (b[1] - a[1]) / len] } else { [1.0, 0.0] };
            }
            LaneChunk { points: chunk_points, segments: used, directions, lengths_m, turn_index: movement.turn_index, center, reach_m }
        })
        .collect()
}

/// Points every `step_m` of arc length along `polyline`, both ends included.
pub(crate) fn resample(polyline: &[[f64; 2]], step_m: f64) -> Vec<[f64; 2]> {
    let mut out = Vec::new();
    let Some(&first) = polyline.first() else { return out };
    out.push(first);
    let mut carried = 0.0;
    for seg in polyline.windows(2) {
        let (a, b) = (seg[0], seg[1]);
        let len = (b[0] - a[0]).hypot(b[1] - a[1]);
        if len == 0.0 {
            continue;
        }
        let mut s = step_m - carried;
        while s <= len {
            let f = s / len;
            out.push([a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])]);
            s += step_m;
        }
        carried = len - (s - step_m);
    }
    let last = *polyline.last().expect("non-empty");
    if out.len() == 1 || out.last().is_some_and(|p| (p[0] - last[0]).hypot(p[1] - last[1]) > 1e-6) {
        out.push(last);
    }
    out
}

impl SceneMap {
    /// The harmonizer's map of an induced or uploaded site geometry. A stop line without a
    /// known signal group still becomes a token, with an unknown signal state.
    pub fn from_geometry(geometry: &crate::geometry::SiteGeometry, radius_m: f64) -> SceneMap {
        let movements: Vec<MapMovement> = geometry
            .movements
            .iter()
            .map(|m| MapMovement {
                id: m.id.clone(),
                entry_zone: m.entry_zone.clone(),
                exit_zone: m.exit_zone.clone(),
                turn_index: TURN_ORDER.iter().position(|t| *t == m.turn).expect("every turn is listed"),
                polyline: m.polyline.clone(),
            })
            .collect();
        let stop_lines: Vec<MapStopLine> = geometry
            .stop_lines
            .iter()
            .map(|s| MapStopLine {
                segment: s.segment,
                movements: s.movement_ids.iter().filter_map(|id| movements.iter().position(|m| &m.id == id)).collect(),
                signal_group: s.signal_group.clone().unwrap_or_default(),
            })
            .collect();
        SceneMap::new(&movements, &stop_lines, radius_m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resampling_keeps_ends_and_spacing() {
        let pts = resample(&[[0.0, 0.0], [5.0, 0.0]], 2.0);
        assert_eq!(pts, vec![[0.0, 0.0], [2.0, 0.0], [4.0, 0.0], [5.0, 0.0]]);
    }

    #[test]
    fn left_turn_yields_to_opposing_through() {
        // North-south through (entering from the south) and a left turn entering from the north.
        let through = MapMovement {
            id: "S-N".into(),
            entry_zone: "S".into(),
            exit_zone: "N".into(),
            turn_index: 1,
            polyline: vec![[2.0, -30.0], [2.0, 30.0]],
        };
        let left = MapMovement {
            id: "N-E".into(),
            entry_zone: "N".into(),
            exit_zone: "E".into(),
            turn_index: 0,
            polyline: vec![[-2.0, 30.0], [-2.0, 5.0], [5.0, -2.0], [30.0, -2.0]],
        };
        let lines = vec![
            MapStopLine { segment: [[0.0, -10.0], [4.0, -10.0]], movements: vec![0], signal_group: "2".into() },
            MapStopLine { segment: [[-4.0, 10.0], [0.0, 10.0]], movements: vec![1], signal_group: "5".into() },
        ];
        let map = SceneMap::new(&[through, left], &lines, 15.0);
        assert_eq!(map.stop_lines[1].yields_to, vec![0], "the left turn yields to group 2");
        assert!(map.stop_lines[0].yields_to.is_empty(), "the through movement yields to nobody");
        assert!((map.stop_lines[1].heading_rad + std::f64::consts::FRAC_PI_2).abs() < 1e-9);
    }
}
