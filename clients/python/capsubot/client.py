"""The client, its jobs and their results, over the server's HTTP/JSON API."""

import json
import os
import time
import urllib.error
import urllib.parse
import urllib.request

from . import errors

_TERMINAL = ("succeeded", "failed", "cancelled")


def _spec_text(spec):
    """A spec as JSON text: a dict (or list), a path to a JSON file, or JSON text."""
    if isinstance(spec, (dict, list)):
        return json.dumps(spec)
    if isinstance(spec, os.PathLike) or (isinstance(spec, str) and not spec.lstrip().startswith("{")):
        with open(spec, encoding="utf-8") as f:
            return f.read()
    if isinstance(spec, str):
        return spec
    raise TypeError(f"a spec is a dict, a path or JSON text, not {type(spec).__name__}")


class Client:
    """A capsubot-server at `url` (e.g. `http://127.0.0.1:8080`). `token` is its
    --auth-token, sent as `Authorization: Bearer` with every request. `timeout` [s] bounds
    each request (not a job's run: see Job.wait)."""

    def __init__(self, url, token=None, timeout=30.0):
        if "://" not in url:
            url = "http://" + url  # host:port, as --addr-file writes it
        self.url = url.rstrip("/")
        self.token = token
        self.timeout = timeout

    def __repr__(self):
        return f"Client({self.url!r})"

    # -- transport

    def _open(self, method, path, body=None, headers=None, timeout=None):
        h = {"Accept": "application/json"}
        if body is not None:
            h["Content-Type"] = "application/json"
        if self.token:
            h["Authorization"] = f"Bearer {self.token}"
        h.update(headers or {})
        req = urllib.request.Request(self.url + path, data=body, headers=h, method=method)
        try:
            return urllib.request.urlopen(req, timeout=timeout or self.timeout)
        except urllib.error.HTTPError as e:
            raise errors.from_answer(e.code, e.read(), e.headers) from None
        except urllib.error.URLError as e:
            raise errors.ServerError(f"cannot reach {self.url}: {e.reason}") from None

    def _json(self, method, path, body=None, headers=None, timeout=None):
        with self._open(method, path, body, headers, timeout) as r:
            return json.loads(r.read())

    # -- jobs

    def submit(self, spec, priority=0, idempotency_key=None, dedupe=False, wait=None):
        """Validates and queues a job spec (a dict, a path to a JSON file, or JSON text).
        With `wait` [s] (0..300) the server answers once the job ended, if it ends within
        that time. Raises InvalidSpec naming the bad field."""
        return self._submit("/v1/jobs", _spec_text(spec), priority, idempotency_key, dedupe, wait)

    def fit(self, fit, priority=0, idempotency_key=None, dedupe=False, wait=None):
        """Queues a friction identification (`POST /v1/fits`; a dict, a path or JSON text
        of the `capsubot fit` format with its `data` inline) and returns its Job: progress
        events carry `fit` (iteration, cost), `result()` is a FitResult. Options as submit."""
        return self._submit("/v1/fits", _spec_text(fit), priority, idempotency_key, dedupe, wait)

    def _submit(self, path, text, priority, idempotency_key, dedupe, wait):
        q = {"priority": priority}
        if dedupe:
            q["dedupe"] = "true"
        if wait is not None:
            q["wait"] = wait
        headers = {"Idempotency-Key": idempotency_key} if idempotency_key else None
        timeout = self.timeout + (wait or 0)
        view = self._json("POST", path + "?" + urllib.parse.urlencode(q), text.encode(), headers, timeout)
        return Job(self, view)

    def submit_many(self, specs, priority=0):
        """Queues several specs in one transaction (the batch endpoint). Answers, in order,
        a Job for each queued spec and the CapsubotError (InvalidSpec, ...) of each refused
        one."""
        jobs = [{"spec": json.loads(_spec_text(s)), "priority": priority} for s in specs]
        answer = self._json("POST", "/v1/jobs:batch", json.dumps({"jobs": jobs}).encode())
        out = []
        for item in answer["jobs"]:
            if "id" not in item:  # a refused spec: {"error": problem}
                p = item["error"]
                out.append(errors.from_answer(p.get("status", 400), json.dumps(p).encode(), {}))
            else:
                out.append(Job(self, item))
        return out

    def job(self, job_id):
        """The job with this id (NotFound when there is none)."""
        return Job(self, self._json("GET", "/v1/jobs/" + urllib.parse.quote(job_id, safe="")))

    def jobs(self, state=None, limit=None, page_size=100):
        """Jobs newest first, in `state` (queued, running, succeeded, failed, cancelled) when
        given, at most `limit` of them (all when None), fetched page by page."""
        out, cursor = [], None
        while limit is None or len(out) < limit:
            q = {"limit": page_size if limit is None else min(page_size, limit - len(out))}
            if state:
                q["state"] = state
            if cursor:
                q["cursor"] = cursor
            page = self._json("GET", "/v1/jobs?" + urllib.parse.urlencode(q))
            out += [Job(self, v) for v in page["jobs"]]
            cursor = page.get("next_cursor")
            if not cursor:
                break
        return out

    # -- stateless computations

    def design(self, spec):
        """One profile cycle designed from the closed forms (`capsubot design`)."""
        return self._json("POST", "/v1/design", _spec_text(spec).encode())

    def linearize(self, spec):
        """A, B, C, D of the smooth-sign model at an operating point (`capsubot linearize`)."""
        return self._json("POST", "/v1/linearize", _spec_text(spec).encode())


class Job:
    """A job as the server last described it. `state` is one of queued, running, succeeded,
    failed, cancelled; times are RFC 3339 strings; `summary` is the result's summary (a dict)
    once it succeeded. `refresh()` asks again."""

    def __init__(self, client, view):
        self._client = client
        self._view = view

    def __repr__(self):
        return f"Job({self.id!r}, state={self.state!r}, name={self.name!r})"

    def __getattr__(self, name):
        try:
            return self._view[name]
        except KeyError:
            raise AttributeError(name) from None

    @property
    def view(self):
        """The job as the server's JSON (`GET /v1/jobs/{id}`)."""
        return dict(self._view)

    @property
    def done(self):
        return self.state in _TERMINAL

    def refresh(self):
        self._view = self._client._json("GET", f"/v1/jobs/{self.id}")
        return self

    def events(self, timeout=None):
        """The job's server-sent events as (name, data) pairs: a `snapshot`, `started`,
        `progress` (fraction, simulated_time [s], tracking_error [m], ...), ending with
        `finished`. `timeout` [s] bounds the silence between two events."""
        r = self._client._open(
            "GET", f"/v1/jobs/{self.id}/events", headers={"Accept": "text/event-stream"},
            timeout=timeout or max(self._client.timeout, 60.0),
        )
        with r:
            name, data = None, []
            for raw in r:
                line = raw.decode("utf-8").rstrip("\r\n")
                if line.startswith("event:"):
                    name = line[6:].strip()
                elif line.startswith("data:"):
                    data.append(line[5:].lstrip())
                elif line == "" and (name or data):
                    yield name or "message", json.loads("\n".join(data)) if data else None
                    if name == "finished":
                        return
                    name, data = None, []

    def wait(self, timeout=None, progress=None):
        """Follows the job until it ends and returns it, refreshed. `progress`, if given, is
        called with each progress event's data. Raises TimeoutError after `timeout` [s]."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self.done:
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                raise TimeoutError(f"job {self.id} still {self.state} after {timeout} s")
            try:
                for name, data in self.events(timeout=left):
                    if name == "progress" and progress:
                        progress(data)
                    if deadline is not None and time.monotonic() > deadline:
                        break
                    if name == "finished":
                        break
            except (TimeoutError, OSError) as e:
                if deadline is not None and time.monotonic() >= deadline:
                    raise TimeoutError(f"job {self.id} still running after {timeout} s") from e
            self.refresh()
        return self

    def result(self):
        """The result of a succeeded job (Conflict while it has not succeeded): a Result, or
        a FitResult for a fit."""
        document = self._client._json("GET", f"/v1/jobs/{self.id}/result")
        return FitResult(document) if self.kind == "fit" else Result(document)

    def cancel(self):
        """Cancels a queued or running job; returns it as the server then describes it (a
        running job is still `running` until its worker stops it, moments later: `wait()`)."""
        self._view = self._client._json("POST", f"/v1/jobs/{self.id}/cancel", b"{}")
        return self


class Result:
    """A simulation result: `summary` (dict), `series` (a pandas DataFrame indexed by sample,
    columns t [s], capsule_position [m], ..., force [N]; a dict of lists without pandas),
    `cycles`, `segments`, `events`, `warnings` (lists of dicts), `document` (the whole JSON)."""

    def __init__(self, document):
        self.document = document
        self.summary = document.get("summary", {})
        self.cycles = document.get("cycles", [])
        self.segments = document.get("segments", [])
        self.events = document.get("events", [])
        self.warnings = document.get("warnings", [])
        series = document.get("series", {})
        try:
            import pandas
        except ImportError:
            pandas = None
        self.series = pandas.DataFrame(series) if pandas is not None else series

    def __repr__(self):
        n = len(self.document.get("series", {}).get("t", []))
        return f"Result({n} samples, {len(self.cycles)} cycles)"


class FitResult:
    """A fit: `parameters` and `standard_errors` (dicts by path; a standard error is None
    when the data do not determine it), `names` and `correlation`, `residual_rms` [m],
    `iterations`, `evaluations`, `converged`, `message`, `warnings`, and `fitted` (a pandas
    DataFrame of t [s], capsule_position_measured, capsule_position_fitted, residual [m]; a
    dict of lists without pandas), `document` (the whole JSON)."""

    def __init__(self, document):
        self.document = document
        for key in ("parameters", "standard_errors", "names", "correlation", "residual_rms",
                    "iterations", "evaluations", "converged", "message", "warnings"):
            setattr(self, key, document[key])
        try:
            import pandas
        except ImportError:
            pandas = None
        fitted = document["fitted"]
        self.fitted = pandas.DataFrame(fitted) if pandas is not None else fitted

    def __repr__(self):
        return f"FitResult({self.parameters}, converged={self.converged})"
