"""Why a server cannot listen at an address: the operating system's own words.

gRPC says only "Failed to bind to address …" (its reason goes to gRPC core's log, which
``--log-format json`` silences) and uvicorn logs its reason a line before ``serve``'s own, so the line
an operator reads first named no cause. :func:`listen_problem` asks the system again with a socket of
its own, the way the servers bind (SO_REUSEADDR, as both set it; gRPC's SO_REUSEPORT is off here).
"""

from __future__ import annotations

import os
import socket

__all__ = ["listen_problem"]


def listen_problem(host: str, port: int) -> str | None:
    """Why a TCP socket cannot listen on ``host``:``port`` now ("Address already in use", "Cannot assign
    requested address", "Permission denied", or that the name does not resolve); None when it can (the
    address was freed since, or the failure lay elsewhere). ``host`` may be bracketed IPv6 (``[::1]``).
    """
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    try:
        found = socket.getaddrinfo(host or None, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except (socket.gaierror, UnicodeError) as exc:
        return f"{host!r} does not resolve to an address of this machine ({exc})"
    for family, kind, proto, _, address in found:
        try:
            with socket.socket(family, kind, proto) as probe:
                probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                probe.bind(address)
                probe.listen()
        except OSError as exc:
            return os.strerror(exc.errno) if exc.errno else str(exc)
    return None
