"""The client, its jobs and their results, over the server's HTTP/JSON API."""

import http.client
import json
import logging
import os
import random
import threading
import time
import urllib.parse

from . import errors

_TERMINAL = ("succeeded", "failed", "cancelled")

_log = logging.getLogger("capsubot")

# Backoff without a server delay: 0.25 s doubled per retry up to 10 s, drawn from the upper
# half (jitter, so that many clients do not come back in step).
_BACKOFF_FIRST = 0.25
_BACKOFF_CAP = 10.0

# A kept-alive connection idle longer than this is replaced before a request that is not safe
# to repeat: the server may have closed it meanwhile, and a request lost on a closed
# connection could not be told from one the server stored.
_FRESH_FOR = 4.0


class _Lost(Exception):
    """A request whose connection failed (refused, reset, closed, timed out)."""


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
    each request (not a job's run: see Job.wait).

    `retries` (default 10) and `retry_deadline` [s] (default 120) govern retries: a 429 or
    503 (a full queue, a replica shutting down, a store outage: the server stored nothing) is
    retried for any call after the server's Retry-After, else after capped exponential
    backoff with jitter; a failed connection only for calls safe to repeat (reads, cancels,
    submissions with an idempotency key). Each wait is logged on the `capsubot` logger.
    One HTTP/1.1 connection is kept alive per thread."""

    def __init__(self, url, token=None, timeout=30.0, retries=10, retry_deadline=120.0):
        if "://" not in url:
            url = "http://" + url  # host:port, as --addr-file writes it
        self.url = url.rstrip("/")
        parts = urllib.parse.urlsplit(self.url)
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise ValueError(f"url: an http:// or https:// address, got {url!r}")
        self._https = parts.scheme == "https"
        self._host, self._port = parts.hostname, parts.port
        self._prefix = parts.path
        self.token = token
        self.timeout = timeout
        if int(retries) != retries or retries < 0:
            raise ValueError(f"retries: a whole number >= 0, got {retries!r}")
        if not 0 <= retry_deadline <= 86400:
            raise ValueError(f"retry_deadline: seconds within 0..86400, got {retry_deadline!r}")
        self.retries = int(retries)
        self.retry_deadline = float(retry_deadline)
        self._local = threading.local()

    def __repr__(self):
        return f"Client({self.url!r})"

    # -- transport

    def _connect(self, timeout):
        cls = http.client.HTTPSConnection if self._https else http.client.HTTPConnection
        return cls(self._host, self._port, timeout=timeout)

    def _connection(self, timeout, safe):
        """This thread's kept-alive connection (a new one when there is none, or when it has
        idled past _FRESH_FOR before an unsafe request)."""
        conn = getattr(self._local, "conn", None)
        idle = time.monotonic() - getattr(self._local, "used", 0.0)
        if conn is not None and not safe and idle > _FRESH_FOR:
            conn.close()
            conn = None
        if conn is None:
            conn = self._local.conn = self._connect(timeout)
        conn.timeout = timeout
        if conn.sock is not None:
            conn.sock.settimeout(timeout)
        return conn

    def _drop_connection(self):
        conn = getattr(self._local, "conn", None)
        if conn is not None:
            conn.close()
        self._local.conn = None

    def _headers(self, body, headers):
        h = {"Accept": "application/json"}
        if body is not None:
            h["Content-Type"] = "application/json"
        if self.token:
            h["Authorization"] = f"Bearer {self.token}"
        h.update(headers or {})
        return h

    def _once(self, method, path, body, headers, timeout, safe):
        """One request on the kept-alive connection: (status, headers, body)."""
        conn = self._connection(timeout, safe)
        try:
            conn.request(method, self._prefix + path, body=body, headers=self._headers(body, headers))
            r = conn.getresponse()
            data = r.read()
        except (OSError, http.client.HTTPException) as e:
            self._drop_connection()
            raise _Lost(str(e) or type(e).__name__) from e
        self._local.used = time.monotonic()
        if r.will_close:
            self._drop_connection()
        return r.status, r.headers, data

    def _request(self, method, path, body=None, headers=None, timeout=None, safe=True, hopeless=None):
        """The body of a 2xx answer, retrying as the class says (not a refusal `hopeless`
        says waiting cannot mend); raises the answer's error."""
        timeout = timeout or self.timeout
        start, n = time.monotonic(), 0
        while True:
            try:
                status, h, data = self._once(method, path, body, headers, timeout, safe)
            except _Lost as e:
                if not safe:
                    raise errors.ServerError(f"cannot reach {self.url}: {e}") from None
                error, server_delay = errors.ServerError(f"cannot reach {self.url}: {e}"), None
            else:
                if status < 300:
                    return data
                error = errors.from_answer(status, data, h)
                if status not in (429, 503) or (hopeless is not None and hopeless(error)):
                    raise error
                retry = h.get("Retry-After")
                server_delay = float(retry) if retry and retry.strip().isdigit() else None
            if n >= self.retries:
                if n:
                    error.args = (f"{error.args[0]}; gave up after {n + 1} attempts (retries={self.retries})",)
                    error.detail = error.args[0]
                raise error
            n += 1
            if server_delay is not None:
                wait = server_delay * (1 + 0.25 * random.random())
            else:
                wait = min(_BACKOFF_FIRST * 2 ** (n - 1), _BACKOFF_CAP) * (0.5 + 0.5 * random.random())
            elapsed = time.monotonic() - start
            if elapsed + wait > self.retry_deadline:
                error.args = (f"{error.args[0]}; gave up after {n} attempts in {elapsed:.1f} s "
                              f"(retry_deadline={self.retry_deadline:g} s)",)
                error.detail = error.args[0]
                raise error
            _log.warning("%s; retrying in %.1f s (retry %d of %d)", error.args[0], wait, n, self.retries)
            time.sleep(wait)

    def _open(self, method, path, body=None, headers=None, timeout=None):
        """A streaming answer (server-sent events) on a connection of its own, closed with
        the answer."""
        timeout = timeout or self.timeout
        conn = self._connect(timeout)
        try:
            conn.request(method, self._prefix + path, body=body, headers=self._headers(body, headers))
            r = conn.getresponse()
        except (OSError, http.client.HTTPException) as e:
            conn.close()
            raise errors.ServerError(f"cannot reach {self.url}: {e}") from None
        if r.status >= 300:
            data = r.read()
            conn.close()
            raise errors.from_answer(r.status, data, r.headers)
        return _Stream(conn, r)

    def _json(self, method, path, body=None, headers=None, timeout=None, safe=True, hopeless=None):
        return json.loads(self._request(method, path, body, headers, timeout, safe, hopeless))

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
        view = self._json("POST", path + "?" + urllib.parse.urlencode(q), text.encode(), headers, timeout,
                          safe=bool(idempotency_key))
        return Job(self, view)

    def submit_many(self, specs, priority=0):
        """Queues several specs, in one transaction (the batch endpoint) when they fit the
        server's queue limit, else in batches of that size, each retried while the queue is
        full. Answers, in order, a Job for each queued spec and the CapsubotError
        (InvalidSpec, ...) of each refused one."""
        jobs = [{"spec": json.loads(_spec_text(s)), "priority": priority} for s in specs]
        pending, items = [jobs], []
        while pending:
            batch = pending.pop(0)
            def never_fits(e, n=len(batch)):
                limit = e.problem.get("limit")
                return isinstance(e, errors.QueueFull) and isinstance(limit, int) and n > max(limit, 1)

            try:
                answer = self._json("POST", "/v1/jobs:batch", json.dumps({"jobs": batch}).encode(),
                                    safe=False, hopeless=never_fits)
            except errors.QueueFull as e:
                if not never_fits(e):
                    raise
                limit = e.problem["limit"]
                size = max(limit, 1)
                _log.warning("a batch of %d jobs cannot fit the queue limit of %d: sending batches of %d",
                             len(batch), limit, size)
                pending[:0] = [batch[i:i + size] for i in range(0, len(batch), size)]
                continue
            items += answer["jobs"]
        out = []
        for item in items:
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


class _Stream:
    """A streaming answer that closes its own connection."""

    def __init__(self, conn, response):
        self._conn, self._response = conn, response

    def __iter__(self):
        return iter(self._response)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        self._response.close()
        self._conn.close()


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
