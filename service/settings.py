"""Settings of ``lasernet serve``: every limit and port is explicit, read from ``LASERNET_*`` variables.

Precedence: command-line flags (``lasernet serve --http-port``) over environment variables
(``LASERNET_HTTP_PORT``) over the defaults here. Settings are frozen once built; the app factories take
one :class:`ServiceSettings` object and never read the environment themselves, so tests build their own.

Sizes: a KITTI sweep is ~120,000 points, 1.9 MB as packed float32 x,y,z,intensity; a 360° sweep with a
ring column ~2.5 MB; the same points as JSON ~6 MB. The defaults leave room for a 300,000-point sweep
(the Detector's own ``max_points``) in every encoding.
"""

from __future__ import annotations

import difflib
import shlex
import ssl
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from service.cpu import MAX_THREADS
from service.sweep import DEFAULT_MAX_POINTS, KNOWN_FIELDS

__all__ = ["ENV_PREFIX", "STREAM_POLICIES", "ServiceSettings", "bracketed_host", "misspelled_variables"]

ENV_PREFIX = "LASERNET_"
STREAM_POLICIES = ("queue", "drop-oldest")
_MiB = 1 << 20
#: what a DetectRequest adds to its points: frame id (≤ 256 characters), timestamp, field names, tags
_REQUEST_OVERHEAD = 512


def bracketed_host(host: str) -> str:
    """``host`` as it stands before ``:port`` in a URL or a gRPC target: an IPv6 literal (``::``, ``::1``)
    in brackets, anything else as it is."""
    return f"[{host}]" if ":" in host and not host.startswith("[") else host


#: Upper bound of the time settings: beyond an hour a timeout is a typo (inf overflowed uvicorn).
_MAX_SECONDS = 3600.0
_MAX_INT32 = 2**31 - 1


def _seconds(default: float, description: str, *, positive: bool = False) -> Any:
    """A time setting in seconds: finite and at most :data:`_MAX_SECONDS`; > 0 when ``positive``, else ≥ 0."""
    bound = {"gt": 0} if positive else {"ge": 0}
    return Field(default=default, le=_MAX_SECONDS, allow_inf_nan=False, description=description, **bound)


class _EncryptedKey(Exception):
    """Raised by the passphrase callback of the TLS check: the key file is encrypted."""


def _var(name: str) -> str:
    """A setting named with its environment variable, for messages that pydantic cannot place."""
    return f"{name} ({ENV_PREFIX}{name.upper()})"


class ServiceSettings(BaseSettings):
    """Everything ``lasernet serve`` can be told (environment variable = ``LASERNET_`` + upper-case name)."""

    # env_ignore_empty: a variable set to nothing (LASERNET_MAX_IN_FLIGHT=, a manifest's value left out) is
    # unset, as the optional paths and counts below always took it; it was "unable to parse string as an
    # integer" for the others
    model_config = SettingsConfigDict(
        env_prefix=ENV_PREFIX, frozen=True, extra="ignore", env_ignore_empty=True
    )

    # --- the model
    model: Path | None = Field(
        default=None, description="the .onnx file; default: the packaged shipped model (LASERNET_MODEL)"
    )
    threads: int | None = Field(
        default=None,
        ge=1,
        le=MAX_THREADS,
        description="onnxruntime intra-op threads; default: the CPUs this process may use (cgroup limit)",
    )
    ring_method: Literal["auto", "field", "order", "geometry"] = Field(
        default="auto", description="how laser ids are found when a request does not say"
    )
    postprocess: str | None = Field(
        default=None,
        description="post-processing overrides on top of the model's defaults: NAME=VALUE items separated by "
        "spaces, quoted as in a shell (e.g. 'class_thresholds=[0.2,0.15,0.15] nms=fixed', or per-class score "
        "floors from `lasernet evaluate`'s operating points, 'class_min_scores=[0.3954,0.9878,0.9404]'; "
        "PostprocessConfig's fields, JSON values); checked when the model loads; GET /v2/models/lasernet "
        "shows what is in effect",
    )
    flip_average: bool = Field(
        default=False,
        description="run the network on each range image and on its mirror image and average the two "
        "(service.flip): mirror-symmetric classes, at twice the network's time and ~67 MiB more peak memory "
        "for one detection at a time (BENCHMARKS.md 'Flip averaging'); off: the paper's detector",
    )
    surround: bool = Field(
        default=False,
        description="detect all around with a model of the front 90° (the shipped ones): the sweep turned "
        "to face each of its four quarters, one batch through the network, each quarter's boxes turned back "
        "(service.surround): four times the network's time, ~166 MiB more peak memory per detection in "
        "flight (BENCHMARKS.md 'Surround detection': size max_in_flight and the memory limit for it); off: "
        "the model's own view",
    )

    # --- where to listen
    host: str = Field(default="127.0.0.1", description="interface for both servers (0.0.0.0 in a container)")
    http_port: int = Field(default=8000, ge=0, le=65535, description="REST port (0: any free port)")
    grpc_port: int = Field(default=50051, ge=0, le=65535, description="gRPC port (0: any free port)")

    # --- limits
    # Upper bounds: "off" written as a huge number passed before, and each large declared body was a
    # 500 with a traceback (numpy could not allocate it).
    max_points: int = Field(default=DEFAULT_MAX_POINTS, ge=1, le=100_000_000, description="points per sweep")
    max_body_bytes: int = Field(
        default=32 * _MiB,
        ge=1,
        le=_MAX_INT32,
        description="REST request body, checked before the body is read whole",
    )
    http_max_head_bytes: int = Field(
        default=64 * 1024,
        ge=1024,
        le=_MAX_INT32,
        description="a REST request's request line and headers; beyond it 431 (h11: its own 400) and the "
        "connection is closed (the httptools parser kept a header line of any length in memory; "
        "service/http_limits.py). Counted by socket read: a head up to one read (asyncio's: 256 KiB) longer "
        "may pass",
    )
    http_head_timeout_s: float = _seconds(
        10.0,
        "a REST request's request line and headers must arrive within this many seconds of its first byte "
        "(408 and the connection is closed), and a new connection must send its first request within it "
        "(over TLS, counted from the end of the handshake, which has the event loop's own 60 s)",
        positive=True,
    )
    grpc_max_message_bytes: int = Field(
        default=8 * _MiB,
        ge=1024,
        le=_MAX_INT32,  # gRPC's channel arguments are C ints
        description="gRPC message size limit, both directions: 8 MiB holds a max_points sweep with all five "
        "fields (300,000 × 20 bytes); with grpc_max_concurrent_rpcs it sets the worst-case memory of streams",
    )
    max_in_flight: int = Field(
        default=4,
        ge=1,
        description="detections running or waiting for a core, REST and gRPC together; beyond it a "
        "request is refused at once (503 / RESOURCE_EXHAUSTED), not queued",
    )
    max_uploads: int = Field(
        default=8,
        ge=1,
        description="REST request bodies being received at once, apart from max_in_flight: a body is "
        "read whole before its detection takes a slot, so slow uploads never hold detection slots; beyond "
        "it 503 at once. max_uploads × max_body_bytes bounds the memory of bodies on their way in (a chunked "
        "body, which declares no length, grows as it comes and may hold up to 1.6 × its bytes)",
    )
    request_timeout_s: float = _seconds(
        5.0,
        "a request (or stream frame) whose detection cannot start within this many seconds of its "
        "arrival (REST: from its head's end, its body's upload included, the head itself timed by "
        "http_head_timeout_s; gRPC: from its whole message; its wait "
        "for a slot and its decoding count) is answered 504 / DEADLINE_EXCEEDED; a gRPC client's own "
        "shorter deadline wins. A gRPC Detect's message itself must arrive within it too",
        positive=True,
    )
    grpc_max_concurrent_rpcs: int = Field(
        default=16,
        ge=1,
        description="open gRPC Detector calls (Detect and StreamDetect; each stream holds one for its "
        "lifetime); beyond it RESOURCE_EXHAUSTED. "
        "Each open stream can hold about 100 MiB when its client sends 8 MiB frames faster than they are "
        "detected (benchmarks/grpc_memory.py): size it with grpc_max_message_bytes to the memory limit",
    )
    grpc_control_calls: int = Field(
        default=4,
        ge=1,
        description="gRPC calls kept beyond grpc_max_concurrent_rpcs for health checks and reflection, so a "
        "probe answers while every Detector call is taken (a health Watch takes none: grpcio's health "
        "servicer answers it without a thread)",
    )
    stream_policy: Literal["queue", "drop-oldest"] = Field(
        default="drop-oldest",
        description="when a stream's client sends faster than the server detects: 'queue' holds up to "
        "stream_queue_size frames and then slows the sender (gRPC flow control); 'drop-oldest' answers the "
        "oldest waiting frame DROPPED so results stay current",
    )
    stream_queue_size: int = Field(
        default=2,
        ge=1,
        le=1024,  # 100 s of a 10 Hz sensor; the answers' uint32 failed every GetModel past 2**32
        description="frames waiting per stream in its queue (each up to grpc_max_message_bytes; under "
        "'queue' its reader holds one more while the queue is full)",
    )
    grpc_bdp_probe: bool = Field(
        default=False,
        description="gRPC's bandwidth-delay-product probing, which grows HTTP/2 receive windows without "
        "bound on fast links; off (the default), each stream's window is grpc_lookahead_bytes",
    )
    grpc_lookahead_bytes: int = Field(
        default=4 * _MiB,
        ge=65_535,
        le=_MAX_INT32,
        description="each gRPC stream's HTTP/2 receive window with BDP probing off: what a client may send "
        "ahead of the server's reads. It bounds what gRPC buffers per stream, and a sweep smaller than it "
        "crosses a long link in one round trip (gRPC's own default, 64 KiB, takes several)",
    )
    shutdown_grace_s: float = _seconds(10.0, "on SIGTERM, how long in-flight requests get to finish")
    stuck_detection_s: float = _seconds(
        60.0,
        "a detection running longer than this makes /v2/health/live answer 503, so the orchestrator restarts "
        "a process whose onnxruntime or post-processing hangs (a detection cannot be interrupted, and its "
        "slot is never given back); 0: liveness never fails. A sweep takes 0.1-0.5 s on 2 cores (0.3-0.5 s "
        "with surround, 4 images a sweep)",
    )

    # --- access control (all optional; off by default for loopback development)
    api_keys: Annotated[tuple[SecretStr, ...], NoDecode] = Field(
        default=(),
        description="accepted API keys, comma-separated (REST: 'Authorization: Bearer KEY'; gRPC: "
        "metadata 'authorization: Bearer KEY'); empty: no authentication",
    )
    api_keys_file: Path | None = Field(
        default=None, description="a file with one API key per line (e.g. a mounted Kubernetes secret)"
    )
    metrics_open: bool = Field(
        default=False,
        description="serve GET /metrics without a key even when API keys are on, for a Prometheus on the "
        "cluster network that should not hold a key able to detect; the metrics are counts, timings, the "
        "limits and the model's name and version, never a sweep or a detection",
    )
    tls_cert_file: Path | None = Field(default=None, description="PEM certificate chain: TLS on both servers")
    tls_key_file: Path | None = Field(default=None, description="PEM private key of tls_cert_file")
    grpc_client_ca_file: Path | None = Field(
        default=None, description="PEM CA bundle: gRPC requires client certificates signed by it (mutual TLS)"
    )

    log_level: Literal["debug", "info", "warning", "error"] = "info"
    log_format: Literal["text", "json"] = Field(
        default="text",
        description="text: one 'time LEVEL logger: message' line per event; json: one JSON object per line "
        "(time in UTC, level, logger, message, and a traceback as one string), for a log pipeline that "
        "would split a traceback into events without a level",
    )
    request_summary_s: float = _seconds(
        60.0,
        "an INFO line of what was answered (by transport and outcome, with the p50 and p99 of the answered "
        "requests) at most this often while requests come; 0: none. A line per request would flood the log "
        "at 10 Hz per vehicle (debug logs REST's per request)",
    )
    http_parser: Literal["auto", "h11", "httptools"] = Field(
        default="auto",
        description="uvicorn's HTTP/1.1 parser: auto takes httptools (C, installed with the serve extras) "
        "when importable, else the pure-Python h11. Under httptools a request with a body that offers an "
        "upgrade (curl --http2 to http:// offers h2c) is refused 400, its body unreadable there; h11 "
        "ignores the offer",
    )
    event_loop: Literal["auto", "asyncio", "uvloop"] = Field(
        default="auto",
        description="the REST server's event loop: auto takes uvloop (libuv, installed with the serve extras "
        "where it builds: not on Windows) when importable, else asyncio's",
    )

    malloc_tuning: bool = Field(
        default=True,
        description="raise glibc's mmap and trim thresholds at start-up (service/allocator.py) so each "
        "sweep's multi-megabyte buffers are reused instead of mapped afresh; off: glibc's defaults",
    )

    def limit_warnings(self) -> list[str]:
        """What the limits say together that none says alone: a ``max_points`` sweep that a transport's size
        limit refuses (binary rows of all five fields, 20 bytes a point). Empty when they agree; ``lasernet
        serve`` logs each at start-up."""
        largest = self.max_points * 4 * len(KNOWN_FIELDS)
        sweep = f"a max_points={self.max_points} sweep with all five fields"
        problems = []
        if self.grpc_max_message_bytes < largest + _REQUEST_OVERHEAD:
            problems.append(
                f"grpc_max_message_bytes={self.grpc_max_message_bytes} is less than {sweep} over gRPC (about "
                f"{largest + _REQUEST_OVERHEAD} bytes): such sweeps are refused RESOURCE_EXHAUSTED"
            )
        if self.max_body_bytes < largest:
            problems.append(
                f"max_body_bytes={self.max_body_bytes} is less than {sweep} as a binary REST body "
                f"({largest} bytes): such sweeps are refused 413"
            )
        return problems

    @field_validator("postprocess")
    @classmethod
    def _check_postprocess(cls, value: str | None) -> str | None:
        # The fields and values are the model's to check (at load); here only the form, so that a typo in the
        # quoting fails at start-up with the variable's name rather than when the model loads.
        if value is None or not value.strip():
            return None
        from service.postprocess import split_override  # imports numpy: only when the setting is given

        try:
            items = shlex.split(value)
        except ValueError as exc:
            raise ValueError(f"cannot be split into NAME=VALUE items: {exc}") from None
        for item in items:
            try:
                split_override(item)
            except ValueError:
                raise ValueError(f"holds {item!r}, not a NAME=VALUE item") from None
        return value

    def postprocess_overrides(self) -> tuple[str, ...]:
        """The ``postprocess`` setting as its NAME=VALUE items (empty when unset)."""
        return tuple(shlex.split(self.postprocess)) if self.postprocess else ()

    @field_validator(
        "model",
        "api_keys_file",
        "tls_cert_file",
        "tls_key_file",
        "grpc_client_ca_file",
        "threads",
        mode="before",
    )
    @classmethod
    def _blank_is_unset(cls, value: object) -> object:
        # LASERNET_MODEL=" " (a variable set to blanks) means unset, as one set to nothing does for every
        # setting (env_ignore_empty); as a path it would be " " or "." (the working directory).
        return None if isinstance(value, str) and not value.strip() else value

    @field_validator(
        "ring_method", "stream_policy", "log_level", "log_format", "http_parser", "event_loop", mode="before"
    )
    @classmethod
    def _choice_in_any_case(cls, value: object) -> object:
        # LASERNET_LOG_LEVEL=INFO is what an operator used to logging's names writes
        return value.strip().lower() if isinstance(value, str) else value

    @field_validator("host")
    @classmethod
    def _check_host(cls, value: str) -> str:
        # gRPC would log its own line and then fail to bind ":0" without naming the setting
        if not value or any(ch.isspace() for ch in value) or not value.isprintable():
            raise ValueError(
                f"must be an interface address or host name (0.0.0.0, ::, 127.0.0.1), got {value!r}"
            )
        if value.startswith("[") and value.endswith("]") and ":" in value:
            # an IPv6 literal written as in a URL: gRPC bound it, uvicorn could not resolve "[::1]" (the
            # REST server failed to start, with no reason in serve's last line); brackets go where needed
            value = value[1:-1]
        return value

    @field_validator("api_keys", mode="before")
    @classmethod
    def _split_keys(cls, value: object) -> object:
        if isinstance(value, str):
            keys = tuple(part.strip() for part in value.split(",") if part.strip())
            # Blank is unset; text without a key (",") is a mistake that would leave the server open.
            if value.strip() and not keys:
                raise ValueError("holds no key (only commas and spaces): authentication would be off")
            return keys
        return value

    @model_validator(mode="after")
    def _check_ports(self) -> ServiceSettings:
        # refused before anything binds: gRPC took the port, uvicorn failed on it, and serve's last line
        # gave no reason (the gRPC server was stopped by the time it looked)
        if self.http_port and self.http_port == self.grpc_port:
            raise ValueError(
                f"{_var('http_port')} and {_var('grpc_port')} are both {self.http_port}: the REST and gRPC "
                "servers need a port each"
            )
        return self

    @model_validator(mode="after")
    def _check_files(self) -> ServiceSettings:
        if (self.tls_cert_file is None) != (self.tls_key_file is None):
            raise ValueError(
                f"{_var('tls_cert_file')} and {_var('tls_key_file')} go together: set both or neither"
            )
        if self.grpc_client_ca_file is not None and self.tls_cert_file is None:
            raise ValueError(
                f"{_var('grpc_client_ca_file')} (mutual TLS) needs {_var('tls_cert_file')} and "
                f"{_var('tls_key_file')}"
            )
        for name in ("api_keys_file", "tls_cert_file", "tls_key_file", "grpc_client_ca_file"):
            path = getattr(self, name)
            if path is not None and not path.is_file():
                raise ValueError(f"{_var(name)} names {path}, which is not a file")
        self._check_tls_files()
        try:
            keys = self.accepted_keys()
        except (OSError, UnicodeDecodeError) as exc:
            raise ValueError(f"{_var('api_keys_file')} {self.api_keys_file} cannot be read: {exc}") from None
        if self.api_keys_file is not None and len(keys) == len(self.api_keys):
            # An empty or not yet populated secret must not leave the server open: fail closed.
            consequence = "" if self.api_keys else ": authentication would be off"
            raise ValueError(
                f"{_var('api_keys_file')} {self.api_keys_file} holds no key (only blank lines and # "
                f"comments){consequence}"
            )
        for number, key in enumerate(keys, start=1):
            # HTTP headers travel as bytes that servers decode as latin-1, gRPC metadata as ASCII: a key
            # outside printable ASCII could never match. The message never shows the key itself.
            if not all("!" <= char <= "~" for char in key):
                raise ValueError(
                    f"API key {number} (of {_var('api_keys')}, then {_var('api_keys_file')}) holds a space "
                    "or a character outside printable ASCII; an Authorization header cannot carry it"
                )
        return self

    def _check_tls_files(self) -> None:
        """Load the certificate, its key and the client CA as the servers will, so that a bad file (not
        PEM, a key of another certificate, swapped, unreadable) is named here by its setting; gRPC would
        log its own lines and then report that it cannot listen on the port."""
        if self.tls_cert_file is None or self.tls_key_file is None:
            return
        context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
        files = f"{_var('tls_cert_file')} {self.tls_cert_file} and {_var('tls_key_file')} {self.tls_key_file}"

        def no_passphrase() -> bytes:
            # OpenSSL would prompt on the terminal for an encrypted key (and block a probe); the servers
            # cannot take one either
            raise _EncryptedKey

        try:
            context.load_cert_chain(self.tls_cert_file, self.tls_key_file, password=no_passphrase)
        except _EncryptedKey:
            raise ValueError(
                f"{_var('tls_key_file')} {self.tls_key_file} is encrypted (it asks for a passphrase); the "
                "servers need the key unencrypted (openssl pkey -in KEY -out PLAIN)"
            ) from None
        except ssl.SSLError as exc:
            raise ValueError(
                f"{files} cannot be loaded as a TLS certificate and its private key ({exc.reason or exc}): "
                "check that each holds what its name says and that the key is the certificate's"
            ) from None
        except OSError as exc:
            raise ValueError(f"{files} cannot be read: {exc.strerror or exc}") from None
        if self.grpc_client_ca_file is not None:
            try:
                context.load_verify_locations(cafile=self.grpc_client_ca_file)
            except (ssl.SSLError, OSError) as exc:
                reason = getattr(exc, "reason", None) or getattr(exc, "strerror", None) or exc
                raise ValueError(
                    f"{_var('grpc_client_ca_file')} {self.grpc_client_ca_file} is not a readable PEM file "
                    f"of CA certificates ({reason})"
                ) from None

    def accepted_keys(self) -> tuple[str, ...]:
        """The API keys: ``api_keys`` plus the lines of ``api_keys_file`` (blank lines and ``#`` comments
        skipped). Empty means authentication is off."""
        keys = [key.get_secret_value() for key in self.api_keys]
        if self.api_keys_file is not None:
            for line in self.api_keys_file.read_text().splitlines():
                line = line.strip()
                if line and not line.startswith("#"):
                    keys.append(line)
        return tuple(keys)


def misspelled_variables(environ: Mapping[str, str]) -> list[str]:
    """The ``LASERNET_*`` variables of ``environ`` that name no setting but nearly name one, one message each.

    Settings ignore variables they do not know (the tests' and benchmarks' ``LASERNET_KITTI_DIR``,
    ``LASERNET_CACHE_DIR`` share the prefix), so a typo in a deployment (``LASERNET_MAX_IN_FLIGH``) would
    leave its setting at the default without a word. A name whose part after the prefix is within difflib's
    ratio 0.85 of a setting's name is taken for a typo of it (``MAX_IN_FLIGH`` 0.96, ``HTTP_PROT`` 0.89;
    ``MODEL_DIR`` against ``MODEL`` 0.71 is not), and so is one that a single setting's name begins with
    (``TLS_CERT`` of ``TLS_CERT_FILE``); any other ``TLS_`` name is said to leave TLS as it is. The
    client examples' ``LASERNET_API_KEY`` is one: set
    where the server runs, it leaves authentication off, which the warning says. ``lasernet serve`` logs each
    at start-up.
    """
    names = [name.upper() for name in ServiceSettings.model_fields]
    problems = []
    for variable in sorted(environ):
        upper = variable.upper()
        if not upper.startswith(ENV_PREFIX):
            continue
        name = upper[len(ENV_PREFIX) :]
        if name in names:
            continue
        meant = difflib.get_close_matches(name, names, n=1, cutoff=0.85)
        # a setting's name cut short: LASERNET_TLS_CERT for LASERNET_TLS_CERT_FILE (ratio 0.76) left the
        # servers in plaintext without a word
        longer = [n for n in names if n.startswith(name + "_")]
        if not meant and len(longer) == 1:
            meant = longer
        if meant:
            meant_variable = ENV_PREFIX + meant[0]
            problems.append(f"{variable} is not a setting and is ignored; did you mean {meant_variable}?")
        elif name.startswith("TLS_"):
            problems.append(
                f"{variable} is not a setting and is ignored: TLS is on with {ENV_PREFIX}TLS_CERT_FILE and "
                f"{ENV_PREFIX}TLS_KEY_FILE"
            )
    return problems


def load_settings(*, flags: Mapping[str, str] | None = None, **overrides: object) -> ServiceSettings:
    """Build settings from the environment with ``overrides`` (command-line flags) on top.

    ``None`` overrides are dropped (a flag not given). flags: the command-line flag of each override that
    came from one (setting → ``--flag``), so that its error names the flag the user typed rather than the
    variable. Raises :class:`~service.errors.LaserNetError` with one line per bad setting; unlike
    pydantic's own message it never echoes input values, which may be secrets (API keys).
    """
    from pydantic import ValidationError

    from service.errors import LaserNetError

    given = {name: value for name, value in overrides.items() if value is not None}
    try:
        return ServiceSettings(**given)
    except ValidationError as exc:
        problems = []
        for error in exc.errors(include_url=False, include_input=False):
            where = ".".join(str(part) for part in error["loc"])
            # pydantic's "Value error, " is how it marks a validator's own message: not the user's concern
            message = error["msg"].removeprefix("Value error, ")
            if not where:  # a check across settings: its message names them
                problems.append(message)
                continue
            name = (
                f"{flags[where]} (the {where} setting)"
                if where in given and flags and where in flags
                else _var(where)
            )
            problems.append(f"{name}: {message}")
        raise LaserNetError("invalid settings: " + "; ".join(problems)) from None
