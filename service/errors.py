"""Domain errors of the runtime.

Transports translate these into status codes: ``InvalidSweepError`` is a client's fault
(HTTP 4xx / gRPC INVALID_ARGUMENT); any other ``LaserNetError`` is the server's (``ModelError``
at start-up: a missing, corrupt or mismatched model file).
"""


class LaserNetError(Exception):
    """Base of every error the runtime raises on purpose."""


class InvalidSweepError(LaserNetError, ValueError):
    """A sweep (or its encoding) is malformed; the message says what is wrong and how to fix it."""


class SensorModelError(LaserNetError, ValueError):
    """A sensor model file is malformed or does not fit the sweep it is applied to."""


class ModelError(LaserNetError):
    """A model file is missing, unreadable, or does not match this runtime; the message says why."""


class ServiceError(LaserNetError):
    """A request the service refuses for a reason other than its content (transports map each subclass
    to one status code: see :mod:`service.engine`)."""


class OverloadedError(ServiceError):
    """Too many requests are in flight (HTTP 503 / gRPC RESOURCE_EXHAUSTED); retry later."""


class NotReadyError(ServiceError):
    """The model is not loaded yet, or the server is shutting down (HTTP 503 / gRPC UNAVAILABLE)."""


class ModelFailedError(NotReadyError):
    """The model failed to load: 503 / UNAVAILABLE as the other not-ready states, but retrying this server
    does not help until its process restarts (no Retry-After; gRPC's pushback says not to retry)."""


class DeadlineExceededError(ServiceError):
    """The request's deadline passed before its work could start (HTTP 504 / gRPC DEADLINE_EXCEEDED)."""


class ClientTimeoutError(DeadlineExceededError):
    """The client's request did not arrive within its deadline (HTTP 408): its upload was too slow, where
    DeadlineExceededError proper is the server not starting the work in time (504). Counted apart
    (outcome ``client_timeout``): more CPU would not have helped."""


class ClientGoneError(ServiceError):
    """The client went away before its answer: a REST client disconnected before its body was whole, a
    gRPC call was cancelled before its message arrived. Nobody reads the answer (HTTP 499, nginx's "client
    closed request", seen only in access logs; gRPC CANCELLED). Counted apart (outcome ``cancelled``), so
    that a load balancer giving up on slow calls does not read as clients sending bad input."""


class UnauthenticatedError(ServiceError):
    """No or an invalid API key (HTTP 401 / gRPC UNAUTHENTICATED). The message never echoes the key."""


def install_hint(extra: str) -> str:
    """How to add the ``extra`` of this package (``serve``, ``train``, ``client``): lasernet is installed
    from its checkout or a wheel built from it (it is on no package index, so ``pip install
    "lasernet[serve]"`` finds nothing)."""
    command = f'pip install ".[{extra}]"'
    if extra == "train":
        # a bare torch requirement takes a multi-GB CUDA build on these machines (README, "Training")
        command = f"pip install torch==2.13.0, then {command}"
    return f"{command} in the lasernet checkout (or the wheel built from it, with [{extra}])"


_MAX_QUOTED_CHARS = 60


def os_error_text(exc: OSError) -> str:
    """An OSError as a command's one error line: its reason and the path it names (``File exists: x``)."""
    where = f": {exc.filename}" if exc.filename else ""
    return f"{exc.strerror or exc}{where}"


def quoted(value: object) -> str:
    """``repr(value)`` for an error message, cut to about ``_MAX_QUOTED_CHARS`` characters when longer: a
    client's or a model file's value can be any size, and the message goes into logs and answers."""
    text = repr(value)
    return text if len(text) <= _MAX_QUOTED_CHARS else f"{text[:_MAX_QUOTED_CHARS]}… ({len(text)} characters)"


#: The gRPC trailing metadata key naming a refusal's outcome (:data:`service.metrics.OUTCOMES`), which the
#: server sends and the client reads: RESOURCE_EXHAUSTED is both the server's "overloaded, retry" and gRPC's
#: own "message too large, do not", which carries none.
ERROR_TYPE_KEY = "lasernet-error-type"
#: gRPC's retry pushback (gRFC A6), in a refusal's trailing metadata when a retry can help: how many
#: milliseconds a client's retry waits before the next attempt.
RETRY_PUSHBACK_KEY = "grpc-retry-pushback-ms"
