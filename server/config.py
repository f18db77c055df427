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
    log_level: str = _env("SVGF_LOG_LEVEL", "uvicorn/log level.", "info")

    def __post_init__(self):
        if self.settings is None:
            object.__setattr__(self, "settings", DenoiserSettings())
        elif isinstance(self.settings, Mapping):
            object.__setattr__(self, "settings", DenoiserSettings.from_dict(dict(self.settings)))
        for name in ("port", "max_body_bytes", "max_sessions", "max_width", "max_height", "workers",
                     "unready_after_errors"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < (0 if name == "port" else 1):
                raise ValueError(f"{name} ({ENV[name]}): expected a positive integer, got {v!r}")
        if self.output_compression not in COMPRESSIONS:
            raise ValueError(f"output_compression (SVGF_OUTPUT_COMPRESSION): {self.output_compression!r} "
                             f"is not one of {', '.join(COMPRESSIONS)}")
        if not self.session_ttl_s > 0:
            raise ValueError(f"session_ttl_s (SVGF_SESSION_TTL): expected > 0 seconds, "
                             f"got {self.session_ttl_s!r}")

    @property
    def tokens(self) -> tuple[str, ...]:
        """Accepted bearer tokens (empty: authentication off)."""
        return tuple(t.strip() for t in (self.api_token or "").split(",") if t.strip())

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


def _parse(f, raw: str):
    env = f.metadata["env"]
    try:
        if f.name == "settings":
            return DenoiserSettings.from_dict(json.loads(raw))
        if f.name in ("port", "max_body_bytes", "max_sessions", "max_width", "max_height", "workers",
                      "unready_after_errors"):
            return int(raw)
        if f.name == "session_ttl_s":
            return float(raw)
        if f.name == "warmup":
            low = raw.strip().lower()
            if low not in ("1", "0", "true", "false", "yes", "no", "on", "off"):
                raise ValueError("expected true/false")
            return low in ("1", "true", "yes", "on")
    except (ValueError, TypeError) as exc:  # json.JSONDecodeError is a ValueError
        raise ValueError(f"{env}={raw!r}: {exc}") from exc
    return raw
