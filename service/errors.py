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
