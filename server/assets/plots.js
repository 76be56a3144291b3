// Interactive plots of the dashboard (uPlot, served from the binary). The element
// #plots[data-jobs="id,id"][data-labels='["a","b"]'] gets one chart per panel, the jobs
// overlaid; the x (time) axes of all panels are linked: drag to zoom into a window, and the
// server sends that window's stored samples (decimated to the envelope only when there are
// more than the chart has pixels for); hover for the values at the cursor (legend); double-click
// or "Reset zoom" for the whole run. The server-rendered SVG beside it is the no-JS fallback.
// data-panels='[{"title": ..., "cols": [...], "points": [...]}]' replaces the simulation's
// panels (a fit's page: measured against fitted, residuals); columns in `points` are drawn
// as markers.
(function () {
  "use strict";
  const root = document.getElementById("plots");
  if (!root || !window.uPlot) return;
  const ids = root.dataset.jobs.split(",").filter(Boolean);
  const labels = JSON.parse(root.dataset.labels || "[]");
  // data-linear="1": every job has the linear model's columns (linear_comparison);
  // data-measured="1": every job has the sampled controller's readings (sensors).
  const linear = root.dataset.linear === "1";
  const measured = root.dataset.measured === "1";
  const PANELS = root.dataset.panels ? JSON.parse(root.dataset.panels) : [
    { title: "Positions [m]", cols: ["capsule_position", "capsule_position_desired", "inner_position"]
      .concat(linear ? ["capsule_position_linear", "inner_position_linear"] : [])
      .concat(measured ? ["inner_position_measured"] : []) },
    { title: "Velocities [m/s]", cols: ["capsule_velocity", "inner_velocity"]
      .concat(linear ? ["capsule_velocity_linear", "inner_velocity_linear"] : []) },
    { title: "Accelerations [m/s^2]", cols: ["capsule_acceleration", "inner_acceleration"] },
    { title: "Actuator force [N]", cols: ["force"] },
  ];
  const COLORS = ["#0b4f9c", "#c0392b", "#1b6e2f", "#7a5800", "#6c3483", "#117a8b"];
  const DASH = [[], [6, 4], [2, 3]];
  const columns = [...new Set(PANELS.flatMap((p) => p.cols))];
  const state = { charts: [], full: null, window: null, syncing: false, loads: 0 };
  window.capsubotPlots = state;

  async function fetchWindow(t0, t1) {
    const points = Math.max(500, Math.min(20000, 2 * (root.clientWidth || 1000)));
    const q = "columns=" + columns.join(",") + "&points=" + points +
      (t0 == null ? "" : "&t0=" + t0 + "&t1=" + t1);
    const answers = await Promise.all(ids.map((id) =>
      fetch("/v1/jobs/" + encodeURIComponent(id) + "/series?" + q).then((r) => {
        if (!r.ok) throw new Error("series of " + id + ": HTTP " + r.status);
        return r.json();
      })));
    return answers.map((a) => a.columns);
  }

  // One aligned table per panel: x = the union of the jobs' times, a series per job and column.
  function tables(perJob) {
    return PANELS.map((p) => {
      const parts = perJob.map((c) => [c.t, ...p.cols.map((n) => c[n])]);
      return parts.length === 1 ? parts[0] : uPlot.join(parts);
    });
  }

  const fmt = (u, v) => (v == null ? "-" : String(v));

  function makeChart(panel, data, width) {
    const series = [{ label: "t [s]", value: fmt }];
    ids.forEach((id, j) => panel.cols.forEach((c, k) => series.push({
      label: (ids.length > 1 ? (labels[j] || id) + ": " : "") + c,
      stroke: COLORS[(ids.length > 1 ? j : k) % COLORS.length],
      dash: ids.length > 1 ? DASH[k % DASH.length]
        : (c.endsWith("_linear") ? DASH[1] : (c.endsWith("_measured") ? DASH[2] : [])),
      width: 1.5, spanGaps: true, value: fmt,
      ...((panel.points || []).includes(c)
        ? { paths: () => null, points: { show: true, size: 5, fill: COLORS[k % COLORS.length] } } : {}),
    })));
    const div = document.createElement("div");
    div.className = "chart";
    root.appendChild(div);
    const chart = new uPlot({
      title: panel.title, width, height: 220, series,
      scales: { x: { time: false } },
      // uPlot's own tick labels round sub-millimetre values to a fixed count of decimals
      // (and lose their sign): four significant digits instead.
      axes: [{ label: "t [s]" }, { size: 70, values: (u, splits) => splits.map((v) => String(+v.toPrecision(4))) }],
      legend: { live: true },
      cursor: {
        sync: { key: "capsubot-" + ids.join(","), setSeries: false },
        drag: { x: true, y: false, setScale: true },
        bind: { dblclick: () => () => { reset(); return null; } },
      },
      hooks: { setScale: [(u, key) => { if (key === "x") linked(u); }] },
    }, data, div);
    chart.root.dataset.panel = panel.cols[0];
    return chart;
  }

  let timer = null;
  function linked(source) {
    if (state.syncing) return;
    const { min, max } = source.scales.x;
    state.syncing = true;
    for (const c of state.charts) if (c !== source) c.setScale("x", { min, max });
    state.syncing = false;
    clearTimeout(timer);
    timer = setTimeout(() => load(min, max), 120);
  }

  async function load(t0, t1) {
    const whole = state.full && t0 <= state.full[0] && t1 >= state.full[1];
    const perJob = whole ? state.fullData : await fetchWindow(t0, t1);
    const data = tables(perJob);
    state.syncing = true;
    state.charts.forEach((c, i) => { c.setData(data[i], false); c.setScale("x", { min: t0, max: t1 }); });
    state.syncing = false;
    state.window = [t0, t1];
    state.loads += 1;
    root.dataset.window = t0 + "," + t1;
  }

  function reset() {
    if (!state.full) return;
    load(state.full[0], state.full[1]);
  }

  async function init() {
    const perJob = await fetchWindow(null, null);
    const tmin = Math.min(...perJob.map((c) => c.t[0]));
    const tmax = Math.max(...perJob.map((c) => c.t[c.t.length - 1]));
    state.full = [tmin, tmax];
    state.fullData = perJob;
    state.window = [tmin, tmax];
    const width = Math.max(400, (root.clientWidth || 1000) - 10);
    const data = tables(perJob);
    state.charts = PANELS.map((p, i) => makeChart(p, data[i], width));
    const button = document.createElement("button");
    button.type = "button";
    button.textContent = "Reset zoom";
    button.addEventListener("click", reset);
    root.insertBefore(button, root.firstChild);
    const fallback = document.getElementById("plots-svg");
    if (fallback) fallback.hidden = true;
    root.dataset.ready = "1";
  }

  init().catch((e) => { root.dataset.error = String(e); });
})();
