//! A small rasterizer for the figure primitives: antialiased thick lines by distance to each
//! segment, and text from the public-domain 8x8 bitmap font of `font8x8`.

use font8x8::UnicodeFonts;

use crate::scene::{Anchor, Prim};

struct Canvas {
    w: u32,
    h: u32,
    px: Vec<u8>,
}

impl Canvas {
    fn blend(&mut self, x: i64, y: i64, c: (u8, u8, u8), a: f64) {
        if x < 0 || y < 0 || x >= self.w as i64 || y >= self.h as i64 || a <= 0.0 {
            return;
        }
        let i = ((y as u32 * self.w + x as u32) * 3) as usize;
        let a = a.min(1.0);
        for (k, v) in [c.0, c.1, c.2].into_iter().enumerate() {
            let old = f64::from(self.px[i + k]);
            self.px[i + k] = (old + (f64::from(v) - old) * a).round() as u8;
        }
    }

    fn segment(&mut self, (ax, ay): (f64, f64), (bx, by): (f64, f64), c: (u8, u8, u8), width: f64) {
        let r = width / 2.0;
        let (minx, maxx) = (
            (ax.min(bx) - r - 1.0).floor() as i64,
            (ax.max(bx) + r + 1.0).ceil() as i64,
        );
        let (miny, maxy) = (
            (ay.min(by) - r - 1.0).floor() as i64,
            (ay.max(by) + r + 1.0).ceil() as i64,
        );
        let (dx, dy) = (bx - ax, by - ay);
        let len2 = dx * dx + dy * dy;
        for y in miny.max(0)..=maxy.min(self.h as i64 - 1) {
            for x in minx.max(0)..=maxx.min(self.w as i64 - 1) {
                let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
                let t = if len2 > 0.0 {
                    (((px - ax) * dx + (py - ay) * dy) / len2).clamp(0.0, 1.0)
                } else {
                    0.0
                };
                let (qx, qy) = (ax + t * dx - px, ay + t * dy - py);
                let d = (qx * qx + qy * qy).sqrt();
                let cov = (r + 0.5 - d).clamp(0.0, 1.0);
                if cov > 0.0 {
                    self.blend(x, y, c, cov);
                }
            }
        }
    }

    fn fill(&mut self, x: f64, y: f64, w: f64, h: f64, c: (u8, u8, u8)) {
        for yy in (y.round() as i64)..((y + h).round() as i64) {
            for xx in (x.round() as i64)..((x + w).round() as i64) {
                self.blend(xx, yy, c, 1.0);
            }
        }
    }

    fn text(&mut self, x: f64, y: f64, s: &str, size: f64, anchor: Anchor, rotate: bool) {
        let scale = if size >= 14.0 { 2 } else { 1 };
        let adv = 8 * scale;
        let width = (s.chars().count() * adv) as f64;
        let start = match anchor {
            Anchor::Start => 0.0,
            Anchor::Middle => -width / 2.0,
            Anchor::End => -width,
        };
        let c = (34, 34, 34);
        for (i, ch) in s.chars().enumerate() {
            let glyph = font8x8::BASIC_FONTS
                .get(ch)
                .or_else(|| font8x8::LATIN_FONTS.get(ch))
                .unwrap_or([0; 8]);
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..8 {
                    if bits & (1 << col) == 0 {
                        continue;
                    }
                    for sy in 0..scale {
                        for sx in 0..scale {
                            let u = start + (i * adv + col * scale + sx) as f64;
                            let v = (row * scale + sy) as f64 - 7.0 * scale as f64;
                            let (px, py) = if rotate {
                                (x + v, y - u)
                            } else {
                                (x + u, y + v)
                            };
                            self.blend(px.round() as i64, py.round() as i64, c, 1.0);
                        }
                    }
                }
            }
        }
    }
}

pub(crate) fn render(prims: &[Prim], w: u32, h: u32) -> Vec<u8> {
    let mut cv = Canvas {
        w,
        h,
        px: vec![255; (w * h * 3) as usize],
    };
    for p in prims {
        match p {
            Prim::Rect {
                x,
                y,
                w,
                h,
                fill,
                stroke,
            } => {
                if let Some(c) = fill {
                    cv.fill(*x, *y, *w, *h, *c);
                }
                if let Some(c) = stroke {
                    let (x1, y1) = (x + w, y + h);
                    for (a, b) in [
                        ((*x, *y), (x1, *y)),
                        ((x1, *y), (x1, y1)),
                        ((x1, y1), (*x, y1)),
                        ((*x, y1), (*x, *y)),
                    ] {
                        cv.segment(a, b, *c, 1.0);
                    }
                }
            }
            Prim::Line {
                pts,
                color,
                width,
                dashed,
                ..
            } => {
                let mut run = 0.0;
                for s in pts.windows(2) {
                    let len = ((s[1].0 - s[0].0).powi(2) + (s[1].1 - s[0].1).powi(2)).sqrt();
                    if !*dashed || (run % 10.0) < 6.0 {
                        cv.segment(s[0], s[1], *color, *width);
                    }
                    run += len;
                }
            }
            Prim::Marks { pts, color, .. } => {
                for &(x, y) in pts {
                    cv.segment((x, y), (x, y), *color, 5.0);
                }
            }
            Prim::Text {
                x,
                y,
                s,
                size,
                anchor,
                rotate,
                ..
            } => cv.text(*x, *y, s, *size, *anchor, *rotate),
        }
    }
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, w, h);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut writer = enc.write_header().expect("in-memory PNG header");
        writer.write_image_data(&cv.px).expect("in-memory PNG data");
    }
    out
}
