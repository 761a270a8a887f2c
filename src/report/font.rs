//! The figure font: DejaVu Sans embedded in the binary and registered with plotters' ab_glyph
//! text backend, so figures render on a machine without fontconfig or system fonts.

use plotters::style::FontStyle;
use std::sync::OnceLock;

/// DejaVu Sans 2.37 (Bitstream Vera license, see `assets/fonts/LICENSE-DejaVu.txt`).
static DEJAVU_SANS: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");

/// Font family name the figures use.
pub const FAMILY: &str = "sans-serif";

/// Registers the embedded font once per process (every style falls back to it). Returns false if
/// the embedded bytes are not a font (a broken build), in which case text cannot be drawn.
pub fn ensure_registered() -> bool {
    static DONE: OnceLock<bool> = OnceLock::new();
    *DONE.get_or_init(|| {
        [FontStyle::Normal, FontStyle::Bold]
            .into_iter()
            .all(|s| plotters::style::register_font(FAMILY, s, DEJAVU_SANS).is_ok())
    })
}

#[cfg(test)]
mod tests {
    #[test]
    fn embedded_font_registers() {
        assert!(super::ensure_registered());
    }
}
