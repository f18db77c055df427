"""The real service: ``python -m svgf serve`` in a subprocess on a loopback port, driven over HTTP.

Needs the OpenCL pipeline (skips with the reason otherwise). Frames are tiny (32x24) so the
whole file runs in seconds on 2 cores.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import httpx
import numpy as np
import pytest
from test_server_support import ROOT, frame_bytes, have_opencl_pipeline, make_frame, rgb_of, serve

REASON = have_opencl_pipeline()
pytestmark = pytest.mark.skipif(REASON is not None, reason=REASON or "")

W, H = 32, 24
EXR = {"Content-Type": "image/x-exr"}


@pytest.fixture(scope="module")
def url():
    with serve("--max-body-mb", "1", "--max-sessions", "12", "--workers", "4", "--no-access-log") as u:
        yield u


def _library(seed: int, n: int) -> list[np.ndarray]:
    from denoiser import Denoiser, DenoiserSettings

    den = Denoiser(W, H, DenoiserSettings())
    return [den.denoise(make_frame(W, H, seed, i)) for i in range(n)]


def _close(got: np.ndarray, want: np.ndarray) -> None:
    """Equal within half-float rounding (the response is half by default)."""
    np.testing.assert_allclose(got, want.astype(np.float16).astype(np.float32), rtol=1e-3, atol=1e-6)


def _stream(client: httpx.Client, seed: int, n: int) -> list[np.ndarray]:
    r = client.post("/v1/sessions", json={"width": W, "height": H})
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    out = []
    for i in range(n):
        r = client.post(
            f"/v1/sessions/{sid}/frames",
            params={"frame_index": i},
            content=frame_bytes(W, H, seed, i),
            headers=EXR,
        )
        assert r.status_code == 200, r.text
        assert r.headers["x-frame-index"] == str(i)
        out.append(rgb_of(r.content))
    assert client.delete(f"/v1/sessions/{sid}").status_code == 204
    return out


def test_stream_equals_library(url):
    with httpx.Client(base_url=url, timeout=60) as c:
        assert c.get("/healthz").json() == {"status": "ok"}
        got = _stream(c, seed=1, n=6)
        want = _library(seed=1, n=6)
        for g, w in zip(got, want, strict=True):
            _close(g, w)
        assert not np.allclose(got[0], got[-1])  # history changed the output
        # the stateless endpoint equals a spatial-only library run
        from denoiser import Denoiser, DenoiserSettings

        r = c.post("/v1/denoise", content=frame_bytes(W, H, 2, 0), headers=EXR)
        assert r.status_code == 200, r.text
        ref = Denoiser(W, H, DenoiserSettings(temporal=False)).denoise(make_frame(W, H, 2, 0))
        _close(rgb_of(r.content), ref)
        m = c.get("/metrics").text
        assert 'svgf_frames_total{endpoint="session"}' in m and "svgf_sessions " in m


def test_eight_sessions_concurrently_without_cross_talk(url):
    n_sessions, n_frames = 8, 20
    results: dict[int, list] = {}
    errors: list = []

    def worker(seed):
        try:
            with httpx.Client(base_url=url, timeout=120) as c:
                results[seed] = _stream(c, seed, n_frames)
        except Exception as exc:  # reported below with the seed
            errors.append((seed, exc))

    t0 = time.perf_counter()
    threads = [threading.Thread(target=worker, args=(s,)) for s in range(10, 10 + n_sessions)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    assert not errors, errors
    for seed, got in results.items():
        for i, (g, w) in enumerate(zip(got, _library(seed, n_frames), strict=True)):
            try:
                _close(g, w)
            except AssertionError as exc:
                raise AssertionError(f"session seed {seed} frame {i} differs from its own library run") from exc
    print(f"{n_sessions}x{n_frames} frames of {W}x{H} over HTTP in {wall:.2f}s")


def test_oversized_body_refused_while_streaming(url):
    """A 64 MiB chunked upload to a 1 MiB limit: 413 (or the server closes) long before the end."""
    sent = 0
    total = 64 * 2**20

    def body():
        nonlocal sent
        chunk = b"\0" * 65536
        while sent < total:
            sent += len(chunk)
            yield chunk

    with httpx.Client(base_url=url, timeout=30) as c:
        sid = c.post("/v1/sessions", json={"width": W, "height": H}).json()["id"]
        try:
            r = c.post(f"/v1/sessions/{sid}/frames", content=body(), headers=EXR)
            assert r.status_code == 413, r.text
            assert r.json()["error"] == "body_too_large"
        except (httpx.WriteError, httpx.RemoteProtocolError, httpx.ReadError):
            pass  # the server answered 413 and closed while we were still sending
        print(f"sent {sent} bytes of {total} before the server stopped the upload")
        assert sent < total // 2, f"sent {sent} bytes before the server stopped us"
        r = c.post(f"/v1/sessions/{sid}/frames", content=frame_bytes(W, H), headers=EXR)
        assert r.status_code == 200  # and it keeps serving
        c.delete(f"/v1/sessions/{sid}")


def test_serve_bad_config_is_a_usage_error():
    env = {**__import__("os").environ, "SVGF_MAX_WIDTH": "big"}
    p = subprocess.run(
        [sys.executable, "-m", "svgf", "serve", "--port", "0"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 1 and "SVGF_MAX_WIDTH" in p.stderr
    p = subprocess.run(
        [sys.executable, "-m", "svgf", "serve", "--max-sessions", "0"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 1 and "max_sessions" in p.stderr


def test_serve_bad_device_spec_fails_fast():
    p = subprocess.run(
        [sys.executable, "-m", "svgf", "serve", "--port", "0", "--device", "no-such-device-xyz"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 2
    assert "no-such-device-xyz" in p.stderr and "matches no device" in p.stderr


def test_opencl_error_mid_frame_resets_history_real_pipeline():
    """A pass failing halfway (history half-updated) gives 503; the next frame equals a fresh start."""
    import pyopencl as cl
    from fastapi.testclient import TestClient

    from denoiser import Denoiser
    from server.app import create_app
    from server.config import ServerConfig

    with TestClient(create_app(ServerConfig(warmup=False))) as c:
        sid = c.post("/v1/sessions", json={"width": W, "height": H}).json()["id"]
        for i in range(3):
            assert c.post(f"/v1/sessions/{sid}/frames", content=frame_bytes(W, H, 4, i), headers=EXR).status_code == 200
        session = c.app.state.store.get(sid, "")
        passes = session.denoiser.passes
        real = passes.atrous

        def broken(*a, **k):
            raise cl.RuntimeError("clEnqueueNDRangeKernel failed: OUT_OF_RESOURCES (injected)")

        passes.atrous = broken
        r = c.post(f"/v1/sessions/{sid}/frames", content=frame_bytes(W, H, 4, 3), headers=EXR)
        assert r.status_code == 503 and r.json()["error"] == "device_error", r.text
        passes.atrous = real
        r = c.post(f"/v1/sessions/{sid}/frames?frame_index=4", content=frame_bytes(W, H, 4, 4), headers=EXR)
        assert r.status_code == 200 and r.headers["x-history-mean"] == "1.000"
        fresh = Denoiser(W, H, device=c.app.state.engine.device).denoise(make_frame(W, H, 4, 4))
        _close(rgb_of(r.content), fresh)
        assert c.get("/readyz").status_code == 200


def test_pipelined_client_two_in_flight(url):
    """Frame i+1 is sent (on a second connection) before frame i's answer: no 409, same output."""
    import asyncio

    async def run():
        out = {}
        async with httpx.AsyncClient(base_url=url, timeout=60) as c:
            sid = (await c.post("/v1/sessions", json={"width": W, "height": H})).json()["id"]
            sent = None
            pending = []

            async def body(data, ev):
                yield data
                ev.set()

            for i in range(12):
                if sent is not None:
                    await sent.wait()  # the client's only duty: send frames in order
                sent = asyncio.Event()
                req = c.post(
                    f"/v1/sessions/{sid}/frames",
                    params={"frame_index": i},
                    content=body(frame_bytes(W, H, 7, i), sent),
                    headers=EXR,
                )
                pending.append((i, asyncio.ensure_future(req)))
                if len(pending) == 2:
                    j, task = pending.pop(0)
                    out[j] = await task
            for j, task in pending:
                out[j] = await task
            await c.delete(f"/v1/sessions/{sid}")
        return out

    out = asyncio.run(run())
    assert all(r.status_code == 200 for r in out.values()), [r.text for r in out.values() if r.status_code != 200]
    for i, want in enumerate(_library(7, 12)):
        _close(rgb_of(out[i].content), want)
