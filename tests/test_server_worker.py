"""Crash isolation: the OpenCL work in a supervised worker process (`server.worker.WorkerEngine`).

A real child process, really killed: the front end keeps answering, the sessions on the dead
worker get 503 + Retry-After + X-History-Reset once and then start afresh on the restarted worker,
and a call stuck past the deadline kills the worker instead of hanging the server.
"""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from denoiser import Denoiser, DenoiserSettings, Frame
from server.app import create_app
from server.config import ServerConfig
from server.engine import WorkerLost
from tests.test_server_support import frame_bytes, have_opencl_pipeline, make_frame

pytestmark = pytest.mark.skipif(have_opencl_pipeline() is not None, reason=str(have_opencl_pipeline()))

W, H = 40, 24
EXR = {"Content-Type": "image/x-exr"}


@pytest.fixture(scope="module")
def engine():
    from server.worker import WorkerEngine

    eng = WorkerEngine(None, threads=2, deadline_s=60.0, restart_delay_s=0.05)
    yield eng
    eng.close()


def _wait_ready(eng, generation=None, timeout=60.0) -> None:
    """Until the worker is up (and, given `generation`, is that generation)."""
    t_end = time.monotonic() + timeout
    while not eng.status()[0] or (generation is not None and eng.generation < generation):
        assert time.monotonic() < t_end, f"worker not back after {timeout} s: {eng.status()}"
        time.sleep(0.05)


def _kill(eng) -> None:
    pid = eng.pid
    eng.kill_worker(signal.SIGKILL)
    t_end = time.monotonic() + 10
    while eng.pid == pid and eng.status()[0]:  # until the front end has noticed
        assert time.monotonic() < t_end
        time.sleep(0.01)


def _shm_files() -> set[str]:
    return {f for f in os.listdir("/dev/shm") if f.startswith("svgf-frame-")} if os.path.isdir("/dev/shm") else set()


def test_worker_denoiser_equals_the_in_process_one(engine, cl_device):
    s = DenoiserSettings()
    remote, local = engine.denoiser(W, H, s), Denoiser(W, H, s, device=cl_device)
    assert remote.memory_bytes() == local.memory_bytes()
    for t in range(4):
        f = make_frame(W, H, seed=3, index=t)
        np.testing.assert_array_equal(remote.denoise(f), local.denoise(f))
        np.testing.assert_array_equal(remote.history_length(), local.history_length())
    np.testing.assert_array_equal(remote.variance(), local.variance())
    remote.reset()
    local.reset()
    f = make_frame(W, H, seed=3, index=9)
    np.testing.assert_array_equal(remote.denoise(f), local.denoise(f))
    assert remote.history_length().max() == 1
    # re-shaded samples do not travel to the worker: refused, not silently dropped, and nothing is lost
    from denoiser.frame import Reshade

    gh, gw = -(-H // 4), -(-W // 4)
    by, bx = np.indices((gh, gw))
    r = Reshade(4, (by * 4 * W + bx * 4).astype(np.int32), np.zeros((gh, gw, 3), np.float32))
    g = make_frame(W, H, seed=3, index=10)
    with pytest.raises(ValueError, match="re-shaded samples are not carried to the service's worker"):
        remote.denoise(Frame(g.color, g.gbuffer, index=10, reshade=r))
    np.testing.assert_array_equal(remote.denoise(g), local.denoise(g))


def test_killed_worker_loses_history_restarts_and_leaves_no_files(engine):
    before = _shm_files()
    den = engine.denoiser(W, H, DenoiserSettings())
    den.denoise(make_frame(W, H, index=0))
    gen = engine.generation
    _kill(engine)
    with pytest.raises(WorkerLost):  # down, or restarted without this session's history
        den.denoise(make_frame(W, H, index=1))
    _wait_ready(engine)
    assert engine.generation == gen + 1 and engine.restarts >= 1
    with pytest.raises(WorkerLost, match="history is gone"):
        den.denoise(make_frame(W, H, index=1))
    fresh = engine.denoiser(W, H, DenoiserSettings())
    assert np.isfinite(fresh.denoise(make_frame(W, H, index=1))).all()
    del den, fresh
    assert _shm_files() <= before  # the blocks are unlinked once both sides have them mapped


def test_a_call_past_the_deadline_kills_the_worker_instead_of_hanging(engine):
    den = engine.denoiser(1024, 1024, DenoiserSettings())
    gen = engine.generation
    engine.deadline_s = 0.02  # one 1024x1024 frame takes far longer on a CPU device
    try:
        t0 = time.monotonic()
        with pytest.raises(WorkerLost, match="deadline"):
            den.denoise(make_frame(1024, 1024))
        assert time.monotonic() - t0 < 10
    finally:
        engine.deadline_s = 60.0
    _wait_ready(engine, gen + 1)
    assert engine.generation == gen + 1 and "deadline" in engine.last_loss


def test_http_sessions_survive_a_worker_crash(engine):
    cfg = ServerConfig(warmup=False)
    with TestClient(create_app(cfg, engine=engine)) as c:
        sids = [c.post("/v1/sessions", json={"width": W, "height": H}).json()["id"] for _ in range(2)]
        for t in range(3):
            for sid in sids:
                r = c.post(f"/v1/sessions/{sid}/frames?frame_index={t}", content=frame_bytes(W, H, 1, t), headers=EXR)
                assert r.status_code == 200, r.text
        instance = r.headers["X-Server-Instance"]
        _kill(engine)
        assert c.get("/healthz").status_code == 200
        for sid in sids:  # each session learns once that its history is gone, then resends
            r = c.post(f"/v1/sessions/{sid}/frames?frame_index=3", content=frame_bytes(W, H, 1, 3), headers=EXR)
            assert r.status_code == 503, r.text
            assert r.json()["error"] == "worker_lost" and int(r.headers["Retry-After"]) >= 1
            assert r.headers["X-History-Reset"] == "true"
            assert r.headers["X-Server-Instance"] == instance  # the same server: not a restart of it
        _wait_ready(engine)
        assert c.get("/readyz").status_code == 200
        for sid in sids:
            r = c.post(f"/v1/sessions/{sid}/frames?frame_index=3", content=frame_bytes(W, H, 1, 3), headers=EXR)
            assert r.status_code == 200, r.text
            assert float(r.headers["X-History-Mean"]) == 1.0  # a fresh history on the new worker
            r = c.post(f"/v1/sessions/{sid}/frames?frame_index=4", content=frame_bytes(W, H, 1, 4), headers=EXR)
            assert r.status_code == 200 and float(r.headers["X-History-Mean"]) > 1.0


def test_readyz_says_when_the_worker_is_down():
    from server.worker import WorkerEngine

    eng = WorkerEngine(None, threads=1, restart_delay_s=3.0)  # a slow restart: the down time is visible
    try:
        with TestClient(create_app(ServerConfig(warmup=False), engine=eng)) as c:
            assert c.get("/readyz").status_code == 200
            _kill(eng)
            r = c.get("/readyz")
            assert r.status_code == 503 and r.json()["error"] == "worker_restarting", r.text
            assert "SIGKILL" in r.json()["detail"]
            assert c.get("/healthz").status_code == 200
            _wait_ready(eng)
            assert c.get("/readyz").status_code == 200
    finally:
        eng.close()


def test_a_bad_device_spec_fails_at_start():
    from server.worker import WorkerEngine

    with pytest.raises(ValueError, match="matches no device"):
        WorkerEngine("no-such-device-anywhere", threads=1)


def test_an_opencl_error_in_the_worker_is_a_device_error(engine):
    from server.engine import RemoteDeviceError, is_device_error

    with pytest.raises(RemoteDeviceError) as err:  # buffers far past the device's largest allocation
        engine._call("create", "huge", 60000, 60000, DenoiserSettings().to_dict(), "/nonexistent", "realtime")
    assert is_device_error(err.value)
    with pytest.raises(OSError, match="no room for a .* frame block"):  # the front end refuses it first
        engine.denoiser(60000, 60000, DenoiserSettings())
    with pytest.raises(RuntimeError) as other:  # not every failure in the worker is the device's
        engine._call("variance", "no-such-session")
    assert not is_device_error(other.value) and "KeyError" in str(other.value)
    assert engine.status()[0]  # neither cost the worker


def test_quality_preset_session_equals_the_library(engine, cl_device):
    pytest.importorskip("pyoidn")
    from denoiser.stabilize import QualityDenoiser
    from tests.test_server_support import read_rgb

    cfg = ServerConfig(warmup=False)
    with TestClient(create_app(cfg, engine=engine)) as c:
        r = c.post("/v1/sessions", json={"width": W, "height": H, "preset": "quality"})
        assert r.status_code == 201 and r.json()["preset"] == "quality", r.text
        sid = r.json()["id"]
        q = QualityDenoiser(W, H, device=cl_device)
        for t in range(3):
            r = c.post(f"/v1/sessions/{sid}/frames?frame_index={t}&float=true", content=frame_bytes(W, H, 2, t),
                       headers=EXR)
            assert r.status_code == 200, r.text
            got = np.dstack([read_rgb(r.content)[ch] for ch in "RGB"])
            np.testing.assert_allclose(got, q.denoise(make_frame(W, H, seed=2, index=t)), rtol=1e-5, atol=1e-6)
        assert float(r.headers["X-History-Mean"]) > 1


def test_quality_preset_without_oidn_is_a_clear_422(engine, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "pyoidn" else real(name, *a))
    with TestClient(create_app(ServerConfig(warmup=False), engine=engine)) as c:
        r = c.post("/v1/sessions", json={"width": W, "height": H, "preset": "quality"})
        assert r.status_code == 422 and r.json()["error"] == "preset_unavailable", r.text
        assert "svgf-denoiser[quality]" in r.json()["detail"]
        r = c.post("/v1/sessions", json={"width": W, "height": H, "preset": "best"})
        assert r.status_code == 422, r.text
