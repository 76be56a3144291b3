"""Python client of capsubot-server (HTTP/JSON, standard library only).

    import capsubot
    client = capsubot.Client("http://127.0.0.1:8080")
    job = client.submit("examples/thesis_triangle_coulomb.json")
    job.wait(timeout=120)
    result = job.result()
    result.summary["tracking"]["rms_error"]    # [m]
    result.series["capsule_position"]          # pandas DataFrame column, or a list

SI units everywhere, as in the server's API: times in s, positions in m, forces in N.
"""

from .client import Client, FitResult, Job, Result
from .errors import (
    CapsubotError,
    Conflict,
    InvalidSpec,
    NotFound,
    QueueFull,
    ServerError,
    Unauthenticated,
)

__all__ = [
    "Client",
    "Job",
    "Result",
    "FitResult",
    "CapsubotError",
    "Conflict",
    "InvalidSpec",
    "NotFound",
    "QueueFull",
    "ServerError",
    "Unauthenticated",
]
__version__ = "0.2.0"
