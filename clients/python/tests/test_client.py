"""The package against a real capsubot-server (started per test module on a free port with a
fresh database). Expected values come from the server's raw HTTP answers, read here with
urllib, not through the client."""

import builtins
import json
import os
import sys
import urllib.request

import pytest

import capsubot

ROOT = os.environ.get("CAPSUBOT_ROOT", os.path.join(os.path.dirname(__file__), "..", "..", ".."))
EXAMPLES = os.path.join(ROOT, "examples")
sys.path.insert(0, os.path.join(ROOT, "tests", "support"))
import capsubot_server  # noqa: E402


@pytest.fixture(scope="module")
def server():
    with capsubot_server.running(os.environ["CAPSUBOT_SERVER_BIN"]) as addr:
        yield "http://" + addr


def raw(url):
    with urllib.request.urlopen(url) as r:
        return json.loads(r.read())


def example(name):
    with open(os.path.join(EXAMPLES, name)) as f:
        return json.load(f)


def slow_spec(name):
    spec = example("thesis_triangle_coulomb.json")
    spec["name"] = name
    spec["integrator"] = {"method": "rk4", "dt": 1e-6, "output_dt": 1e-3}
    return spec


def test_submit_wait_and_read_the_result(server):
    client = capsubot.Client(server)
    job = client.submit(os.path.join(EXAMPLES, "utorque_forward_cycle.json"))
    assert job.state in ("queued", "running", "succeeded")
    seen = []
    job.wait(timeout=60, progress=seen.append)
    assert job.state == "succeeded" and job.done, job
    result = job.result()
    document = raw(f"{server}/v1/jobs/{job.id}/result")
    assert result.summary == document["summary"]
    assert job.summary == document["summary"], "the job's summary is the result's"
    assert list(result.series.columns) == list(document["series"].keys())
    assert result.series["capsule_position"].tolist() == document["series"]["capsule_position"]
    assert len(result.series) == len(document["series"]["t"])
    assert result.cycles == document["cycles"] and result.events == document["events"]


def test_progress_streams_from_snapshot_to_finished(server):
    client = capsubot.Client(server)
    job = client.submit(slow_spec("python progress"))
    names = [name for name, _ in job.events(timeout=60)]
    assert names[0] == "snapshot" and names[-1] == "finished", names
    assert "progress" in names, names
    assert job.refresh().state == "succeeded"
    assert job.result().summary["tracking"]["rms_error"] < 1e-3


def test_a_bad_spec_names_its_field(server):
    client = capsubot.Client(server)
    spec = example("utorque_forward_cycle.json")
    spec["plant"]["capsule_mass"] = -1
    with pytest.raises(capsubot.InvalidSpec) as e:
        client.submit(spec)
    assert e.value.status == 400
    assert e.value.field == "plant.capsule_mass"
    assert e.value.reason and e.value.type == "/problems/invalid-argument"
    with pytest.raises(capsubot.NotFound):
        client.job("no-such-job")


def test_batches_lists_waits_and_cancels(server):
    client = capsubot.Client(server)
    bad = example("utorque_forward_cycle.json")
    bad["integrator"] = {"method": "rk4", "dt": -1}
    answers = client.submit_many([example("utorque_backward_cycle.json"), bad])
    assert isinstance(answers[0], capsubot.Job)
    assert isinstance(answers[1], capsubot.InvalidSpec)
    assert answers[1].field.startswith("jobs[1].spec.integrator"), answers[1].field
    waited = client.submit(example("contrarium_forward_cycle.json"), wait=30)
    assert waited.state == "succeeded", waited
    slow = client.submit(slow_spec("python cancel"))
    # A queued job is cancelled at once; a running one stops at its next progress check.
    assert slow.cancel().wait(timeout=30).state == "cancelled"
    cancelled = {j.id for j in client.jobs(state="cancelled")}
    assert slow.id in cancelled
    listed = client.jobs(limit=3, page_size=2)
    expected = [j["id"] for j in raw(f"{server}/v1/jobs?limit=3")["jobs"]]
    assert [j.id for j in listed] == expected, "pages joined newest first"
    with pytest.raises(capsubot.Conflict):
        slow.result()


def test_wait_times_out(server):
    job = capsubot.Client(server).submit(slow_spec("python timeout"))
    with pytest.raises(TimeoutError):
        job.wait(timeout=0.2)
    job.cancel()


def test_without_pandas_the_series_is_a_dict_of_lists(server, monkeypatch):
    real_import = builtins.__import__

    def no_pandas(name, *args, **kwargs):
        if name == "pandas":
            raise ImportError("no pandas here")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_pandas)
    job = capsubot.Client(server).submit(example("utorque_forward_cycle.json"), wait=30)
    series = job.result().series
    assert isinstance(series, dict)
    assert series["t"] == raw(f"{server}/v1/jobs/{job.id}/result")["series"]["t"]


def test_the_token_is_sent():
    with capsubot_server.running(os.environ["CAPSUBOT_SERVER_BIN"], "--auth-token", "s3cret") as addr:
        url = "http://" + addr
        with pytest.raises(capsubot.Unauthenticated):
            capsubot.Client(url).submit(example("utorque_forward_cycle.json"))
        job = capsubot.Client(url, token="s3cret").submit(example("utorque_forward_cycle.json"), wait=30)
        assert job.state == "succeeded"


def test_the_readme_example_runs_as_written(server):
    with open(os.path.join(ROOT, "README.md")) as f:
        readme = f.read()
    block = readme.split("<!-- python-example -->")[1].split("<!-- /python-example -->")[0]
    code = block.split("```python\n")[1].split("```")[0]
    env = {"CAPSUBOT_URL": server}
    cwd = os.getcwd()
    os.chdir(ROOT)
    try:
        old = os.environ.get("CAPSUBOT_URL")
        os.environ.update(env)
        namespace = {}
        exec(compile(code, "README.md", "exec"), namespace)
    finally:
        os.chdir(cwd)
        if old is None:
            os.environ.pop("CAPSUBOT_URL", None)
    assert namespace["result"].summary["tracking"]["rms_error"] < 1e-3


def test_a_fit_runs_on_the_server(server):
    client = capsubot.Client(server)
    fit = example("fit_friction.json")
    with open(os.path.join(EXAMPLES, fit["data"])) as f:
        rows = [line.split(",") for line in f.read().split()[1:]]
    fit["data"] = {"t": [float(r[0]) for r in rows], "capsule_position": [float(r[1]) for r in rows]}
    job = client.fit(fit, wait=60)
    assert job.state == "succeeded" and job.kind == "fit", job
    result = job.result()
    document = raw(f"{server}/v1/jobs/{job.id}/result")
    assert isinstance(result, capsubot.FitResult)
    assert result.parameters == document["parameters"]
    assert result.standard_errors == document["standard_errors"]
    assert result.converged and result.residual_rms == document["residual_rms"]
    assert result.fitted["capsule_position_fitted"].tolist() == document["fitted"]["capsule_position_fitted"]
    assert job.summary["parameters"] == document["parameters"]
    fit["parameters"]["friction.ground.mu"]["initial"] = 5.0
    with pytest.raises(capsubot.InvalidSpec) as e:
        client.fit(fit)
    assert e.value.field == "parameters.friction.ground.mu.initial"


def test_one_connection_is_kept_alive_across_calls(server):
    client = capsubot.Client(server)
    job = client.submit(example("utorque_forward_cycle.json"), wait=30)
    port = client._local.conn.sock.getsockname()[1]
    for _ in range(20):
        job.refresh()
        client.jobs(limit=5)
    job.result()
    assert client._local.conn.sock.getsockname()[1] == port, "the same TCP connection"


def test_submit_many_waits_for_a_full_queue_and_splits_a_batch_that_never_fits(caplog):
    specs = []
    for i in range(200):
        spec = example("utorque_forward_cycle.json")
        spec["friction"]["ground"]["mu"] = 0.1 + 0.001 * i
        specs.append(spec)
    with capsubot_server.running(os.environ["CAPSUBOT_SERVER_BIN"], "--queue-limit", "10") as addr:
        client = capsubot.Client("http://" + addr)
        with caplog.at_level("WARNING", logger="capsubot"):
            jobs = client.submit_many(specs)
        assert len(jobs) == 200
        assert all(isinstance(j, capsubot.Job) for j in jobs), [j for j in jobs if not isinstance(j, capsubot.Job)]
        messages = [r.getMessage() for r in caplog.records]
        assert any("cannot fit the queue limit of 10" in m for m in messages), messages
        assert any("retrying in" in m for m in messages), messages
        for j in jobs:
            assert j.wait(timeout=60).state == "succeeded"
        assert jobs[0].engine["revision"] == raw("http://" + addr + "/v1/jobs/" + jobs[0].id)["engine"]["revision"]


def test_a_server_that_stays_down_ends_with_a_clear_error_after_the_deadline():
    import socket
    import time as _time

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    client = capsubot.Client(f"http://127.0.0.1:{port}", retries=100, retry_deadline=1.5)
    t0 = _time.monotonic()
    with pytest.raises(capsubot.ServerError) as e:
        client.jobs()
    assert "cannot reach" in str(e.value) and "retry_deadline=1.5 s" in str(e.value), str(e.value)
    assert _time.monotonic() - t0 < 10
    with pytest.raises(capsubot.ServerError) as e:
        capsubot.Client(f"http://127.0.0.1:{port}", retries=0).submit(example("utorque_forward_cycle.json"))
    assert "gave up" not in str(e.value), "no retries: the first error as it is"
    with pytest.raises(ValueError):
        capsubot.Client("http://127.0.0.1:1", retries=-1)
