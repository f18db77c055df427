"""Temporal sessions: one `Denoiser` (its history on the device) per stream, with limits.

The store is touched from the event loop only; a session's frames run in the worker pool one at
a time, in arrival order (``routes._in_order`` chains them on `Session.tail`; a turn is passed on only
when the worker has finished, even if the client went away).
Ids are ``secrets.token_urlsafe(24)`` (192 bits) and bound to a digest of the token that made them:
another token gets 404, exactly as for an id that does not exist.
"""

from __future__ import annotations

import asyncio
import hmac
import math
import secrets
import time
from dataclasses import dataclass, field

from denoiser.settings import DenoiserSettings
from server.errors import ApiError


@dataclass
class Session:
    id: str
    owner: str
    width: int
    height: int
    settings: DenoiserSettings
    denoiser: object | None
    created: float = field(default_factory=time.time)
    last_used: float = field(default_factory=time.monotonic)
    frames: int = 0
    last_index: int | None = None
    resets: int = 0
    device_errors: int = 0
    busy: int = 0
    closed: bool = False
    tail: asyncio.Future | None = field(default=None, repr=False)  # completion of the last queued request

    def touch(self) -> None:
        self.last_used = time.monotonic()

    def memory_bytes(self) -> int:
        try:
            return int(self.denoiser.memory_bytes()) if self.denoiser is not None else 0
        except Exception:  # a broken denoiser reports nothing rather than failing /metrics
            return 0


class SessionStore:
    def __init__(self, max_sessions: int, ttl_s: float):
        self.max_sessions = max_sessions
        self.ttl_s = ttl_s
        self._sessions: dict[str, Session] = {}
        self._pending = 0

    def __len__(self) -> int:
        return len(self._sessions)

    def sessions(self) -> list[Session]:
        return list(self._sessions.values())

    # --- capacity -----------------------------------------------------------------------------
    def reserve(self) -> None:
        """Claim a slot for a session being built, or ApiError 429 with Retry-After."""
        self.sweep()
        if len(self._sessions) + self._pending >= self.max_sessions:
            raise ApiError(429, "too_many_sessions",
                           f"max_sessions={self.max_sessions} (SVGF_MAX_SESSIONS) reached; delete a session "
                           f"or retry after idle ones expire (session TTL {self.ttl_s:g} s)",
                           {"Retry-After": str(self.retry_after())})
        self._pending += 1

    def release(self) -> None:
        self._pending -= 1

    def retry_after(self) -> int:
        """Seconds until the first idle session would be evicted (at least 1)."""
        now = time.monotonic()
        waits = [self.ttl_s - (now - s.last_used) for s in self._sessions.values() if not s.busy]
        return max(1, math.ceil(min(waits))) if waits else max(1, math.ceil(min(self.ttl_s, 60)))

    # --- lifecycle ----------------------------------------------------------------------------
    def add(self, owner: str, width: int, height: int, settings: DenoiserSettings, denoiser) -> Session:
        """Register a session (call `reserve` before building its denoiser, `release` after)."""
        sid = secrets.token_urlsafe(24)
        s = Session(sid, owner, width, height, settings, denoiser)
        self._sessions[sid] = s
        return s

    def get(self, sid: str, owner: str) -> Session:
        s = self._sessions.get(sid)
        if s is None or not hmac.compare_digest(s.owner, owner):
            raise ApiError(404, "session_not_found", f"session {sid!r}: no such session for this token "
                           f"(never created, deleted, or evicted after {self.ttl_s:g} s idle)")
        return s

    def remove(self, s: Session) -> None:
        s.closed = True
        self._sessions.pop(s.id, None)

    def sweep(self) -> int:
        """Evict sessions idle longer than the TTL (never one whose frame is running)."""
        now = time.monotonic()
        old = [s for s in self._sessions.values() if not s.busy and now - s.last_used > self.ttl_s]
        for s in old:
            self.remove(s)
            s.denoiser = None  # drops its device buffers
        return len(old)

    def clear(self) -> None:
        for s in list(self._sessions.values()):
            self.remove(s)
            s.denoiser = None

    def device_bytes(self) -> int:
        return sum(s.memory_bytes() for s in self._sessions.values())
