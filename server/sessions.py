"""Temporal sessions: one `Denoiser` (its history on the device) per stream, with limits.

The store is touched from the event loop only; a session's frames run in the worker pool one at
a time, in frame_index order (`Turns`: a frame that arrives early waits, bounded, for the earlier
ones; a turn is passed on only when the worker has finished, even if the client went away).
Ids are ``secrets.token_urlsafe(24)`` (192 bits) and bound to a digest of the token that made them:
another token gets 404, exactly as for an id that does not exist.
"""

from __future__ import annotations

import asyncio
import heapq
import hmac
import math
import secrets
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from denoiser.settings import DenoiserSettings
from server.errors import ApiError


class Turns:
    """Which request of a session runs next: one at a time, in arrival order, except that frames with
    an explicit ``frame_index`` that wait together run in index order. A pipelining client (frame
    i+1 sent before frame i's answer, on another connection) may have i+1 arrive first: when
    `expect` (the session's next expected index, or None for "any") says i+1 is ahead, i+1 waits
    up to `wait_s` seconds from its arrival for the frames before it (which then run first), and
    after that runs anyway. Requests without an index, with ``reset=true`` and ``/reset`` are
    barriers: strictly in arrival order relative to everything else.
    """

    def __init__(self, expect: Callable[[], int | None] | None = None, wait_s: float = 0.0):
        self._heap: list = []
        self._seq = 0
        self._epoch = 0
        self._expect = expect
        self._wait_s = wait_s
        self._timer: asyncio.TimerHandle | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.running = False

    def enter(self, index: int | None, barrier: bool = False) -> asyncio.Future:
        """Queue a request; the returned future completes when it is this request's turn."""
        self._loop = loop = asyncio.get_running_loop()
        self._seq += 1
        if barrier or index is None:
            self._epoch += 1
            key = (self._epoch, -1, self._seq)  # after everything before it, before everything after
        else:
            key = (self._epoch, index, self._seq)
        fut = loop.create_future()
        heapq.heappush(self._heap, (key, loop.time() + self._wait_s, fut))  # keys are unique: fut never compared
        self._grant()
        return fut

    def leave(self, _=None) -> None:
        """The running request is done: grant the next turn."""
        self.running = False
        self._grant()

    def waiting(self) -> int:
        """Requests queued and not yet granted."""
        return sum(not f.done() for *_, f in self._heap)

    def _grant(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        while not self.running and self._heap:
            key, deadline, fut = self._heap[0]
            if fut.done():  # (defensive: the routes never cancel a turn)
                heapq.heappop(self._heap)
                continue
            want = self._expect() if self._expect is not None and key[1] >= 0 else None
            if want is not None and key[1] > want:  # ahead: wait for the frames before it, up to its deadline
                delay = deadline - self._loop.time()
                if delay > 0:
                    self._timer = self._loop.call_later(delay, self._grant)
                    return
            heapq.heappop(self._heap)
            self.running = True
            fut.set_result(None)


@dataclass
class Session:
    id: str
    owner: str
    width: int
    height: int
    settings: DenoiserSettings
    denoiser: object | None
    preset: str = "realtime"
    created: float = field(default_factory=time.time)
    last_used: float = field(default_factory=time.monotonic)
    frames: int = 0
    last_index: int | None = None
    expect: int | None = 0  # frame_index the next frame should have (None: any, after /reset); see Turns
    skipped: set[int] = field(default_factory=set, repr=False)  # failed indices >= expect: not waited for
    resets: int = 0
    device_errors: int = 0
    busy: int = 0
    closed: bool = False
    turns: Turns = field(default_factory=lambda: Turns(), repr=False)
    # a cluster session (server.cluster): its actor owns the history and the frame order; the front end
    # never replaces its denoiser, does not reorder-wait (the actor does) and does not refuse by index
    actor: bool = False
    adopted: bool = False  # made by another front end: not counted against this one's max_sessions

    def next_expected(self) -> int | None:
        """The index an early frame waits for (`Turns`): `expect`, past indices that failed."""
        e = self.expect
        if e is None:
            return None
        while e in self.skipped:
            e += 1
        return e

    def ran(self, index: int) -> None:
        """Frame `index` was denoised: the next one expected is index + 1."""
        self.expect = index + 1
        self.skipped = {i for i in self.skipped if i > index}

    def give_up(self, index: int) -> None:
        """Frame `index` failed (bad body, error, client gone): later frames do not wait for it (a
        resend is still accepted while no later frame has run)."""
        if self.expect is not None and index >= self.expect and len(self.skipped) < 1024:
            self.skipped.add(index)
        if self.actor and self.denoiser is not None:  # the actor orders the frames: it must not wait either
            self.denoiser.skip(index)

    def cut(self) -> None:
        """History dropped by /reset: the next frame may have any index and waits for none."""
        self.expect = None
        self.skipped.clear()

    def touch(self) -> None:
        self.last_used = time.monotonic()

    def sync(self, info: dict) -> None:
        """Take the counters of a cluster session's actor (`server.cluster`), which every front end feeds."""
        self.frames, self.last_index, self.resets = int(info["frames"]), info["last_index"], int(info["resets"])
        self.expect = info["expect"]
        self.created = float(info.get("created", self.created))

    def memory_bytes(self) -> int:
        try:
            return int(self.denoiser.memory_bytes()) if self.denoiser is not None else 0
        except Exception:  # a broken denoiser reports nothing rather than failing /metrics
            return 0


class SessionStore:
    def __init__(self, max_sessions: int, ttl_s: float, reorder_wait_s: float = 0.0):
        self.max_sessions = max_sessions
        self.ttl_s = ttl_s
        self.reorder_wait_s = reorder_wait_s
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
        if sum(not s.adopted for s in self._sessions.values()) + self._pending >= self.max_sessions:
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
    def add(self, owner: str, width: int, height: int, settings: DenoiserSettings, denoiser,
            preset: str = "realtime", sid: str | None = None) -> Session:
        """Register a session (call `reserve` before building its denoiser, `release` after). `sid`: the id
        its denoiser was made under (a cluster session's actor is named after it); default a new one."""
        sid = sid or secrets.token_urlsafe(24)
        s = Session(sid, owner, width, height, settings, denoiser, preset)
        s.actor = getattr(denoiser, "session_id", None) is not None
        s.turns = Turns(None if s.actor else s.next_expected, self.reorder_wait_s)
        self._sessions[sid] = s
        return s

    def adopt(self, sid: str, owner: str, info: dict, denoiser) -> Session:
        """A cluster session made by another front end (or before this one restarted), found by its
        actor: cached here like one of ours, with the actor's counters. Not counted against
        max_sessions (it exists already)."""
        s = self._sessions.get(sid)
        if s is not None:  # two requests looked it up at once
            return s
        s = Session(sid, owner, int(info["width"]), int(info["height"]), DenoiserSettings.from_dict(info["settings"]),
                    denoiser, info["preset"])
        s.sync(info)
        s.actor = s.adopted = True
        s.turns = Turns(None, self.reorder_wait_s)  # the actor waits for early frames, whichever front end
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
