"""The HTTP service with TestClient and a numpy stand-in engine: every endpoint and every error."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pyopencl as cl
import pytest
from fastapi.testclient import TestClient
from test_server_support import FakeDenoiser, FakeEngine, frame_bytes, make_frame, read_rgb, rgb_of

from server.app import create_app
from server.config import ServerConfig

W, H = 16, 12
EXR = {"Content-Type": "image/x-exr"}


def _client(**cfg) -> TestClient:
    cfg.setdefault("warmup", False)
    return TestClient(create_app(ServerConfig(**cfg), engine=FakeEngine()))


@pytest.fixture
def client():
    FakeDenoiser.fail_next = []
    with _client() as c:
        yield c


def _session(c, w=W, h=H, **extra) -> str:
    r = c.post("/v1/sessions", json={"width": w, "height": h, **extra})
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _err(r, status, kind):
    assert r.status_code == status, r.text
    body = r.json()
    assert body["error"] == kind, body
    assert isinstance(body["detail"], str) and body["detail"]
    return body["detail"]


# --- service endpoints ----------------------------------------------------------------------------
def _slow_decode(monkeypatch, index: int, seconds: float) -> None:
    """Make decoding frame `index` take `seconds` longer, so requests overlap in a known way."""
    import server.routes as routes

    real = routes.decode_frame

    def slow(data, i, **kw):
        if i == index:
            time.sleep(seconds)
        return real(data, i, **kw)

    monkeypatch.setattr(routes, "decode_frame", slow)


def test_healthz_readyz_and_warmup():
    eng = FakeEngine()
    with TestClient(create_app(ServerConfig(warmup=True), engine=eng)) as c:
        assert c.get("/healthz").json() == {"status": "ok"}
        for _ in range(100):
            r = c.get("/readyz")
            if r.status_code == 200:
                break
            time.sleep(0.01)
        assert r.status_code == 200 and r.json()["device"] == "fake numpy engine"
        assert eng.warmed == 1


def test_readyz_reports_failed_warmup():
    class Broken(FakeEngine):
        def warm_up(self, settings):
            raise RuntimeError("OpenCL build of atrous.cl failed")

    with TestClient(create_app(ServerConfig(warmup=True), engine=Broken())) as c:
        for _ in range(100):
            r = c.get("/readyz")
            if "failed" in r.text:
                break
            time.sleep(0.01)
        assert "atrous.cl" in _err(r, 503, "not_ready")
        assert c.get("/healthz").status_code == 200


def test_devices(client):
    r = client.get("/v1/devices")
    assert r.status_code == 200
    rows = r.json()
    assert isinstance(rows, list)
    for row in rows:
        assert {"spec", "platform", "name", "kind", "selected"} <= set(row)


def test_unknown_route_and_method_are_json(client):
    assert "/v1" in _err(client.get("/nope"), 404, "not_found")
    _err(client.put("/v1/sessions"), 405, "method_not_allowed")


# --- sessions ---------------------------------------------------------------------------------------
def test_session_lifecycle(client):
    r = client.post("/v1/sessions", json={"width": W, "height": H, "settings": {"alpha": 0.5}})
    assert r.status_code == 201
    s = r.json()
    assert r.headers["location"] == f"/v1/sessions/{s['id']}"
    assert len(s["id"]) >= 32 and s["settings"]["alpha"] == 0.5 and s["next_index"] == 0
    sid = s["id"]
    for i in range(3):
        r = client.post(f"/v1/sessions/{sid}/frames?frame_index={i}", content=frame_bytes(W, H, 0, i), headers=EXR)
        assert r.status_code == 200, r.text
        assert r.headers["content-type"] == "image/x-exr"
        assert r.headers["x-frame-index"] == str(i)
        assert float(r.headers["x-elapsed-ms"]) >= 0
        assert float(r.headers["x-history-mean"]) == i + 1
    info = client.get(f"/v1/sessions/{sid}").json()
    assert info["frames"] == 3 and info["last_index"] == 2 and info["next_index"] == 3
    assert info["memory_bytes"] == W * H * 64
    r = client.post(f"/v1/sessions/{sid}/reset")
    assert r.status_code == 200 and r.json()["last_index"] is None and r.json()["resets"] == 1
    assert client.delete(f"/v1/sessions/{sid}").status_code == 204
    _err(client.get(f"/v1/sessions/{sid}"), 404, "session_not_found")
    _err(client.delete(f"/v1/sessions/{sid}"), 404, "session_not_found")
    _err(client.post(f"/v1/sessions/{sid}/reset"), 404, "session_not_found")


def test_output_matches_denoiser_and_formats(client):
    sid = _session(client)
    ref = FakeDenoiser(W, H, ServerConfig().settings)
    for i in range(3):
        f = make_frame(W, H, 3, i)
        want = ref.denoise(f)
        r = client.post(
            f"/v1/sessions/{sid}/frames",
            params={"float": "true", "aov": "variance,history"},
            content=frame_bytes(W, H, 3, i),
            headers=EXR,
        )
        assert r.status_code == 200
        ch = read_rgb(r.content)
        assert ch["R"].dtype == np.float32
        assert set(ch) == {"R", "G", "B", "variance.Y", "history.Y"}
        np.testing.assert_allclose(rgb_of(r.content), want, rtol=1e-6)
        assert (ch["history.Y"] == i + 1).all()
        assert r.headers["x-frame-index"] == str(i)  # frame_index defaults to last + 1
    r = client.post(
        f"/v1/sessions/{sid}/frames",
        content=frame_bytes(W, H, 3, 3),
        headers={"Content-Type": "application/octet-stream"},
    )
    ch = read_rgb(r.content)
    assert set(ch) == {"R", "G", "B"} and ch["R"].dtype == np.float16
    for ctype in ("image/aces", "image/x-exr; charset=binary"):
        r = client.post(
            f"/v1/sessions/{sid}/frames",
            content=frame_bytes(W, H, 3, 9),
            headers={"Content-Type": ctype},
            params={"reset": "true"},
        )
        assert r.status_code == 200, r.text


def test_response_compression(client):
    import io

    import OpenEXR

    sid = _session(client)
    url = f"/v1/sessions/{sid}/frames"
    for comp, want in (
        ("none", OpenEXR.NO_COMPRESSION),
        ("rle", OpenEXR.RLE_COMPRESSION),
        (None, OpenEXR.ZIP_COMPRESSION),
    ):
        r = client.post(url, content=frame_bytes(W, H), headers=EXR, params={"compression": comp} if comp else {})
        assert r.status_code == 200, r.text
        with OpenEXR.File(io.BytesIO(r.content), header_only=True) as f:
            assert f.header()["compression"] == want
    assert "compression" in _err(
        client.post(url, content=frame_bytes(W, H), headers=EXR, params={"compression": "lzma"}),
        422,
        "validation_error",
    )
    with _client(output_compression="none") as c:
        r = c.post("/v1/denoise", content=frame_bytes(W, H), headers=EXR)
        with OpenEXR.File(io.BytesIO(r.content), header_only=True) as f:
            assert f.header()["compression"] == OpenEXR.NO_COMPRESSION
    with pytest.raises(ValueError, match="SVGF_OUTPUT_COMPRESSION"):
        ServerConfig(output_compression="lzma")


def test_frame_order_409_and_reset(client):
    sid = _session(client)
    body = frame_bytes(W, H)
    assert client.post(f"/v1/sessions/{sid}/frames?frame_index=5", content=body, headers=EXR).status_code == 200
    for idx in (5, 3):
        d = _err(
            client.post(f"/v1/sessions/{sid}/frames?frame_index={idx}", content=body, headers=EXR),
            409,
            "frame_out_of_order",
        )
        assert "frame_index" in d and ">= 6" in d
    r = client.post(f"/v1/sessions/{sid}/frames?frame_index=0&reset=true", content=body, headers=EXR)
    assert r.status_code == 200 and r.headers["x-history-mean"] == "1.000"
    assert client.post(f"/v1/sessions/{sid}/frames?frame_index=6", content=body, headers=EXR).status_code == 200
    assert client.get(f"/v1/sessions/{sid}").json()["resets"] == 1


def test_create_validation_errors(client):
    assert "width" in _err(client.post("/v1/sessions", json={"height": 4}), 422, "validation_error")
    assert "width" in _err(client.post("/v1/sessions", json={"width": 0, "height": 4}), 422, "validation_error")
    d = _err(client.post("/v1/sessions", json={"width": 5000, "height": 4}), 422, "limit_exceeded")
    assert "max_width=4096" in d and "SVGF_MAX_WIDTH" in d
    d = _err(client.post("/v1/sessions", json={"width": 4, "height": 9000}), 422, "limit_exceeded")
    assert "max_height" in d
    d = _err(
        client.post("/v1/sessions", json={"width": 4, "height": 4, "settings": {"alpha": 7}}),
        422,
        "validation_error",
    )
    assert "settings.alpha" in d
    d = _err(
        client.post("/v1/sessions", json={"width": 4, "height": 4, "settings": {"bogus": 1}}),
        422,
        "validation_error",
    )
    assert "bogus" in d
    d = _err(
        client.post(
            "/v1/sessions",
            json={"width": 4, "height": 4, "settings": {"atrous_iterations": 2, "feedback_tap": 3}},
        ),
        422,
        "invalid_settings",
    )
    assert "feedback_tap" in d
    _err(
        client.post("/v1/sessions", content=b"{not json", headers={"Content-Type": "application/json"}),
        422,
        "validation_error",
    )


def test_frame_body_errors(client):
    sid = _session(client)
    url = f"/v1/sessions/{sid}/frames"
    assert "magic" in _err(client.post(url, content=b"hello world, not an exr", headers=EXR), 400, "invalid_exr")
    _err(client.post(url, content=b"", headers=EXR), 400, "empty_body")
    assert "Content-Type" in _err(
        client.post(url, content=frame_bytes(W, H), headers={"Content-Type": "text/plain"}),
        415,
        "unsupported_media_type",
    )
    d = _err(client.post(url, content=frame_bytes(W + 1, H), headers=EXR), 422, "resolution_mismatch")
    assert f"{W + 1}x{H}" in d and f"{W}x{H}" in d
    # a frame without its normal channels names them
    import OpenEXR

    from server.codec import encode_image

    no_normal = encode_image(np.ones((H, W, 3), np.float32))
    assert "N.X" in _err(client.post(url, content=no_normal, headers=EXR), 422, "invalid_frame")
    truncated = frame_bytes(W, H)[:300]
    r = client.post(url, content=truncated, headers=EXR)
    assert r.status_code in (400, 422) and r.json()["error"] in ("invalid_exr", "invalid_frame")
    assert "aov" in _err(
        client.post(url + "?aov=albedo", content=frame_bytes(W, H), headers=EXR), 422, "validation_error"
    )
    _err(client.post(url + "?frame_index=-1", content=frame_bytes(W, H), headers=EXR), 422, "validation_error")
    _err(
        client.post("/v1/sessions/nope/frames", content=frame_bytes(W, H), headers=EXR),
        404,
        "session_not_found",
    )
    assert OpenEXR  # imported for the encoder above


def test_body_limit_413_content_length_and_chunked():
    with _client(max_body_bytes=4096) as c:
        sid = _session(c)
        big = frame_bytes(W, H) + b"\0" * 8192
        d = _err(c.post(f"/v1/sessions/{sid}/frames", content=big, headers=EXR), 413, "body_too_large")
        assert "max_body_bytes=4096" in d
        _err(c.post("/v1/denoise", content=big, headers=EXR), 413, "body_too_large")

        def gen():
            for _ in range(10):
                yield b"\0" * 1024

        _err(c.post(f"/v1/sessions/{sid}/frames", content=gen(), headers=EXR), 413, "body_too_large")


def test_body_limit_stops_reading_early():
    """The ASGI app stops pulling body chunks once the limit is passed (no Content-Length)."""
    app = create_app(ServerConfig(max_body_bytes=10_000, warmup=False), engine=FakeEngine())
    with TestClient(app):  # runs the lifespan: pool, engine
        pulled = 0
        sent: list = []

        async def receive():
            nonlocal pulled
            pulled += 1
            return {"type": "http.request", "body": b"\0" * 1000, "more_body": pulled < 1000}

        async def send(msg):
            sent.append(msg)

        scope = {
            "type": "http",
            "asgi": {"version": "3.0"},
            "http_version": "1.1",
            "method": "POST",
            "scheme": "http",
            "path": "/v1/denoise",
            "raw_path": b"/v1/denoise",
            "query_string": b"",
            "root_path": "",
            "headers": [(b"content-type", b"image/x-exr"), (b"host", b"test")],
            "client": ("127.0.0.1", 1),
            "server": ("127.0.0.1", 80),
        }
        asyncio.run(app(scope, receive, send))
    assert sent[0]["status"] == 413
    assert pulled <= 12, f"read {pulled} chunks of 1000 bytes for a 10000-byte limit"


def test_max_sessions_429_retry_after_and_ttl_eviction():
    with _client(max_sessions=2, session_ttl_s=0.4) as c:
        a = _session(c)
        _session(c)
        r = c.post("/v1/sessions", json={"width": W, "height": H})
        assert "max_sessions=2" in _err(r, 429, "too_many_sessions")
        assert 1 <= int(r.headers["retry-after"]) <= 1
        time.sleep(0.6)  # both idle past the TTL: the sweeper (or the next create) evicts them
        _err(c.get(f"/v1/sessions/{a}"), 404, "session_not_found")
        _session(c)
        m = c.get("/metrics").text
        assert "svgf_sessions_evicted_total 2" in m
        assert 'svgf_errors_total{kind="too_many_sessions"} 1' in m


def test_active_session_is_kept_alive():
    with _client(session_ttl_s=0.5) as c:
        sid = _session(c)
        for i in range(4):
            time.sleep(0.2)
            r = c.post(f"/v1/sessions/{sid}/frames?frame_index={i}", content=frame_bytes(W, H), headers=EXR)
            assert r.status_code == 200, r.text  # each frame refreshes the idle clock


def test_device_error_503_resets_history_and_server_keeps_serving(client):
    sid = _session(client)
    url = f"/v1/sessions/{sid}/frames"
    for i in range(3):
        assert client.post(f"{url}?frame_index={i}", content=frame_bytes(W, H, 0, i), headers=EXR).status_code == 200
    FakeDenoiser.fail_next = [cl.RuntimeError("clEnqueueNDRangeKernel failed: OUT_OF_RESOURCES")]
    r = client.post(f"{url}?frame_index=3", content=frame_bytes(W, H, 0, 3), headers=EXR)
    d = _err(r, 503, "device_error")
    assert "OUT_OF_RESOURCES" in d and "reset" in d and r.headers["retry-after"] == "1"
    info = client.get(f"/v1/sessions/{sid}").json()
    assert info["device_errors"] == 1 and info["resets"] == 1 and info["last_index"] is None
    r = client.post(f"{url}?frame_index=3", content=frame_bytes(W, H, 0, 3), headers=EXR)
    assert r.status_code == 200 and r.headers["x-history-mean"] == "1.000"  # history restarted
    other = _session(client)
    assert client.post(f"/v1/sessions/{other}/frames", content=frame_bytes(W, H), headers=EXR).status_code == 200
    # a non-OpenCL failure is a 500 with the same JSON shape, and also resets
    FakeDenoiser.fail_next = [ValueError("boom")]
    _err(client.post(f"{url}?frame_index=9", content=frame_bytes(W, H), headers=EXR), 500, "internal_error")
    assert 'svgf_errors_total{kind="device_error"} 1' in client.get("/metrics").text


def test_repeated_device_errors_turn_readyz_503():
    with _client(unready_after_errors=2) as c:
        sid = _session(c)
        url = f"/v1/sessions/{sid}/frames"
        FakeDenoiser.fail_next = [cl.LogicError("INVALID_COMMAND_QUEUE")] * 2
        _err(c.post(url, content=frame_bytes(W, H), headers=EXR), 503, "device_error")
        assert c.get("/readyz").status_code == 200  # one error: still ready
        _err(c.post(url, content=frame_bytes(W, H), headers=EXR), 503, "device_error")
        d = _err(c.get("/readyz"), 503, "device_failing")
        assert "INVALID_COMMAND_QUEUE" in d and "SVGF_UNREADY_AFTER_ERRORS" in d
        assert c.post(url, content=frame_bytes(W, H), headers=EXR).status_code == 200
        assert c.get("/readyz").status_code == 200  # a success clears the streak


def test_stateless_denoise(client):
    r = client.post("/v1/denoise", content=frame_bytes(20, 10, 1), headers=EXR, params={"aov": "history"})
    assert r.status_code == 200, r.text
    np.testing.assert_allclose(rgb_of(r.content), make_frame(20, 10, 1).color, rtol=1e-3)  # fake: identity
    assert set(read_rgb(r.content)) == {"R", "G", "B", "history.Y"}
    r = client.post(
        "/v1/denoise",
        content=frame_bytes(20, 10, 1),
        headers=EXR,
        params={"settings": '{"atrous_iterations": 2}', "float": "1"},
    )
    assert r.status_code == 200 and read_rgb(r.content)["R"].dtype == np.float32
    assert "sigma_depth" in _err(
        client.post("/v1/denoise", content=frame_bytes(8, 8), headers=EXR, params={"settings": '{"sigma_depth": -1}'}),
        422,
        "invalid_settings",
    )
    _err(
        client.post("/v1/denoise", content=frame_bytes(8, 8), headers=EXR, params={"settings": "[1]"}),
        422,
        "invalid_settings",
    )
    _err(
        client.post("/v1/denoise", content=frame_bytes(8, 8), headers=EXR, params={"settings": "{x"}),
        422,
        "invalid_settings",
    )
    with _client(max_width=16, max_height=16) as c:
        d = _err(c.post("/v1/denoise", content=frame_bytes(20, 10), headers=EXR), 422, "frame_too_large")
        assert "max_width=16" in d
    FakeDenoiser.fail_next = [cl.MemoryError("MEM_OBJECT_ALLOCATION_FAILURE")]
    _err(client.post("/v1/denoise", content=frame_bytes(8, 8), headers=EXR), 503, "device_error")


def test_metrics_text(client):
    sid = _session(client)
    client.post(f"/v1/sessions/{sid}/frames", content=frame_bytes(W, H), headers=EXR)
    client.get("/v1/sessions/nope")
    r = client.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain; version=0.0.4")
    m = r.text
    assert 'svgf_frames_total{endpoint="session"} 1' in m
    assert 'svgf_frame_seconds_bucket{endpoint="session",le="+Inf"} 1' in m
    assert 'svgf_frame_seconds_count{endpoint="session"} 1' in m
    assert "svgf_sessions 1" in m and "svgf_sessions_created_total 1" in m
    assert f"svgf_session_device_bytes {W * H * 64}" in m
    assert 'svgf_errors_total{kind="session_not_found"} 1' in m
    for line in m.splitlines():  # every sample line is "name{labels} value"
        if not line.startswith("#"):
            float(line.rsplit(" ", 1)[1])


# --- authentication -------------------------------------------------------------------------------
def test_bearer_token_and_session_binding():
    with _client(api_token="alpha-token,beta-token") as c:
        A = {"Authorization": "Bearer alpha-token"}
        B = {"Authorization": "Bearer beta-token"}
        assert c.get("/healthz").status_code == 200  # probes stay open
        r = c.post("/v1/sessions", json={"width": W, "height": H})
        assert r.headers["www-authenticate"] == "Bearer"
        assert "missing" in _err(r, 401, "unauthorized")
        assert "not accepted" in _err(
            c.get("/v1/devices", headers={"Authorization": "Bearer wrong"}), 401, "unauthorized"
        )
        _err(c.get("/v1/devices", headers={"Authorization": "Basic YWxwaGEtdG9rZW4="}), 401, "unauthorized")
        sid = c.post("/v1/sessions", json={"width": W, "height": H}, headers=A).json()["id"]
        assert c.get(f"/v1/sessions/{sid}", headers=A).status_code == 200
        _err(c.get(f"/v1/sessions/{sid}", headers=B), 404, "session_not_found")  # another token: not found
        _err(
            c.post(f"/v1/sessions/{sid}/frames", content=frame_bytes(W, H), headers={**B, **EXR}),
            404,
            "session_not_found",
        )
        _err(c.delete(f"/v1/sessions/{sid}", headers=B), 404, "session_not_found")
        _err(c.post(f"/v1/sessions/{sid}/frames", content=frame_bytes(W, H), headers=EXR), 401, "unauthorized")
        r = c.post(f"/v1/sessions/{sid}/frames", content=frame_bytes(W, H), headers={**A, **EXR})
        assert r.status_code == 200


def test_session_ids_are_unguessable(client):
    ids = {_session(client, 4, 4) for _ in range(8)}
    assert len(ids) == 8 and all(len(i) >= 32 for i in ids)


# --- concurrency --------------------------------------------------------------------------------
def test_frames_of_one_session_never_overlap():
    """Concurrent posts to one session run one at a time; another session runs meanwhile."""
    import threading

    active: dict[int, int] = {}
    peak: dict[int, int] = {}
    lock = threading.Lock()

    class Tracking(FakeDenoiser):
        def denoise(self, frame):
            with lock:
                active[id(self)] = active.get(id(self), 0) + 1
                peak[id(self)] = max(peak.get(id(self), 0), active[id(self)])
            time.sleep(0.02)
            try:
                return super().denoise(frame)
            finally:
                with lock:
                    active[id(self)] -= 1

    class Eng(FakeEngine):
        def denoiser(self, width, height, settings, preset="realtime"):
            return Tracking(width, height, settings)

    with TestClient(create_app(ServerConfig(warmup=False, workers=4), engine=Eng())) as c:
        sids = [_session(c), _session(c)]
        body = frame_bytes(W, H)
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(8) as ex:
            codes = list(
                ex.map(
                    lambda k: c.post(f"/v1/sessions/{sids[k % 2]}/frames", content=body, headers=EXR).status_code,
                    range(12),
                )
            )
        assert codes == [200] * 12
        assert max(peak.values()) == 1
        assert all(c.get(f"/v1/sessions/{s}").json()["frames"] == 6 for s in sids)


# --- config ---------------------------------------------------------------------------------------
def test_config_from_env_and_overrides():
    env = {
        "SVGF_PORT": "9001",
        "SVGF_MAX_SESSIONS": "3",
        "SVGF_SESSION_TTL": "12.5",
        "SVGF_API_TOKEN": "t1, t2",
        "SVGF_WARMUP": "off",
        "SVGF_SETTINGS": '{"alpha": 0.1}',
        "SVGF_MAX_BODY_BYTES": "1000",
    }
    c = ServerConfig.from_env(env, max_sessions=5, port=None)
    assert (c.port, c.max_sessions, c.session_ttl_s, c.warmup, c.max_body_bytes) == (
        9001,
        5,
        12.5,
        False,
        1000,
    )
    assert c.tokens == ("t1", "t2") and c.settings.alpha == 0.1
    assert "t1" not in repr(c)
    with pytest.raises(ValueError, match="SVGF_MAX_SESSIONS"):
        ServerConfig.from_env({"SVGF_MAX_SESSIONS": "many"})
    with pytest.raises(ValueError, match="max_sessions"):
        ServerConfig(max_sessions=0)
    with pytest.raises(ValueError, match="SVGF_SETTINGS.*alpha"):
        ServerConfig.from_env({"SVGF_SETTINGS": '{"alpha": 9}'})
    with pytest.raises(ValueError, match="SVGF_WARMUP"):
        ServerConfig.from_env({"SVGF_WARMUP": "maybe"})
    assert ServerConfig.from_env({}).host == "127.0.0.1"
    assert {row[1] for row in ServerConfig.describe()} >= {
        "SVGF_API_TOKEN",
        "SVGF_MAX_WIDTH",
        "SVGF_SESSION_TTL",
    }


def test_cluster_settings_are_checked():
    c = ServerConfig.from_env({"SVGF_CLUSTER": "ray://head:10001", "SVGF_REPLAY_FRAMES": "0",
                               "SVGF_CLUSTER_GPUS": "0.25", "SVGF_CLUSTER_CPUS": "2"})
    assert (c.cluster, c.replay_frames, c.gpus_per_session, c.cpus_per_session) == ("ray://head:10001", 0, 0.25, 2.0)
    assert ServerConfig().cluster is None and ServerConfig().replay_frames == 8  # off unless asked for
    for env, what in (({"SVGF_CLUSTER_CPUS": "0"}, "SVGF_CLUSTER_CPUS.*> 0 CPUs"),
                      ({"SVGF_REPLAY_FRAMES": "-1"}, "SVGF_REPLAY_FRAMES"),
                      ({"SVGF_CLUSTER_GPUS": "-0.5"}, "SVGF_CLUSTER_GPUS.*>= 0")):
        with pytest.raises(ValueError, match=what):
            ServerConfig.from_env(env)


def test_requests_of_a_session_run_in_arrival_order(monkeypatch):
    """Frame 1 arrives while frame 0 is still decoding: it waits its turn instead of jumping ahead
    (which would make frame 0 a 409). A failing request passes its turn on."""
    import threading

    _slow_decode(monkeypatch, index=0, seconds=0.3)
    with _client() as c:
        sid = _session(c)
        res = {}

        def post(i, body):
            res[i] = c.post(f"/v1/sessions/{sid}/frames?frame_index={i}", content=body, headers=EXR)

        t0 = threading.Thread(target=post, args=(0, frame_bytes(W, H, 0, 0)))
        t0.start()
        time.sleep(0.1)
        post(1, frame_bytes(W, H, 0, 1))
        t0.join()
        assert res[0].status_code == 200 and res[1].status_code == 200, (res[0].text, res[1].text)
        assert res[1].headers["x-history-mean"] == "2.000"
        t2 = threading.Thread(target=post, args=(0, b"not an exr"))  # slow, then 400
        t2.start()
        time.sleep(0.1)
        post(2, frame_bytes(W, H, 0, 2))
        t2.join()
        assert res[0].status_code == 400 and res[2].status_code == 200
        assert c.get(f"/v1/sessions/{sid}").json()["last_index"] == 2


def test_pipelined_frames_arriving_out_of_order_run_in_index_order(monkeypatch):
    import threading

    _slow_decode(monkeypatch, index=0, seconds=0.4)
    with _client() as c:
        sid = _session(c)
        res = {}

        def post(i):
            res[i] = c.post(f"/v1/sessions/{sid}/frames?frame_index={i}", content=frame_bytes(W, H, 0, i), headers=EXR)

        threads = []
        for i in (0, 2, 1):  # 2 overtakes 1 on the way in, while 0 holds the session
            threads.append(threading.Thread(target=post, args=(i,)))
            threads[-1].start()
            time.sleep(0.1)
        for t in threads:
            t.join()
        assert [res[i].status_code for i in range(3)] == [200, 200, 200], [res[i].text for i in range(3)]
        assert [res[i].headers["x-history-mean"] for i in range(3)] == ["1.000", "2.000", "3.000"]


def test_turns_order_and_barriers():
    from server.sessions import Turns

    async def scenario():
        t = Turns()
        order = []
        first = t.enter(0)  # granted at once
        futs = {
            name: t.enter(idx, barrier)
            for name, idx, barrier in [
                ("f5", 5, False),
                ("f3", 3, False),
                ("reset", 0, True),
                ("g2", 2, False),
                ("g1", 1, False),
            ]
        }
        assert first.done() and not any(f.done() for f in futs.values())
        t.leave()
        while len(order) < len(futs):
            name = next(n for n, f in futs.items() if f.done() and n not in order)
            order.append(name)
            t.leave()
        return order

    assert asyncio.run(scenario()) == ["f3", "f5", "reset", "g1", "g2"]


def test_blender_multilayer_body(client):
    """A Blender Cycles multilayer EXR (View Layer passes, Vector motion) is accepted as it is."""
    import io

    import OpenEXR

    rng = np.random.default_rng(3)
    color = rng.random((H, W, 3)).astype(np.float32)
    p = "View.Layer.1."  # layer names may hold dots
    ch = {f"{p}Combined.{c}": np.ascontiguousarray(color[..., i]) for i, c in enumerate("RGB")}
    ch[f"{p}Combined.A"] = np.ones((H, W), np.float32)
    for c in "XYZ":
        ch[f"{p}Normal.{c}"] = np.full((H, W), float(c == "Z"), np.float32)
    ch[f"{p}Depth.Z"] = np.full((H, W), 3.0, np.float32)
    for c in "RGB":
        ch[f"{p}Denoising Albedo.{c}"] = np.full((H, W), 0.5, np.float32)
    for c in "XYZW":
        ch[f"{p}Vector.{c}"] = np.zeros((H, W), np.float32)
    buf = io.BytesIO()
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, ch) as f:
        f.write(buf)
    sid = _session(client)
    r = client.post(f"/v1/sessions/{sid}/frames", content=buf.getvalue(), headers=EXR, params={"float": "1"})
    assert r.status_code == 200, r.text
    np.testing.assert_allclose(rgb_of(r.content), color, rtol=1e-6)  # the fake returns frame 0 as it is
