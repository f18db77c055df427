"""Soak test of the HTTP service: many sessions, good and bad bodies, one injected worker crash.

    python benchmarks/soak.py [--quick] [--size 64x48] [--sessions 16] [--frames 500] [--bad-every 10]

Starts a real ``python -m svgf serve`` (SVGF_API_TOKEN set, crash isolation on: the default) on a
free loopback port and runs `--sessions` client sessions at once (asyncio + httpx, one client each),
each sending `--frames` good frames in order with an explicit ``frame_index``. Before every
`--bad-every`-th good frame the session first sends one bad request for that index, cycling
through: a truncated EXR, a body that is not an EXR, the wrong resolution, an EXR without its
depth channel, 200 bytes of garbage, a wrong Content-Type and a missing token. Each must get its
documented 4xx and leave the session alone: the good frame that follows gets 200 and its
``X-History-Mean`` does not drop (it grows up to ``history_cap``).

Midway (when half the good frames are answered) the OpenCL worker child of the server
(``svgf-opencl-worker``) is killed with SIGKILL. Requests it costs get 503 ``worker_lost`` with
Retry-After and ``X-History-Reset: true``; the client waits Retry-After and resends the frame (the
documented protocol), counting it as crash-affected, not lost; the resent frame must start a fresh
history (``X-History-Mean`` 1).

The server's RSS (VmRSS of the server process plus its children, from /proc) is sampled all along,
and compared as medians over windows of progress (share of good frames answered): the front end,
which lives through the crash, at 10-20% against 90-100%; the server plus its worker per worker
lifetime (10-20% against the 10% before the kill; from 10% after the restart against the end),
since the restarted worker is a new process with its own footprint (~170 MiB more when it compiles
kernels itself, e.g. after a PoCL cache miss, than when it loads them from the cache); the whole
run's change is reported only. Targets: 0 lost good frames except the crash-affected ones (resent),
0 5xx other than the documented 503s, RSS flat within 10% after warm-up. Prints a table and
writes benchmarks/results/soak.json; exit status 1 if a target fails. Loopback only, bounded in
count and in time (``--max-seconds``).
"""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import os
import platform
import random
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
TOKEN = "soak-" + os.urandom(12).hex()
EXR_TYPE = "image/x-exr"
DOCUMENTED_503 = ("worker_lost", "device_error")
"""503 kinds the frame route documents (Retry-After, history reset, resend the frame)."""
BAD_KINDS = ("truncated", "not_exr", "wrong_resolution", "missing_channel", "garbage_200", "wrong_content_type",
             "missing_token")
EXPECTED = {  # bad kind -> documented (status, error kind)
    "truncated": (422, "invalid_frame"),  # header intact, pixels cut: "truncated or corrupt EXR file"
    "not_exr": (400, "invalid_exr"),
    "wrong_resolution": (422, "resolution_mismatch"),
    "missing_channel": (422, "invalid_frame"),
    "garbage_200": (400, "invalid_exr"),
    "wrong_content_type": (415, "unsupported_media_type"),
    "missing_token": (401, "unauthorized"),
}


# --- request bodies -------------------------------------------------------------------------------
def _exr(frame, compression: str = "zip") -> bytes:
    from denoiser.io import write_canonical

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "f.exr"
        write_canonical(p, frame, compression=compression)
        return p.read_bytes()


def _without_channel(data: bytes, drop: str) -> bytes:
    """`data` (an EXR) rewritten without channel `drop`."""
    import OpenEXR

    with OpenEXR.File(io.BytesIO(data), separate_channels=True) as f:
        header = dict(f.header())
        channels = {k: OpenEXR.Channel(np.array(c.pixels)) for k, c in f.channels().items() if k != drop}
    header = {k: v for k, v in header.items() if k in ("compression", "type")}
    buf = io.BytesIO()
    with OpenEXR.File(header, channels) as out:
        out.write(buf)
    return buf.getvalue()


def make_frame(w: int, h: int, t: int):
    """Frame `t` of a static scene (two planes, a checker albedo; no motion), new 1-spp-like noise each t."""
    from denoiser.frame import Frame, GBuffer

    rng = np.random.default_rng(1000 + t)
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    albedo = np.where((((x // 8) + (y // 8)) % 2)[..., None] > 0, np.float32([0.7, 0.6, 0.5]),
                      np.float32([0.3, 0.35, 0.4])).astype(np.float32)
    color = (albedo * 0.8 * rng.exponential(1.0, (h, w, 3))).astype(np.float32)
    normal = np.zeros((h, w, 3), np.float32)
    normal[..., 2] = 1.0
    right = x > w // 2
    depth = (2.0 + 0.01 * y + right * 1.0).astype(np.float32)
    motion = np.zeros((h, w, 2), np.float32)
    oid = np.where(right, 2, 1).astype(np.uint32)
    return Frame(color, GBuffer(normal=normal, depth=depth, albedo=albedo, motion=motion, object_id=oid), index=t)


def make_bodies(w: int, h: int, distinct: int = 8) -> tuple[list[bytes], dict[str, bytes]]:
    """`distinct` good frames (`make_frame`) and one body per bad kind."""
    good = [_exr(make_frame(w, h, t)) for t in range(distinct)]
    rng = random.Random(9)
    bad = {
        "truncated": good[0][: len(good[0]) // 2],
        "not_exr": b"P6\n%d %d\n255\n" % (w, h) + rng.randbytes(w * h * 3),
        "wrong_resolution": _exr(make_frame(w + 8, h, 0)),
        "missing_channel": _without_channel(good[0], "Z"),
        "garbage_200": rng.randbytes(200),
        "wrong_content_type": good[1],
        "missing_token": good[2],
    }
    return good, bad


# --- the server's processes -----------------------------------------------------------------------
def _children(pid: int) -> list[int]:
    out: list[int] = []
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for t in tasks:
        try:
            out += [int(c) for c in Path(f"/proc/{pid}/task/{t}/children").read_text().split()]
        except OSError:
            pass
    return sorted(set(out))


def _descendants(pid: int) -> list[int]:
    seen, todo = [], [pid]
    while todo:
        p = todo.pop()
        for c in _children(p):
            if c not in seen:
                seen.append(c)
                todo.append(c)
    return seen


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _rss_kib(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def worker_pid(server_pid: int) -> int | None:
    """The server's OpenCL worker child (a multiprocessing spawn child, not its resource tracker)."""
    for c in _children(server_pid):
        cmd = _cmdline(c)
        if "resource_tracker" in cmd:
            continue
        if "multiprocessing" in cmd or "svgf-opencl-worker" in cmd or "python" in cmd:
            return c
    return None


def rss(server_pid: int) -> dict[str, int]:
    """VmRSS in KiB: the front end, its worker, and the server with every descendant."""
    wp = worker_pid(server_pid)
    front = _rss_kib(server_pid)
    return {"front_kib": front, "worker_kib": _rss_kib(wp) if wp else 0,
            "total_kib": front + sum(_rss_kib(c) for c in _descendants(server_pid)), "worker_pid": wp or 0}


# --- the soak -------------------------------------------------------------------------------------
class Soak:
    def __init__(self, args, url: str, server_pid: int, good: list[bytes], bad: dict[str, bytes]):
        self.args, self.url, self.server_pid, self.good, self.bad = args, url, server_pid, good, bad
        self.total_good = args.sessions * args.frames
        self.answered = 0  # good frames answered 200
        self.t_end = time.monotonic() + args.max_seconds
        self.lat: list[float] = []
        self.server_ms: list[float] = []
        self.good_sent = 0  # good frames (not requests: a resend is the same frame)
        self.good_requests = 0
        self.lost: list[dict] = []
        self.bad_sent: Counter = Counter()
        self.bad_codes: dict[str, Counter] = {k: Counter() for k in BAD_KINDS}
        self.bad_unexpected: list[dict] = []
        self.statuses: Counter = Counter()  # every response, "status error" (error kind for non-200)
        self.worker_lost_503 = 0
        self.worker_lost_reset_header = 0
        self.other_documented_503 = 0
        self.undocumented_5xx: list[dict] = []
        self.transport_errors: list[dict] = []
        self.crash_affected_frames = 0
        self.crash_resend_lat: list[float] = []
        self.history_regressions: list[dict] = []
        self.history_not_fresh: list[dict] = []
        self.after_bad_checked = 0
        self.index_mismatch = 0
        self.samples: list[dict] = []
        self.crash: dict = {}
        self.sessions_done = 0
        self.incomplete_sessions = 0
        self.all_sent = asyncio.Event()

    # -- helpers -------------------------------------------------------------------------------
    def progress(self) -> float:
        return self.answered / self.total_good if self.total_good else 1.0

    def sample(self, tag: str = "") -> dict:
        s = {"t": round(time.monotonic() - self.t0, 3), "progress": round(self.progress(), 4), **rss(self.server_pid)}
        if tag:
            s["tag"] = tag
        self.samples.append(s)
        return s

    def _hdr(self, token: bool = True, ctype: str | None = EXR_TYPE) -> dict:
        h = {}
        if token:
            h["Authorization"] = f"Bearer {TOKEN}"
        if ctype:
            h["Content-Type"] = ctype
        return h

    async def _post(self, c, path, **kw):
        try:
            return await c.post(path, **kw)
        except Exception as exc:  # httpx.HTTPError and friends: the server went away or hung up
            return exc

    @staticmethod
    def _kind(r) -> str:
        try:
            return str(r.json().get("error", "?"))
        except Exception:
            return "-"

    # -- one session -----------------------------------------------------------------------------
    async def session(self, httpx, k: int) -> None:
        a = self.args
        async with httpx.AsyncClient(base_url=self.url, timeout=a.request_timeout,
                                     limits=httpx.Limits(max_connections=2, max_keepalive_connections=2)) as c:
            sid = None
            for _ in range(20):
                r = await self._post(c, "/v1/sessions", json={"width": a.width, "height": a.height},
                                     headers=self._hdr(ctype=None))
                if not isinstance(r, Exception) and r.status_code == 201:
                    sid = r.json()["id"]
                    break
                await asyncio.sleep(1.0)
            if sid is None:
                self.incomplete_sessions += 1
                self.lost.append({"session": k, "frame": None, "why": f"session not created: {r!r}"})
                return
            path = f"/v1/sessions/{sid}/frames"
            prev_mean = 0.0
            expect_fresh = True  # the next 200 must have history mean 1 (new session, or after a reset)
            bad_i = k
            for i in range(a.frames):
                if time.monotonic() > self.t_end:
                    self.incomplete_sessions += 1
                    break
                after_bad = False
                if a.bad_every and i and i % a.bad_every == 0:
                    kind = BAD_KINDS[bad_i % len(BAD_KINDS)]
                    bad_i += 1
                    await self._send_bad(c, path, kind, i, k)
                    after_bad = True
                body = self.good[(k + i) % len(self.good)]
                self.good_sent += 1
                hit_crash = False
                t_first = time.perf_counter()
                for attempt in range(a.max_resends + 1):
                    t1 = time.perf_counter()
                    self.good_requests += 1
                    r = await self._post(c, path, content=body, headers=self._hdr(), params={"frame_index": i})
                    dt = time.perf_counter() - t1
                    if isinstance(r, Exception):
                        self.statuses["transport"] += 1
                        self.transport_errors.append({"session": k, "frame": i, "error": repr(r)})
                        if attempt < a.max_resends:
                            await asyncio.sleep(0.5)
                            continue
                        self.lost.append({"session": k, "frame": i, "why": repr(r)})
                        break
                    st = r.status_code
                    if st == 200:
                        self.statuses["200"] += 1
                        self.lat.append(dt)
                        self.server_ms.append(float(r.headers.get("X-Elapsed-Ms", "nan")))
                        if r.headers.get("X-Frame-Index") != str(i) or r.content[:4] != b"\x76\x2f\x31\x01":
                            self.index_mismatch += 1
                        mean = float(r.headers.get("X-History-Mean", "nan"))
                        if expect_fresh:
                            if not abs(mean - 1.0) <= 1e-3:
                                self.history_not_fresh.append({"session": k, "frame": i, "mean": mean,
                                                               "after_crash": hit_crash})
                        elif not mean >= prev_mean - a.history_tolerance:
                            self.history_regressions.append({"session": k, "frame": i, "mean": mean,
                                                             "previous": prev_mean, "after_bad": after_bad})
                        if after_bad and not expect_fresh:
                            self.after_bad_checked += 1
                        prev_mean, expect_fresh = mean, False
                        self.answered += 1
                        if hit_crash:
                            self.crash_resend_lat.append(time.perf_counter() - t_first)
                        break
                    kind = self._kind(r)
                    self.statuses[f"{st} {kind}"] += 1
                    if st == 503 and kind in DOCUMENTED_503:
                        if kind == "worker_lost":
                            self.worker_lost_503 += 1
                            self.worker_lost_reset_header += r.headers.get("X-History-Reset") == "true"
                            if not hit_crash:
                                self.crash_affected_frames += 1
                            hit_crash = True
                        else:
                            self.other_documented_503 += 1
                        expect_fresh = r.headers.get("X-History-Reset") == "true" or expect_fresh
                        if attempt < a.max_resends and time.perf_counter() - t_first < a.resend_window:
                            await asyncio.sleep(min(float(r.headers.get("Retry-After", "1")), 5.0))
                            continue
                    elif st >= 500:
                        self.undocumented_5xx.append({"session": k, "frame": i, "status": st, "error": kind,
                                                      "body": r.text[:300]})
                    self.lost.append({"session": k, "frame": i, "status": st, "error": kind, "body": r.text[:300]})
                    break
                if self.progress() >= 0.999 and not self.all_sent.is_set():
                    self.all_sent.set()
            self.sessions_done += 1
            if self.sessions_done == a.sessions:
                self.all_sent.set()
            while not self.finished.is_set():  # keep the session (and its memory) until the end sample
                await asyncio.sleep(0.05)
            try:
                await c.delete(f"/v1/sessions/{sid}", headers=self._hdr(ctype=None))
            except Exception:
                pass

    async def _send_bad(self, c, path: str, kind: str, i: int, k: int) -> None:
        body = self.bad[kind]
        headers = self._hdr(token=kind != "missing_token",
                            ctype="text/plain" if kind == "wrong_content_type" else EXR_TYPE)
        self.bad_sent[kind] += 1
        r = await self._post(c, path, content=body, headers=headers, params={"frame_index": i})
        if isinstance(r, Exception):
            self.statuses["transport"] += 1
            self.bad_codes[kind]["transport"] += 1
            self.transport_errors.append({"session": k, "frame": i, "bad": kind, "error": repr(r)})
            return
        st, err = r.status_code, self._kind(r)
        self.statuses[f"{st} {err}"] += 1
        self.bad_codes[kind][str(st)] += 1
        if st == 503 and err in DOCUMENTED_503:  # the crash can hit a bad body too (it is decoded first)
            self.worker_lost_503 += err == "worker_lost"
            return
        if st >= 500:
            self.undocumented_5xx.append({"session": k, "frame": i, "bad": kind, "status": st, "error": err,
                                          "body": r.text[:300]})
        if (st, err) != EXPECTED[kind]:
            self.bad_unexpected.append({"session": k, "frame": i, "bad": kind, "status": st, "error": err,
                                        "body": r.text[:300]})

    # -- crash injector, RSS sampler ---------------------------------------------------------------
    async def injector(self, httpx) -> None:
        a = self.args
        if a.no_crash:
            return
        while self.progress() < a.crash_at and not self.all_sent.is_set():
            await asyncio.sleep(0.02)
        pid = worker_pid(self.server_pid)
        before = self.sample("before_crash")
        if pid is None:
            self.crash = {"error": "no worker child found"}
            return
        cmdline = _cmdline(pid)[:200]
        t_kill = time.monotonic()
        os.kill(pid, signal.SIGKILL)
        self.crash = {"worker_pid": pid, "cmdline": cmdline, "at_progress": round(self.progress(), 4),
                      "t": round(t_kill - self.t0, 3), "rss_before": before}
        healthz, readyz = Counter(), Counter()
        async with httpx.AsyncClient(base_url=self.url, timeout=10) as c:
            new = None
            while time.monotonic() - t_kill < 120:
                for name, cnt in (("/healthz", healthz), ("/readyz", readyz)):
                    try:
                        cnt[str((await c.get(name)).status_code)] += 1
                    except Exception as exc:
                        cnt[type(exc).__name__] += 1
                new = worker_pid(self.server_pid)
                if new not in (None, pid) and readyz["200"]:
                    break
                await asyncio.sleep(0.05)
        self.crash.update(new_worker_pid=new, restart_s=round(time.monotonic() - t_kill, 3),
                          healthz_during_restart=dict(healthz), readyz_during_restart=dict(readyz))

    async def sampler(self) -> None:
        while not self.finished.is_set():
            self.sample()
            await asyncio.sleep(self.args.sample_every)

    async def run(self, httpx) -> None:
        self.finished = asyncio.Event()
        self.t0 = time.monotonic()
        self.sample("start")
        tasks = [asyncio.create_task(self.session(httpx, k)) for k in range(self.args.sessions)]
        side = [asyncio.create_task(self.injector(httpx)), asyncio.create_task(self.sampler())]
        while self.sessions_done < self.args.sessions:
            await asyncio.sleep(0.05)
            if all(t.done() for t in tasks):
                break
        self.wall = time.monotonic() - self.t0
        self.sample("end")
        await side[0]
        self.finished.set()
        await asyncio.gather(*tasks, side[1])
        await asyncio.sleep(0.5)
        self.sample("after_delete")


# --- report ---------------------------------------------------------------------------------------
def _pct(xs, q) -> float:
    return float(np.percentile(np.asarray(xs), q)) if xs else float("nan")


def _median_rss(samples, lo, hi, key="total_kib", pid=None) -> int:
    """Median of `key` over the untagged samples with progress in [lo, hi] (and, given `pid`, that worker)."""
    vals = [x[key] for x in samples if lo <= x["progress"] <= hi and "tag" not in x
            and (pid is None or x["worker_pid"] == pid)]
    return int(statistics.median(vals)) if vals else 0


def _pct_change(a: int, b: int) -> float:
    return round((b / a - 1) * 100, 2) if a and b else float("nan")


def rss_summary(samples, crash: dict, crash_at: float) -> dict:
    """RSS windows (medians of the samples, KiB). The front end lives through the run: warm (10-20% of
    the good frames) against end (90-100%). The worker is a new process after the crash, so the server's
    total is compared per worker lifetime: 10-20% against the last 10% before the kill, and from 10%
    after the restart (crash_at + 0.1 .. + 0.2) against the end."""
    r: dict = {"front_warm_kib": _median_rss(samples, 0.10, 0.20, "front_kib"),
               "front_end_kib": _median_rss(samples, 0.90, 1.0, "front_kib"),
               "total_warm_kib": _median_rss(samples, 0.10, 0.20), "total_end_kib": _median_rss(samples, 0.90, 1.0),
               "max_kib": max((x["total_kib"] for x in samples), default=0)}
    r["front_change_pct"] = _pct_change(r["front_warm_kib"], r["front_end_kib"])
    r["total_change_pct"] = _pct_change(r["total_warm_kib"], r["total_end_kib"])
    lives = []
    if crash.get("worker_pid"):
        old, new = crash["worker_pid"], crash.get("new_worker_pid")
        lives.append(("before the crash", old, (0.10, 0.20), (crash_at - 0.10, crash_at)))
        lives.append(("after the restart", new, (crash_at + 0.10, crash_at + 0.20), (0.90, 1.0)))
    else:
        lives.append(("whole run", None, (0.10, 0.20), (0.90, 1.0)))
    r["worker_lives"] = []
    for name, pid, (a, b), (c, d) in lives:
        warm, end = _median_rss(samples, a, b, pid=pid), _median_rss(samples, c, d, pid=pid)
        r["worker_lives"].append({"life": name, "worker_pid": pid, "warm_window": [round(a, 2), round(b, 2)],
                                  "end_window": [round(c, 2), round(d, 2)], "warm_kib": warm, "end_kib": end,
                                  "change_pct": _pct_change(warm, end),
                                  "worker_warm_kib": _median_rss(samples, a, b, "worker_kib", pid),
                                  "worker_end_kib": _median_rss(samples, c, d, "worker_kib", pid)})
    r["start"] = samples[0] if samples else None
    r["after_delete"] = samples[-1] if samples else None
    return r


def _flat(pct: float, limit: float = 10.0) -> bool:
    return pct == pct and abs(pct) <= limit


def report(s: Soak, args, log_text: str, startup_s: float) -> dict:
    m = rss_summary(s.samples, s.crash, args.crash_at)
    lost = s.lost
    crash_ok = args.no_crash or (s.crash.get("worker_pid") and s.worker_lost_503 >= 1)
    targets = {
        "0 lost good frames (crash-affected ones resent)": len(lost) == 0 and s.incomplete_sessions == 0,
        "bad bodies get their documented 4xx": not s.bad_unexpected,
        "bad bodies do not disturb the session (history mean holds)": not s.history_regressions,
        "0 5xx other than the documented 503s": not s.undocumented_5xx,
        "0 transport errors": not s.transport_errors,
        "crash injected, seen as 503 worker_lost, fresh history after": bool(crash_ok) and not s.history_not_fresh,
        "RSS flat within 10% after warm-up: front end over the run": _flat(m["front_change_pct"]),
        "RSS flat within 10% after warm-up: server + worker, per worker lifetime":
            all(_flat(x["change_pct"]) for x in m["worker_lives"]),
    }
    log_counts = {k: log_text.count(k) for k in ("event=worker_lost", "event=worker_restarted", "event=frame_failed",
                                                 "Traceback", "internal_error", "unhandled error")}
    res = {
        "benchmark": "soak", "time": time.strftime("%Y-%m-%dT%H:%M:%S"), "host": platform.node(),
        "cpus": os.cpu_count(), "width": args.width, "height": args.height, "sessions": args.sessions,
        "frames_per_session": args.frames, "bad_every": args.bad_every, "server_startup_s": round(startup_s, 2),
        "wall_s": round(s.wall, 2),
        "good": {"frames_sent": s.good_sent, "requests": s.good_requests, "answered_200": s.answered,
                 "lost": len(lost), "lost_detail": lost[:20], "crash_affected_frames": s.crash_affected_frames,
                 "frame_index_or_body_mismatch": s.index_mismatch,
                 "latency_ms": {"p50": round(_pct(s.lat, 50) * 1e3, 2),
                                "p99": round(_pct(s.lat, 99) * 1e3, 2), "max": round(max(s.lat, default=0) * 1e3, 2),
                                "server_p50": round(_pct(s.server_ms, 50), 2),
                                "server_p99": round(_pct(s.server_ms, 99), 2)},
                 "crash_resend_latency_ms": [round(x * 1e3, 1) for x in sorted(s.crash_resend_lat)][-64:],
                 "throughput_fps": round(s.answered / s.wall, 2) if s.wall else 0.0},
        "bad": {"sent": sum(s.bad_sent.values()), "by_kind": {k: {"sent": s.bad_sent[k], "expected": EXPECTED[k][0],
                                                                  "codes": dict(s.bad_codes[k])} for k in BAD_KINDS},
                "unexpected": s.bad_unexpected[:20], "followed_by_checked_good_frame": s.after_bad_checked},
        "statuses": dict(sorted(s.statuses.items())),
        "worker_lost_503": s.worker_lost_503, "worker_lost_with_history_reset_header": s.worker_lost_reset_header,
        "other_documented_503": s.other_documented_503, "undocumented_5xx": s.undocumented_5xx[:20],
        "transport_errors": s.transport_errors[:20],
        "history_regressions": s.history_regressions[:20], "history_not_fresh": s.history_not_fresh[:20],
        "crash": s.crash,
        "rss": m,
        "rss_samples": s.samples[:: max(1, len(s.samples) // 200)],
        "server_log": log_counts,
        "targets": {k: "PASS" if v else "FAIL" for k, v in targets.items()},
        "pass": all(targets.values()),
    }
    return res


def print_report(r: dict) -> None:
    g, b = r["good"], r["bad"]
    print(f"soak: {r['sessions']} sessions x {r['frames_per_session']} frames at {r['width']}x{r['height']}, "
          f"a bad request before every {r['bad_every']}th frame; {r['cpus']} CPUs; wall {r['wall_s']} s "
          f"(server start {r['server_startup_s']} s)")
    rows = [
        ("good frames sent", g["frames_sent"]), ("good requests (with resends)", g["requests"]),
        ("good frames answered 200", g["answered_200"]), ("lost good frames", g["lost"]),
        ("crash-affected frames (resent, 200)", g["crash_affected_frames"]),
        ("  first send to 200, median / max (ms)", f"{_pct(g['crash_resend_latency_ms'], 50):.0f} / "
                                                     f"{max(g['crash_resend_latency_ms'], default=0):.0f}"),
        ("503 worker_lost", r["worker_lost_503"]),
        ("  of which with X-History-Reset: true", r["worker_lost_with_history_reset_header"]),
        ("other documented 503", r["other_documented_503"]), ("undocumented 5xx", len(r["undocumented_5xx"])),
        ("transport errors", len(r["transport_errors"])),
        ("history regressions (no reset)", len(r["history_regressions"])),
        ("resends without a fresh history", len(r["history_not_fresh"])),
        ("X-Frame-Index / body mismatches", g["frame_index_or_body_mismatch"]),
        ("latency p50 / p99 / max (ms)", f"{g['latency_ms']['p50']} / {g['latency_ms']['p99']} / "
                                         f"{g['latency_ms']['max']}"),
        ("server X-Elapsed-Ms p50 / p99", f"{g['latency_ms']['server_p50']} / {g['latency_ms']['server_p99']}"),
        ("throughput (good frames/s)", g["throughput_fps"]),
        ("bad requests sent", b["sent"]),
    ]
    for kind, v in b["by_kind"].items():
        codes = ", ".join(f"{c}: {n}" for c, n in sorted(v["codes"].items()))
        rows.append((f"  {kind} (expect {v['expected']})", f"{v['sent']} -> {codes}"))
    rows.append(("good frames checked right after a bad one", b["followed_by_checked_good_frame"]))
    c = r["crash"]
    if c:
        rows.append(("worker killed (pid, at progress)", f"{c.get('worker_pid')} at {c.get('at_progress')}"))
        rows.append(("worker back after (s), new pid", f"{c.get('restart_s')}, {c.get('new_worker_pid')}"))
        rows.append(("/healthz, /readyz during restart", f"{c.get('healthz_during_restart')}, "
                                                         f"{c.get('readyz_during_restart')}"))
    m = r["rss"]
    rows += [("RSS front end warm / end MiB", f"{m['front_warm_kib'] / 1024:.1f} / {m['front_end_kib'] / 1024:.1f} "
                                              f"({m['front_change_pct']:+.1f}%)"),
             ("RSS server + worker warm / end MiB", f"{m['total_warm_kib'] / 1024:.1f} / "
                                                    f"{m['total_end_kib'] / 1024:.1f} ({m['total_change_pct']:+.1f}%; "
                                                    "across the restart: not a target)")]
    for x in m["worker_lives"]:
        rows.append((f"  {x['life']} (progress {x['warm_window'][0]}-{x['warm_window'][1]} vs "
                     f"{x['end_window'][0]}-{x['end_window'][1]})",
                     f"{x['warm_kib'] / 1024:.1f} / {x['end_kib'] / 1024:.1f} MiB ({x['change_pct']:+.1f}%), "
                     f"worker alone {x['worker_warm_kib'] / 1024:.1f} / {x['worker_end_kib'] / 1024:.1f}"))
    rows += [("  max MiB", f"{m['max_kib'] / 1024:.1f}"),
             ("server log", ", ".join(f"{k}: {v}" for k, v in r["server_log"].items()))]
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"  {k:<{width}}  {v}")
    for k, v in r["targets"].items():
        print(f"  [{v}] {k}")
    print("RESULT:", "PASS" if r["pass"] else "FAIL")


# --- main -----------------------------------------------------------------------------------------
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="4 sessions x 60 frames (a fast check).")
    ap.add_argument("--size", default="64x48")
    ap.add_argument("--sessions", type=int, default=None, help="Default 16 (4 with --quick).")
    ap.add_argument("--frames", type=int, default=None, help="Good frames per session; default 500 (60 with --quick).")
    ap.add_argument("--bad-every", type=int, default=10, help="One bad request before every Nth good frame (0: none).")
    ap.add_argument("--crash-at", type=float, default=0.5, help="Kill the worker when this share of good frames "
                    "is answered.")
    ap.add_argument("--no-crash", action="store_true")
    ap.add_argument("--max-resends", type=int, default=60, help="Most resends of one good frame after a 503.")
    ap.add_argument("--resend-window", type=float, default=90.0, help="Seconds from a good frame's first send "
                    "during which a documented 503 is followed by a resend (then the frame is lost).")
    ap.add_argument("--history-tolerance", type=float, default=0.05,
                    help="How much X-History-Mean may drop between two good frames without a reset.")
    ap.add_argument("--max-seconds", type=float, default=900.0, help="Stop sending after this long (then FAIL).")
    ap.add_argument("--request-timeout", type=float, default=60.0)
    ap.add_argument("--sample-every", type=float, default=0.2, help="RSS sampling period (s).")
    ap.add_argument("--workers", type=int, default=None, help="svgf serve --workers (default: the server's).")
    ap.add_argument("--device", default=None)
    ap.add_argument("--out", default=None, help="Default benchmarks/results/soak.json (soak_quick.json with --quick).")
    args = ap.parse_args(argv)
    args.sessions = args.sessions or (4 if args.quick else 16)
    args.frames = args.frames or (60 if args.quick else 500)
    args.width, args.height = (int(v) for v in args.size.lower().split("x"))
    out = Path(args.out or RESULTS / ("soak_quick.json" if args.quick else "soak.json"))

    import httpx

    sys.path.insert(0, str(ROOT))
    from tests.test_server_support import free_port

    good, bad = make_bodies(args.width, args.height)
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    env = {**os.environ, "SVGF_API_TOKEN": TOKEN, "SVGF_ISOLATE": "1"}
    if args.device:
        env["SVGF_DEVICE"] = args.device
    cmd = [sys.executable, "-m", "svgf", "serve", "--host", "127.0.0.1", "--port", str(port), "--no-access-log",
           "--max-sessions", str(args.sessions + 1), "--log-level", "info"]
    if args.workers:
        cmd += ["--workers", str(args.workers)]
    log = tempfile.TemporaryFile(mode="w+")
    t_start = time.monotonic()
    server = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT, text=True)
    try:
        while True:
            why = ""
            try:
                r = httpx.get(url + "/readyz", timeout=2)
                if r.status_code == 200:
                    break
                why = r.text
            except httpx.HTTPError:
                pass
            if server.poll() is not None or time.monotonic() - t_start > 180 or "failed" in why:
                log.seek(0)
                raise SystemExit(f"server did not start:\n{log.read()}")
            time.sleep(0.2)
        startup = time.monotonic() - t_start
        soak = Soak(args, url, server.pid, good, bad)
        asyncio.run(soak.run(httpx))
    finally:
        if server.poll() is None:
            server.send_signal(signal.SIGTERM)
        try:
            server.wait(timeout=40)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()
        log.seek(0)
        log_text = log.read()
        log.close()
    res = report(soak, args, log_text, startup)
    res["server_exit_code"] = server.returncode
    if not res["pass"]:
        res["server_log_tail"] = log_text[-6000:]
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2) + "\n")
    print_report(res)
    print(f"server exit code {server.returncode}; wrote {out}")
    return 0 if res["pass"] else 1


if __name__ == "__main__":
    sys.exit(main())
