"""server.heap.retain_heap: freed frame-sized buffers stay mapped (no page faults on the next request)."""

from __future__ import annotations

import platform
from pathlib import Path

import httpx
import pytest
from test_server_support import make_frame, serve_fake

from server import rawframe
from server.config import ServerConfig


def test_retain_heap_zero_keeps_the_defaults():
    from server.heap import retain_heap

    assert retain_heap(0) is False
    assert retain_heap(-5) is False


def test_heap_retain_config():
    assert ServerConfig().heap_retain_mib == 256
    assert ServerConfig.from_env({"SVGF_HEAP_RETAIN_MIB": "0"}).heap_retain_mib == 0
    with pytest.raises(ValueError, match="SVGF_HEAP_RETAIN_MIB"):
        ServerConfig.from_env({"SVGF_HEAP_RETAIN_MIB": "-1"})


def _minflt(pid: int) -> int:
    return int(open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[7])  # field 10: minflt


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc" or not Path("/proc/self/stat").exists(),
                    reason="glibc and /proc only")
def test_server_keeps_frame_buffers_between_requests():
    """The real server (uvicorn, the raw decode, the answer) on the numpy engine: the page faults of
    its process per 640x360 float32 raw request, glibc's defaults against the retained heap."""
    w, h = 640, 360
    body = rawframe.encode_frame(make_frame(w, h), "float32")
    pages = len(body) // 4096
    per_frame = {}
    for mib in (0, 256):
        with serve_fake({"SVGF_HEAP_RETAIN_MIB": str(mib)}) as (url, proc, _log), \
                httpx.Client(base_url=url, timeout=30) as c:
            sid = c.post("/v1/sessions", json={"width": w, "height": h}).json()["id"]
            for i in range(8):
                if i == 2:  # the first frames allocate the session and warm the heap up
                    f0 = _minflt(proc.pid)
                r = c.post(f"/v1/sessions/{sid}/frames", content=body, params={"frame_index": i},
                           headers={"Content-Type": rawframe.MEDIA_TYPE, "Accept": rawframe.MEDIA_TYPE})
                assert r.status_code == 200, r.text
            per_frame[mib] = (_minflt(proc.pid) - f0) / 6
    # retained: a few faults per request at most. glibc's defaults (measured for the message only: how
    # far its own threshold adapts varies from run to run) faulted 986-5876 a request here, a body being
    # 2925 pages, so a retain_heap that changed nothing fails this.
    assert per_frame[256] < pages / 20, per_frame
