//! The relative-to-Local heatmap figure (PNG) with its title, axis titles and colour scale.

use std::path::Path;

use plotters::prelude::*;

use super::Report;

impl Report {
    /// Draws the relative-to-Local heatmap of Zero-Shot, Fine-Tuned and Pooled to `path`: one
    /// panel per method (rows: minADE then minFDE at each horizon; columns: sites), each cell
    /// coloured by `method / Local − 1` and labelled with it in per cent, with a title, axis
    /// titles and a colour scale.
    pub fn draw_heatmap(&self, path: &Path) -> anyhow::Result<()> {
        use plotters::style::text_anchor::{HPos, Pos, VPos};
        crate::util::figure::register()?;
        let err = |e: &dyn std::fmt::Display| anyhow::anyhow!("drawing the heatmap: {e}");
        let text = crate::util::figure::text;
        let at = |h, v| Pos::new(h, v);
        let sites = self.sites();
        let horizons = self.horizons();
        let rows: Vec<(usize, f64)> = [0usize, 1].iter().flat_map(|&m| horizons.iter().map(move |&h| (m, h))).collect();
        let (cell_w, cell_h) = (86i32, 30i32);
        let (left, right, title_h, heading_h, ticks_h, gap, axis_h) = (150i32, 150i32, 74i32, 30i32, 24i32, 12i32, 34i32);
        let grid_w = sites.len().max(1) as i32 * cell_w;
        let panel_h = heading_h + rows.len() as i32 * cell_h + ticks_h + gap;
        let panels = [("zero_shot", "Zero-Shot"), ("fine_tuned", "Fine-Tuned"), ("pooled", "Pooled")];
        let width = left + grid_w + right;
        let height = title_h + panels.len() as i32 * panel_h + axis_h;
        let root = BitMapBackend::new(path, (width as u32, height as u32)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(&e))?;
        let dark = RGBColor(40, 40, 40);
        let put = |s: &str, xy: (i32, i32), style: TextStyle<'static>| root.draw(&Text::new(s.to_string(), xy, style));
        put("Error relative to Local (test split)", (width / 2, 18), text(22.0, BLACK).pos(at(HPos::Center, VPos::Center)))
            .map_err(|e| err(&e))?;
        put(
            "each cell: method's error / Local's − 1; blue: lower error than Local (better), red: higher",
            (width / 2, 46),
            text(14.0, dark).pos(at(HPos::Center, VPos::Center)),
        )
        .map_err(|e| err(&e))?;
        let mut grid_top = None;
        let mut grid_bottom = 0;
        for (p, (method, name)) in panels.iter().enumerate() {
            let top = title_h + p as i32 * panel_h;
            put(name, (left, top + heading_h / 2), text(17.0, BLACK).pos(at(HPos::Left, VPos::Center))).map_err(|e| err(&e))?;
            let rows_top = top + heading_h;
            grid_top.get_or_insert(rows_top);
            for (ri, &(metric, h)) in rows.iter().enumerate() {
                let y0 = rows_top + ri as i32 * cell_h;
                let label = format!("{} {h} s", if metric == 0 { "minADE" } else { "minFDE" });
                put(&label, (left - 10, y0 + cell_h / 2), text(14.0, dark).pos(at(HPos::Right, VPos::Center))).map_err(|e| err(&e))?;
                for (ci, site) in sites.iter().enumerate() {
                    let value = match (self.cell(site, method, h), self.cell(site, "local", h)) {
                        (Some(a), Some(l)) => {
                            let (x, y) = if metric == 0 { (a.min_ade, l.min_ade) } else { (a.min_fde, l.min_fde) };
                            Some(x / y - 1.0)
                        }
                        _ => None,
                    };
                    let (fill, ink, label) = match value {
                        None => (RGBColor(200, 200, 200), dark, "–".to_string()),
                        Some(v) => (diverging(v), if (v / 0.5).abs() > 0.55 { WHITE } else { BLACK }, percent(v)),
                    };
                    let x0 = left + ci as i32 * cell_w;
                    root.draw(&Rectangle::new([(x0, y0), (x0 + cell_w - 2, y0 + cell_h - 2)], fill.filled())).map_err(|e| err(&e))?;
                    put(&label, (x0 + cell_w / 2 - 1, y0 + cell_h / 2 - 1), text(14.0, ink).pos(at(HPos::Center, VPos::Center)))
                        .map_err(|e| err(&e))?;
                }
            }
            let ticks_y = rows_top + rows.len() as i32 * cell_h + ticks_h / 2;
            grid_bottom = rows_top + rows.len() as i32 * cell_h;
            for (ci, site) in sites.iter().enumerate() {
                put(site, (left + ci as i32 * cell_w + cell_w / 2 - 1, ticks_y), text(14.0, dark).pos(at(HPos::Center, VPos::Center)))
                    .map_err(|e| err(&e))?;
            }
        }
        // Axis titles.
        put("site", (left + grid_w / 2, height - axis_h / 2), text(16.0, BLACK).pos(at(HPos::Center, VPos::Center)))
            .map_err(|e| err(&e))?;
        let grid_top = grid_top.unwrap_or(title_h);
        put(
            "metric and horizon",
            (22, (grid_top + grid_bottom) / 2),
            text(16.0, BLACK).transform(FontTransform::Rotate270).pos(at(HPos::Center, VPos::Center)),
        )
        .map_err(|e| err(&e))?;
        // The colour scale: +50 % at the top to −50 % at the bottom, saturating beyond.
        let bar_x = left + grid_w + 28;
        let (bar_top, bar_bottom) = (grid_top + 24, grid_bottom);
        put("vs Local", (bar_x + 11, grid_top + 8), text(14.0, BLACK).pos(at(HPos::Center, VPos::Center))).map_err(|e| err(&e))?;
        let span = (bar_bottom - bar_top).max(1);
        for y in bar_top..=bar_bottom {
            let v = 0.5 - (y - bar_top) as f64 / span as f64;
            root.draw(&PathElement::new(vec![(bar_x, y), (bar_x + 22, y)], diverging(v))).map_err(|e| err(&e))?;
        }
        root.draw(&Rectangle::new([(bar_x, bar_top), (bar_x + 22, bar_bottom)], dark.stroke_width(1))).map_err(|e| err(&e))?;
        for (v, label) in [(0.5, "≥ +50 %"), (0.25, "+25 %"), (0.0, "0 %"), (-0.25, "−25 %"), (-0.5, "≤ −50 %")] {
            let y = bar_top + ((0.5 - v) * span as f64).round() as i32;
            root.draw(&PathElement::new(vec![(bar_x + 22, y), (bar_x + 28, y)], dark)).map_err(|e| err(&e))?;
            put(label, (bar_x + 32, y), text(14.0, dark).pos(at(HPos::Left, VPos::Center))).map_err(|e| err(&e))?;
        }
        root.present().map_err(|e| err(&e))?;
        Ok(())
    }
}

/// A relative change as a signed whole per cent: `−36 %`, `+4 %`, `0 %`.
fn percent(v: f64) -> String {
    let p = (v * 100.0).round();
    if p == 0.0 { "0 %".into() } else { format!("{p:+.0} %").replace('-', "−") }
}

/// Blue for a negative relative change (better than Local), red for positive; saturating at ±50 %.
fn diverging(v: f64) -> RGBColor {
    let t = (v / 0.5).clamp(-1.0, 1.0);
    let fade = |c: f64| (255.0 - (255.0 - c) * t.abs()) as u8;
    if t < 0.0 { RGBColor(fade(33.0), fade(102.0), fade(172.0)) } else { RGBColor(fade(178.0), fade(24.0), fade(43.0)) }
}
