//! PNG: the figure's own SVG, rendered by resvg (tiny-skia) with one embedded font, DejaVu
//! Sans (its license in plot/fonts/): the same picture as the SVG, antialiased, with real
//! text, identical on every machine (no system fonts are read).

use std::sync::{Arc, LazyLock};

use resvg::{tiny_skia, usvg};

static FONT: &[u8] = include_bytes!("../fonts/DejaVuSans.ttf");

static OPTIONS: LazyLock<usvg::Options<'static>> = LazyLock::new(|| {
    let mut fonts = usvg::fontdb::Database::new();
    fonts.load_font_data(FONT.to_vec());
    fonts.set_sans_serif_family("DejaVu Sans");
    usvg::Options {
        fontdb: Arc::new(fonts),
        font_family: "DejaVu Sans".into(),
        ..Default::default()
    }
});

/// An SVG document (as `Figure::to_svg` writes it) as PNG bytes, on a white background.
pub fn svg_to_png(svg: &str) -> Result<Vec<u8>, String> {
    let tree = usvg::Tree::from_str(svg, &OPTIONS).map_err(|e| format!("svg: {e}"))?;
    let size = tree.size().to_int_size();
    let mut pixmap = tiny_skia::Pixmap::new(size.width(), size.height())
        .ok_or_else(|| format!("empty figure {} x {}", size.width(), size.height()))?;
    pixmap.fill(tiny_skia::Color::WHITE);
    resvg::render(&tree, tiny_skia::Transform::default(), &mut pixmap.as_mut());
    pixmap.encode_png().map_err(|e| format!("png: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decode(png: &[u8]) -> tiny_skia::Pixmap {
        tiny_skia::Pixmap::decode_png(png).unwrap()
    }

    fn ink(p: &tiny_skia::Pixmap) -> usize {
        p.pixels()
            .iter()
            .filter(|c| c.red() < 128 && c.green() < 128 && c.blue() < 128)
            .count()
    }

    /// Text is drawn with the embedded font (a document of text alone is not blank), where
    /// the SVG puts it, and the same document gives the same bytes.
    #[test]
    fn text_is_rendered_with_the_embedded_font() {
        let svg = "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"200\" height=\"40\" \
                   font-family=\"DejaVu Sans, Helvetica, Arial, sans-serif\">\
                   <text x=\"10\" y=\"30\" font-size=\"24\">x_M [mm]</text></svg>";
        let png = svg_to_png(svg).unwrap();
        let p = decode(&png);
        assert_eq!((p.width(), p.height()), (200, 40));
        assert!(ink(&p) > 100, "{} dark pixels", ink(&p));
        let left_of_text = (0..40)
            .flat_map(|y| (0..8).map(move |x| (x, y)))
            .all(|(x, y)| p.pixel(x, y).unwrap().red() == 255);
        assert!(left_of_text, "ink left of x = 10");
        assert_eq!(svg_to_png(svg).unwrap(), png, "deterministic");
    }

    #[test]
    fn a_bad_document_is_an_error() {
        assert!(svg_to_png("<svg").is_err());
    }
}
