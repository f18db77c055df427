"""Prometheus text exposition (format 0.0.4), written by hand: no extra dependency.

``svgf_frames_total{endpoint}``, ``svgf_frame_seconds`` (histogram, per endpoint), ``svgf_sessions``
(gauge), ``svgf_sessions_created_total``, ``svgf_sessions_evicted_total``, ``svgf_session_device_bytes``
(gauge), ``svgf_requests_in_flight`` (gauge, /v1), ``svgf_errors_total{kind}`` (every JSON error by its
``error`` kind).
"""

from __future__ import annotations

import threading
from collections import defaultdict

BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
"""Seconds: upper bounds of the frame-latency histogram (request handling, decode to encode)."""


class _Histogram:
    def __init__(self):
        self.counts = [0] * (len(BUCKETS) + 1)
        self.sum = 0.0

    def observe(self, v: float) -> None:
        i = next((i for i, b in enumerate(BUCKETS) if v <= b), len(BUCKETS))
        self.counts[i] += 1
        self.sum += v


def _esc(v: str) -> str:
    return v.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


class Metrics:
    """Thread-safe counters; `render(sessions, device_bytes, in_flight)` gives the text for ``/metrics``."""

    def __init__(self):
        self._lock = threading.Lock()
        self.frames: dict[str, int] = defaultdict(int)
        self.latency: dict[str, _Histogram] = defaultdict(_Histogram)
        self.errors: dict[str, int] = defaultdict(int)
        self.created = 0
        self.evicted = 0

    def frame(self, endpoint: str, seconds: float) -> None:
        with self._lock:
            self.frames[endpoint] += 1
            self.latency[endpoint].observe(seconds)

    def error(self, kind: str) -> None:
        with self._lock:
            self.errors[kind] += 1

    def session_created(self) -> None:
        with self._lock:
            self.created += 1

    def sessions_evicted(self, n: int) -> None:
        with self._lock:
            self.evicted += n

    def render(self, sessions: int, device_bytes: int, in_flight: int = 0) -> str:
        out: list[str] = []

        def head(name, kind, doc):
            out.append(f"# HELP {name} {doc}")
            out.append(f"# TYPE {name} {kind}")

        with self._lock:
            head("svgf_frames_total", "counter", "Frames denoised, by endpoint (session or stateless).")
            for ep in sorted(set(self.frames) | {"session", "stateless"}):
                out.append(f'svgf_frames_total{{endpoint="{_esc(ep)}"}} {self.frames.get(ep, 0)}')
            head("svgf_frame_seconds", "histogram", "Frame handling time: decode, denoise, encode.")
            for ep in sorted(set(self.latency) | {"session", "stateless"}):
                h = self.latency.get(ep) or _Histogram()
                cum = 0
                for b, c in zip(BUCKETS, h.counts, strict=False):
                    cum += c
                    out.append(f'svgf_frame_seconds_bucket{{endpoint="{ep}",le="{b}"}} {cum}')
                cum += h.counts[-1]
                out.append(f'svgf_frame_seconds_bucket{{endpoint="{ep}",le="+Inf"}} {cum}')
                out.append(f'svgf_frame_seconds_sum{{endpoint="{ep}"}} {h.sum:.6f}')
                out.append(f'svgf_frame_seconds_count{{endpoint="{ep}"}} {cum}')
            for name, kind, doc, value in (
                    ("svgf_sessions", "gauge", "Live temporal sessions.", sessions),
                    ("svgf_sessions_created_total", "counter", "Sessions created.", self.created),
                    ("svgf_sessions_evicted_total", "counter", "Sessions evicted after the idle TTL.", self.evicted),
                    ("svgf_session_device_bytes", "gauge", "Device memory held by live sessions' histories.",
                     device_bytes),
                    ("svgf_requests_in_flight", "gauge", "/v1 requests being handled (waiting, reading or running).",
                     in_flight)):
                head(name, kind, doc)
                out.append(f"{name} {value}")
            head("svgf_errors_total", "counter", "Error responses, by error kind.")
            for kind in sorted(self.errors):
                out.append(f'svgf_errors_total{{kind="{_esc(kind)}"}} {self.errors[kind]}')
        return "\n".join(out) + "\n"
