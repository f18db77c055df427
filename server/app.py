"""`create_app(config)`: the FastAPI service (docs/design.md §10-11).

The lifespan opens the OpenCL device once (``Engine``), compiles the kernels in the background
(``/readyz`` says when), starts the idle-session sweeper and the worker pool that decodes,
denoises and encodes frames so the event loop stays free. `server.middleware.Guard` runs in front
of everything (ids on every response, authentication and body limits before any route).

    uvicorn "server.app:create_app" --factory      # or: svgf serve --host 127.0.0.1 --port 8000
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import secrets
from concurrent.futures import ThreadPoolExecutor

from fastapi import FastAPI

from server import errors, ui
from server.config import ServerConfig
from server.engine import Engine
from server.metrics import Metrics
from server.middleware import Guard
from server.routes import router, v1
from server.sessions import SessionStore

log = logging.getLogger("svgf.server")


class _App(FastAPI):
    """FastAPI with `Guard` outside even Starlette's error middleware, so every response, a 500
    included, carries the instance and request ids."""

    def build_middleware_stack(self):
        return Guard(super().build_middleware_stack(), self.state)


def create_app(config: ServerConfig | None = None, *, engine: Engine | None = None) -> FastAPI:
    """The app. `config` defaults to ``ServerConfig.from_env()``; `engine` (tests) replaces the
    OpenCL engine opened at start-up."""
    config = config or ServerConfig.from_env()

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        st = app.state
        st.engine = engine or Engine.open(config.device)  # a bad SVGF_DEVICE fails start-up here
        st.pool = ThreadPoolExecutor(max_workers=config.workers, thread_name_prefix="svgf-worker")
        st.ready = not config.warmup
        st.draining = False
        st.not_ready = "compiling OpenCL kernels" if config.warmup else ""
        loop = asyncio.get_running_loop()
        log.info("event=start instance=%s device=%r max_sessions=%d ttl_s=%g max_size=%dx%d max_body_bytes=%d "
                 "max_json_bytes=%d auth=%s", st.instance_id, st.engine.describe(), config.max_sessions,
                 config.session_ttl_s, config.max_width, config.max_height, config.max_body_bytes,
                 config.max_json_bytes, "on" if config.tokens else "off")

        async def warm():
            try:
                await loop.run_in_executor(st.pool, st.engine.warm_up, config.settings)
                st.ready, st.not_ready = True, ""
            except Exception as exc:  # stay up: /readyz reports it, requests get 503 per frame
                log.exception("event=warmup_failed instance=%s", st.instance_id)
                st.not_ready = f"kernel warm-up failed: {type(exc).__name__}: {exc}"

        async def sweep():
            period = min(max(config.session_ttl_s / 4, 0.05), 30.0)
            while True:
                await asyncio.sleep(period)
                n = st.store.sweep()
                if n:
                    st.metrics.sessions_evicted(n)
                    log.info("event=evicted sessions=%d", n)

        tasks = [asyncio.create_task(sweep())]
        if config.warmup:
            tasks.append(asyncio.create_task(warm()))
        try:
            yield
        finally:
            st.draining = True  # (svgf serve sets it at the signal already, see server.serve)
            for t in tasks:
                t.cancel()
            for t in tasks:
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await t
            st.store.clear()
            st.pool.shutdown(wait=True, cancel_futures=True)

    app = _App(title="SVGF denoise service", version="1", lifespan=lifespan,
                  description="Temporal (SVGF) denoising of 1-spp path-traced sequences, frames as EXR or as "
                              "the raw format application/x-svgf-frame (docs/service-raw-format.md). A session "
                              "per stream holds its history on the OpenCL device. Errors are JSON "
                              '`{"error": kind, "detail": text}`.')
    app.state.config = config
    app.state.instance_id = secrets.token_hex(8)  # X-Server-Instance: a new one tells a client of a restart
    app.state.in_flight = 0  # /v1 requests in progress (Guard)
    app.state.draining = False  # shutting down: /readyz 503, no new sessions
    app.state.denoise_running = 0  # /v1/denoise requests in progress (max_denoise_concurrency)
    app.state.device_error_streak = 0  # consecutive OpenCL failures; /readyz turns 503 at the limit
    app.state.last_device_error = ""
    app.state.metrics = Metrics()
    app.state.store = SessionStore(config.max_sessions, config.session_ttl_s, config.reorder_wait_s)
    errors.install(app)
    app.include_router(router)
    app.include_router(v1)
    ui.install(app)  # /v1/preview and the page at /ui
    return app
