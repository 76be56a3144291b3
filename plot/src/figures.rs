//! The figures capsubot draws: the thesis's Figs 5.1-5.6, a job's full set, a database, a
//! fit.

use capsubot_sim::database::Database;
use capsubot_sim::fit::Fitted;
use capsubot_sim::{JobSpec, SimResult};

use crate::scene::{Figure, Panel, Series};

/// A result with the label it gets in legends, and its spec when known (for limits).
#[derive(Debug, Clone, Copy)]
pub struct Labelled<'a> {
    pub label: &'a str,
    pub result: &'a SimResult,
    pub spec: Option<&'a JobSpec>,
}

fn series(
    label: &str,
    key: &str,
    x: &[f64],
    y: &[f64],
    scale: f64,
    color: usize,
    dashed: bool,
) -> Series {
    Series {
        label: label.to_string(),
        key: key.to_string(),
        x: x.to_vec(),
        y: y.iter().map(|v| v * scale).collect(),
        color,
        dashed,
        points: false,
    }
}

/// One panel with one column of every run, and dashed the run's linear model of that
/// column when it has one (`linear_comparison`); `desired` adds a dashed reference from the
/// first run.
fn panel(
    runs: &[Labelled<'_>],
    title: &str,
    y_label: &str,
    key: &str,
    scale: f64,
    desired: Option<(&str, &str)>,
) -> Panel {
    let mut p = Panel {
        title: title.into(),
        x_label: "t [s]".into(),
        y_label: y_label.into(),
        ..Panel::default()
    };
    for (i, r) in runs.iter().enumerate() {
        let s = &r.result.series;
        if let Some(col) = s.columns().into_iter().find(|(n, _)| *n == key) {
            p.series
                .push(series(r.label, key, &s.t, col.1, scale, i, false));
        }
        let linear = format!("{key}_linear");
        if let Some(col) = s.columns().into_iter().find(|(n, _)| *n == linear) {
            let label = format!("{} (linear model)", r.label);
            p.series
                .push(series(&label, &linear, &s.t, col.1, scale, i + 1, true));
        }
    }
    if let (Some((dkey, dlabel)), Some(r)) = (desired, runs.first()) {
        let s = &r.result.series;
        if let Some(col) = s.columns().into_iter().find(|(n, _)| *n == dkey) {
            p.series
                .push(series(dlabel, dkey, &s.t, col.1, scale, 6, true));
        }
    }
    p
}

/// The thesis's six panels (Figs 5.1-5.6): capsule position against the desired path, and
/// the capsule's and the inner mass's position, velocity and acceleration; runs overlaid.
pub fn thesis_figure(title: &str, runs: &[Labelled<'_>]) -> Figure {
    let mut f = Figure::new(title, 2);
    f.panels = vec![
        panel(
            runs,
            "Capsule position (Fig. 5.3)",
            "x_M [mm]",
            "capsule_position",
            1e3,
            Some(("capsule_position_desired", "desired")),
        ),
        panel(
            runs,
            "Inner-mass position (Fig. 5.6)",
            "x_m [mm]",
            "inner_position",
            1e3,
            Some(("inner_position_desired", "desired")),
        ),
        panel(
            runs,
            "Capsule velocity (Fig. 5.2)",
            "v_M [mm/s]",
            "capsule_velocity",
            1e3,
            None,
        ),
        panel(
            runs,
            "Inner-mass velocity (Fig. 5.5)",
            "v_m [mm/s]",
            "inner_velocity",
            1e3,
            None,
        ),
        panel(
            runs,
            "Capsule acceleration (Fig. 5.1)",
            "a_M [m/s^2]",
            "capsule_acceleration",
            1.0,
            None,
        ),
        panel(
            runs,
            "Inner-mass acceleration (Fig. 5.4)",
            "a_m [m/s^2]",
            "inner_acceleration",
            1.0,
            None,
        ),
    ];
    f
}

/// Everything a job page shows: the thesis panels, the tracking error, the relative position
/// against the stroke and end stops, the actuator force against its limit, and the bristles.
pub fn job_figure(title: &str, runs: &[Labelled<'_>]) -> Figure {
    let mut f = thesis_figure(title, runs);
    let mut err = Panel {
        title: "Tracking error".into(),
        x_label: "t [s]".into(),
        y_label: "x_M - x_d [mm]".into(),
        ..Panel::default()
    };
    let mut rel = Panel {
        title: "Relative position and stroke".into(),
        x_label: "t [s]".into(),
        y_label: "x_m - x_M [mm]".into(),
        ..Panel::default()
    };
    let mut force = Panel {
        title: "Actuator force".into(),
        x_label: "t [s]".into(),
        y_label: "F [N]".into(),
        ..Panel::default()
    };
    let mut bristle = Panel {
        title: "LuGre bristle deflection".into(),
        x_label: "t [s]".into(),
        y_label: "z [um]".into(),
        ..Panel::default()
    };
    for (i, r) in runs.iter().enumerate() {
        let s = &r.result.series;
        let e: Vec<f64> = s
            .capsule_position
            .iter()
            .zip(&s.capsule_position_desired)
            .map(|(a, b)| a - b)
            .collect();
        err.series
            .push(series(r.label, "tracking_error", &s.t, &e, 1e3, i, false));
        let x: Vec<f64> = s
            .inner_position
            .iter()
            .zip(&s.capsule_position)
            .map(|(a, b)| a - b)
            .collect();
        rel.series.push(series(
            r.label,
            "relative_position",
            &s.t,
            &x,
            1e3,
            i,
            false,
        ));
        force
            .series
            .push(series(r.label, "force", &s.t, &s.force, 1.0, i, false));
        for (key, z, which) in [
            ("ground_bristle", &s.ground_bristle, "ground"),
            ("inner_bristle", &s.inner_bristle, "inner"),
        ] {
            if let Some(z) = z {
                let label = format!("{} ({which})", r.label);
                bristle.series.push(series(
                    &label,
                    key,
                    &s.t,
                    z,
                    1e6,
                    2 * i + usize::from(which == "inner"),
                    which == "inner",
                ));
            }
        }
    }
    if let Some(spec) = runs.iter().find_map(|r| r.spec) {
        let (k, e) = (spec.plant.half_stroke * 1e3, spec.plant.end_stop() * 1e3);
        rel.hlines = vec![
            (k, "+k".into()),
            (-k, "-k".into()),
            (e, "end stop".into()),
            (-e, "end stop".into()),
        ];
        let fmax = spec.actuator.max_force;
        force.hlines = vec![(fmax, "max force".into()), (-fmax, "-max force".into())];
    }
    f.panels.extend([err, rel, force]);
    if !bristle.series.is_empty() {
        f.panels.push(bristle);
    }
    f
}

/// A profile database: average velocity over the big magnitude, feasible and infeasible rows
/// as separate point series.
pub fn database_figure(title: &str, db: &Database) -> Figure {
    let mut f = Figure::new(title, 2);
    for (name, rows) in [("utorque", &db.utorque), ("contrarium", &db.contrarium)] {
        let mut p = Panel {
            title: format!("{name}: average velocity per cycle"),
            x_label: "big acceleration magnitude [m/s^2]".into(),
            y_label: "average velocity [mm/s]".into(),
            ..Panel::default()
        };
        for (feasible, color, label) in [(true, 0, "feasible"), (false, 1, "infeasible")] {
            let pick: Vec<_> = rows.iter().filter(|r| r.feasible == feasible).collect();
            p.series.push(Series {
                label: label.into(),
                key: format!("{name}_{label}"),
                x: pick.iter().map(|r| r.big).collect(),
                y: pick.iter().map(|r| r.average_velocity * 1e3).collect(),
                color,
                dashed: false,
                points: true,
            });
        }
        f.panels.push(p);
    }
    f
}

/// A fit: the measured capsule positions (markers) against the fitted model's (line), and
/// the residuals, both in mm against t [s].
pub fn fit_figure(title: &str, f: &Fitted) -> Figure {
    let mm = |v: &[f64]| v.iter().map(|x| x * 1e3).collect::<Vec<_>>();
    let mut fig = Figure::new(title, 1);
    fig.panels.push(Panel {
        title: "capsule position: measured and fitted".into(),
        x_label: "t [s]".into(),
        y_label: "x_M [mm]".into(),
        series: vec![
            Series {
                label: "measured".into(),
                key: "capsule_position_measured".into(),
                x: f.t.clone(),
                y: mm(&f.capsule_position_measured),
                color: 6,
                dashed: false,
                points: true,
            },
            Series {
                label: "fitted".into(),
                key: "capsule_position_fitted".into(),
                x: f.t.clone(),
                y: mm(&f.capsule_position_fitted),
                color: 0,
                dashed: false,
                points: false,
            },
        ],
        hlines: Vec::new(),
    });
    fig.panels.push(Panel {
        title: "residual: fitted - measured".into(),
        x_label: "t [s]".into(),
        y_label: "residual [mm]".into(),
        series: vec![Series {
            label: "residual".into(),
            key: "residual".into(),
            x: f.t.clone(),
            y: mm(&f.residual),
            color: 1,
            dashed: false,
            points: true,
        }],
        hlines: vec![(0.0, "0".into())],
    });
    fig
}
