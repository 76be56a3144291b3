"""Browser test of the dashboard's live list and interactive plots, in headless Chromium
(Debian's, driven by Playwright) against a real capsubot-server on a free port.

- A list page with more than six live jobs keeps answering: while ten jobs run, a request
  from the page is answered in well under a second (one multiplexed event stream, not a
  connection per row), and every row reaches its final state without a reload.
- A job page: dragging across the first chart zooms every panel to that window (one cycle),
  the server sends that window's samples, and the hovered values in the legend equal the
  stored series at the hovered time; double-click resets.
- A comparison page: zooming one panel zooms the others.

    python3 tests/browser/dashboard.py target/release/capsubot-server
"""
import json
import os
import sys
import time
import urllib.request

from playwright.sync_api import sync_playwright

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.join(ROOT, "tests", "support"))
import capsubot_server  # noqa: E402
CHROMIUM = os.environ.get("CHROMIUM", "/usr/bin/chromium")


def post(url, body):
    req = urllib.request.Request(url, data=json.dumps(body).encode(), method="POST",
                                 headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req) as r:
        return json.loads(r.read())


def get(url):
    with urllib.request.urlopen(url) as r:
        return json.loads(r.read())


def example(name):
    with open(os.path.join(ROOT, "examples", name)) as f:
        return json.load(f)


def slow(name, dt):
    spec = example("thesis_triangle_coulomb.json")
    spec["name"] = name
    spec["integrator"] = {"method": "rk4", "dt": dt, "output_dt": 1e-3}
    return spec


def check_live_list(page, base):
    ids = [post(f"{base}/v1/jobs", slow(f"live {i}", 2e-6))["id"] for i in range(10)]
    streams = []
    page.on("request", lambda r: streams.append(r.url) if "/events" in r.url else None)
    page.goto(base + "/")
    live = page.eval_on_selector_all("progress[data-job]", "els => els.length")
    assert live == 10, f"{live} live rows"
    # While all ten are live, the page still gets answers at once.
    for _ in range(3):
        took = page.evaluate("""async () => { const t = performance.now();
            const r = await fetch('/v1/jobs?limit=1'); await r.json(); return performance.now() - t; }""")
        assert took < 1000, f"a request from the page took {took:.0f} ms"
    assert len(streams) == 1 and "/v1/events?ids=" in streams[0], streams
    wait(page, """() => [...document.querySelectorAll('tr[data-job-row] [data-state]')]
        .every(c => c.dataset.state === 'succeeded')""", timeout=120_000)
    states = {get(f"{base}/v1/jobs/{i}")["state"] for i in ids}
    assert states == {"succeeded"}, states
    return ids


def wait(page, expr, arg=None, timeout=10_000):
    """Polls `expr` (a JS function of `arg`) until it is truthy. (Playwright's own
    wait_for_function evaluates a string inside the page, which the dashboard's CSP forbids.)"""
    deadline = time.monotonic() + timeout / 1000
    while True:
        if page.evaluate(expr, arg):
            return
        if time.monotonic() > deadline:
            raise TimeoutError(f"still false after {timeout} ms: {expr}")
        time.sleep(0.05)


def chart_box(page, index):
    return page.evaluate("""(i) => { const c = window.capsubotPlots.charts[i];
        const r = c.over.getBoundingClientRect(); return {left: r.left, top: r.top, width: r.width, height: r.height}; }""", index)


def drag_zoom(page, index, t0, t1):
    box = chart_box(page, index)
    x0, x1 = page.evaluate("""([i, a, b]) => { const c = window.capsubotPlots.charts[i];
        return [c.valToPos(a, 'x'), c.valToPos(b, 'x')]; }""", [index, t0, t1])
    y = box["top"] + box["height"] / 2
    loads = page.evaluate("window.capsubotPlots.loads")
    page.mouse.move(box["left"] + x0, y)
    page.mouse.down()
    page.mouse.move(box["left"] + (x0 + x1) / 2, y, steps=5)
    page.mouse.move(box["left"] + x1, y, steps=5)
    page.mouse.up()
    wait(page, "(n) => window.capsubotPlots.loads > n", loads)


def scales(page):
    return page.evaluate("window.capsubotPlots.charts.map(c => [c.scales.x.min, c.scales.x.max])")


def check_job_page(page, base, job_id):
    page.goto(f"{base}/jobs/{job_id}")
    wait(page, "() => document.getElementById('plots').dataset.ready === '1'", timeout=15_000)
    assert page.evaluate("document.getElementById('plots-svg').hidden"), "the SVG fallback stays shown"
    assert page.evaluate("window.capsubotPlots.charts.length") == 4
    stored = get(f"{base}/v1/jobs/{job_id}/result")["series"]
    cycle = get(f"{base}/v1/jobs/{job_id}/result")["cycles"][3]
    t0, t1 = cycle["start"], cycle["start"] + cycle["duration"]
    # The mouse lands on whole pixels: the window is the cycle's to within two of them.
    px = page.evaluate("() => { const c = window.capsubotPlots.charts[0]; return c.posToVal(2, 'x') - c.posToVal(0, 'x'); }")
    drag_zoom(page, 0, t0, t1)
    got = scales(page)
    for lo, hi in got:
        assert abs(lo - t0) < px and abs(hi - t1) < px, (got, t0, t1, px)
    assert got.count(got[0]) == 4, f"panels not linked: {got}"
    window = page.evaluate("document.getElementById('plots').dataset.window")
    assert window, "no window was loaded"
    # Hover at the middle of the cycle; the legend reads the values at the cursor.
    box = chart_box(page, 0)
    page.mouse.move(box["left"] + box["width"] * 0.5, box["top"] + box["height"] * 0.5)
    page.wait_for_timeout(200)
    legend = page.evaluate("""() => { const c = window.capsubotPlots.charts[0];
        const i = c.cursor.idx; return {i, t: c.data[0][i], x: c.data[1][i], xm: c.data[3][i],
        shown: [...c.root.querySelectorAll('.u-legend .u-value')].map(e => e.textContent)}; }""")
    assert legend["i"] is not None, legend
    k = stored["t"].index(legend["t"])
    assert legend["x"] == stored["capsule_position"][k], (legend, stored["capsule_position"][k])
    assert legend["xm"] == stored["inner_position"][k], legend
    assert legend["shown"][0] == str(legend["t"]) or float(legend["shown"][0]) == legend["t"], legend
    assert float(legend["shown"][1]) == stored["capsule_position"][k], legend
    # Double-click resets every panel to the whole run.
    page.mouse.dblclick(box["left"] + box["width"] * 0.5, box["top"] + box["height"] * 0.5)
    wait(page, "(t) => window.capsubotPlots.charts.every(c => c.scales.x.max >= t)",
         stored["t"][-1] * 0.999)
    return legend


def check_compare(page, base, ids):
    page.goto(f"{base}/compare?ids={ids[0]},{ids[1]}")
    wait(page, "() => document.getElementById('plots').dataset.ready === '1'", timeout=15_000)
    drag_zoom(page, 2, 1.0, 1.5)
    got = scales(page)
    assert got.count(got[0]) == 4, f"comparison panels not linked: {got}"
    assert abs(got[0][0] - 1.0) < 0.05 and abs(got[0][1] - 1.5) < 0.05, got
    n_series = page.evaluate("window.capsubotPlots.charts[0].series.length")
    assert n_series == 1 + 2 * 3, f"{n_series} series in the position panel"


def check_linear_overlay(page, base):
    """A linear_comparison job: the position panel overlays the linear model's columns,
    drawn from the stored samples."""
    job = post(f"{base}/v1/jobs?wait=30", example("linear_comparison.json"))
    assert job["state"] == "succeeded", job
    page.goto(f"{base}/jobs/{job['id']}")
    wait(page, "() => document.getElementById('plots').dataset.ready === '1'", timeout=15_000)
    got = page.evaluate("""() => { const c = window.capsubotPlots.charts[0];
        const i = c.series.findIndex(s => s.label === 'capsule_position_linear');
        return {i, n: c.data[0].length, y: i < 0 ? null : Array.from(c.data[i])}; }""")
    assert got["i"] > 0, f"no linear series in the position panel: {got['i']}"
    stored = get(f"{base}/v1/jobs/{job['id']}/result")["series"]["capsule_position_linear"]
    assert got["y"] == stored, "the overlaid linear column is not the stored one"


def fit_with_data():
    """The shipped fit with its CSV data inline (the server takes no file names)."""
    fit = example("fit_friction.json")
    with open(os.path.join(ROOT, "examples", fit["data"])) as f:
        rows = [line.split(",") for line in f.read().split()[1:]]
    fit["data"] = {"t": [float(r[0]) for r in rows], "capsule_position": [float(r[1]) for r in rows]}
    return fit


def check_fit_page(page, base):
    """A fit's page: two charts (measured against fitted, residuals) drawn from the stored
    columns, the measured ones as markers, and the estimates table."""
    job = post(f"{base}/v1/fits?wait=60", fit_with_data())
    assert job["state"] == "succeeded", job
    page.goto(f"{base}/jobs/{job['id']}")
    wait(page, "() => document.getElementById('plots').dataset.ready === '1'", timeout=15_000)
    got = page.evaluate("""() => window.capsubotPlots.charts.map(c => ({
        labels: c.series.map(s => s.label),
        data: c.data.map(d => Array.from(d)),
        lines: c.series.map(s => s.paths == null ? 'none' : typeof s.paths(c, 1, 0, 1)) }))""")
    assert [c["labels"][1:] for c in got] == [
        ["capsule_position_measured", "capsule_position_fitted"], ["residual"]], got
    fitted = get(f"{base}/v1/jobs/{job['id']}/result")["fitted"]
    assert got[0]["data"][0] == fitted["t"]
    assert got[0]["data"][1] == fitted["capsule_position_measured"]
    assert got[0]["data"][2] == fitted["capsule_position_fitted"]
    assert got[1]["data"][1] == fitted["residual"]
    rows = page.locator("table.estimates tbody tr").count()
    assert rows == len(job["summary"]["parameters"]), rows
    return job["summary"]


def main():
    server_bin = sys.argv[1]
    with capsubot_server.running(server_bin) as addr:
        base = "http://" + addr
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
            page = browser.new_page(viewport={"width": 1200, "height": 1400})
            errors = []
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on("response", lambda r: errors.append(f"{r.status} {r.url}") if r.status >= 400 else None)
            ids = check_live_list(page, base)
            legend = check_job_page(page, base, ids[0])
            check_compare(page, base, ids)
            check_linear_overlay(page, base)
            fit = check_fit_page(page, base)
            assert not errors, f"browser errors: {errors}"
            browser.close()
        print(f"browser: live list of 10, hover read t = {legend['t']} s, x_M = {legend['x']} m")
        print(f"browser: fit page of {sorted(fit['parameters'])}")
        print("browser: 1 passed, 0 failed")


if __name__ == "__main__":
    main()
