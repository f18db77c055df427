"""`run(config)`: what ``svgf serve`` does: open the device (fail fast on a bad spec), run uvicorn.

Connection limits come from `ServerConfig` (uvicorn's h11 protocol): ``keep_alive_s`` (idle
keep-alive connections closed), ``max_connections`` (uvicorn's ``limit_concurrency``: 503 above),
``max_header_bytes`` (h11's largest incomplete event: 400 above) and ``header_timeout_s`` (a
connection that does not complete a request's headers in time gets 408 and is closed; uvicorn has
no such timer of its own). Body timeouts and sizes are the app's (`server.middleware`).
``heap_retain_mib`` tunes malloc in the server and its worker (`server.heap`).

SIGTERM/SIGINT drain: ``/readyz`` answers 503 ``draining`` at once and new sessions are refused,
while requests in flight (frames waiting their turn included) go on being served until none is
left or ``drain_timeout_s`` passes; then uvicorn stops accepting, finishes what is still running
(10 s more at most) and the lifespan closes the device. A second signal stops at once.
"""

from __future__ import annotations

import json
import logging
import threading
import time

from server.config import ServerConfig
from server.heap import retain_heap

log = logging.getLogger("svgf.server")


def header_timeout_protocol(timeout_s: float):
    """uvicorn's h11 protocol with a deadline on each request's headers: `timeout_s` from the
    connection's opening (first request) or from the first byte of the next request (keep-alive)."""
    import h11
    from uvicorn.protocols.http.h11_impl import H11Protocol

    detail = (f"request headers not complete after {timeout_s:g} s (header_timeout_s, "
              "SVGF_HEADER_TIMEOUT)")
    body = json.dumps({"error": "header_timeout", "detail": detail}).encode()
    answer = (b"HTTP/1.1 408 Request Timeout\r\ncontent-type: application/json\r\nconnection: close\r\n"
              b"content-length: " + str(len(body)).encode() + b"\r\n\r\n" + body)

    class HeaderTimeoutH11Protocol(H11Protocol):
        _header_timer = None

        def connection_made(self, transport):
            super().connection_made(transport)
            self._arm()

        def data_received(self, data: bytes) -> None:
            if self._header_timer is None and self.conn.their_state is h11.IDLE:
                self._arm()  # the next request on a keep-alive connection starts
            super().data_received(data)
            if self.conn.their_state is not h11.IDLE:
                self._disarm()

        def connection_lost(self, exc):
            self._disarm()
            super().connection_lost(exc)

        def _arm(self) -> None:
            self._disarm()
            self._header_timer = self.loop.call_later(timeout_s, self._expired)

        def _disarm(self) -> None:
            if self._header_timer is not None:
                self._header_timer.cancel()
                self._header_timer = None

        def _expired(self) -> None:
            self._header_timer = None
            if self.conn.their_state is h11.IDLE and not self.transport.is_closing():
                self.transport.write(answer)
                self.transport.close()

    return HeaderTimeoutH11Protocol


def uvicorn_config(app, config: ServerConfig, access_log: bool = True):
    """The uvicorn.Config of `app` under `config`'s connection limits."""
    import uvicorn

    return uvicorn.Config(app, host=config.host, port=config.port, log_level=config.log_level.lower(),
                          access_log=access_log, timeout_graceful_shutdown=10,
                          timeout_keep_alive=config.keep_alive_s, limit_concurrency=config.max_connections,
                          h11_max_incomplete_event_size=config.max_header_bytes,
                          http=header_timeout_protocol(config.header_timeout_s))


def draining_server(uv_config, state, drain_timeout_s: float):
    """A uvicorn.Server whose first SIGTERM/SIGINT sets ``state.draining`` and waits (up to
    `drain_timeout_s`) for ``state.in_flight`` to reach 0 before uvicorn's own shutdown."""
    import uvicorn

    class DrainingServer(uvicorn.Server):
        _drain: threading.Thread | None = None

        def handle_exit(self, sig, frame) -> None:
            if self._drain is not None or self.should_exit:  # a second signal: uvicorn's own handling
                super().handle_exit(sig, frame)
                return
            state.draining = True
            log.info("event=draining signal=%d in_flight=%d drain_timeout_s=%g", sig, state.in_flight,
                     drain_timeout_s)
            self._drain = threading.Thread(target=self._wait, args=(sig, frame), name="svgf-drain", daemon=True)
            self._drain.start()

        def _wait(self, sig, frame) -> None:
            deadline = time.monotonic() + drain_timeout_s
            while state.in_flight > 0 and time.monotonic() < deadline and not self.should_exit:
                time.sleep(0.05)
            log.info("event=drained in_flight=%d", state.in_flight)
            if not self.should_exit:
                super().handle_exit(sig, frame)

    return DrainingServer(uv_config)


def run(config: ServerConfig, access_log: bool = True, engine=None) -> None:
    """Serve until SIGTERM/SIGINT. `engine` (tests) replaces the OpenCL engine."""
    from server.app import create_app
    from server.engine import Engine

    if config.log_level.lower() in ("info", "debug", "trace"):
        logging.getLogger("svgf.server").setLevel(logging.INFO)  # start-up line, evictions, device errors
    retain_heap(config.heap_retain_mib)  # before the first request's buffers (server.heap)
    own = engine is None
    if own and config.cluster:  # every session an actor on the cluster (server.cluster)
        from server.cluster import RayEngine

        engine = RayEngine(config.cluster, device=config.device, cpus_per_session=config.cpus_per_session,
                           gpus_per_session=config.gpus_per_session, replay_frames=config.replay_frames,
                           ttl_s=config.session_ttl_s, reorder_wait_s=config.reorder_wait_s,
                           deadline_s=config.frame_deadline_s, warmup=config.warmup)
    elif own and config.isolate:  # the device in a supervised worker process (a crash costs history, not the server)
        from server.worker import WorkerEngine

        engine = WorkerEngine(config.device, threads=config.workers, deadline_s=config.frame_deadline_s,
                              heap_retain_mib=config.heap_retain_mib)
    elif own:
        engine = Engine.open(config.device)  # ValueError/RuntimeError naming the spec and the devices
    if config.host not in ("127.0.0.1", "localhost", "::1"):
        log.warning("binding %s: the service is reachable from other machines (auth %s, no TLS)",
                    config.host, "on" if config.tokens else "OFF")
    app = create_app(config, engine=engine)
    server = draining_server(uvicorn_config(app, config, access_log), app.state, config.drain_timeout_s)
    try:
        server.run()
    finally:
        if own and hasattr(engine, "close"):
            engine.close()
    if not server.started:  # uvicorn logged why (e.g. the port is taken)
        raise SystemExit(3)
