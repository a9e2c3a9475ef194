"""``lasernet health``: is the server on this machine ready? The container image's HEALTHCHECK.

It asks ``GET /v2/health/ready`` of the REST server that the same ``LASERNET_*`` settings describe as
``lasernet serve`` reads them: the port (``LASERNET_HTTP_PORT``), the scheme (https when
``LASERNET_TLS_CERT_FILE`` is set) and the interface (loopback when the server binds every interface).
So a health check stays right when a deployment moves the port or turns TLS on, which a fixed
``http://127.0.0.1:8000`` URL did not. It goes straight to the server: ``http_proxy`` / ``https_proxy``
(set in a container for its other traffic) are not used.

Exit status: 0 when the server answers 200 (ready), 1 otherwise: not ready (503 while the model warms
up or drains), unreachable, or settings or flags that do not parse. Docker reserves 2 for itself, so
this command never uses it (argparse's usage errors included: ``service.cli.main``); one line on stderr
says why (after argparse's usage line, for a flag).
"""

from __future__ import annotations

import argparse
import http.client
import ipaddress
import math
import ssl
import sys
import threading
import urllib.error
import urllib.request

__all__ = ["add_health_command", "ready_url"]

READY_PATH = "/v2/health/ready"
#: A health check that waits longer than this is not one (and urllib overflows on inf).
MAX_TIMEOUT_S = 3600.0


def add_health_command(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "health",
        help="exit 0 when the local server is ready, 1 when not (the container's health check)",
        description=(
            f"GET {READY_PATH} of the server that the LASERNET_* settings describe (port, TLS, interface) on "
            "this machine: exit 0 on 200, else one line on stderr and exit 1. Over TLS the certificate is "
            "not verified: this asks whether the server is ready, not who it is."
        ),
    )
    p.add_argument(
        "--url",
        default=None,
        help="the server's base URL, e.g. http://127.0.0.1:8000, or its readiness URL (ending in "
        f"{READY_PATH}) (default: from the LASERNET_* settings)",
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=4.0,
        metavar="S",
        help="seconds to wait for the whole answer (default 4)",
    )
    p.set_defaults(handler=_cmd_health)


def ready_url(host: str, port: int, tls: bool) -> str:
    """The readiness URL of a server bound to ``host``:``port``, as seen from the same machine.

    A server bound to every interface (``0.0.0.0``, ``::`` or empty) is asked on loopback; any other
    host is asked as it is (an IPv6 address in brackets).
    """
    try:
        address = ipaddress.ip_address(host) if host else None
    except ValueError:
        address = None  # a name: asked by that name
    if not host or (address is not None and address.is_unspecified):
        host = "::1" if address is not None and address.version == 6 else "127.0.0.1"
        address = ipaddress.ip_address(host)
    netloc = f"[{host}]" if address is not None and address.version == 6 else host
    return f"{'https' if tls else 'http'}://{netloc}:{port}{READY_PATH}"


def _not_ready(message: str) -> int:
    """The command's one line on stderr, and its status for "not ready" (1: Docker reserves 2)."""
    print(f"lasernet health: {message}", file=sys.stderr)
    return 1


def _cmd_health(args: argparse.Namespace) -> int:
    from service.errors import LaserNetError

    if not (math.isfinite(args.timeout) and 0 < args.timeout <= MAX_TIMEOUT_S):
        return _not_ready(f"--timeout must be seconds in (0, {MAX_TIMEOUT_S:g}], got {args.timeout}")
    if args.url is not None:
        if not args.url.startswith(("http://", "https://")):
            return _not_ready(f"--url must start with http:// or https://, got {args.url!r}")
        base = args.url.rstrip("/")
        # the README's curl line names the readiness URL itself: asked with the path twice, it was a 404
        url = base if base.endswith(READY_PATH) else base + READY_PATH
    else:
        from service.settings import load_settings

        try:
            settings = load_settings()
        except LaserNetError as exc:
            return _not_ready(str(exc))
        if settings.http_port == 0:
            # serve took a free port and logged it ("listening: REST ..."); the setting does not say which
            return _not_ready(
                "LASERNET_HTTP_PORT is 0 (any free port): the settings do not say which port serve took; "
                "give it with --url http://HOST:PORT"
            )
        url = ready_url(settings.host, settings.http_port, settings.tls_cert_file is not None)
    context = None
    if url.startswith("https:"):
        context = ssl.create_default_context()
        context.check_hostname = False
        context.verify_mode = ssl.CERT_NONE
    # Straight to the server, never through http_proxy / https_proxy: the probe asks this machine's (or the
    # pod's) own server, and a container with a proxy set for its other traffic would read as unhealthy.
    opener = urllib.request.build_opener(
        urllib.request.ProxyHandler({}), urllib.request.HTTPSHandler(context=context)
    )
    outcome: list[int | str] = []

    def ask() -> None:
        try:
            with opener.open(url, timeout=args.timeout) as response:
                status = response.status
        except urllib.error.HTTPError as exc:  # urlopen raises on every status but 2xx
            outcome.append(f"{url} answered {exc.code} (not ready)")
        except (OSError, ValueError) as exc:  # refused, timed out, TLS failure, a malformed --url
            outcome.append(f"{url}: {getattr(exc, 'reason', None) or exc}")
        except http.client.HTTPException as exc:  # something else answers the port (the gRPC server, say)
            outcome.append(f"{url}: not an HTTP answer ({type(exc).__name__})")
        else:
            outcome.append(status)

    # urllib's timeout bounds each socket operation, not the request: a server sending its answer a line
    # a second (an event loop stalled) held the check for 30 s past --timeout 2, until Docker's own limit
    # killed it. The request runs on a thread that the process leaves behind when the time is up.
    worker = threading.Thread(target=ask, name="lasernet-health", daemon=True)
    worker.start()
    worker.join(args.timeout)
    if not outcome:
        return _not_ready(f"{url}: no whole answer within --timeout {args.timeout:g} s")
    (result,) = outcome
    if isinstance(result, str):
        return _not_ready(result)
    return 0 if result == 200 else _not_ready(f"{url} answered {result} (not ready)")
