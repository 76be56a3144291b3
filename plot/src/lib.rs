//! Plots of capsubot results as SVG (text as `<text>`, rendered by the viewer's fonts) or PNG
//! (rasterized here, text from an embedded 8x8 bitmap font): no font library, no system fonts,
//! deterministic output. One module for the CLI's `plot` command and the dashboard.
//!
//! plotters was the first choice; its text layout needs a font backend (font-kit and the
//! system's fontconfig, or an embedded TrueType file), which this project avoids.

pub mod figures;
mod png_backend;
mod scene;

pub use figures::{Labelled, database_figure, job_figure, thesis_figure};
pub use scene::{Figure, Panel, Series, decimate};
