//! Figures of line-plot panels, laid out into drawing primitives, written as SVG or PNG.

use std::fmt::Write;

/// Okabe-Ito colours: distinguishable with the common colour-vision deficiencies.
pub const PALETTE: [(u8, u8, u8); 7] = [
    (0, 114, 178),
    (213, 94, 0),
    (0, 158, 115),
    (204, 121, 167),
    (230, 159, 0),
    (86, 180, 233),
    (0, 0, 0),
];

/// One line of a panel.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// Legend text.
    pub label: String,
    /// Machine-readable name, written as `data-series` in SVG (e.g. `capsule_position`).
    pub key: String,
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    /// Palette index.
    pub color: usize,
    pub dashed: bool,
    /// Draw markers instead of a line (scatter).
    pub points: bool,
}

/// One set of axes.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Panel {
    pub title: String,
    /// Axis labels with units, e.g. "t [s]".
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
    /// Horizontal reference lines (value, label), e.g. end stops.
    pub hlines: Vec<(f64, String)>,
}

/// A grid of panels, filled row by row.
#[derive(Debug, Clone, PartialEq)]
pub struct Figure {
    pub title: String,
    pub columns: usize,
    /// Size of one panel [px].
    pub panel_width: f64,
    pub panel_height: f64,
    pub panels: Vec<Panel>,
}

/// Most points a series keeps for display (storage keeps all).
pub const MAX_POINTS: usize = 2000;

/// Min-max decimation: per bucket keep the first, smallest and largest point, so peaks survive.
pub fn decimate(x: &[f64], y: &[f64], max_points: usize) -> (Vec<f64>, Vec<f64>) {
    let n = x.len().min(y.len());
    if n <= max_points || max_points < 4 {
        return (x[..n].to_vec(), y[..n].to_vec());
    }
    let buckets = max_points / 3;
    let (mut xo, mut yo) = (
        Vec::with_capacity(max_points),
        Vec::with_capacity(max_points),
    );
    for b in 0..buckets {
        let (lo, hi) = (
            b * n / buckets,
            ((b + 1) * n / buckets).max(b * n / buckets + 1),
        );
        let mut idx = vec![lo];
        let (mut imin, mut imax) = (lo, lo);
        for i in lo..hi {
            if y[i] < y[imin] {
                imin = i;
            }
            if y[i] > y[imax] {
                imax = i;
            }
        }
        idx.extend([imin, imax]);
        idx.sort_unstable();
        idx.dedup();
        for i in idx {
            xo.push(x[i]);
            yo.push(y[i]);
        }
    }
    xo.push(x[n - 1]);
    yo.push(y[n - 1]);
    (xo, yo)
}

/// "Nice" tick values (1, 2, 5 times a power of ten) covering [lo, hi].
pub fn ticks(lo: f64, hi: f64, target: usize) -> Vec<f64> {
    let span = hi - lo;
    if span.is_nan() || span <= 0.0 || !span.is_finite() {
        return vec![lo];
    }
    let raw = span / target.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| span / s <= target as f64 + 0.5)
        .unwrap_or(10.0 * mag);
    let first = (lo / step).ceil();
    (0..)
        .map(|i| (first + i as f64) * step)
        .take_while(|v| *v <= hi + step * 1e-9)
        .map(|v| if v.abs() < step * 1e-9 { 0.0 } else { v })
        .collect()
}

fn fmt_tick(v: f64, step: f64) -> String {
    let decimals = if step >= 1.0 {
        0
    } else {
        (-step.log10().floor()) as usize
    };
    let s = format!("{v:.decimals$}");
    if s == "-0" { "0".into() } else { s }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Anchor {
    Start,
    Middle,
    End,
}

#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Prim {
    Line {
        pts: Vec<(f64, f64)>,
        color: (u8, u8, u8),
        width: f64,
        dashed: bool,
        key: Option<String>,
        label: Option<String>,
    },
    Marks {
        pts: Vec<(f64, f64)>,
        color: (u8, u8, u8),
        key: Option<String>,
    },
    Rect {
        x: f64,
        y: f64,
        w: f64,
        h: f64,
        fill: Option<(u8, u8, u8)>,
        stroke: Option<(u8, u8, u8)>,
    },
    Text {
        x: f64,
        y: f64,
        s: String,
        size: f64,
        anchor: Anchor,
        rotate: bool,
        bold: bool,
    },
}

const GRID: (u8, u8, u8) = (225, 225, 225);
const AXIS: (u8, u8, u8) = (60, 60, 60);
const REF: (u8, u8, u8) = (150, 150, 150);

impl Figure {
    pub fn new(title: impl Into<String>, columns: usize) -> Figure {
        Figure {
            title: title.into(),
            columns: columns.max(1),
            panel_width: 560.0,
            panel_height: 300.0,
            panels: Vec::new(),
        }
    }

    pub fn size(&self) -> (f64, f64) {
        let rows = self.panels.len().div_ceil(self.columns).max(1);
        (
            self.columns as f64 * self.panel_width,
            40.0 + rows as f64 * self.panel_height,
        )
    }

    pub(crate) fn layout(&self) -> Vec<Prim> {
        let (w, h) = self.size();
        let mut out = vec![Prim::Rect {
            x: 0.0,
            y: 0.0,
            w,
            h,
            fill: Some((255, 255, 255)),
            stroke: None,
        }];
        out.push(Prim::Text {
            x: w / 2.0,
            y: 26.0,
            s: self.title.clone(),
            size: 18.0,
            anchor: Anchor::Middle,
            rotate: false,
            bold: true,
        });
        for (i, p) in self.panels.iter().enumerate() {
            let (col, row) = (i % self.columns, i / self.columns);
            let ox = col as f64 * self.panel_width;
            let oy = 40.0 + row as f64 * self.panel_height;
            layout_panel(p, ox, oy, self.panel_width, self.panel_height, &mut out);
        }
        out
    }

    /// The figure as a standalone SVG document.
    pub fn to_svg(&self) -> String {
        let (w, h) = self.size();
        let mut s = String::new();
        let _ = write!(
            s,
            "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" viewBox=\"0 0 {w} {h}\" \
             font-family=\"DejaVu Sans, Helvetica, Arial, sans-serif\" role=\"img\" aria-label=\"{}\">\n<title>{}</title>\n",
            esc(&self.title),
            esc(&self.title)
        );
        for p in self.layout() {
            match p {
                Prim::Rect {
                    x,
                    y,
                    w,
                    h,
                    fill,
                    stroke,
                } => {
                    let _ = writeln!(
                        s,
                        "<rect x=\"{x:.1}\" y=\"{y:.1}\" width=\"{w:.1}\" height=\"{h:.1}\" fill=\"{}\" stroke=\"{}\"/>",
                        fill.map_or("none".into(), rgb),
                        stroke.map_or("none".into(), rgb)
                    );
                }
                Prim::Line {
                    pts,
                    color,
                    width,
                    dashed,
                    key,
                    label,
                } => {
                    let mut d = String::with_capacity(pts.len() * 14);
                    for (i, (x, y)) in pts.iter().enumerate() {
                        let _ = write!(d, "{}{x:.2},{y:.2}", if i == 0 { "M" } else { " L" });
                    }
                    let attrs = match (&key, &label) {
                        (Some(k), Some(l)) => format!(
                            " data-series=\"{}\" data-label=\"{}\" data-points=\"{}\"",
                            esc(k),
                            esc(l),
                            pts.len()
                        ),
                        _ => String::new(),
                    };
                    let _ = writeln!(
                        s,
                        "<path d=\"{d}\" fill=\"none\" stroke=\"{}\" stroke-width=\"{width}\"{}{attrs} stroke-linejoin=\"round\"/>",
                        rgb(color),
                        if dashed {
                            " stroke-dasharray=\"6 4\""
                        } else {
                            ""
                        }
                    );
                }
                Prim::Marks { pts, color, key } => {
                    let _ = writeln!(
                        s,
                        "<g fill=\"{}\"{}>",
                        rgb(color),
                        key.map_or(String::new(), |k| format!(
                            " data-series=\"{}\" data-points=\"{}\"",
                            esc(&k),
                            pts.len()
                        ))
                    );
                    for (x, y) in pts {
                        let _ = writeln!(s, "<circle cx=\"{x:.2}\" cy=\"{y:.2}\" r=\"2.5\"/>");
                    }
                    s.push_str("</g>\n");
                }
                Prim::Text {
                    x,
                    y,
                    s: t,
                    size,
                    anchor,
                    rotate,
                    bold,
                } => {
                    let a = match anchor {
                        Anchor::Start => "start",
                        Anchor::Middle => "middle",
                        Anchor::End => "end",
                    };
                    let tr = if rotate {
                        format!(" transform=\"rotate(-90 {x:.1} {y:.1})\"")
                    } else {
                        String::new()
                    };
                    let _ = writeln!(
                        s,
                        "<text x=\"{x:.1}\" y=\"{y:.1}\" font-size=\"{size}\" text-anchor=\"{a}\" fill=\"#222\"{}{tr}>{}</text>",
                        if bold { " font-weight=\"bold\"" } else { "" },
                        esc(&t)
                    );
                }
            }
        }
        s.push_str("</svg>\n");
        s
    }

    /// The figure as a PNG image: its SVG, rendered.
    pub fn to_png(&self) -> Result<Vec<u8>, String> {
        crate::raster::svg_to_png(&self.to_svg())
    }
}

fn rgb(c: (u8, u8, u8)) -> String {
    format!("#{:02x}{:02x}{:02x}", c.0, c.1, c.2)
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// Rows the wrapped legend takes at the given width.
fn legend_rows(p: &Panel, width: f64) -> usize {
    let mut rows = usize::from(!p.series.is_empty());
    let mut x = 0.0;
    for s in &p.series {
        let item = 30.0 + 8.0 * s.label.chars().count() as f64;
        if x + item > width && x > 0.0 {
            rows += 1;
            x = 0.0;
        }
        x += item + 12.0;
    }
    rows
}

fn layout_panel(p: &Panel, ox: f64, oy: f64, pw: f64, ph: f64, out: &mut Vec<Prim>) {
    let legend_rows = legend_rows(p, pw - 88.0);
    let (left, right, top, bottom) = (72.0, 16.0, 30.0 + 14.0 * legend_rows as f64 + 6.0, 46.0);
    let (x0, y0, w, h) = (ox + left, oy + top, pw - left - right, ph - top - bottom);
    out.push(Prim::Text {
        x: ox + pw / 2.0,
        y: oy + 18.0,
        s: p.title.clone(),
        size: 14.0,
        anchor: Anchor::Middle,
        rotate: false,
        bold: true,
    });
    let mut xs = (f64::INFINITY, f64::NEG_INFINITY);
    let mut ys = (f64::INFINITY, f64::NEG_INFINITY);
    for s in &p.series {
        for (&x, &y) in s.x.iter().zip(&s.y) {
            if x.is_finite() && y.is_finite() {
                xs = (xs.0.min(x), xs.1.max(x));
                ys = (ys.0.min(y), ys.1.max(y));
            }
        }
    }
    for (v, _) in &p.hlines {
        ys = (ys.0.min(*v), ys.1.max(*v));
    }
    if !xs.0.is_finite() {
        xs = (0.0, 1.0);
        ys = (0.0, 1.0);
    }
    if xs.1 <= xs.0 {
        xs = (xs.0 - 0.5, xs.0 + 0.5);
    }
    if ys.1 <= ys.0 {
        let d = if ys.0 == 0.0 { 1.0 } else { ys.0.abs() * 0.1 };
        ys = (ys.0 - d, ys.1 + d);
    }
    let pad = 0.05 * (ys.1 - ys.0);
    ys = (ys.0 - pad, ys.1 + pad);
    let sx = |x: f64| x0 + (x - xs.0) / (xs.1 - xs.0) * w;
    let sy = |y: f64| y0 + h - (y - ys.0) / (ys.1 - ys.0) * h;
    let xt = ticks(xs.0, xs.1, 6);
    let yt = ticks(ys.0, ys.1, 5);
    let step = |t: &[f64]| if t.len() > 1 { t[1] - t[0] } else { 1.0 };
    for &t in &xt {
        out.push(Prim::Line {
            pts: vec![(sx(t), y0), (sx(t), y0 + h)],
            color: GRID,
            width: 1.0,
            dashed: false,
            key: None,
            label: None,
        });
        out.push(Prim::Text {
            x: sx(t),
            y: y0 + h + 16.0,
            s: fmt_tick(t, step(&xt)),
            size: 11.0,
            anchor: Anchor::Middle,
            rotate: false,
            bold: false,
        });
    }
    for &t in &yt {
        out.push(Prim::Line {
            pts: vec![(x0, sy(t)), (x0 + w, sy(t))],
            color: GRID,
            width: 1.0,
            dashed: false,
            key: None,
            label: None,
        });
        out.push(Prim::Text {
            x: x0 - 6.0,
            y: sy(t) + 4.0,
            s: fmt_tick(t, step(&yt)),
            size: 11.0,
            anchor: Anchor::End,
            rotate: false,
            bold: false,
        });
    }
    // Reference lines come in pairs (+k/-k, end stops, force limits): pairs alternate between
    // the left and the right end so that close lines do not write over each other's labels,
    // and a label sits outside its line (above the upper, below the lower).
    for (i, (v, label)) in p.hlines.iter().enumerate() {
        out.push(Prim::Line {
            pts: vec![(x0, sy(*v)), (x0 + w, sy(*v))],
            color: REF,
            width: 1.0,
            dashed: true,
            key: None,
            label: None,
        });
        let left = (i / 2) % 2 == 0;
        let upper = *v >= 0.5 * (ys.0 + ys.1);
        out.push(Prim::Text {
            x: if left { x0 + 4.0 } else { x0 + w - 4.0 },
            y: if upper { sy(*v) - 3.0 } else { sy(*v) + 11.0 },
            s: label.clone(),
            size: 10.0,
            anchor: if left { Anchor::Start } else { Anchor::End },
            rotate: false,
            bold: false,
        });
    }
    for s in &p.series {
        let color = PALETTE[s.color % PALETTE.len()];
        let (dx, dy) = decimate(&s.x, &s.y, MAX_POINTS);
        let pts: Vec<(f64, f64)> = dx
            .iter()
            .zip(&dy)
            .filter(|(x, y)| x.is_finite() && y.is_finite())
            .map(|(x, y)| (sx(*x), sy(*y)))
            .collect();
        if s.points {
            out.push(Prim::Marks {
                pts,
                color,
                key: Some(s.key.clone()),
            });
        } else {
            out.push(Prim::Line {
                pts,
                color,
                width: 1.6,
                dashed: s.dashed,
                key: Some(s.key.clone()),
                label: Some(s.label.clone()),
            });
        }
    }
    out.push(Prim::Rect {
        x: x0,
        y: y0,
        w,
        h,
        fill: None,
        stroke: Some(AXIS),
    });
    out.push(Prim::Text {
        x: x0 + w / 2.0,
        y: oy + ph - 8.0,
        s: p.x_label.clone(),
        size: 12.0,
        anchor: Anchor::Middle,
        rotate: false,
        bold: false,
    });
    out.push(Prim::Text {
        x: ox + 16.0,
        y: y0 + h / 2.0,
        s: p.y_label.clone(),
        size: 12.0,
        anchor: Anchor::Middle,
        rotate: true,
        bold: false,
    });
    // Legend above the axes (never over the data), wrapped into rows.
    let mut lx = x0;
    let mut ly = oy + 36.0;
    for s in &p.series {
        let color = PALETTE[s.color % PALETTE.len()];
        let item = 30.0 + 8.0 * s.label.chars().count() as f64;
        if lx + item > x0 + w && lx > x0 {
            lx = x0;
            ly += 14.0;
        }
        if s.points {
            out.push(Prim::Marks {
                pts: vec![(lx + 10.0, ly - 4.0)],
                color,
                key: None,
            });
        } else {
            out.push(Prim::Line {
                pts: vec![(lx, ly - 4.0), (lx + 20.0, ly - 4.0)],
                color,
                width: 2.0,
                dashed: s.dashed,
                key: None,
                label: None,
            });
        }
        out.push(Prim::Text {
            x: lx + 25.0,
            y: ly,
            s: s.label.clone(),
            size: 11.0,
            anchor: Anchor::Start,
            rotate: false,
            bold: false,
        });
        lx += item + 12.0;
    }
}
