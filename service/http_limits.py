"""Limits on a REST request's head (its request line and headers), which uvicorn's httptools protocol lacks.

httptools (llhttp) keeps a header line that has not ended in memory, however long, and uvicorn waits for a
head however slowly it comes: two clients each sending a 100 MiB header line took ``lasernet serve`` from 155
to 451 MiB resident, held until they closed their connections, and a client sending a byte now and then held
its connection for good (measured 2026-12-25 on the 2-core VM; 155 MiB throughout with these limits). The body
limits (``max_body_bytes``, ``max_uploads``, ``request_timeout_s``) apply only once the head is complete and
the app runs. A chunked body's trailer fields, after its last chunk, are headers that httptools keeps the same
way, however long, while they grow the event loop stalls on them: they count against ``max_head_bytes`` too
(431, connection closed). :func:`bounded_httptools` makes uvicorn's protocol refuse a head longer than
``max_head_bytes`` (431, connection closed) or slower than ``head_timeout_s`` (408, connection closed; a
connection that sends nothing in that time is closed without an answer). Its refusals and uvicorn's own
per-request warnings (a request line httptools cannot parse, answered 400; an upgrade it does not support) are
logged with the peer, within one budget of 20 lines a minute: any client can cause them at will. An Upgrade
offer (``curl --http2`` over ``http://`` offers h2c) is answered as HTTP/1.1, as RFC 9110 allows; but
llhttp takes the bytes after such a head for the offered protocol, so under httptools a request that offers
one and has a body is refused 400 naming the offer (the app saw a body of 0 bytes, uvicorn#2722). h11
ignores the offer and reads the body.

h11, the pure-Python parser (``http_parser = "h11"``), bounds the head's size itself
(``h11_max_incomplete_event_size``, which :class:`service.server.ServiceProcess` sets to the same
``max_head_bytes``; a longer head is h11's 400). :func:`bounded_h11` gives it the same time limit (408,
an idle new connection closed) and puts its per-request warnings within the same kind of budget.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

from service.log_budget import LogBudget, held_back_note

if TYPE_CHECKING:  # imported where it is used: a server without httptools runs on h11
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

__all__ = ["bounded_h11", "bounded_httptools"]

log = logging.getLogger("lasernet.rest")


class _BudgetedWarnings:
    """A connection's uvicorn logger whose warnings (each malformed request, each upgrade request it does
    not support: lines any client can cause at will) go through ``budget``, with the peer named; every
    other call passes to the logger as it is."""

    def __init__(self, logger: logging.Logger, budget: LogBudget, peer: str) -> None:
        self._logger, self._budget, self._peer = logger, budget, peer

    def warning(self, message: object, *args: object, **kwargs: Any) -> None:
        held = self._budget.take()
        if held is not None:
            text = str(message) % args if args else str(message)
            self._logger.warning("REST: %s (from %s)%s", text, self._peer, held_back_note(held), **kwargs)

    def __getattr__(self, name: str) -> object:
        return getattr(self._logger, name)


def _peer(client: tuple[str, int] | None) -> str:
    """A connection's peer as uvicorn names it (``host:port``)."""
    return "%s:%d" % client if client else "a client"  # noqa: UP031 (uvicorn's form)


def _budget_warnings(protocol: HttpToolsProtocol | H11Protocol, budget: LogBudget) -> None:
    """Put ``protocol``'s (a new connection's) uvicorn warnings within ``budget``: uvicorn warns once per
    bad request line ("Invalid HTTP request received.") or upgrade, and a scanner's garbage filled the log
    at one line per request."""
    protocol.logger = _BudgetedWarnings(protocol.logger, budget, _peer(protocol.client))  # type: ignore[assignment]


def _reason(status: int) -> bytes:
    return {400: b"Bad Request", 408: b"Request Timeout", 431: b"Request Header Fields Too Large"}[status]


def _offer(protocol: HttpToolsProtocol | H11Protocol) -> str:
    """The protocol a request's Upgrade header offers, cut short for a log line or an answer."""
    return (protocol._get_upgrade() or b"?").decode("latin-1")[:40]


def _upgrade_warning(protocol: HttpToolsProtocol | H11Protocol) -> None:
    """uvicorn's warning for an Upgrade offer it does not take, without its advice to install a WebSocket
    library: the service serves no WebSocket, and an h2c offer (``curl --http2``) is not one."""
    protocol.logger.warning(
        "Unsupported upgrade request (Upgrade: %s): answered as HTTP/1.1", _offer(protocol)
    )


def _declares_body(headers: list[tuple[bytes, bytes]]) -> bool:
    """Whether a head's headers (lower-case names) announce a body: a Content-Length above 0, or a
    Transfer-Encoding."""
    for name, value in headers:
        if name == b"transfer-encoding" or (name == b"content-length" and value.strip() not in (b"0", b"")):
            return True
    return False


#: The refusal of a body behind an Upgrade offer under httptools (llhttp takes what follows such a head for
#: the offered protocol: the body was lost, and the request answered as if it had ended at 0 bytes).
UPGRADE_WITH_BODY = (
    "the request offers to upgrade the connection (Upgrade: {offer}), which this server does not take, and "
    "its HTTP parser (httptools) then cannot read the request's body: send it without the offer (curl: "
    "--http1.1, not --http2 over http://), or serve with LASERNET_HTTP_PARSER=h11, which ignores the offer"
)


def _refuse(transport: asyncio.Transport, budget: LogBudget, peer: str, status: int, message: str) -> None:
    """Answer a head the HTTP layer refuses (408, 431) in plain text and close the connection; logged with
    the peer within ``budget``."""
    if transport.is_closing():
        return
    budget.warning(log, "REST: refused %s's request (%d): %s", peer, status, message)
    body = message.encode("ascii")
    transport.write(
        b"HTTP/1.1 %d %s\r\n" % (status, _reason(status))
        + b"content-type: text/plain; charset=utf-8\r\n"
        + b"content-length: %d\r\n" % len(body)
        + b"connection: close\r\n\r\n"
        + body
    )
    transport.close()


def _check_limits(max_head_bytes: int, head_timeout_s: float) -> None:
    if max_head_bytes < 1 or not head_timeout_s > 0:
        raise ValueError(
            f"need max_head_bytes >= 1 and head_timeout_s > 0, got {max_head_bytes}, {head_timeout_s}"
        )


def _too_slow(head_timeout_s: float) -> str:
    return f"the request line and headers did not arrive within {head_timeout_s:g} s"


class _HeadTimer:
    """A connection's time limit on its current request head, shared by both parsers' protocols.

    :meth:`start` with ``seen=False`` when a head may begin (the connection is new: it has
    ``timeout_s`` to send its first byte), with ``seen=True`` at a head's first byte. When the time runs
    out while the head is still incomplete (``in_head()``) the client is answered 408 and the connection
    closed, or, when no byte came (an idle new connection), the connection is closed without an answer."""

    def __init__(
        self,
        loop: asyncio.AbstractEventLoop,
        timeout_s: float,
        transport: asyncio.Transport,
        budget: LogBudget,
        peer: str,
        in_head: Callable[[], bool],
    ) -> None:
        self._loop, self._timeout_s, self._transport = loop, timeout_s, transport
        self._budget, self._peer, self._in_head = budget, peer, in_head
        self._handle: asyncio.TimerHandle | None = None
        self.seen = False  # a byte of the timed head has arrived

    def start(self, *, seen: bool) -> None:
        self.stop()
        self.seen = seen
        self._handle = self._loop.call_later(self._timeout_s, self._expired)

    def stop(self) -> None:
        if self._handle is not None:
            self._handle.cancel()
            self._handle = None

    def refuse(self, status: int, message: str) -> None:
        """Answer ``status`` with ``message`` and close the connection; the timer stops."""
        self.stop()
        _refuse(self._transport, self._budget, self._peer, status, message)

    def _expired(self) -> None:
        self._handle = None
        if not self._in_head() or self._transport.is_closing():
            return
        if self.seen:
            self.refuse(408, _too_slow(self._timeout_s))
        else:
            self._transport.close()  # an idle connection: nothing to answer


def bounded_httptools(max_head_bytes: int, head_timeout_s: float) -> type[asyncio.Protocol]:
    """uvicorn's httptools protocol, refusing a request head of more than ``max_head_bytes`` bytes (431) or
    one that takes more than ``head_timeout_s`` seconds from its first byte (408); either answer closes the
    connection. A new connection that sends nothing within ``head_timeout_s`` is closed.

    For ``uvicorn.Config(http=...)``. Raises ImportError without httptools."""
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

    _check_limits(max_head_bytes, head_timeout_s)
    # a client can cause these at will: the refusals here and uvicorn's warnings share one budget
    budget = LogBudget(lines=20, interval_s=60.0)

    class BoundedHttpToolsProtocol(HttpToolsProtocol):
        _in_head = False
        _head_bytes = 0
        _head_timer: _HeadTimer | None = None
        # between a head's end and its message's end: the body section, whose reads that carry no body
        # byte (chunk framing, the trailer fields after the last chunk) are counted as a head's are
        _in_body = False
        _body_seen = False
        _framing_bytes = 0
        _refused = False  # an Upgrade offer with a body was answered 400: the connection is closing

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            _budget_warnings(self, budget)
            self._head_timer = _HeadTimer(
                self.loop, head_timeout_s, transport, budget, _peer(self.client), lambda: self._in_head
            )
            self._begin_head(seen=False)

        def connection_lost(self, exc: Exception | None) -> None:
            self._end_head()
            super().connection_lost(exc)

        def on_message_begin(self) -> None:
            super().on_message_begin()
            if not self._in_head:  # the first request's head began when the connection was made
                self._begin_head(seen=True)
            if self._head_timer is not None:
                self._head_timer.seen = True

        def on_headers_complete(self) -> None:
            self._end_head()
            self._in_body, self._framing_bytes = True, 0
            if self.parser.should_upgrade() and not self._should_upgrade() and _declares_body(self.headers):
                # uvicorn#2722: llhttp passes the bytes after an Upgrade offer's head to the offered
                # protocol, so the app saw a body of 0 bytes ("body ended after 0 of N bytes", a 400 that
                # names the wrong problem). Refused before the app sees the request.
                self._in_body, self._refused = False, True
                if self._head_timer is not None:
                    self._head_timer.refuse(400, UPGRADE_WITH_BODY.format(offer=_offer(self)))
                return
            super().on_headers_complete()

        def on_body(self, body: bytes) -> None:
            if self._refused:
                return
            self._body_seen = True
            super().on_body(body)

        def on_message_complete(self) -> None:
            self._in_body = False
            if self._refused:
                return
            super().on_message_complete()

        def _unsupported_upgrade_warning(self) -> None:
            if not self._refused:  # the refusal has its own line
                _upgrade_warning(self)

        def data_received(self, data: bytes) -> None:
            timer = self._head_timer
            if data and self._in_head and timer is not None and not timer.seen:
                # the first byte of the connection's first head: it had head_timeout_s to begin, and the
                # head has head_timeout_s from here (it was timed from the connection's start)
                self._begin_head(seen=True)
            elif data and not self._in_head and not self._in_body:
                # a byte after a message (a keep-alive connection's): uvicorn stops its keep-alive timer on
                # it, and llhttp begins no message for the CRLFs it skips, so the next head is timed from
                # here: one stray CRLF held a connection open for good
                self._begin_head(seen=True)
            was_in_head, was_in_body = self._in_head, self._in_body
            self._body_seen = False
            super().data_received(data)
            # A chunk counts when all of it was head: it began in one and the head did not end in it (the
            # part of a chunk that begins a head is not counted: a head is refused at most one socket
            # read late, never for the body of the request before it).
            if was_in_head and self._in_head:
                self._head_bytes += len(data)
                if self._head_bytes > max_head_bytes:
                    self._end_head()
                    if timer is not None:
                        timer.refuse(431, f"the request line and headers exceed {max_head_bytes} bytes")
            # Trailer fields are headers too, which httptools keeps in memory however long, as a head's:
            # reads of a body section that bring no body byte count up to the same bound (a read with
            # body bytes starts the count again, so chunk framing between chunks never adds up).
            elif was_in_body and self._in_body:
                self._framing_bytes = 0 if self._body_seen else self._framing_bytes + len(data)
                if self._framing_bytes > max_head_bytes and timer is not None:
                    self._in_body = False
                    timer.refuse(
                        431, f"the chunked body's framing and trailer fields exceed {max_head_bytes} bytes"
                    )

        def _begin_head(self, *, seen: bool) -> None:
            self._in_head, self._head_bytes = True, 0
            if self._head_timer is not None:
                self._head_timer.start(seen=seen)

        def _end_head(self) -> None:
            self._in_head = False
            if self._head_timer is not None:
                self._head_timer.stop()

    return BoundedHttpToolsProtocol


def bounded_h11(max_head_bytes: int, head_timeout_s: float) -> type[asyncio.Protocol]:
    """uvicorn's h11 protocol refusing a request head that takes more than ``head_timeout_s`` seconds from
    its first byte (408, the connection closed), and closing a new connection that sends nothing within
    ``head_timeout_s``; its per-request warnings (a request h11 cannot parse, answered 400; an unsupported
    upgrade) logged with the peer within a budget of 20 lines a minute, as :func:`bounded_httptools` does.
    h11 bounds the head's size itself: ``uvicorn.Config(http=..., h11_max_incomplete_event_size=
    max_head_bytes)``. A head is timed from its first byte (between a keep-alive connection's requests
    uvicorn's keep-alive timeout applies)."""
    _check_limits(max_head_bytes, head_timeout_s)
    budget = LogBudget(lines=20, interval_s=60.0)

    class BoundedH11Protocol(H11Protocol):
        _head_timer: _HeadTimer | None = None

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            _budget_warnings(self, budget)
            self._head_timer = _HeadTimer(
                self.loop, head_timeout_s, transport, budget, _peer(self.client), self._in_head
            )
            self._head_timer.start(seen=False)

        def connection_lost(self, exc: Exception | None) -> None:
            self._end_head()
            super().connection_lost(exc)

        def data_received(self, data: bytes) -> None:
            timer = self._head_timer
            if data and timer is not None and self._in_head() and not timer.seen:
                timer.start(seen=True)  # a head's first byte: its time starts here
            super().data_received(data)
            if not self._in_head():  # the head is complete (or h11 refused it)
                self._end_head()

        def _unsupported_upgrade_warning(self) -> None:
            _upgrade_warning(self)

        def _in_head(self) -> bool:
            return self.conn.their_state is h11.IDLE

        def _end_head(self) -> None:
            if self._head_timer is not None:
                # the next head (a keep-alive connection's) is timed from its own first byte
                self._head_timer.stop()
                self._head_timer.seen = False

    return BoundedH11Protocol
