"""REST dispatch cost of ``POST /v1/detect`` in process: from the ASGI call to the endpoint's first answer.

No model, no body and no socket: the request carries an unsupported Content-Type, so ``/v1/detect`` answers
415 right after its API-key, query and media-type checks, before admission and before reading a byte. What
is timed is the Python work of the app's middleware, routing, the route's wrappers, those checks and the
error answer: the part of the REST overhead that the endpoint's own code decides. Three routes in one app
take turns, each with the same checks and the same 415:

- ``/v1/detect``: the endpoint as shipped (the key and ``DetectParams`` checked in the endpoint, one
  dependency for the engine);
- the same checks declared the FastAPI way: six ``Query`` parameters and the API key as a chain of
  dependencies (what ``/v1/detect`` did until 2026-12-17);
- a bare Starlette route that only runs the media-type check: the floor of the app's middleware and error
  handling.

On a 2-core VM the figures are hot-cache times; right after a detection the same code runs several times
slower (BENCHMARKS.md "Service"), which is why the relative cost matters.

Usage: ``python benchmarks/bench_rest_dispatch.py [--requests 2000] [--rounds 5]``
"""

from __future__ import annotations

import argparse
import asyncio
import datetime
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Annotated, Any, Literal

from _harness import count, cpu_name

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repo's packages, from any folder

from fastapi import APIRouter, Query, Request, Response

from service import rest
from service.engine import DetectionEngine
from service.settings import ServiceSettings

QUERY = b"frame_id=f-1&timestamp_ns=1700000000000000000&intensity_scale=1"
ROUTES = {
    "/v1/detect (as shipped)": "/v1/detect",
    "FastAPI Query parameters + key dependencies": "/bench/declared",
    "bare Starlette route (media type check only)": "/bench/bare",
}


def build_app() -> Any:
    """The service's app (an engine without a model: nothing here reaches it) plus the two references."""
    app = rest.create_app(engine=DetectionEngine(ServiceSettings()))
    declared = APIRouter(route_class=rest._CountedRoute)

    @declared.post("/bench/declared")
    async def declared_detect(
        request: Request,
        engine: rest.AuthorizedEngine,
        fields: Annotated[str | None, Query(max_length=200)] = None,
        frame_id: Annotated[str | None, Query(max_length=256)] = None,
        timestamp_ns: Annotated[int | None, Query(ge=-(2**63), lt=2**63)] = None,
        intensity_scale: Annotated[float, Query(gt=0)] = 1.0,
        ring_method: Annotated[Literal["auto", "field", "order", "geometry"] | None, Query()] = None,
        output: Annotated[Literal["json", "png"], Query(alias="format")] = "json",
    ) -> Response:
        rest._media_type(request)  # raises: the same 415 as /v1/detect
        raise AssertionError("the media type check let text/plain through")

    async def bare(request: Request) -> Response:
        rest._media_type(request)
        raise AssertionError("the media type check let text/plain through")

    app.include_router(declared)
    app.router.add_route("/bench/bare", bare, methods=["POST"])
    return app


async def dispatch(app: Any, path: str) -> int:
    """One POST through the ASGI app; returns the answer's status."""

    async def receive() -> dict[str, Any]:
        return {"type": "http.request", "body": b"", "more_body": False}

    status = 0

    async def send(message: dict[str, Any]) -> None:
        nonlocal status
        if message["type"] == "http.response.start":
            status = message["status"]

    scope = {
        "type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST",
        "scheme": "http", "path": path, "raw_path": path.encode(), "query_string": QUERY,
        "root_path": "", "headers": [(b"host", b"bench"), (b"content-type", b"text/plain")],
        "client": ("127.0.0.1", 40000), "server": ("127.0.0.1", 8000), "state": {},
    }  # fmt: skip
    await app(scope, receive, send)
    return status


async def measure(requests: int, rounds: int) -> dict[str, list[float]]:
    app = build_app()
    times: dict[str, list[float]] = {name: [] for name in ROUTES}
    for path in ROUTES.values():  # warm-up, and the check that every route answers the same 415
        for _ in range(50):
            status = await dispatch(app, path)
        if status != 415:
            raise SystemExit(f"{path} answered {status}, expected 415")
    for _ in range(rounds):
        for name, path in ROUTES.items():
            for _ in range(requests):
                start = time.perf_counter()
                await dispatch(app, path)
                times[name].append(1e6 * (time.perf_counter() - start))
    return times


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--requests", type=count, default=2000, help="requests per route and round")
    parser.add_argument("--rounds", type=count, default=5, help="rounds, the routes taking turns")
    args = parser.parse_args(argv)
    if args.requests * args.rounds < 2:  # the p90 needs two values (statistics.quantiles raised)
        parser.error("--requests × --rounds must be at least 2 (the p90 needs two)")
    times = asyncio.run(measure(args.requests, args.rounds))
    now = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    print(f"### REST dispatch to a 415 answer, in process — {platform.node()}, {now}\n")
    print(
        f"{cpu_name()}, Python {platform.python_version()}; {args.rounds} rounds of {args.requests} requests "
        "per route, the routes taking turns; query "
        f"`{QUERY.decode()}`, Content-Type text/plain\n"
    )
    bare = statistics.median(times[next(reversed(ROUTES))])
    print("| route | median µs | p90 µs | over the bare route µs |")
    print("|---|---:|---:|---:|")
    for name, values in times.items():
        median = statistics.median(values)
        p90 = statistics.quantiles(values, n=10)[-1]
        print(f"| {name} | {median:.0f} | {p90:.0f} | {median - bare:+.0f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
