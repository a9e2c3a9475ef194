"""A real uvicorn server on a loopback port for the REST tests (no mocked transport)."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import uvicorn


@contextmanager
def running_server(app: object, *, start_timeout_s: float = 10.0, graceful_s: float = 5.0) -> Iterator[str]:
    """Serve ``app`` (an ASGI app) with uvicorn on 127.0.0.1, a free port, in a thread; yields the base URL
    (``http://127.0.0.1:PORT``) and stops the server on exit (in-flight requests get ``graceful_s``)."""
    config = uvicorn.Config(
        app,
        host="127.0.0.1",
        port=0,
        lifespan="on",
        # None: leave the test process's logging alone, so caplog sees every record.
        log_config=None,
        timeout_graceful_shutdown=graceful_s,
    )
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, name="uvicorn-test", daemon=True)
    thread.start()
    deadline = time.monotonic() + start_timeout_s
    while not server.started:
        if not thread.is_alive():
            raise RuntimeError("uvicorn exited during start-up (see the captured log)")
        if time.monotonic() > deadline:
            server.should_exit = True
            raise RuntimeError(f"uvicorn did not start within {start_timeout_s} s")
        time.sleep(0.005)
    host, port = server.servers[0].sockets[0].getsockname()[:2]
    try:
        yield f"http://{host}:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=graceful_s + 5.0)
