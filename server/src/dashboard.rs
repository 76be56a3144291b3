//! The results dashboard: server-rendered HTML with inline SVG figures (capsubot-plot), no
//! build step and no external assets. Everything works without JavaScript; a few lines of it
//! add live progress (fed by the SSE endpoint) and reload a running job's page when it ends.

use std::fmt::Write;

use axum::Router;
use axum::extract::{Path, Query, State};
use axum::http::StatusCode;
use axum::response::{Html, IntoResponse, Response};
use axum::routing::get;
use capsubot_plot::{Labelled, database_figure, fit_figure, job_figure};
use capsubot_sim::database::Database;
use capsubot_sim::fit::{FitResult, FitSpec};
use capsubot_sim::{JobSpec, SimResult};
use serde::Deserialize;

use crate::error::{ApiError, ApiResult};
use crate::job::{JobKind, JobState};
use crate::state::AppState;
use crate::view::JobView;

pub fn router() -> Router<AppState> {
    Router::new()
        .route("/", get(index))
        .route("/jobs/{id}", get(job_page))
        .route("/compare", get(compare))
        .route("/databases", get(databases))
        .route("/databases/{key}", get(database_page))
        .route("/assets/{file}", get(asset))
}

/// The dashboard's static files, compiled in: uPlot (vendored from the npm registry, see
/// server/assets/uplot/README.md) and the plots that use it. Immutable per server version.
const ASSETS: [(&str, &str, &str); 3] = [
    (
        "uplot.iife.min.js",
        "text/javascript",
        include_str!("../assets/uplot/uPlot.iife.min.js"),
    ),
    (
        "uplot.min.css",
        "text/css",
        include_str!("../assets/uplot/uPlot.min.css"),
    ),
    (
        "plots.js",
        "text/javascript",
        include_str!("../assets/plots.js"),
    ),
];

async fn asset(Path(file): Path<String>) -> Response {
    match ASSETS.iter().find(|(name, _, _)| *name == file) {
        Some((_, content_type, body)) => (
            [
                (axum::http::header::CONTENT_TYPE, *content_type),
                (axum::http::header::CACHE_CONTROL, "public, max-age=3600"),
            ],
            *body,
        )
            .into_response(),
        None => (StatusCode::NOT_FOUND, "no such asset\n").into_response(),
    }
}

/// The interactive plots of `ids` (labelled), over the server-rendered SVG `figure`, which
/// stays the figure without JavaScript (and is hidden once the charts are drawn).
/// Columns beyond the usual ones that every plotted job has, which the charts then overlay.
#[derive(Debug, Clone, Copy)]
struct Extra {
    /// The linear model's (`linear_comparison`).
    linear: bool,
    /// The sampled controller's readings (`sensors.inner_position`).
    measured: bool,
}

impl Extra {
    fn of<'a>(results: impl IntoIterator<Item = &'a SimResult>) -> Extra {
        let mut e = Extra {
            linear: true,
            measured: true,
        };
        for r in results {
            e.linear &= r.series.capsule_position_linear.is_some();
            e.measured &= r.series.inner_position_measured.is_some();
        }
        e
    }
}

fn interactive(ids: &[&str], labels: &[&str], extra: Extra, figure: &str) -> String {
    format!(
        "<div id=\"plots\" class=\"plots\" data-jobs=\"{}\" data-labels=\"{}\" data-linear=\"{}\" data-measured=\"{}\"></div>\
         <div id=\"plots-svg\">{figure}</div>\
         <link rel=\"stylesheet\" href=\"/assets/uplot.min.css\">\
         <script src=\"/assets/uplot.iife.min.js\"></script><script src=\"/assets/plots.js\"></script>",
        esc(&ids.join(",")),
        esc(&serde_json::to_string(labels).unwrap_or_default()),
        u8::from(extra.linear),
        u8::from(extra.measured),
    )
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

pub const STYLE: &str = r#"
body { font-family: system-ui, -apple-system, "Segoe UI", Roboto, "DejaVu Sans", sans-serif; margin: 0; color: #1a1a1a; background: #fff; }
header { background: #16324f; color: #fff; padding: 0.6rem 1.2rem; display: flex; gap: 1.5rem; align-items: baseline; }
header a { color: #fff; } header h1 { font-size: 1.2rem; margin: 0; }
main { padding: 1rem 1.2rem; max-width: 1200px; }
table { border-collapse: collapse; margin: 0.5rem 0 1rem; font-size: 0.9rem; }
th, td { border-bottom: 1px solid #ddd; padding: 0.25rem 0.6rem; text-align: left; vertical-align: top; }
th { background: #f3f5f8; } td.num { text-align: right; font-variant-numeric: tabular-nums; }
a { color: #0b4f9c; }
.state { font-weight: 600; } .succeeded { color: #1b6e2f; } .failed { color: #a11d1d; } .cancelled { color: #555; } .running { color: #0b4f9c; } .queued { color: #7a5800; }
form.filters { display: flex; gap: 1rem; align-items: end; margin: 0.5rem 0; }
form.filters label { display: flex; flex-direction: column; font-size: 0.85rem; }
progress { width: 8rem; } pre { background: #f6f8fa; padding: 0.6rem; overflow: auto; max-height: 30rem; font-size: 0.8rem; }
.warn { background: #fff6dd; border-left: 4px solid #c78a00; padding: 0.3rem 0.6rem; margin: 0.2rem 0; }
figure { margin: 1rem 0; } figure svg { max-width: 100%; height: auto; }
.plots .chart { margin: 0.4rem 0; } .plots button { margin: 0.3rem 0; }
.metrics td:first-child { font-weight: 600; }
"#;

fn page(title: &str, body: &str, extra_head: &str) -> Html<String> {
    Html(format!(
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\
         <title>{} - capsubot</title><link rel=\"icon\" href=\"data:,\"><style>{STYLE}</style>{extra_head}</head><body>\
         <header><h1><a href=\"/\">capsubot</a></h1><nav><a href=\"/\">jobs</a> &middot; <a href=\"/databases\">databases</a> &middot; <a href=\"/v1/schemas/job.json\">job spec schema</a> &middot; <a href=\"/openapi.json\">API</a></nav></header>\
         <main>{body}</main></body></html>",
        esc(title)
    ))
}

fn mm(v: Option<f64>) -> String {
    v.map_or(String::new(), |x| format!("{:.3}", x * 1e3))
}

fn summary_f(j: &JobView, path: &[&str]) -> Option<f64> {
    let mut v = j.summary.as_ref()?;
    for p in path {
        v = v.get(p)?;
    }
    v.as_f64()
}

fn state_cell(j: &JobView) -> String {
    let live = !j.state.is_terminal();
    format!(
        "<span class=\"state {s}\" data-state=\"{s}\">{s}</span>{}",
        if live {
            format!(
                " <progress max=\"1\" value=\"0\" data-job=\"{}\" aria-label=\"progress of {}\"></progress>",
                esc(&j.id),
                esc(&j.name)
            )
        } else {
            String::new()
        },
        s = j.state
    )
}

/// Live updates: every `progress[data-job]` of the page follows its job on one multiplexed
/// stream (`/v1/events?ids=...`): a browser allows six connections per host over HTTP/1.1,
/// and a stream per row would leave none for the page's links.
pub const LIVE_SCRIPT: &str = r#"
const bars = new Map();
for (const bar of document.querySelectorAll('progress[data-job]')) { bars.set(bar.dataset.job, bar); }
if (bars.size) {
  const es = new EventSource('/v1/events?ids=' + [...bars.keys()].map(encodeURIComponent).join(','));
  const show = (bar, s) => { const cell = bar.parentElement.querySelector('[data-state]'); if (cell) { cell.textContent = s; cell.className = 'state ' + s; cell.dataset.state = s; } };
  es.addEventListener('started', (e) => { const d = JSON.parse(e.data); const bar = bars.get(d.id); if (bar) { show(bar, 'running'); } });
  es.addEventListener('progress', (e) => { const d = JSON.parse(e.data); const bar = bars.get(d.id); if (bar) { bar.value = d.fraction; bar.dataset.live = 'progress'; }
    const it = d.fit && document.querySelector('[data-fit-live="' + d.id + '"]');
    if (it) { it.textContent = 'iteration ' + d.fit.iteration + ' of at most ' + d.fit.max_iterations + ', cost ' + d.fit.cost.toExponential(4) + ' m^2, ' + d.fit.evaluations + ' simulations'; } });
  es.addEventListener('finished', (e) => {
    const d = JSON.parse(e.data); const bar = bars.get(d.id); if (!bar) { return; }
    bar.value = 1; show(bar, d.state); bars.delete(d.id);
    if (bars.size === 0) { es.close(); }
    if (document.body.dataset.reloadOnFinish) { location.reload(); }
  });
}
"#;

fn live_js() -> String {
    format!("<script>{LIVE_SCRIPT}</script>")
}

/// The sign-in page of --auth-reads: one password field; the token goes into a cookie.
pub(crate) fn login_form(error: Option<&str>) -> Html<String> {
    let err = error.map_or(String::new(), |e| {
        format!("<p class=\"warn\" role=\"alert\">{}</p>", esc(e))
    });
    page(
        "Sign in",
        &format!(
            "<h2>Sign in</h2>{err}<form method=\"post\" action=\"/login\">\
             <label for=\"token\">Access token <input id=\"token\" name=\"token\" type=\"password\" autocomplete=\"current-password\" required></label> \
             <button type=\"submit\">Sign in</button></form>"
        ),
        "",
    )
}

#[derive(Debug, Deserialize)]
struct IndexQuery {
    state: Option<String>,
    name: Option<String>,
    cursor: Option<String>,
}

async fn index(
    State(state): State<AppState>,
    Query(q): Query<IndexQuery>,
) -> ApiResult<Html<String>> {
    let st = q.state.as_deref().filter(|s| !s.is_empty());
    let page_ = state
        .list_named(st, q.name.as_deref(), Some(50), q.cursor.as_deref())
        .await?;
    let mut b = String::new();
    b.push_str("<h2>Jobs</h2><form class=\"filters\" method=\"get\" action=\"/\">");
    b.push_str("<label for=\"f-state\">State<select id=\"f-state\" name=\"state\"><option value=\"\">all</option>");
    for s in JobState::ALL.map(JobState::as_str) {
        let _ = write!(
            b,
            "<option{} value=\"{s}\">{s}</option>",
            if st == Some(s) { " selected" } else { "" }
        );
    }
    let _ = write!(
        b,
        "</select></label><label for=\"f-name\">Name contains<input id=\"f-name\" name=\"name\" value=\"{}\"></label><button type=\"submit\">Filter</button></form>",
        esc(q.name.as_deref().unwrap_or(""))
    );
    b.push_str(
        "<form method=\"get\" action=\"/compare\"><table><thead><tr><th scope=\"col\">Compare</th><th scope=\"col\">State</th><th scope=\"col\">Name</th>\
         <th scope=\"col\">Ground</th><th scope=\"col\">Inner</th><th scope=\"col\">Created</th><th scope=\"col\">Finished</th>\
         <th scope=\"col\">Run [s]</th><th scope=\"col\">RMS error [mm]</th><th scope=\"col\">Final error [mm]</th></tr></thead><tbody>",
    );
    for j in &page_.jobs {
        let _ = write!(
            b,
            "<tr data-job-row=\"{id}\"><td><input type=\"checkbox\" name=\"ids\" value=\"{id}\" aria-label=\"compare {name}\"></td><td>{}</td>\
             <td><a href=\"/jobs/{id}\">{name}</a></td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td class=\"num\">{}</td><td class=\"num\" data-metric=\"rms\">{}</td><td class=\"num\">{}</td></tr>",
            state_cell(j),
            esc(&j.ground_friction),
            esc(&j.inner_friction),
            esc(&j.created_at),
            esc(j.finished_at.as_deref().unwrap_or("")),
            j.run_seconds.map_or(String::new(), |s| format!("{s:.2}")),
            mm(summary_f(j, &["tracking", "rms_error"])),
            mm(summary_f(j, &["tracking", "final_error"])),
            id = esc(&j.id),
            name = esc(if j.name.is_empty() { &j.id } else { &j.name }),
        );
    }
    b.push_str("</tbody></table><button type=\"submit\">Compare selected</button></form>");
    if page_.jobs.is_empty() {
        b.push_str("<p>No jobs match.</p>");
    }
    if let Some(c) = &page_.next_cursor {
        let mut qs = format!("cursor={}", esc(c));
        if let Some(s) = st {
            let _ = write!(qs, "&amp;state={}", esc(s));
        }
        if let Some(n) = q.name.as_deref().filter(|n| !n.is_empty()) {
            let _ = write!(qs, "&amp;name={}", esc(&urlencode(n)));
        }
        let _ = write!(
            b,
            "<p><a rel=\"next\" href=\"/?{qs}\">Older jobs &rarr;</a></p>"
        );
    }
    b.push_str(&live_js());
    Ok(page("Jobs", &b, ""))
}

fn urlencode(s: &str) -> String {
    s.bytes()
        .map(|c| {
            if c.is_ascii_alphanumeric() || b"-_.~".contains(&c) {
                (c as char).to_string()
            } else {
                format!("%{c:02X}")
            }
        })
        .collect()
}

fn metrics_rows(r: &SimResult) -> Vec<(&'static str, String)> {
    let s = &r.summary;
    let mut rows = vec![];
    if let Some(t) = &s.tracking {
        rows.push((
            "tracking RMS error [mm]",
            format!("{:.4}", t.rms_error * 1e3),
        ));
        rows.push((
            "tracking max |error| [mm]",
            format!("{:.4}", t.max_abs_error * 1e3),
        ));
        rows.push((
            "tracking final error [mm]",
            format!("{:.4}", t.final_error * 1e3),
        ));
    }
    if let Some(t) = &s.inner_tracking {
        rows.push((
            "inner-mass RMS error [um]",
            format!("{:.4}", t.rms_error * 1e6),
        ));
    }
    if let Some(l) = &s.linear_comparison {
        rows.push((
            "linear model: max / RMS |x_M difference| [mm]",
            format!(
                "{:.4} / {:.4}",
                l.max_abs_difference * 1e3,
                l.rms_difference * 1e3
            ),
        ));
        rows.push((
            "linear model: difference first above a tenth of the stroke [s]",
            l.exceeds_threshold_at
                .map_or("never".to_string(), |t| format!("{t}")),
        ));
        rows.push((
            "linear model: final capsule position [mm]",
            format!("{:.4}", l.final_capsule_position * 1e3),
        ));
    }
    rows.extend([
        ("simulated time [s]", format!("{}", s.duration)),
        (
            "final capsule position [mm]",
            format!("{:.4}", s.final_state.capsule_position * 1e3),
        ),
        (
            "relative position min / max [mm]",
            format!(
                "{:.4} / {:.4}",
                s.relative_position_min * 1e3,
                s.relative_position_max * 1e3
            ),
        ),
        ("peak actuator force [N]", format!("{:.4}", s.peak_force)),
        ("actuator work [J]", format!("{:.5}", s.energy)),
        ("saturated time [s]", format!("{}", s.saturated_time)),
        ("integration steps", format!("{}", s.steps)),
        ("events", format!("{}", s.event_count)),
    ]);
    rows
}

/// A database build: its state and progress, its failed attempts, and the database once built.
fn database_job_page(job: &JobView) -> Html<String> {
    let mut b = format!(
        "<h2>{}</h2><p>Database job <code>{}</code>: {}",
        esc(&job.name),
        esc(&job.id),
        state_cell(job)
    );
    if let Some(e) = &job.error {
        let _ = write!(b, " &mdash; <span class=\"failed\">{}</span>", esc(e));
    }
    b.push_str("</p>");
    if job.state == JobState::Succeeded {
        let _ = write!(
            b,
            "<p><a href=\"/databases/{k}\">The database</a> (key <code>{k}</code>).</p>",
            k = esc(&job.spec_hash)
        );
    }
    attempts_table(&mut b, job);
    let mut head = String::new();
    if !job.state.is_terminal() {
        b.push_str(&live_js());
        head.push_str("<noscript><meta http-equiv=\"refresh\" content=\"5\"></noscript>");
    }
    let Html(mut html) = page(&job.name, &b, &head);
    if !job.state.is_terminal() {
        html = html.replacen("<body>", "<body data-reload-on-finish=\"1\">", 1);
    }
    Html(html)
}

/// A fit: the estimates with their standard errors and 95 % intervals against the boxes they
/// were sought in, the correlations, the warnings, and measured against fitted with the
/// residuals (interactive over the stored columns; the SVG without JavaScript).
async fn fit_job_page(state: &AppState, job: &JobView) -> ApiResult<Html<String>> {
    let spec = FitSpec::from_json(&state.store.get_spec(&job.id).await?)
        .map_err(|e| ApiError::Internal(e.to_string()))?;
    let result: Option<FitResult> = if job.state == JobState::Succeeded {
        match state.store.result_document(&job.id, true).await? {
            Some(crate::store::StoredResult { body: Some(b), .. }) => {
                Some(serde_json::from_slice(&b.into_document()?)?)
            }
            _ => None,
        }
    } else {
        None
    };
    let mut b = format!(
        "<h2>{}</h2><p>Fit <code>{}</code>: {} <span data-fit-live=\"{}\"></span>",
        esc(&job.name),
        esc(&job.id),
        state_cell(job),
        esc(&job.id)
    );
    if let Some(e) = &job.error {
        let _ = write!(b, " &mdash; <span class=\"failed\">{}</span>", esc(e));
    }
    b.push_str("</p>");
    let _ = write!(b, "<p>Engine: {}</p>", engine_cell(job));
    attempts_table(&mut b, job);
    let _ = write!(
        b,
        "<details><summary>Fit spec (normalized; the job at the starting values)</summary><pre>{}</pre></details>",
        esc(&serde_json::to_string_pretty(&spec).unwrap_or_default())
    );
    let mut head = String::new();
    if let Some(r) = &result {
        let _ = write!(
            b,
            "<p>Download: <a href=\"/v1/jobs/{id}/result\" download=\"{id}.json\">fit (JSON)</a> &middot; \
             <a href=\"/v1/jobs/{id}/result?format=csv\" download=\"{id}.csv\">measured and fitted (CSV)</a></p>",
            id = esc(&job.id)
        );
        b.push_str(
            "<h3>Estimates</h3><table class=\"estimates\"><thead><tr><th scope=\"col\">Parameter</th><th scope=\"col\">Estimate</th>\
             <th scope=\"col\">Standard error</th><th scope=\"col\">95 % interval</th><th scope=\"col\">Start</th><th scope=\"col\">Bounds</th></tr></thead><tbody>",
        );
        for name in &r.names {
            let value = r.parameters.get(name).copied().unwrap_or(f64::NAN);
            let se = r.standard_errors.get(name).copied().flatten();
            let bounds = spec.parameters.get(name);
            let _ = write!(
                b,
                "<tr data-parameter=\"{n}\"><th scope=\"row\"><code>{n}</code></th><td class=\"num\">{value:.6e}</td><td class=\"num\">{}</td><td class=\"num\">{}</td><td class=\"num\">{}</td><td class=\"num\">{}</td></tr>",
                se.map_or("not identifiable".into(), |s| format!("{s:.3e}")),
                se.map_or(String::new(), |s| format!(
                    "{:.6e} .. {:.6e}",
                    value - 1.96 * s,
                    value + 1.96 * s
                )),
                bounds.map_or(String::new(), |p| format!("{:.6e}", p.initial)),
                bounds.map_or(String::new(), |p| format!("[{:.6e}, {:.6e}]", p.min, p.max)),
                n = esc(name),
            );
        }
        b.push_str("</tbody></table>");
        if r.names.len() > 1 {
            b.push_str("<h3>Correlation of the estimates</h3><table class=\"correlation\"><thead><tr><th></th>");
            for n in &r.names {
                let _ = write!(b, "<th scope=\"col\"><code>{}</code></th>", esc(n));
            }
            b.push_str("</tr></thead><tbody>");
            for (n, row) in r.names.iter().zip(&r.correlation) {
                let _ = write!(b, "<tr><th scope=\"row\"><code>{}</code></th>", esc(n));
                for c in row {
                    let _ = write!(
                        b,
                        "<td class=\"num\">{}</td>",
                        c.map_or("-".into(), |c| format!("{c:.3}"))
                    );
                }
                b.push_str("</tr>");
            }
            b.push_str("</tbody></table>");
        }
        let _ = write!(
            b,
            "<table class=\"metrics\"><tbody><tr><th scope=\"row\">Residual RMS [um]</th><td class=\"num\">{:.3}</td></tr>\
             <tr><th scope=\"row\">Data points</th><td class=\"num\">{}</td></tr><tr><th scope=\"row\">Iterations</th><td class=\"num\">{}</td></tr>\
             <tr><th scope=\"row\">Simulations</th><td class=\"num\">{}</td></tr><tr><th scope=\"row\">Converged</th><td>{} ({})</td></tr></tbody></table>",
            r.residual_rms * 1e6,
            r.fitted.t.len(),
            r.iterations,
            r.evaluations,
            if r.converged { "yes" } else { "no" },
            esc(&r.message)
        );
        if !r.warnings.is_empty() {
            b.push_str("<h3>Warnings</h3>");
            for w in &r.warnings {
                let _ = write!(b, "<p class=\"warn\">{}</p>", esc(w));
            }
        }
        let svg = fit_figure(&job.name, &r.fitted).to_svg();
        let panels = serde_json::json!([
            {"title": "Capsule position [m]: measured and fitted",
             "cols": ["capsule_position_measured", "capsule_position_fitted"],
             "points": ["capsule_position_measured"]},
            {"title": "Residual, fitted - measured [m]", "cols": ["residual"], "points": ["residual"]},
        ]);
        let _ = write!(
            b,
            "<h3>Measured and fitted</h3><figure><div id=\"plots\" class=\"plots\" data-jobs=\"{}\" data-labels=\"{}\" data-panels=\"{}\"></div>\
             <div id=\"plots-svg\">{svg}</div><link rel=\"stylesheet\" href=\"/assets/uplot.min.css\">\
             <script src=\"/assets/uplot.iife.min.js\"></script><script src=\"/assets/plots.js\"></script>\
             <figcaption>The measured capsule position (markers) against the model's at the estimates (line), and the residuals. \
             Drag across a chart to zoom (both follow), hover to read values, double-click to reset.</figcaption></figure>",
            esc(&job.id),
            esc(&serde_json::to_string(&[&job.name]).unwrap_or_default()),
            esc(&panels.to_string())
        );
    } else if !job.state.is_terminal() {
        b.push_str(
            "<p>The estimates appear when the fit has finished; this page updates itself.</p>",
        );
        head.push_str("<noscript><meta http-equiv=\"refresh\" content=\"5\"></noscript>");
    }
    b.push_str(&live_js());
    let Html(mut html) = page(&job.name, &b, &head);
    if !job.state.is_terminal() {
        html = html.replacen("<body>", "<body data-reload-on-finish=\"1\">", 1);
    }
    Ok(Html(html))
}

/// "revision N (release x.y.z)", or a dash before the job ended.
fn engine_cell(job: &JobView) -> String {
    match &job.engine {
        Some(e) => format!("revision {} (release {})", e.revision, esc(&e.version)),
        None => "&mdash;".to_string(),
    }
}

fn attempts_table(b: &mut String, job: &JobView) {
    if job.errors.is_empty() {
        return;
    }
    b.push_str(
        "<h3>Failed attempts</h3><table class=\"errors\"><thead><tr><th scope=\"col\">Attempt</th>\
         <th scope=\"col\">Ended</th><th scope=\"col\">Worker</th><th scope=\"col\">Error</th></tr></thead><tbody>",
    );
    for e in &job.errors {
        let _ = write!(
            b,
            "<tr><td class=\"num\">{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            e.attempt,
            esc(&e.at),
            esc(e.worker.as_deref().unwrap_or("")),
            esc(&e.error)
        );
    }
    b.push_str("</tbody></table>");
}

/// A simulation job with its spec and (once it succeeded) its result; 409 for a job of
/// another kind, whose spec is not a job spec.
async fn load_run(state: &AppState, id: &str) -> ApiResult<(JobView, JobSpec, Option<SimResult>)> {
    let job = state.job_view(id).await?;
    if job.kind != JobKind::Simulation {
        return Err(ApiError::Conflict(format!(
            "job {id} is a {} job; only simulations have this view",
            job.kind.as_str()
        )));
    }
    let spec = JobSpec::from_json(&state.store.get_spec(id).await?)
        .map_err(|e| ApiError::Internal(e.to_string()))?;
    let result = if job.state == JobState::Succeeded {
        state.result_preview(id).await?
    } else {
        None
    };
    Ok((job, spec, result))
}

async fn job_page(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    if let Ok(job) = state.job_view(&id).await {
        match job.kind {
            JobKind::Database => return Ok(database_job_page(&job).into_response()),
            JobKind::Fit => return Ok(fit_job_page(&state, &job).await?.into_response()),
            JobKind::Simulation => {}
        }
    }
    let (job, spec, result) = match load_run(&state, &id).await {
        Err(ApiError::NotFound(what)) => {
            return Ok((
                StatusCode::NOT_FOUND,
                page(
                    "Not found",
                    &format!("<p>{} not found.</p>", esc(&what)),
                    "",
                ),
            )
                .into_response());
        }
        other => other?,
    };
    let title = if job.name.is_empty() {
        job.id.clone()
    } else {
        job.name.clone()
    };
    let mut b = String::new();
    let _ = write!(
        b,
        "<h2>{}</h2><p>Job <code>{}</code>: {}",
        esc(&title),
        esc(&job.id),
        state_cell(&job)
    );
    if let Some(e) = &job.error {
        let _ = write!(b, " &mdash; <span class=\"failed\">{}</span>", esc(e));
    }
    b.push_str("</p>");
    let _ = write!(
        b,
        "<table><tbody><tr><th scope=\"row\">Created</th><td>{}</td></tr><tr><th scope=\"row\">Started</th><td>{}</td></tr>\
         <tr><th scope=\"row\">Finished</th><td>{}</td></tr><tr><th scope=\"row\">Worker</th><td>{}</td></tr><tr><th scope=\"row\">Attempts</th><td>{} of {}</td></tr>\
         <tr><th scope=\"row\">Friction</th><td>ground {}, inner {}</td></tr><tr><th scope=\"row\">Spec hash</th><td><code>{}</code></td></tr>\
         <tr><th scope=\"row\">Engine</th><td>{}</td></tr></tbody></table>",
        esc(&job.created_at),
        esc(job.started_at.as_deref().unwrap_or("")),
        esc(job.finished_at.as_deref().unwrap_or("")),
        esc(job.worker.as_deref().unwrap_or("")),
        job.attempts,
        job.max_attempts,
        esc(&job.ground_friction),
        esc(&job.inner_friction),
        esc(&job.spec_hash),
        engine_cell(&job)
    );
    attempts_table(&mut b, &job);
    let spec_json = serde_json::to_string_pretty(&spec).unwrap_or_default();
    let _ = write!(
        b,
        "<details><summary>Spec (normalized, defaults filled in)</summary><pre>{}</pre></details>",
        esc(&spec_json)
    );
    let mut head = String::new();
    if let Some(r) = &result {
        let _ = write!(
            b,
            "<p>Download: <a href=\"/v1/jobs/{id}/result\" download=\"{id}.json\">result (JSON)</a> &middot; \
             <a href=\"/v1/jobs/{id}/result?format=csv\" download=\"{id}.csv\">series (CSV)</a></p>",
            id = esc(&job.id)
        );
        b.push_str("<h3>Summary</h3><table class=\"metrics\"><tbody>");
        for (k, v) in metrics_rows(r) {
            let _ = write!(
                b,
                "<tr><th scope=\"row\">{k}</th><td class=\"num\">{v}</td></tr>"
            );
        }
        b.push_str("</tbody></table>");
        if !r.warnings.is_empty() {
            b.push_str("<h3>Warnings</h3>");
            for w in &r.warnings {
                let _ = write!(b, "<p class=\"warn\">{}</p>", esc(w));
            }
        }
        let fig = job_figure(
            &title,
            &[Labelled {
                label: "simulated",
                result: r,
                spec: Some(&spec),
            }],
        );
        let svg = fig.to_svg();
        let _ = write!(
            b,
            "<h3>Plots</h3><figure>{}<figcaption>Positions, velocities and accelerations (thesis Figs 5.1-5.6), tracking error, relative position against the stroke and end stops, actuator force against its limit{}. Drag across a chart to zoom (all panels follow), hover to read values, double-click to reset.</figcaption></figure>",
            interactive(&[&job.id], &[&title], Extra::of([r]), &svg),
            if r.series.ground_bristle.is_some() || r.series.inner_bristle.is_some() {
                ", LuGre bristle deflections"
            } else {
                ""
            }
        );
        if !r.segments.is_empty() {
            b.push_str(
                "<h3>Segments</h3><table><thead><tr><th scope=\"col\">#</th><th scope=\"col\">Start [s]</th><th scope=\"col\">End [s]</th>\
                 <th scope=\"col\">Desired mean velocity [mm/s]</th><th scope=\"col\">Chosen [mm/s]</th><th scope=\"col\">Achieved [mm/s]</th>\
                 <th scope=\"col\">Profile</th><th scope=\"col\">Row</th><th scope=\"col\">Cycles</th><th scope=\"col\">Contrarium</th></tr></thead><tbody>",
            );
            for s in &r.segments {
                let achieved = if s.end > s.start {
                    (s.capsule_end - s.capsule_start) / (s.end - s.start)
                } else {
                    0.0
                };
                let _ = write!(
                    b,
                    "<tr data-segment><td class=\"num\">{}</td><td class=\"num\">{:.3}</td><td class=\"num\">{:.3}</td><td class=\"num\">{:.4}</td><td class=\"num\">{:.4}</td><td class=\"num\">{:.4}</td><td>{}</td><td class=\"num\">{}</td><td class=\"num\">{}</td><td>{}</td></tr>",
                    s.index,
                    s.start,
                    s.end,
                    s.desired_velocity * 1e3,
                    s.chosen_velocity * 1e3,
                    achieved * 1e3,
                    s.profile.map_or("hold", |p| p.name()),
                    s.row.map_or(String::new(), |r| r.to_string()),
                    s.cycles,
                    if s.contrarium { "yes" } else { "" }
                );
            }
            b.push_str("</tbody></table>");
        }
        let _ = write!(
            b,
            "<h3>Events</h3><details><summary>{} mode switches</summary><table><thead><tr><th scope=\"col\">t [s]</th><th scope=\"col\">Contact</th><th scope=\"col\">New mode</th></tr></thead><tbody>",
            r.events.len()
        );
        for e in r.events.iter().take(500) {
            let _ = write!(
                b,
                "<tr><td class=\"num\">{:.6}</td><td>{}</td><td>{}</td></tr>",
                e.t,
                esc(&e.contact),
                esc(&e.mode)
            );
        }
        b.push_str("</tbody></table></details>");
        if r.events.len() > 500 {
            b.push_str("<p>(the first 500 shown; all are in the JSON result)</p>");
        }
    } else if !job.state.is_terminal() {
        b.push_str("<p>The plots appear when the job has finished; this page updates itself.</p>");
        head.push_str("<noscript><meta http-equiv=\"refresh\" content=\"5\"></noscript>");
    }
    b.push_str(&live_js());
    let mut html = page(&title, &b, &head).0;
    if !job.state.is_terminal() {
        html = html.replacen("<body>", "<body data-reload-on-finish=\"1\">", 1);
    }
    Ok(Html(html).into_response())
}

/// `/compare?ids=a,b,c`, or `ids=a&ids=b` as the list's checkboxes send it.
async fn compare(
    State(state): State<AppState>,
    axum::extract::RawQuery(raw): axum::extract::RawQuery,
) -> ApiResult<Html<String>> {
    let mut ids: Vec<String> = Vec::new();
    for part in raw
        .as_deref()
        .unwrap_or("")
        .split('&')
        .filter_map(|p| p.strip_prefix("ids="))
    {
        for id in part.split("%2C").flat_map(|p| p.split(',')) {
            if !ids.iter().any(|i| i == id) {
                ids.push(id.to_string());
            }
        }
    }
    ids.retain(|i| !i.is_empty());
    if ids.is_empty() {
        return Err(ApiError::invalid(
            "ids",
            "name the jobs to compare: /compare?ids=a,b",
        ));
    }
    let mut runs = Vec::new();
    for id in &ids {
        let (job, spec, result) = load_run(&state, id).await?;
        let result = result.ok_or_else(|| {
            ApiError::Conflict(format!(
                "job {id} is {}; only succeeded jobs can be compared",
                job.state
            ))
        })?;
        runs.push((job, spec, result));
    }
    let labels: Vec<String> = runs
        .iter()
        .map(|(j, _, _)| {
            if j.name.is_empty() {
                j.id.clone()
            } else {
                j.name.clone()
            }
        })
        .collect();
    let mut b = String::from(
        "<h2>Comparison</h2><table class=\"metrics\"><thead><tr><th scope=\"col\">Metric</th>",
    );
    for (l, (j, _, _)) in labels.iter().zip(&runs) {
        let _ = write!(
            b,
            "<th scope=\"col\"><a href=\"/jobs/{}\">{}</a></th>",
            esc(&j.id),
            esc(l)
        );
    }
    b.push_str("</tr></thead><tbody>");
    let table: Vec<Vec<(&str, String)>> = runs.iter().map(|(_, _, r)| metrics_rows(r)).collect();
    for (name, _) in &table[0] {
        let _ = write!(b, "<tr><th scope=\"row\">{name}</th>");
        for rows in &table {
            let _ = write!(
                b,
                "<td class=\"num\">{}</td>",
                rows.iter()
                    .find(|(n, _)| n == name)
                    .map_or("", |(_, v)| v.as_str())
            );
        }
        b.push_str("</tr>");
    }
    b.push_str("</tbody></table>");
    let labelled: Vec<Labelled<'_>> = runs
        .iter()
        .zip(&labels)
        .map(|((_, spec, r), l)| Labelled {
            label: l,
            result: r,
            spec: Some(spec),
        })
        .collect();
    let fig = job_figure("Comparison", &labelled);
    let id_refs: Vec<&str> = ids.iter().map(String::as_str).collect();
    let label_refs: Vec<&str> = labels.iter().map(String::as_str).collect();
    let _ = write!(
        b,
        "<figure>{}<figcaption>{} overlaid. Drag across a chart to zoom (all panels follow), hover to read values, double-click to reset.</figcaption></figure>",
        interactive(
            &id_refs,
            &label_refs,
            Extra::of(runs.iter().map(|(_, _, r)| r)),
            &fig.to_svg()
        ),
        esc(&labels.join(", "))
    );
    Ok(page("Comparison", &b, ""))
}

async fn databases(State(state): State<AppState>) -> ApiResult<Html<String>> {
    let list = state.store.list_databases().await?;
    let mut b = String::from(
        "<h2>Profile databases</h2><table><thead><tr><th scope=\"col\">Key</th><th scope=\"col\">Source</th><th scope=\"col\">Rows</th><th scope=\"col\">Created</th><th scope=\"col\">Engine</th></tr></thead><tbody>",
    );
    for d in &list {
        let _ = write!(
            b,
            "<tr><td><a href=\"/databases/{k}\"><code>{short}</code></a></td><td>{}</td><td class=\"num\">{}</td><td>{}</td><td>revision {}</td></tr>",
            esc(&d.source),
            d.rows,
            crate::view::rfc3339(d.created_at),
            d.engine_revision,
            k = esc(&d.key),
            short = esc(&d.key[..16.min(d.key.len())])
        );
    }
    b.push_str("</tbody></table>");
    if list.is_empty() {
        b.push_str("<p>No databases yet: path jobs build them.</p>");
    }
    Ok(page("Databases", &b, ""))
}

async fn database_page(
    State(state): State<AppState>,
    Path(key): Path<String>,
) -> ApiResult<Response> {
    let Some(body) = state.store.get_database(&key).await? else {
        return Ok((
            StatusCode::NOT_FOUND,
            page(
                "Not found",
                &format!("<p>Database {} not found.</p>", esc(&key)),
                "",
            ),
        )
            .into_response());
    };
    let db: Database = serde_json::from_str(&body)?;
    let name = |v: serde_json::Result<serde_json::Value>| {
        v.ok()
            .and_then(|v| v.as_str().map(str::to_string))
            .unwrap_or_default()
    };
    let mut b = format!(
        "<h2>Profile database</h2><p><code>{}</code>: {} rows, {} design.</p>",
        esc(&db.key),
        name(serde_json::to_value(db.source)),
        name(serde_json::to_value(db.design))
    );
    let fig = database_figure("Average velocity over the acceleration grid", &db);
    let _ = write!(
        b,
        "<figure>{}<figcaption>Feasible and infeasible rows; backward profiles are the mirror images.</figcaption></figure>",
        fig.to_svg()
    );
    for (name, rows) in [
        ("Utorque (A1 = A4 = small, A2 = A3 = big)", &db.utorque),
        ("Contrarium (A1 = big, A2 = small)", &db.contrarium),
    ] {
        let feasible = rows.iter().filter(|r| r.feasible).count();
        let _ = write!(
            b,
            "<h3>{name}</h3><p>{feasible} of {} rows feasible.</p><details><summary>Rows</summary><table><thead><tr><th scope=\"col\">Small [m/s^2]</th><th scope=\"col\">Big [m/s^2]</th>\
             <th scope=\"col\">Cycle time [s]</th><th scope=\"col\">Displacement [mm]</th><th scope=\"col\">Average velocity [mm/s]</th><th scope=\"col\">Feasible</th><th scope=\"col\">Why not</th></tr></thead><tbody>",
            rows.len()
        );
        for r in rows.iter() {
            let _ = write!(
                b,
                "<tr{}><td class=\"num\">{}</td><td class=\"num\">{}</td><td class=\"num\">{:.5}</td><td class=\"num\">{:.5}</td><td class=\"num\">{:.4}</td><td>{}</td><td>{}</td></tr>",
                if r.feasible {
                    ""
                } else {
                    " class=\"cancelled\""
                },
                r.small,
                r.big,
                r.cycle_time,
                r.displacement * 1e3,
                r.average_velocity * 1e3,
                if r.feasible { "yes" } else { "no" },
                esc(r.violations.first().map_or("", String::as_str))
            );
        }
        b.push_str("</tbody></table></details>");
    }
    Ok(page("Database", &b, "").into_response())
}
