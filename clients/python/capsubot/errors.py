"""Errors of the capsubot API, one class per kind of problem the server answers (RFC 9457
problem documents: `type`, `title`, `status`, `detail`; bad input adds `field` and `reason`)."""


class CapsubotError(Exception):
    """An error answer of the server, or no answer at all (`status` None)."""

    def __init__(self, detail, status=None, problem=None):
        super().__init__(detail)
        self.detail = detail
        self.status = status
        self.problem = problem or {}

    @property
    def type(self):
        """The problem's URL path on the server, e.g. `/problems/invalid-argument`."""
        return self.problem.get("type")


class InvalidSpec(CapsubotError):
    """HTTP 400: a spec field (or a parameter) is bad. `field` is its JSON path
    (`plant.capsule_mass`, `integrator.output_dt`), `reason` why."""

    @property
    def field(self):
        return self.problem.get("field")

    @property
    def reason(self):
        return self.problem.get("reason")


class Unauthenticated(CapsubotError):
    """HTTP 401: the server wants `token=` (its --auth-token)."""


class NotFound(CapsubotError):
    """HTTP 404: no such job or database."""


class Conflict(CapsubotError):
    """HTTP 409: e.g. the result of a job that has not succeeded, or an idempotency key used
    with another spec."""


class QueueFull(CapsubotError):
    """HTTP 429: the queue is full; retry after `retry_after` seconds."""

    def __init__(self, detail, status=None, problem=None, retry_after=None):
        super().__init__(detail, status, problem)
        self.retry_after = retry_after


class ServerError(CapsubotError):
    """HTTP 5xx, or the server could not be reached."""


_BY_STATUS = {400: InvalidSpec, 401: Unauthenticated, 404: NotFound, 409: Conflict}


def from_answer(status, body, headers):
    """The error of an error answer (a problem document, or any body)."""
    import json

    try:
        problem = json.loads(body)
        if not isinstance(problem, dict):
            problem = {}
    except ValueError:
        problem = {}
    detail = problem.get("detail") or body.decode("utf-8", "replace").strip() or f"HTTP {status}"
    if status == 429:
        retry = headers.get("Retry-After")
        return QueueFull(detail, status, problem, float(retry) if retry else None)
    cls = _BY_STATUS.get(status, ServerError if status >= 500 else CapsubotError)
    return cls(detail, status, problem)
