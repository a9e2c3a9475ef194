"""``lasernet serve``: REST (FastAPI on uvicorn) and gRPC in one process over one DetectionEngine.

Start-up: both servers bind first (so liveness answers and the ports are known), then the model loads
and warms up in a background thread; readiness (REST ``/v2/health/ready``, gRPC health) turns true only
then. A model that cannot load (missing, corrupt, mismatched) ends the process with its one-line reason
and exit status 2.

Shutdown on SIGTERM or SIGINT (Kubernetes sends SIGTERM, then SIGKILL after the grace period):

1. readiness turns false and new detections are refused (503 / UNAVAILABLE), so a load balancer moves
   traffic elsewhere;
2. detections in flight get up to ``shutdown_grace_s`` to finish (REST and gRPC alike), and so do the
   frames gRPC streams have queued (those that can start within the first half of the grace): each stream
   takes no more, answers those, then ends UNAVAILABLE;
3. the gRPC server stops (within what is left of the grace), uvicorn closes its connections, the process
   exits 0.

A second SIGINT skips the wait: ``lasernet serve`` exits 1 at once, its running detections not waited
for (``ServiceProcess.abandoned``; the interpreter's exit waited for a REST worker's thread). A stop
while the model is still loading waits for the load (onnxruntime's session build cannot be interrupted,
and exiting under it aborts the process), up to the grace; a second signal then exits at once.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib
import logging
import os
import platform
import signal
import sys
import threading
import time
from collections.abc import Callable, Generator
from types import FrameType
from typing import Any

import prometheus_client
import uvicorn

from service import __version__
from service.allocator import tune_malloc
from service.engine import PUBLISHED_LIMITS, DetectionEngine
from service.errors import LaserNetError
from service.http_limits import bounded_h11, bounded_httptools
from service.json_logs import JsonLogFormatter
from service.listen import listen_problem
from service.settings import ServiceSettings, bracketed_host, misspelled_variables

__all__ = ["ServiceProcess", "configure_logging", "run"]

log = logging.getLogger("lasernet.server")


def configure_logging(level: str, log_format: str = "text") -> None:
    """One format for the service's and uvicorn's loggers, on stderr: ``text`` lines, or ``json`` objects
    (:class:`JsonLogFormatter`)."""
    handler = logging.StreamHandler(sys.stderr)
    if log_format == "json":
        handler.setFormatter(JsonLogFormatter())
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    logging.basicConfig(level=level.upper(), handlers=[handler], force=True)
    # A thread that dies of an exception prints its traceback over many lines of stderr, which a log
    # shipper reading JSON cannot parse: in JSON mode it is one record, the traceback in one field. Text
    # mode leaves the hook as it is (an embedding program's own, say).
    if log_format == "json":
        threading.excepthook = _log_thread_exception


def _log_thread_exception(args: threading.ExceptHookArgs) -> None:
    if args.exc_type is SystemExit:  # as threading's own hook: a thread's sys.exit() is no error
        return
    name = args.thread.name if args.thread is not None else "unknown"
    exc_info = (args.exc_type, args.exc_value, args.exc_traceback)
    logging.getLogger("lasernet").error("uncaught exception in thread %s", name, exc_info=exc_info)


#: The start-up log's limits line: what bounds the work, the memory and the waits of this process.
_LOGGED_LIMITS = (
    *PUBLISHED_LIMITS,
    "grpc_control_calls",
    "stream_policy",
    "shutdown_grace_s",
    "request_summary_s",
)


def _onnxruntime() -> str:
    import onnxruntime

    return onnxruntime.__version__


def _resolve(setting: str, fast: str, fallback: str) -> str:
    """``auto`` → ``fast`` when that module imports (the serve extras install it), else ``fallback``."""
    if setting != "auto":
        return setting
    try:  # imported, not only found: a module there that does not load (a wheel of another ABI) is not
        importlib.import_module(fast)
    except ImportError:
        return fallback
    return fast


def http_protocol(parser: str, settings: ServiceSettings) -> dict[str, Any]:
    """uvicorn.Config's arguments for ``parser`` (``httptools`` or ``h11``) with the settings' limits on a
    request's head (:mod:`service.http_limits`)."""
    if parser == "httptools":
        return {"http": bounded_httptools(settings.http_max_head_bytes, settings.http_head_timeout_s)}
    return {
        "http": bounded_h11(settings.http_max_head_bytes, settings.http_head_timeout_s),
        "h11_max_incomplete_event_size": settings.http_max_head_bytes,
    }


class _Uvicorn(uvicorn.Server):
    """uvicorn, with process signals handled by :class:`ServiceProcess` (drain first, then stop).

    uvicorn's own handler starts closing connections at once and re-raises the signal after shutdown
    (the process would then die by SIGTERM instead of exiting 0).
    """

    def __init__(self, config: uvicorn.Config, on_signal: Callable[[int], None]) -> None:
        super().__init__(config)
        self._on_signal = on_signal

    @contextlib.contextmanager
    def capture_signals(self) -> Generator[None, None, None]:
        with _signals_to(self._handle):
            yield

    def _handle(self, sig: int, frame: FrameType | None) -> None:
        self._on_signal(sig)


@contextlib.contextmanager
def _signals_to(handler: Callable[[int, FrameType | None], None]) -> Generator[None, None, None]:
    """SIGINT and SIGTERM go to ``handler`` for the block, the previous handlers back after it; in a
    thread other than the main one (tests, embedders) signals cannot be handled, and nothing changes."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, restored in previous.items():
            signal.signal(sig, restored)


class ServiceProcess:
    """Both servers over one engine; :meth:`run` blocks until shutdown and returns the exit status.

    Tests and embedders can call :meth:`shutdown` from another thread instead of sending a signal.
    """

    def __init__(self, settings: ServiceSettings, *, engine: DetectionEngine | None = None) -> None:
        from service.grpc_server import create_grpc_server
        from service.rest import create_app

        self.settings = settings
        self.engine = DetectionEngine(settings) if engine is None else engine
        self.grpc = create_grpc_server(self.engine, settings)
        #: What ``auto`` resolved to: told in the start-up log, so an image missing an extra shows.
        self.http_parser = _resolve(settings.http_parser, "httptools", "h11")
        self.event_loop = _resolve(settings.event_loop, "uvloop", "asyncio")
        ssl = {}
        if settings.tls_cert_file is not None:
            ssl = {"ssl_certfile": str(settings.tls_cert_file), "ssl_keyfile": str(settings.tls_key_file)}
        config = uvicorn.Config(
            create_app(settings, engine=self.engine),
            host=settings.host,
            port=settings.http_port,
            log_config=None,  # configure_logging's format for every logger
            access_log=settings.log_level == "debug",
            # The peer is the socket's: uvicorn otherwise believes X-Forwarded-For from loopback (kubectl
            # port-forward, a sidecar), and the refused-credentials log would name whom a client says.
            proxy_headers=False,
            **http_protocol(self.http_parser, settings),
            loop=self.event_loop,
            timeout_graceful_shutdown=max(1, round(settings.shutdown_grace_s)),
            **ssl,
        )
        self.http = _Uvicorn(config, self._on_signal)
        self._exit_status = 0
        self._stopping = threading.Event()
        self._stuck = False  # detections were still running when the drain's grace ran out
        self._forced = False  # a second interrupt: stopped without waiting for in-flight work
        #: set by run(): it returned with detections still running, or without waiting for them (a second
        #: interrupt) (see leave_if_abandoned)
        self.abandoned = False
        self._signals = 0
        self.http_port: int | None = None

    def _on_signal(self, sig: int) -> None:
        self._signals += 1
        if self._signals > 1 and sig == signal.SIGINT:
            log.warning("second interrupt: stopping without waiting for in-flight work")
            # uvicorn's cancel of a REST request gives its slot back while its worker thread runs on, and
            # the interpreter's exit waited for that thread (the "stop at once" took as long as the
            # detection): leave_if_abandoned ends the process instead
            self._forced = True
            # a forced exit skips the app's lifespan shutdown, whose task uvicorn then logs cancelled
            logging.getLogger("uvicorn.error").addFilter(_lifespan_cancelled)
            self.http.force_exit = True
            self.grpc.stop(0)
            self.http.should_exit = True
            return
        log.info("received %s: draining", signal.Signals(sig).name)
        self.shutdown()

    def shutdown(self, exit_status: int | None = None) -> None:
        """Drain and stop both servers (returns at once; the work happens in a thread)."""
        if exit_status is not None:
            self._exit_status = exit_status
        if self._stopping.is_set():
            return
        self._stopping.set()
        threading.Thread(target=self._drain, name="lasernet-drain", daemon=True).start()

    def _summarize(self) -> None:
        """Write the request summary when its interval is up, also while no request comes to trigger it,
        and what is left of it at the stop."""
        interval = self.settings.request_summary_s
        while not self._stopping.wait(min(max(interval / 4, 0.25), 5.0)):
            self.engine.metrics.flush_summary()

    def _drain(self) -> None:
        grace = self.settings.shutdown_grace_s
        start = time.monotonic()
        self.engine.begin_drain()
        # REST bodies still arriving are requests taken in too: their detections are admitted
        if not self.engine.wait_idle(grace, uploads=True):
            self._stuck = self.engine.in_flight > 0
            log.warning(
                "%d detections still running and %d request bodies still arriving after %.1f s; "
                "stopping anyway", self.engine.in_flight, self.engine.uploading, grace,
            )  # fmt: skip
        remaining = max(0.0, grace - (time.monotonic() - start))
        self.grpc.stop(remaining).wait()
        # uvicorn's own graceful wait (uploads still arriving) comes after this one: it gets what is
        # left of the grace, not a second grace (it reads the setting when it shuts down; 0 would be
        # no limit at all).
        self.http.config.timeout_graceful_shutdown = max(0.1, grace - (time.monotonic() - start))
        self.http.should_exit = True
        self.engine.metrics.flush_summary(force=True)
        log.info("stopped after %.2f s", time.monotonic() - start)

    def _load(self) -> None:
        try:
            self.engine.load()
        except LaserNetError as exc:
            log.error("cannot serve: %s", exc)
            self.shutdown(exit_status=2)
            return
        except Exception:  # a bug, not a bad model file; still the process must end, not idle not-ready
            log.exception("cannot serve: the model failed to load")
            self.shutdown(exit_status=2)
            return
        if self._stopping.is_set():  # loaded after a stop began: it will not serve
            m = self.engine.detector.metadata
            log.info("model %s %s loaded after the stop; not serving", m.model_name, m.model_version)

    def _announce(self) -> None:
        """Log the bound ports once uvicorn listens (port 0 picks free ones), then load the model."""
        while not self.http.started and not self._stopping.is_set():
            time.sleep(0.01)
        if self.http.started:
            self.http_port = self.http.servers[0].sockets[0].getsockname()[1]
            scheme = "https" if self.settings.tls_cert_file is not None else "http"
            host = bracketed_host(self.settings.host)
            log.info(
                "listening: REST %s://%s:%d  gRPC %s:%d  (HTTP parser %s, event loop %s)",
                scheme, host, self.http_port, host, self.grpc.port, self.http_parser, self.event_loop,
            )  # fmt: skip
        if not self._stopping.is_set():
            self._load()

    def run(self) -> int:
        """Serve until shutdown; 0 after a graceful stop, 2 when the model could not load."""
        self.grpc.start()
        loader = threading.Thread(target=self._announce, name="lasernet-load", daemon=True)
        loader.start()
        if self.settings.request_summary_s:
            threading.Thread(target=self._summarize, name="lasernet-summary", daemon=True).start()
        try:
            # uvicorn.Server.serve runs on whatever loop it is given: the configured factory (uvloop with
            # the serve extras) is applied here, as uvicorn.run would.
            with asyncio.Runner(loop_factory=self.http.config.get_loop_factory()) as runner:
                runner.run(self.http.serve())
        except SystemExit as exc:
            # uvicorn exits (status 3) when it cannot bind, after logging why: answered below with this
            # CLI's status 2 and one line naming the address. Any other exit (a SIGTERM before uvicorn
            # took the signals over: 143) goes on as it is.
            if self.http.started or exc.code != uvicorn.server.STARTUP_FAILURE:
                raise
        finally:
            self.grpc.stop(0)
            self.engine.metrics.flush_summary(force=True)  # what was answered after the drain's line
            # The announcer waits for the REST server to start or for a stop: after a failed start
            # neither would come, and the join below would wait out the grace.
            self._stopping.set()
        status = self._exit_status
        if not self.http.started and status == 0:
            host, port = self.settings.host, self.settings.http_port
            reason = listen_problem(host, port)  # uvicorn logged it a line before: the last line says it too
            because = f": {reason}" if reason else ""
            log.error("the REST server could not start on %s:%d%s", host, port, because)
            status = 2
        # A stop while the model loads: onnxruntime's session cannot be interrupted, and an interpreter
        # that exits while that thread is inside it aborts (std::terminate, status -6). Wait for it; a
        # signal meanwhile (uvicorn has put the default handlers back) ends the wait the same way.
        if loader.is_alive():
            self._wait_for_loader(loader, status)
        # uvicorn's cancel of a REST request releases its slot while its thread runs on: in_flight may read 0
        self.abandoned = self._stuck or self._forced or self.engine.in_flight > 0
        return status

    def _wait_for_loader(self, loader: threading.Thread, status: int) -> None:
        """Join the model loader for up to ``shutdown_grace_s``; past that, or on a further signal, leave
        with ``os._exit(status)``, which does not unwind the interpreter under onnxruntime's thread (so
        ``run`` ends the whole process then, also when embedded)."""

        def leave(reason: str) -> None:
            log.warning("%s; exiting without waiting for the model load", reason)
            logging.shutdown()
            os._exit(status)

        with _signals_to(lambda number, _frame: leave(f"received {signal.Signals(number).name} again")):
            loader.join(self.settings.shutdown_grace_s)
        if loader.is_alive():
            leave(f"the model was still loading {self.settings.shutdown_grace_s:.0f} s after the stop")


def _lifespan_cancelled(record: logging.LogRecord) -> bool:
    """False for uvicorn's ERROR record of the app's lifespan task cancelled by a forced exit (a traceback
    in the log of a stop that was asked for)."""
    if "lifespan" not in record.pathname:  # uvicorn/lifespan/on.py
        return True
    # starlette answers the cancel with "lifespan.shutdown.failed" and its traceback as the message
    exc = record.exc_info[1] if record.exc_info else None
    text = str(record.msg).rstrip()
    return not (isinstance(exc, asyncio.CancelledError) or text.endswith("CancelledError"))


def leave_if_abandoned(process: ServiceProcess, status: int) -> int:
    """``status``, or the end of the process (``os._exit(1)``) when ``process.run()`` returned with
    detections still running past the stop's grace: they cannot be interrupted, and the interpreter's exit
    would wait for their threads (REST's worker, gRPC's pool) for good. For ``lasernet serve``; code that
    embeds a ServiceProcess decides for itself."""
    if not process.abandoned:
        return status
    if process._forced:
        log.warning("stopped at a second interrupt; exiting 1 without waiting for in-flight work")
    else:
        log.warning("detections were still running after the stop's grace; exiting 1 without them")
    logging.shutdown()
    os._exit(1)


def run(settings: ServiceSettings) -> int:
    """``lasernet serve``: configure logging, tune malloc (``settings.malloc_tuning``), serve, return the
    exit status."""
    configure_logging(settings.log_level, settings.log_format)
    # Process-wide, so here rather than in service.metrics: a *_created series beside every counter and
    # histogram doubles what Prometheus stores and no dashboard of this service reads it.
    prometheus_client.disable_created_metrics()
    log.info("lasernet %s, onnxruntime %s, Python %s", __version__, _onnxruntime(), platform.python_version())
    log.info("limits: %s", ", ".join(f"{name}={getattr(settings, name)}" for name in _LOGGED_LIMITS))
    if settings.malloc_tuning:
        # Before anything serves: process-wide, and the entry point is where process-wide choices belong.
        log.info(tune_malloc().describe())
    else:
        log.info("malloc tuning off (LASERNET_MALLOC_TUNING=false): glibc's defaults")
    for problem in settings.limit_warnings():
        log.warning("settings: %s", problem)
    for problem in misspelled_variables(os.environ):
        log.warning("settings: %s", problem)
    process = ServiceProcess(settings)
    # The engine's keys, read once: the settings' check read the file, the engine kept what it found.
    keys = process.engine.api_key_count
    if keys:
        also = " and /metrics (LASERNET_METRICS_OPEN)" if settings.metrics_open else ""
        log.info(
            "authentication on: %d API key(s) accepted (the health routes and checks%s stay open)", keys, also
        )
    else:
        log.info("authentication off: no API key set (LASERNET_API_KEYS, LASERNET_API_KEYS_FILE)")
    return leave_if_abandoned(process, process.run())
