"""`ServerConfig`: every limit and knob of the HTTP service, from flags and ``SVGF_*`` variables.

Precedence: explicit values (``svgf serve`` flags) > environment > defaults. Each field names the
environment variable that sets it; see :data:`ENV`.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field, fields

from denoiser.io import COMPRESSIONS
from denoiser.settings import DenoiserSettings


def _env(name: str, doc: str, default, **kw):
    return field(default=default, metadata={"env": name, "doc": doc}, **kw)


@dataclass(frozen=True)
class ServerConfig:
    host: str = _env("SVGF_HOST", "Address to bind (loopback by default; put a TLS proxy in front "
                     "before exposing it).", "127.0.0.1")
    port: int = _env("SVGF_PORT", "TCP port.", 8000)
    device: str | None = _env("SVGF_DEVICE", "OpenCL device spec (P:D or a name substring); "
                              "default: GPU, else best CPU.", None)
    api_token: str | None = _env("SVGF_API_TOKEN", "Bearer token(s) required on /v1 (comma-separated "
                                 "for several clients). Unset = no authentication.", None, repr=False)
    max_body_bytes: int = _env("SVGF_MAX_BODY_BYTES", "Largest accepted request body (413 above).",
                               256 * 2**20)
    max_sessions: int = _env("SVGF_MAX_SESSIONS", "Most live sessions at once (429 above).", 16)
    session_ttl_s: float = _env("SVGF_SESSION_TTL", "Seconds of inactivity after which a session "
                                "(and its device memory) is evicted.", 300.0)
    max_width: int = _env("SVGF_MAX_WIDTH", "Largest frame width (422 above).", 4096)
    max_height: int = _env("SVGF_MAX_HEIGHT", "Largest frame height (422 above).", 4096)
    workers: int = _env("SVGF_WORKERS", "Threads that decode, denoise and encode frames (sessions run "
                        "concurrently up to this number).", 4)
    warmup: bool = _env("SVGF_WARMUP", "Compile the kernels at start-up (readyz is 503 until "
                         "done) and run one dummy frame in each new session.", True)
    settings: DenoiserSettings = _env("SVGF_SETTINGS", "Default DenoiserSettings as JSON (each session "
                                      "may override fields).", None)
    output_compression: str = _env("SVGF_OUTPUT_COMPRESSION", "EXR compression of responses unless a "
                                    "request names one (?compression=): zip, none, rle, zips, piz, dwaa.",
                                    "zip")
    unready_after_errors: int = _env("SVGF_UNREADY_AFTER_ERRORS", "Consecutive OpenCL errors (any session, "
                                     "no success between) after which /readyz turns 503 so an orchestrator "
                                     "restarts the process (a lost device context does not come back).", 5)
    max_json_bytes: int = _env("SVGF_MAX_JSON_BYTES", "Largest JSON (or other non-frame) request body, e.g. "
                               "POST /v1/sessions (413 above; checked before the body is parsed).", 2**20)
    body_chunk_timeout_s: float = _env("SVGF_BODY_CHUNK_TIMEOUT", "Seconds a request body may go without "
                                       "sending data (408 above).", 10.0)
    body_timeout_s: float = _env("SVGF_BODY_TIMEOUT", "Seconds a whole request body may take to arrive "
                                 "(408 above): with max_body_bytes this sets the slowest accepted upload.", 120.0)
    header_timeout_s: float = _env("SVGF_HEADER_TIMEOUT", "Seconds a connection may take to send a request's "
                                   "headers (from its first byte, or from the connection's opening); then it "
                                   "is closed (svgf serve only).", 10.0)
    keep_alive_s: float = _env("SVGF_KEEP_ALIVE", "Seconds an idle keep-alive connection stays open between "
                               "requests (svgf serve only).", 5.0)
    max_connections: int = _env("SVGF_MAX_CONNECTIONS", "Most open connections plus running requests; uvicorn "
                                "answers 503 above (svgf serve only).", 512)
    max_header_bytes: int = _env("SVGF_MAX_HEADER_BYTES", "Largest request line plus headers; the connection "
                                 "gets 400 above (svgf serve only).", 16384)
    max_denoise_concurrency: int = _env("SVGF_MAX_DENOISE_CONCURRENCY", "Most /v1/denoise requests in "
                                        "progress at once (429 with Retry-After above).", 4)
    allowed_sigma_normal: tuple[int, ...] = _env("SVGF_ALLOWED_SIGMA_NORMAL", "sigma_normal values a request "
                                                 "may ask for, comma-separated (422 otherwise): each distinct "
                                                 "value compiles its own kernels. The default settings' value "
                                                 "is always allowed.", (16, 32, 64, 128, 256))
    max_queued_frames: int = _env("SVGF_MAX_QUEUED_FRAMES", "Most requests of one session in flight at once "
                                  "(running or waiting their turn; 429 above).", 16)
    reorder_wait_s: float = _env("SVGF_REORDER_WAIT", "Seconds a frame whose frame_index is ahead of the "
                                 "session's next expected one waits (from its arrival) for the frames before "
                                 "it; then it runs and a late earlier frame gets 409.", 2.0)
    drain_timeout_s: float = _env("SVGF_DRAIN_TIMEOUT", "On SIGTERM/SIGINT: /readyz answers 503 at once and "
                                  "requests in flight are served for at most this many seconds before the "
                                  "server stops (svgf serve only).", 30.0)
    isolate: bool = _env("SVGF_ISOLATE", "Run the OpenCL work (every session's denoiser and history) in a "
                         "supervised worker process: a native crash or a stuck kernel then costs the sessions "
                         "their history (503 + Retry-After, X-History-Reset) and a worker restart, not the "
                         "server (svgf serve only).", True)
    frame_deadline_s: float = _env("SVGF_FRAME_DEADLINE", "Seconds one call into the OpenCL worker (a frame, a "
                                   "session's allocation) may take before the worker is killed as stuck and "
                                   "restarted (with isolate on).", 60.0)
    max_decoded_bytes: int = _env("SVGF_MAX_DECODED_BYTES", "Largest decoded size of a frame body, from its "
                                  "EXR header before any pixel is decoded (channels x pixels x bytes, over "
                                  "every part; 422 above). 0: max_width x max_height x 76 bytes, a full "
                                  "canonical float frame at the largest size.", 0)
    cluster: str | None = _env("SVGF_CLUSTER", "Run every session as an actor on this Ray cluster (auto, local, "
                               "ray://HOST:PORT or HOST:PORT; needs the [cluster] extra): the front end keeps no "
                               "session state, several front ends serve the same sessions, and a session whose "
                               "node dies is restarted and its history replayed (svgf serve only; isolate is "
                               "then moot). Unset: sessions live in this process (or its worker).", None)
    cpus_per_session: float = _env("SVGF_CLUSTER_CPUS", "CPUs Ray reserves for each session's actor (the CPU "
                                   "OpenCL runtime's threads are capped to them).", 1.0)
    gpus_per_session: float = _env("SVGF_CLUSTER_GPUS", "GPUs for each session's actor (0: CPU; a fraction "
                                   "shares a GPU; the GPU Ray assigns picks the OpenCL device).", 0.0)
    replay_frames: int = _env("SVGF_REPLAY_FRAMES", "Frames of each cluster session the front end keeps to "
                              "rebuild the history of an actor that Ray restarted (0: none; each frame costs "
                              "its decoded planes, up to 64 bytes a pixel).", 8)
    heap_retain_mib: int = _env("SVGF_HEAP_RETAIN_MIB", "MiB of freed memory the server and its worker keep "
                                "mapped for the next request (glibc only; blocks up to 32 MiB then come from the "
                                "heap): without it every frame request faults a frame's worth of fresh pages in "
                                "(about half of a raw request's HTTP time at 640x360). 0: glibc's defaults "
                                "(svgf serve only).", 256)
    log_level: str = _env("SVGF_LOG_LEVEL", "uvicorn/log level.", "info")

    def __post_init__(self):
        if self.settings is None:
            object.__setattr__(self, "settings", DenoiserSettings())
        elif isinstance(self.settings, Mapping):
            object.__setattr__(self, "settings", DenoiserSettings.from_dict(dict(self.settings)))
        for name in _INTS:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < (0 if name in _ZERO_OK else 1):
                raise ValueError(f"{name} ({ENV[name]}): expected a positive integer, got {v!r}")
        for name in _FLOATS:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or v != v or not (
                    v >= 0 if name in _ZERO_OK else v > 0):
                what = "a count >= 0" if name in _ZERO_OK else "> 0 CPUs" if name == "cpus_per_session" else \
                    "> 0 seconds"
                raise ValueError(f"{name} ({ENV[name]}): expected {what}, got {v!r}")
        choices = self.allowed_sigma_normal
        if isinstance(choices, (int, str)) or not all(isinstance(v, int) and not isinstance(v, bool)
                                                      and 0 <= v <= 1024 for v in choices) or not choices:
            raise ValueError(f"allowed_sigma_normal (SVGF_ALLOWED_SIGMA_NORMAL): expected integers in "
                             f"[0; 1024], got {choices!r}")
        object.__setattr__(self, "allowed_sigma_normal", tuple(sorted(set(choices))))
        if self.output_compression not in COMPRESSIONS:
            raise ValueError(f"output_compression (SVGF_OUTPUT_COMPRESSION): {self.output_compression!r} "
                             f"is not one of {', '.join(COMPRESSIONS)}")

    @property
    def tokens(self) -> tuple[str, ...]:
        """Accepted bearer tokens (empty: authentication off)."""
        return tuple(t.strip() for t in (self.api_token or "").split(",") if t.strip())

    @property
    def sigma_normal_choices(self) -> tuple[int, ...]:
        """sigma_normal values a request may use: `allowed_sigma_normal` plus the default settings' value."""
        return tuple(sorted({*self.allowed_sigma_normal, self.settings.sigma_normal}))

    def replace(self, **changes) -> ServerConfig:
        return dataclasses.replace(self, **{k: v for k, v in changes.items() if v is not None})

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None, **overrides) -> ServerConfig:
        """Defaults, then ``SVGF_*`` from `environ` (default ``os.environ``), then non-None `overrides`."""
        environ = os.environ if environ is None else environ
        kw: dict = {}
        for f in fields(cls):
            raw = environ.get(f.metadata["env"])
            if raw is None or raw == "":
                continue
            kw[f.name] = _parse(f, raw)
        kw.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**kw)

    @classmethod
    def describe(cls) -> list[tuple[str, str, object, str]]:
        """(field, env var, default, doc) rows, for ``svgf serve --help`` and docs."""
        return [(f.name, f.metadata["env"], f.default, f.metadata["doc"]) for f in fields(cls)]


ENV = {f.name: f.metadata["env"] for f in fields(ServerConfig)}
_INTS = tuple(f.name for f in fields(ServerConfig) if f.type == "int")
_FLOATS = tuple(f.name for f in fields(ServerConfig) if f.type == "float")
_ZERO_OK = ("port", "max_decoded_bytes", "replay_frames", "gpus_per_session", "heap_retain_mib")


def _parse(f, raw: str):
    env = f.metadata["env"]
    try:
        if f.name == "settings":
            return DenoiserSettings.from_dict(json.loads(raw))
        if f.name in _INTS:
            return int(raw)
        if f.name in _FLOATS:
            return float(raw)
        if f.name == "allowed_sigma_normal":
            return tuple(int(v) for v in raw.split(",") if v.strip())
        if f.name in ("warmup", "isolate"):
            low = raw.strip().lower()
            if low not in ("1", "0", "true", "false", "yes", "no", "on", "off"):
                raise ValueError("expected true/false")
            return low in ("1", "true", "yes", "on")
    except (ValueError, TypeError) as exc:  # json.JSONDecodeError is a ValueError
        raise ValueError(f"{env}={raw!r}: {exc}") from exc
    return raw
