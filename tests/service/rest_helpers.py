"""A real uvicorn server on a loopback port for the REST tests (no mocked transport)."""

from __future__ import annotations

import threading
import time
import typing
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import uvicorn
from pydantic import BaseModel

from service.rest import DetectResponseOut


def assert_documented_answer(answer: dict[str, Any], schema: type[BaseModel] = DetectResponseOut) -> None:
    """``answer`` is a ``schema`` (a detect answer by default) and carries no field the schema leaves out.
    The published schema is open, so that clients ignore fields a later server adds; the server's own
    answers must still be documented to the last field, so the test is strict where the schema is not."""
    schema.model_validate(answer)
    _assert_fields(schema, answer, "answer")


def _assert_fields(model: type[BaseModel], value: dict[str, Any], where: str) -> None:
    undocumented = set(value) - set(model.model_fields)
    assert not undocumented, f"{where} has fields its schema does not document: {sorted(undocumented)}"
    for name, field in model.model_fields.items():
        inner, kind = field.annotation, typing.get_origin(field.annotation)
        if kind is list:
            (inner,) = typing.get_args(inner)
        if isinstance(inner, type) and issubclass(inner, BaseModel) and value.get(name) is not None:
            for i, item in enumerate(value[name] if kind is list else [value[name]]):
                _assert_fields(inner, item, f"{where}.{name}[{i}]" if kind is list else f"{where}.{name}")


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
