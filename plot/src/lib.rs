//! Plots of capsubot results as SVG (text as `<text>`, rendered by the viewer's fonts) or PNG
//! (the same SVG rendered by resvg with an embedded DejaVu Sans: no system fonts, deterministic
//! output). One module for the CLI's `plot` command and the dashboard.
//!
//! PNG was first rasterized here with an 8x8 bitmap font (font8x8). resvg + tiny-skia were
//! chosen by measurement (docs/plots.md): +3.1 MB of stripped binary (the font is 0.74 MB of
//! it), about the same time (60 ms for the thesis figure), and a figure that reads like the
//! SVG: proportional antialiased text, dashed reference lines (the bitmap path drew them
//! solid).

pub mod figures;
mod raster;
mod scene;

pub use figures::{Labelled, database_figure, fit_figure, job_figure, thesis_figure};
pub use scene::{Figure, Panel, Series, decimate};
