"""Budgets before work, ordering without lost frames, a lost worker: the app in-process (TestClient,
or the ASGI app driven from one event loop where the arrival order of requests must be exact),
on the numpy stand-in engine."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading

import httpx
import pytest
from fastapi.testclient import TestClient
from test_server_support import FakeDenoiser, FakeEngine, frame_bytes

from denoiser.settings import DenoiserSettings
from server.app import create_app
from server.config import ServerConfig
from server.engine import WorkerLost

W, H = 16, 12
EXR = {"Content-Type": "image/x-exr"}
TOKEN = {"Authorization": "Bearer alpha-token"}


@pytest.fixture(autouse=True)
def _no_injected_failures():
    FakeDenoiser.fail_next = []
    yield
    FakeDenoiser.fail_next = []


def _err(r, status, kind):
    assert r.status_code == status, r.text[:500]
    body = r.json()
    assert body["error"] == kind, body
    assert isinstance(body["detail"], str) and body["detail"]
    return body["detail"]


def _scope(method: str, path: str, headers: list[tuple[bytes, bytes]]) -> dict:
    return {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": method, "scheme": "http",
            "path": path, "raw_path": path.encode(), "query_string": b"", "root_path": "",
            "headers": [(b"host", b"test"), *headers], "client": ("127.0.0.1", 1), "server": ("127.0.0.1", 80)}


def _drive(app, scope, chunks: int, chunk: bytes = b" " * 65536) -> tuple[int, int]:
    """Call `app` with a body of `chunks` chunks; (response status, chunks the app pulled)."""
    pulled = 0
    sent: list = []

    async def receive():
        nonlocal pulled
        pulled += 1
        return {"type": "http.request", "body": chunk, "more_body": pulled < chunks}

    async def send(msg):
        sent.append(msg)

    asyncio.run(app(scope, receive, send))
    return sent[0]["status"], pulled


@contextlib.asynccontextmanager
async def _asgi(config: ServerConfig, engine=None):
    """The app with its lifespan, and an httpx client calling it in this event loop."""
    app = create_app(config, engine=engine or FakeEngine())
    async with app.router.lifespan_context(app):
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://test",
                                     timeout=30) as c:
            yield app, c


class _Gated(FakeDenoiser):
    """denoise() signals `entered` and blocks until `release` (10 s at most)."""

    entered = threading.Event()
    release = threading.Event()

    def denoise(self, frame):
        _Gated.entered.set()
        _Gated.release.wait(10)
        return super().denoise(frame)


class _GatedEngine(FakeEngine):
    def denoiser(self, width, height, settings, preset="realtime"):
        return _Gated(width, height, settings)


@pytest.fixture
def gate():
    _Gated.entered.clear()
    _Gated.release.clear()
    yield _Gated
    _Gated.release.set()


# --- authentication and body budgets before any body is read -----------------------------------------
def test_unauthenticated_json_body_is_never_read():
    """No token, a 200 MiB JSON body declared or streamed: 401 before the app pulls a single chunk
    (the route's JSON parsing used to read all of it before the token dependency ran)."""
    app = create_app(ServerConfig(warmup=False, api_token="alpha-token"), engine=FakeEngine())
    with TestClient(app):
        n = 200 * 16  # 200 MiB in 64 KiB chunks
        json_ct = (b"content-type", b"application/json")
        for extra in ([(b"content-length", str(n * 65536).encode())], [(b"transfer-encoding", b"chunked")], []):
            for path in ("/v1/sessions", "/v1/sessions/x/reset", "/v1/sessions/x/frames", "/v1/denoise"):
                status, pulled = _drive(app, _scope("POST", path, [json_ct, *extra]), n)
                assert (status, pulled) == (401, 0), (path, extra, status, pulled)
        status, pulled = _drive(app, _scope("POST", "/v1/sessions", [json_ct, (b"authorization", b"Bearer nope")]), n)
        assert (status, pulled) == (401, 0)


def test_json_body_limit_from_content_length_and_while_streaming():
    cfg = ServerConfig(warmup=False, api_token="alpha-token", max_json_bytes=100_000)
    app = create_app(cfg, engine=FakeEngine())
    with TestClient(app) as c:
        padded = b'{"width": 16, "height": 12}' + b" " * 200_000  # valid JSON, 200 kB
        r = c.post("/v1/sessions", content=padded, headers={**TOKEN, "Content-Type": "application/json"})
        d = _err(r, 413, "body_too_large")
        assert "max_json_bytes=100000" in d and "SVGF_MAX_JSON_BYTES" in d
        ok = c.post("/v1/sessions", content=b'{"width": 16, "height": 12}' + b" " * 1000,
                    headers={**TOKEN, "Content-Type": "application/json"})
        assert ok.status_code == 201, ok.text
        # streamed without Content-Length: refused after about the limit, never read to its end
        auth = (b"authorization", b"Bearer alpha-token")
        status, pulled = _drive(app, _scope("POST", "/v1/sessions", [(b"transfer-encoding", b"chunked"), auth]),
                                200 * 16)
        assert status == 413 and pulled <= 3, (status, pulled)
        status, pulled = _drive(app, _scope("POST", "/v1/sessions", [(b"content-length", b"999999999"), auth]), 10)
        assert (status, pulled) == (413, 0)
        assert 'svgf_errors_total{kind="body_too_large"} 3' in c.get("/metrics").text
    with pytest.raises(ValueError, match="SVGF_MAX_JSON_BYTES"):
        ServerConfig(max_json_bytes=0)


# --- bounded program cache and /v1/denoise concurrency -------------------------------------------------
def test_sigma_normal_only_from_the_allowed_set():
    """Each distinct sigma_normal builds its own kernels (never evicted): a sweep over 0..40 may only
    ever reach the allowed values; others are a 422 that names the field and SVGF_ALLOWED_SIGMA_NORMAL."""
    seen: set[int] = set()

    class Recording(FakeEngine):
        def denoiser(self, width, height, settings, preset="realtime"):
            seen.add(settings.sigma_normal)
            return super().denoiser(width, height, settings)

    assert DenoiserSettings().sigma_normal == 64  # the default is always allowed too
    cfg = ServerConfig(warmup=False, allowed_sigma_normal=(16, 128))
    with TestClient(create_app(cfg, engine=Recording())) as c:
        codes = {}
        for v in range(0, 41):
            r = c.post("/v1/denoise", content=frame_bytes(8, 8), headers=EXR,
                       params={"settings": f'{{"sigma_normal": {v}}}'})
            codes[v] = r.status_code
            if v not in (16,):
                d = _err(r, 422, "invalid_settings")
                assert "sigma_normal" in d and "SVGF_ALLOWED_SIGMA_NORMAL" in d and "16, 64, 128" in d
        assert codes[16] == 200
        assert c.post("/v1/denoise", content=frame_bytes(8, 8), headers=EXR).status_code == 200  # default 64
        _err(c.post("/v1/sessions", json={"width": 4, "height": 4, "settings": {"sigma_normal": 100}}),
             422, "invalid_settings")
        r = c.post("/v1/sessions", json={"width": 4, "height": 4, "settings": {"sigma_normal": 128}})
        assert r.status_code == 201, r.text
    assert seen <= {16, 64, 128}, seen
    c = ServerConfig.from_env({"SVGF_ALLOWED_SIGMA_NORMAL": "8, 32"})
    assert c.allowed_sigma_normal == (8, 32) and c.sigma_normal_choices == (8, 32, 64)
    with pytest.raises(ValueError, match="SVGF_ALLOWED_SIGMA_NORMAL"):
        ServerConfig(allowed_sigma_normal=(2000,))


def test_denoise_concurrency_cap_429_retry_after(gate):
    async def scenario():
        async with _asgi(ServerConfig(warmup=False, max_denoise_concurrency=1), _GatedEngine()) as (app, c):
            first = asyncio.ensure_future(c.post("/v1/denoise", content=frame_bytes(8, 8), headers=EXR))
            assert await asyncio.to_thread(gate.entered.wait, 10)
            over = await c.post("/v1/denoise", content=frame_bytes(8, 8), headers=EXR)
            sessions_ok = await c.post("/v1/sessions", json={"width": 4, "height": 4})  # sessions are not capped
            gate.release.set()
            return over, (await first), sessions_ok, (await c.post("/v1/denoise", content=frame_bytes(8, 8),
                                                                   headers=EXR))

    over, first, sessions_ok, after = asyncio.run(scenario())
    d = _err(over, 429, "too_many_requests")
    assert "max_denoise_concurrency=1" in d and "SVGF_MAX_DENOISE_CONCURRENCY" in d
    assert over.headers["retry-after"] == "1"
    assert first.status_code == 200 and after.status_code == 200 and sessions_ok.status_code == 201


# --- ordering: early frames wait, no frame lost -----------------------------------------------------
def test_eight_frames_fired_at_once_in_shuffled_order_all_run_in_index_order():
    order: list[int] = []

    class Recording(FakeDenoiser):
        def denoise(self, frame):
            order.append(frame.index)
            return super().denoise(frame)

    class Eng(FakeEngine):
        def denoiser(self, width, height, settings, preset="realtime"):
            return Recording(width, height, settings)

    shuffled = [5, 2, 7, 0, 3, 6, 1, 4]

    async def scenario():
        async with _asgi(ServerConfig(warmup=False, reorder_wait_s=30), Eng()) as (app, c):
            sid = (await c.post("/v1/sessions", json={"width": W, "height": H})).json()["id"]
            posts = [c.post(f"/v1/sessions/{sid}/frames", params={"frame_index": i},
                            content=frame_bytes(W, H, 0, i), headers=EXR) for i in shuffled]
            res = await asyncio.gather(*posts)  # requests start in this (shuffled) order
            info = (await c.get(f"/v1/sessions/{sid}")).json()
            return dict(zip(shuffled, res, strict=True)), info

    res, info = asyncio.run(scenario())
    assert [res[i].status_code for i in range(8)] == [200] * 8, {i: r.text for i, r in res.items()}
    assert order == list(range(8))
    assert [res[i].headers["x-history-mean"] for i in range(8)] == [f"{i + 1}.000" for i in range(8)]
    assert info["frames"] == 8 and info["last_index"] == 7


def test_early_frame_runs_after_the_wait_and_409_only_for_repeats_or_passed_indices():
    async def scenario():
        async with _asgi(ServerConfig(warmup=False, reorder_wait_s=0.2)) as (app, c):
            sid = (await c.post("/v1/sessions", json={"width": W, "height": H})).json()["id"]
            url = f"/v1/sessions/{sid}/frames"
            body = frame_bytes(W, H)
            ahead = await c.post(url, params={"frame_index": 3}, content=body, headers=EXR)  # 0-2 never come
            passed = await c.post(url, params={"frame_index": 1}, content=body, headers=EXR)
            twins = await asyncio.gather(*[c.post(url, params={"frame_index": 4}, content=body, headers=EXR)
                                           for _ in range(2)])
            return ahead, passed, twins

    ahead, passed, twins = asyncio.run(scenario())
    assert ahead.status_code == 200 and ahead.headers["x-frame-index"] == "3"
    assert ">= 4" in _err(passed, 409, "frame_out_of_order")
    assert sorted(r.status_code for r in twins) == [200, 409]  # a true repeat


def test_frames_after_a_failed_frame_do_not_wait_for_it():
    """A bad body (or a failed denoise) at index i: i + 1 runs without waiting for i to come back."""
    async def scenario():
        async with _asgi(ServerConfig(warmup=False, reorder_wait_s=60)) as (app, c):
            sid = (await c.post("/v1/sessions", json={"width": W, "height": H})).json()["id"]
            url = f"/v1/sessions/{sid}/frames"
            out = [await c.post(url, params={"frame_index": 0}, content=frame_bytes(W, H), headers=EXR),
                   await c.post(url, params={"frame_index": 1}, content=b"not an exr", headers=EXR)]
            out.append(await asyncio.wait_for(c.post(url, params={"frame_index": 2}, content=frame_bytes(W, H),
                                                     headers=EXR), 20))
            FakeDenoiser.fail_next = [WorkerLost("worker 1 exited with SIGSEGV")]
            out.append(await c.post(url, params={"frame_index": 3}, content=frame_bytes(W, H), headers=EXR))
            out.append(await asyncio.wait_for(c.post(url, params={"frame_index": 4}, content=frame_bytes(W, H),
                                                     headers=EXR), 20))
            return out

    assert [r.status_code for r in asyncio.run(scenario())] == [200, 400, 200, 503, 200]


def test_frames_after_a_cut_do_not_wait():
    """After /reset (or reset=true) the next index is free: a frame ahead of nothing runs at once."""
    async def scenario():
        async with _asgi(ServerConfig(warmup=False, reorder_wait_s=30)) as (app, c):
            sid = (await c.post("/v1/sessions", json={"width": W, "height": H})).json()["id"]
            url = f"/v1/sessions/{sid}/frames"
            r0 = await c.post(url, params={"frame_index": 100, "reset": "true"}, content=frame_bytes(W, H),
                              headers=EXR)
            await c.post(f"/v1/sessions/{sid}/reset")
            r1 = await asyncio.wait_for(c.post(url, params={"frame_index": 50}, content=frame_bytes(W, H),
                                               headers=EXR), 20)
            return r0, r1

    r0, r1 = asyncio.run(scenario())
    assert r0.status_code == 200 and r1.status_code == 200


def test_queued_frames_per_session_are_bounded(gate):
    async def scenario():
        async with _asgi(ServerConfig(warmup=False, max_queued_frames=3), _GatedEngine()) as (app, c):
            sid = (await c.post("/v1/sessions", json={"width": W, "height": H})).json()["id"]
            url = f"/v1/sessions/{sid}/frames"
            first = [asyncio.ensure_future(c.post(url, params={"frame_index": i}, content=frame_bytes(W, H),
                                                  headers=EXR)) for i in range(3)]
            assert await asyncio.to_thread(gate.entered.wait, 10)
            over = await c.post(url, params={"frame_index": 3}, content=frame_bytes(W, H), headers=EXR)
            gate.release.set()
            return over, await asyncio.gather(*first)

    over, first = asyncio.run(scenario())
    d = _err(over, 429, "too_many_queued")
    assert "max_queued_frames=3" in d and "SVGF_MAX_QUEUED_FRAMES" in d and over.headers["retry-after"] == "1"
    assert [r.status_code for r in first] == [200] * 3


# --- a lost worker process ----------------------------------------------------------------------------
class _Counting(FakeEngine):
    def __init__(self):
        super().__init__()
        self.made = 0
        self.fail_make: list = []

    def denoiser(self, width, height, settings, preset="realtime"):
        if self.fail_make:
            raise self.fail_make.pop(0)
        self.made += 1
        return super().denoiser(width, height, settings)


def test_worker_lost_is_503_retry_after_and_resets_the_session():
    eng = _Counting()
    with TestClient(create_app(ServerConfig(warmup=False), engine=eng)) as c:
        sid = c.post("/v1/sessions", json={"width": W, "height": H}).json()["id"]
        other = c.post("/v1/sessions", json={"width": W, "height": H}).json()["id"]
        url = f"/v1/sessions/{sid}/frames"
        for i in range(3):
            r = c.post(url, params={"frame_index": i}, content=frame_bytes(W, H, 0, i), headers=EXR)
            assert r.status_code == 200, r.text
        FakeDenoiser.fail_next = [WorkerLost("worker 1 exited with SIGSEGV", retry_after_s=2.5)]
        r = c.post(url, params={"frame_index": 3}, content=frame_bytes(W, H, 0, 3), headers=EXR)
        d = _err(r, 503, "worker_lost")
        assert "SIGSEGV" in d and "reset" in d
        assert r.headers["retry-after"] == "3" and r.headers["x-history-reset"] == "true"
        info = c.get(f"/v1/sessions/{sid}").json()
        assert info["last_index"] is None and info["resets"] == 1 and info["device_errors"] == 0
        assert c.get("/healthz").status_code == 200 and c.get("/readyz").status_code == 200
        made = eng.made
        r = c.post(url, params={"frame_index": 3}, content=frame_bytes(W, H, 0, 3), headers=EXR)  # the resend
        assert r.status_code == 200 and r.headers["x-history-mean"] == "1.000"
        assert eng.made == made + 1  # a new denoiser (the old one's worker is gone)
        # engine.denoiser() itself may find the worker gone: the same answer, and the next frame works
        FakeDenoiser.fail_next = [WorkerLost("worker 1 exited with SIGSEGV")]
        _err(c.post(url, params={"frame_index": 4}, content=frame_bytes(W, H), headers=EXR), 503, "worker_lost")
        eng.fail_make = [WorkerLost("worker restarting", retry_after_s=0.2)]
        r = c.post(url, params={"frame_index": 4}, content=frame_bytes(W, H), headers=EXR)
        assert _err(r, 503, "worker_lost") and r.headers["retry-after"] == "1"
        assert r.headers["x-history-reset"] == "true"
        assert c.post(url, params={"frame_index": 4}, content=frame_bytes(W, H), headers=EXR).status_code == 200
        # the other session, the stateless endpoint and session creation
        assert c.post(f"/v1/sessions/{other}/frames", content=frame_bytes(W, H), headers=EXR).status_code == 200
        FakeDenoiser.fail_next = [WorkerLost("worker 1 exited with SIGSEGV")]
        r = c.post("/v1/denoise", content=frame_bytes(8, 8), headers=EXR)
        assert _err(r, 503, "worker_lost") and "retry-after" in r.headers
        eng.fail_make = [WorkerLost("worker restarting")]
        _err(c.post("/v1/sessions", json={"width": W, "height": H}), 503, "worker_lost")
        assert 'svgf_errors_total{kind="worker_lost"} 5' in c.get("/metrics").text


# --- ids, logs, drain ------------------------------------------------------------------------------------
def test_instance_and_request_ids_on_every_response_and_in_the_log(caplog):
    caplog.set_level(logging.DEBUG, logger="svgf.server")
    with TestClient(create_app(ServerConfig(warmup=False, api_token="alpha-token"), engine=FakeEngine())) as c:
        rs = [c.get("/healthz"), c.get("/nope"), c.post("/v1/sessions", json={}),
              c.post("/v1/sessions", json={"width": 4, "height": 4}, headers=TOKEN)]
        sid = rs[-1].json()["id"]
        FakeDenoiser.fail_next = [ValueError("boom")]
        rs.append(c.post(f"/v1/sessions/{sid}/frames", content=frame_bytes(4, 4), headers={**TOKEN, **EXR,
                                                                                             "X-Request-Id": "req-42"}))
        assert [r.status_code for r in rs] == [200, 404, 401, 201, 500]
        ids = {r.headers["x-server-instance"] for r in rs}
        assert len(ids) == 1 and len(ids.pop()) >= 16
        assert rs[-1].headers["x-request-id"] == "req-42"
        assert len({r.headers["x-request-id"] for r in rs}) == len(rs)
        bad = c.get("/healthz", headers={"X-Request-Id": "no spaces or\ttabs please"})
        assert bad.headers["x-request-id"] != "no spaces or\ttabs please"
    with TestClient(create_app(ServerConfig(warmup=False), engine=FakeEngine())) as c2:
        assert c2.get("/healthz").headers["x-server-instance"] != rs[0].headers["x-server-instance"]
    lines = [r.getMessage() for r in caplog.records]
    failed = [m for m in lines if m.startswith("event=frame_failed")]
    assert failed and f"session={sid[:8]}" in failed[0] and "request_id=req-42" in failed[0]
    req = [m for m in lines if m.startswith("event=request") and "request_id=req-42" in m]
    assert req and "status=500" in req[0] and "route=/v1/sessions/{id}/frames" in req[0]


def test_draining_readyz_503_and_no_new_sessions():
    with TestClient(create_app(ServerConfig(warmup=False), engine=FakeEngine())) as c:
        sid = c.post("/v1/sessions", json={"width": W, "height": H}).json()["id"]
        c.app.state.draining = True  # what the signal handler of svgf serve sets (see test_server_live)
        assert "shutting down" in _err(c.get("/readyz"), 503, "draining")
        _err(c.post("/v1/sessions", json={"width": W, "height": H}), 503, "draining")
        assert c.post(f"/v1/sessions/{sid}/frames", content=frame_bytes(W, H), headers=EXR).status_code == 200


def test_read_limited_timeouts_and_cancellation():
    """The per-chunk and total deadlines give 408 naming the limit and what arrived; a cancellation from
    outside (client gone, shutdown) is not turned into a 408; the chunks come back joined in order."""
    from server.errors import ApiError
    from server.middleware import read_limited

    too_big = ApiError(413, "body_too_large", "too big")

    def chunks(parts, pause_after=None, pause_s=0.0):
        it = iter(range(len(parts)))

        async def receive():
            i = next(it, None)
            if i is None or (pause_after is not None and i >= pause_after):
                await asyncio.sleep(pause_s if i is not None else 3600)
            return {"type": "http.request", "body": parts[i], "more_body": i < len(parts) - 1}

        return receive

    async def scenario():
        got = await read_limited(chunks([b"ab", b"", b"cd"]), 10, too_big, 1.0, 5.0)
        assert got == b"abcd"
        with pytest.raises(ApiError) as e:
            await read_limited(chunks([b"ab", b"cd"], pause_after=1, pause_s=3600), 10, too_big, 0.1, 5.0)
        assert e.value.status == 408 and "no data for 0.1 s" in e.value.detail and "2 bytes" in e.value.detail
        with pytest.raises(ApiError) as e:
            # each wait (0.05 s) fits the 0.5 s per chunk with a wide margin, their sum not the 0.12 s in all
            slow = chunks([b"ab", b"cd", b"ef", b"gh"], pause_after=1, pause_s=0.05)
            await read_limited(slow, 10, too_big, 0.5, 0.12)
        assert e.value.status == 408 and "not complete after 0.12 s" in e.value.detail
        with pytest.raises(ApiError) as e:
            await read_limited(chunks([b"abcdef", b"ghijkl"]), 10, too_big, 1.0, 5.0)
        assert e.value is too_big
        t = asyncio.ensure_future(read_limited(chunks([b"ab"], pause_after=0, pause_s=3600), 10, too_big, 5.0, 5.0))
        await asyncio.sleep(0.05)
        t.cancel()
        with pytest.raises(asyncio.CancelledError):
            await t
        # after a 408 the task is not left cancelled: it goes on awaiting normally
        with pytest.raises(ApiError):
            await read_limited(chunks([b"ab"], pause_after=0, pause_s=3600), 10, too_big, 0.05, 5.0)
        await asyncio.sleep(0.01)
        return True

    assert asyncio.run(scenario())
