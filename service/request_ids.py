"""Request ids: the label a request is logged and answered under, on both transports (``x-request-id``).

Numpy-free and transport-free, so the client extra (``service.client``) checks an id with the rule the
server applies.
"""

from __future__ import annotations

import string
import uuid

__all__ = ["REQUEST_ID_KEY", "is_sound_request_id", "request_id"]

#: The header (REST) and metadata key (gRPC) that carries a request's id: a client's, or one the server makes.
REQUEST_ID_KEY = "x-request-id"
_REQUEST_ID_CHARS = frozenset(string.ascii_letters + string.digits + "-_.:/+=@")


def is_sound_request_id(text: object) -> bool:
    """Whether ``text`` is an id the server takes as it is: 1 to 128 characters of letters, digits and
    ``-_.:/+=@`` (a UUID, a trace id, a gateway's id). It goes into log lines, so it may not carry spaces,
    newlines or terminal escapes."""
    return isinstance(text, str) and 0 < len(text) <= 128 and _REQUEST_ID_CHARS.issuperset(text)


def request_id(sent: str | None) -> str:
    """The id a request is logged and answered under: the client's ``x-request-id`` when it is sound
    (:func:`is_sound_request_id`), else a new one (32 hex digits). A client's unsound id is replaced, not
    refused: a request is not failed over its label."""
    return sent if is_sound_request_id(sent) else uuid.uuid4().hex
