//! `phaseshift geometry render`: the induced movements, stop lines, zones and signal groups over
//! the raw tracks, with the truth overlay when a sidecar is present. Drawn with plotters'
//! bitmap backend and no text, so no system font is needed.
//!
//! Key: light grey — raw vehicle tracks; thin black — truth paths (usage-weighted mean of the
//! SUMO lanes); dark grey circle — field of view; coloured thick lines — induced movements,
//! coloured by their signal group, with an arrowhead at the exit; red bars — induced stop lines
//! (coloured tick at the centre: their signal group); black crosses — truth stop points; green
//! and blue outlines — entry and exit zones.

use std::collections::BTreeMap;
use std::path::Path;

use plotters::prelude::*;

use super::SiteGeometry;
use super::check::truth_path;
use super::path::{self, P};
use crate::bench::truth::SiteTruth;
use crate::data::Recording;

const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(23, 190, 207),
    RGBColor(188, 189, 34),
];

fn err(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("drawing: {e}")
}

/// Renders the site to a PNG at `out`, `size` pixels.
pub fn render(
    recording: &Recording,
    geometry: &SiteGeometry,
    truth: Option<&SiteTruth>,
    out: &Path,
    size: (u32, u32),
) -> anyhow::Result<()> {
    // Extent: the movements, the zones and the field of view.
    let mut pts: Vec<P> = geometry.movements.iter().flat_map(|m| m.polyline.iter().copied()).collect();
    pts.extend(geometry.zones.iter().flat_map(|z| z.polygon.iter().copied()));
    if let Some(t) = truth {
        let (c, r) = (t.field_of_view.center, t.field_of_view.radius_m);
        pts.extend([[c[0] - r, c[1] - r], [c[0] + r, c[1] + r]]);
    }
    if pts.is_empty() {
        pts.extend(recording.tracks.iter().flat_map(|t| t.samples.iter().map(|s| [s.x_m, s.y_m])));
    }
    anyhow::ensure!(!pts.is_empty(), "nothing to draw for site {}", geometry.site_id);
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for p in &pts {
        x0 = x0.min(p[0]);
        x1 = x1.max(p[0]);
        y0 = y0.min(p[1]);
        y1 = y1.max(p[1]);
    }
    let pad = 5.0;
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let aspect = size.0 as f64 / size.1 as f64;
    let mut half_w = (x1 - x0) / 2.0 + pad;
    let mut half_h = (y1 - y0) / 2.0 + pad;
    if half_w / half_h < aspect {
        half_w = half_h * aspect;
    } else {
        half_h = half_w / aspect;
    }
    let root = BitMapBackend::new(out, size).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let mut chart = ChartBuilder::on(&root).build_cartesian_2d(cx - half_w..cx + half_w, cy - half_h..cy + half_h).map_err(err)?;
    let xy = |p: &P| (p[0], p[1]);

    let grey = RGBColor(205, 205, 205);
    for track in recording.tracks.iter().filter(|t| t.class.is_vehicle()).take(3000) {
        let line: Vec<(f64, f64)> = track.samples.iter().step_by(3).map(|s| (s.x_m, s.y_m)).collect();
        chart.draw_series(std::iter::once(PathElement::new(line, grey.stroke_width(1)))).map_err(err)?;
    }
    if let Some(t) = truth {
        let (c, r) = (t.field_of_view.center, t.field_of_view.radius_m);
        let circle: Vec<(f64, f64)> = (0..=180)
            .map(|k| {
                let a = k as f64 / 180.0 * std::f64::consts::TAU;
                (c[0] + r * a.cos(), c[1] + r * a.sin())
            })
            .collect();
        chart.draw_series(std::iter::once(PathElement::new(circle, RGBColor(90, 90, 90).stroke_width(1)))).map_err(err)?;
    }
    for zone in &geometry.zones {
        let color = if zone.kind == super::ZoneKind::Entry { RGBColor(0, 150, 0) } else { RGBColor(0, 0, 200) };
        let mut ring: Vec<(f64, f64)> = zone.polygon.iter().map(xy).collect();
        ring.push(ring[0]);
        chart.draw_series(std::iter::once(PathElement::new(ring, color.stroke_width(2)))).map_err(err)?;
    }
    let mut group_color: BTreeMap<String, RGBColor> = BTreeMap::new();
    for line in &geometry.stop_lines {
        if let Some(g) = &line.signal_group {
            let n = group_color.len();
            group_color.entry(g.clone()).or_insert(PALETTE[n % PALETTE.len()]);
        }
    }
    for m in &geometry.movements {
        let color = geometry.signal_group_of(&m.id).and_then(|g| group_color.get(g).copied()).unwrap_or(RGBColor(60, 60, 60));
        chart
            .draw_series(std::iter::once(PathElement::new(m.polyline.iter().map(xy).collect::<Vec<_>>(), color.stroke_width(3))))
            .map_err(err)?;
        // Arrowhead at the exit.
        let n = m.polyline.len();
        if n >= 2 {
            let (a, b) = (m.polyline[n.saturating_sub(3)], m.polyline[n - 1]);
            let h = path::heading(a, b);
            let l = 3.0;
            let left = [b[0] - l * (h - 0.45).cos(), b[1] - l * (h - 0.45).sin()];
            let right = [b[0] - l * (h + 0.45).cos(), b[1] - l * (h + 0.45).sin()];
            chart.draw_series(std::iter::once(Polygon::new(vec![xy(&b), xy(&left), xy(&right)], color.filled()))).map_err(err)?;
        }
    }
    if let Some(t) = truth {
        for m in &t.movements {
            let p = truth_path(m, &t.field_of_view);
            chart
                .draw_series(std::iter::once(PathElement::new(p.iter().map(xy).collect::<Vec<_>>(), BLACK.stroke_width(1))))
                .map_err(err)?;
            for sp in &m.stop_points {
                chart.draw_series(std::iter::once(Cross::new(xy(sp), 4, BLACK.stroke_width(2)))).map_err(err)?;
            }
        }
    }
    for line in &geometry.stop_lines {
        chart
            .draw_series(std::iter::once(PathElement::new(vec![xy(&line.segment[0]), xy(&line.segment[1])], RED.stroke_width(4))))
            .map_err(err)?;
        if let Some(c) = line.signal_group.as_ref().and_then(|g| group_color.get(g)) {
            let mid = [(line.segment[0][0] + line.segment[1][0]) / 2.0, (line.segment[0][1] + line.segment[1][1]) / 2.0];
            chart.draw_series(std::iter::once(Circle::new(xy(&mid), 5, c.filled()))).map_err(err)?;
        }
    }
    root.present().map_err(err)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::fixture::four_leg;
    use crate::geometry::{InduceConfig, induce};

    #[test]
    fn renders_a_png_without_fonts() {
        let fx = four_leg(3, 4.0, 2.1, [-800.0, 1200.0], (0, 1), 0);
        let g = induce(&fx.recording, &InduceConfig::default());
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("fx.png");
        render(&fx.recording, &g, Some(&fx.truth), &out, (400, 400)).unwrap();
        let bytes = std::fs::read(&out).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
    }
}
