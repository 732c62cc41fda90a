//! Text on the figures (the experiment's heatmap, the geometry pictures): DejaVu Sans, embedded
//! in the binary and registered with plotters' `ab_glyph` font table, so a picture has its title,
//! labels and values on any machine, with no system font and nothing fetched at build time. The
//! font file and its licence (Bitstream Vera, with the DejaVu changes in the public domain) are
//! in `assets/fonts/`.

use std::sync::OnceLock;

use plotters::style::{FontStyle, IntoFont, RGBColor, TextStyle, register_font};

/// DejaVu Sans 2.37 (Debian's `fonts-dejavu-core`).
static DEJAVU_SANS: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");

/// The family the font is registered under: plotters' `FontFamily::SansSerif`.
pub const FAMILY: &str = "sans-serif";

/// Registers the embedded font (once per process); every drawing function that writes text calls
/// this first. Bold and italic requests fall back to the one regular face.
pub fn register() -> anyhow::Result<()> {
    static LOADED: OnceLock<bool> = OnceLock::new();
    let loaded = *LOADED.get_or_init(|| register_font(FAMILY, FontStyle::Normal, DEJAVU_SANS).is_ok());
    anyhow::ensure!(loaded, "the embedded font (assets/fonts/DejaVuSans.ttf) is not a font plotters can read");
    Ok(())
}

/// Text of `size` pixels in `color`, in the embedded font.
pub fn text(size: f64, color: RGBColor) -> TextStyle<'static> {
    (FAMILY, size).into_font().color(&color)
}

#[cfg(test)]
mod tests {
    use super::*;
    use plotters::prelude::*;

    #[test]
    fn the_embedded_font_draws_glyphs() {
        register().unwrap();
        let (w, h) = (120u32, 40u32);
        let mut buf = vec![255u8; (w * h * 3) as usize];
        {
            let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
            root.draw(&Text::new("Ag 10 %", (4, 8), text(20.0, BLACK))).unwrap();
            root.present().unwrap();
        }
        let inked = buf.chunks(3).filter(|p| p[0] < 128).count();
        assert!(inked > 40, "only {inked} dark pixels: the text was not drawn");
    }
}
