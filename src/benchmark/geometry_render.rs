//! `phaseshift geometry render`: the induced movements, stop lines, zones and signal groups over
//! the raw tracks, with the truth overlay when a sidecar is present. Drawn with plotters'
//! bitmap backend; the title, the axes (metres) and the legend beside the map are written in the
//! font [`crate::util::figure`] embeds.
//!
//! Key (the legend says the same): light grey — raw vehicle tracks; thin black — truth paths
//! (usage-weighted mean of the SUMO lanes); dark grey circle — field of view; coloured thick
//! lines — induced movements, coloured by their signal group, with an arrowhead at the exit; red
//! bars — induced stop lines (coloured dot at the centre: their signal group); black crosses —
//! truth stop points; green and blue outlines — entry and exit zones.

use std::collections::BTreeMap;
use std::path::Path;

use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::geometry_check::truth_path;
use crate::benchmark::truth::SiteTruth;
use crate::data::Recording;
use crate::geometry::SiteGeometry;
use crate::geometry::path::{self, P};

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
    crate::util::figure::register()?;
    let text = crate::util::figure::text;
    // The map keeps `size`; the legend is a strip to its right.
    let legend_w = LEGEND_W.min(size.0);
    let root = BitMapBackend::new(out, (size.0 + legend_w, size.1)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let title = format!("Site {}: induced geometry over the raw tracks", geometry.site_id);
    // Drawn centred on its band (plotters' own `titled` anchors the text at its top, which cuts
    // the capitals off with this font).
    let title_px = title_size(size);
    let band = (2.2 * title_px) as u32;
    let centre = Pos::new(HPos::Center, VPos::Center);
    root.draw(&Text::new(title, (((size.0 + legend_w) / 2) as i32, (band / 2) as i32), text(title_px, BLACK).pos(centre))).map_err(err)?;
    let (_, body) = root.split_vertically(band);
    let (map, legend) = body.split_horizontally(size.0);
    let (margin, x_area, y_area) = (12u32, 56u32, 76u32);
    let (w, h) = map.dim_in_pixel();
    let plot_w = w.saturating_sub(2 * margin + y_area).max(1) as f64;
    let plot_h = h.saturating_sub(2 * margin + x_area).max(1) as f64;
    let pad = 5.0;
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let aspect = plot_w / plot_h;
    let mut half_w = (x1 - x0) / 2.0 + pad;
    let mut half_h = (y1 - y0) / 2.0 + pad;
    if half_w / half_h < aspect {
        half_w = half_h * aspect;
    } else {
        half_h = half_w / aspect;
    }
    let mut chart = ChartBuilder::on(&map)
        .margin(margin)
        .x_label_area_size(x_area)
        .y_label_area_size(y_area)
        .build_cartesian_2d(cx - half_w..cx + half_w, cy - half_h..cy + half_h)
        .map_err(err)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc("x (m)")
        .y_desc("y (m)")
        .label_style(text(15.0, BLACK))
        .axis_desc_style(text(17.0, BLACK))
        .x_label_formatter(&|v| format!("{v:.0}"))
        .y_label_formatter(&|v| format!("{v:.0}"))
        .draw()
        .map_err(err)?;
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
        let color = if zone.kind == crate::geometry::ZoneKind::Entry { RGBColor(0, 150, 0) } else { RGBColor(0, 0, 200) };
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
        let color = geometry.signal_group_of(&m.id).and_then(|g| group_color.get(g).copied()).unwrap_or(UNGROUPED);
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
    let ungrouped = geometry.movements.iter().any(|m| geometry.signal_group_of(&m.id).and_then(|g| group_color.get(g)).is_none());
    draw_legend(&legend, truth.is_some(), &group_color, ungrouped)?;
    root.present().map_err(err)?;
    Ok(())
}

/// Width of the legend strip, pixels.
const LEGEND_W: u32 = 360;
/// Colour of a movement with no signal group.
const UNGROUPED: RGBColor = RGBColor(60, 60, 60);

fn title_size(size: (u32, u32)) -> f64 {
    (size.0.min(size.1) as f64 / 50.0).clamp(14.0, 28.0)
}

/// What a legend entry shows beside its words.
enum Swatch {
    Line(RGBColor, u32),
    Arrow(RGBColor),
    StopLine,
    Outline(RGBColor),
    Cross,
}

/// The legend: one entry per kind of mark drawn (the truth's only with a truth overlay), then
/// the colour of each signal group.
fn draw_legend<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    truth: bool,
    groups: &BTreeMap<String, RGBColor>,
    ungrouped: bool,
) -> anyhow::Result<()> {
    let text = |size: f64| crate::util::figure::text(size, BLACK).pos(Pos::new(HPos::Left, VPos::Center));
    let mut entries: Vec<(Swatch, String)> = vec![
        (Swatch::Line(RGBColor(205, 205, 205), 2), "raw vehicle tracks".into()),
        (Swatch::Arrow(PALETTE[0]), "induced movement (arrow: exit)".into()),
        (Swatch::StopLine, "induced stop line (dot: its group)".into()),
        (Swatch::Outline(RGBColor(0, 150, 0)), "entry zone".into()),
        (Swatch::Outline(RGBColor(0, 0, 200)), "exit zone".into()),
    ];
    if truth {
        entries.push((Swatch::Line(BLACK, 1), "truth lane path".into()));
        entries.push((Swatch::Cross, "truth stop point".into()));
        entries.push((Swatch::Line(RGBColor(90, 90, 90), 1), "field of view".into()));
    }
    let (x, dx, line_h) = (14i32, 54i32, 30i32);
    let mut y = 40i32;
    area.draw(&Text::new("Legend", (x, y), text(19.0))).map_err(err)?;
    y += line_h + 4;
    let put = |swatch: &Swatch, label: &str, y: i32| -> anyhow::Result<()> {
        let (a, b) = ((x, y), (x + dx - 12, y));
        match *swatch {
            Swatch::Line(c, w) => area.draw(&PathElement::new(vec![a, b], c.stroke_width(w))).map_err(err)?,
            Swatch::Arrow(c) => {
                area.draw(&PathElement::new(vec![a, (b.0 - 6, y)], c.stroke_width(3))).map_err(err)?;
                area.draw(&Polygon::new(vec![(b.0 + 2, y), (b.0 - 10, y - 6), (b.0 - 10, y + 6)], c.filled())).map_err(err)?;
            }
            Swatch::StopLine => {
                area.draw(&PathElement::new(vec![a, b], RED.stroke_width(4))).map_err(err)?;
                area.draw(&Circle::new(((a.0 + b.0) / 2, y), 5, PALETTE[0].filled())).map_err(err)?;
            }
            Swatch::Outline(c) => area.draw(&Rectangle::new([(x, y - 9), (x + dx - 12, y + 9)], c.stroke_width(2))).map_err(err)?,
            Swatch::Cross => area.draw(&Cross::new(((a.0 + b.0) / 2, y), 5, BLACK.stroke_width(2))).map_err(err)?,
        }
        area.draw(&Text::new(label.to_string(), (x + dx, y), text(16.0))).map_err(err)?;
        Ok(())
    };
    for (swatch, label) in &entries {
        put(swatch, label, y)?;
        y += line_h;
    }
    if groups.is_empty() && !ungrouped {
        return Ok(());
    }
    y += 12;
    area.draw(&Text::new("Movement colour: signal group", (x, y), text(17.0))).map_err(err)?;
    y += line_h;
    let mut named: Vec<(&String, &RGBColor)> = groups.iter().collect();
    // Numbered groups in numeric order (2 before 10), named ones after them.
    named.sort_by_key(|(g, _)| (g.parse::<u64>().map_err(|_| ()), g.len(), g.to_string()));
    let mut swatches: Vec<(RGBColor, String)> = named.into_iter().map(|(g, c)| (*c, format!("group {g}"))).collect();
    if ungrouped {
        swatches.push((UNGROUPED, "no signal group".into()));
    }
    for (c, label) in swatches {
        put(&Swatch::Line(c, 4), &label, y)?;
        y += line_h;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::benchmark::fixture::four_leg;
    use crate::geometry::{InduceConfig, induce};

    #[test]
    fn renders_a_png_with_a_title_axes_and_a_legend() {
        let fx = four_leg(3, 4.0, 2.1, [-800.0, 1200.0], (0, 1), 0);
        let g = induce(&fx.recording, &InduceConfig::default());
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("fx.png");
        render(&fx.recording, &g, Some(&fx.truth), &out, (400, 400)).unwrap();
        let img = image::open(&out).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (400 + LEGEND_W, 400), "the legend is a strip beside the map");
        let dark = |x0: u32, x1: u32, y0: u32, y1: u32| {
            (x0..x1).flat_map(|x| (y0..y1).map(move |y| (x, y))).filter(|&(x, y)| img.get_pixel(x, y).0.iter().all(|&c| c < 100)).count()
        };
        // The title band above the map, the legend strip, and the y-axis's tick labels and title.
        assert!(dark(0, 400 + LEGEND_W, 0, 24) > 100, "no title");
        assert!(dark(400, 400 + LEGEND_W, 24, 400) > 500, "no legend");
        assert!(dark(0, 60, 24, 340) > 100, "no y-axis labels");
    }
}
