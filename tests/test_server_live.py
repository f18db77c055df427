"""The real uvicorn server (`server.serve.run`: its connection limits, timeouts and drain) on the numpy
stand-in engine, in a subprocess on a loopback port, driven with raw sockets where a client must
misbehave (trickled bodies, unfinished headers, silent connections). Needs no OpenCL."""

from __future__ import annotations

import json
import re
import select
import signal
import socket
import threading
import time
from pathlib import Path

import httpx
import pytest
from test_server_support import frame_bytes, serve_fake

W, H = 16, 12
EXR = {"Content-Type": "image/x-exr"}
LIMITS = {"SVGF_BODY_CHUNK_TIMEOUT": "0.5", "SVGF_BODY_TIMEOUT": "2", "SVGF_HEADER_TIMEOUT": "1",
          "SVGF_KEEP_ALIVE": "1"}


@pytest.fixture(scope="module")
def live():
    with serve_fake(LIMITS) as (url, _proc, _log):
        yield url


def _connect(url: str) -> socket.socket:
    host, port = url.removeprefix("http://").split(":")
    s = socket.create_connection((host, int(port)), timeout=10)
    return s


def _receive(s: socket.socket, limit_s: float, complete=None) -> tuple[bytes, bool]:
    """What the server sends within `limit_s` seconds, until it closes or `complete(received)` holds:
    (the bytes, whether the server closed the connection)."""
    out = b""
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline and not (complete and complete(out)):
        ready, _, _ = select.select([s], [], [], max(0.0, deadline - time.monotonic()))
        if not ready:
            break
        try:
            chunk = s.recv(65536)
        except ConnectionResetError:
            break
        if not chunk:
            return out, True
        out += chunk
    return out, False


def _read_all(s: socket.socket, limit_s: float = 10.0) -> bytes:
    """Everything the server sends until it closes (at most `limit_s` seconds; then what came)."""
    out, closed = _receive(s, limit_s)
    if closed:
        return out
    raise AssertionError(f"the server did not close the connection within {limit_s} s; got {out[:200]!r}")


def _whole_response(raw: bytes) -> bool:
    """A head and as many body bytes as its Content-Length says."""
    head, sep, body = raw.partition(b"\r\n\r\n")
    m = re.search(rb"(?im)^content-length:\s*(\d+)", head) if sep else None
    return m is not None and len(body) >= int(m.group(1))


def _read_response(s: socket.socket, limit_s: float = 10.0) -> bytes:
    """One response, head and body (or what came before the server closed, or within `limit_s`
    seconds). The head and the body may come in separate segments, so one recv() is not enough."""
    return _receive(s, limit_s, _whole_response)[0]


def _json_body(raw: bytes) -> dict:
    return json.loads(raw.split(b"\r\n\r\n", 1)[1])


def _session(url: str) -> str:
    r = httpx.post(url + "/v1/sessions", json={"width": W, "height": H}, timeout=10)
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _frame_head(sid: str, length: int, index: int = 0) -> bytes:
    return (f"POST /v1/sessions/{sid}/frames?frame_index={index} HTTP/1.1\r\nHost: 127.0.0.1\r\n"
            f"Content-Type: image/x-exr\r\nContent-Length: {length}\r\n\r\n").encode()


def test_trickled_body_408_and_the_session_turn_is_passed_on(live):
    """A frame body trickled at ~200 B/s (each pause shorter than the chunk timeout) is cut off by the
    total body timeout with a JSON 408; the session then takes the frame from a normal client."""
    sid = _session(live)
    s = _connect(live)
    s.sendall(_frame_head(sid, 100_000))
    answer = b""
    for _ in range(50):  # 10 s of trickling at most; the server's total body timeout is 2 s
        try:
            s.sendall(b"\0" * 40)
        except (BrokenPipeError, ConnectionResetError):
            break
        ready, _, _ = select.select([s], [], [], 0.2)
        if ready:
            answer = _read_response(s)
            break
    s.close()
    assert answer.startswith(b"HTTP/1.1 408"), answer[:200]
    body = _json_body(answer)
    assert body["error"] == "body_timeout" and "SVGF_BODY_TIMEOUT" in body["detail"]
    r = httpx.post(f"{live}/v1/sessions/{sid}/frames", params={"frame_index": 0}, content=frame_bytes(W, H),
                   headers=EXR, timeout=20)
    assert r.status_code == 200, r.text


def test_stalled_body_408_after_the_chunk_timeout(live):
    for path in ("/v1/sessions/{sid}/frames", "/v1/sessions"):  # a frame body and a JSON body
        sid = _session(live)
        s = _connect(live)
        head = _frame_head(sid, 100_000) if "frames" in path else (
            b"POST /v1/sessions HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 500\r\n\r\n")
        s.sendall(head + b'{"width"')
        raw = _read_all(s)
        s.close()
        assert raw.startswith(b"HTTP/1.1 408"), raw[:200]
        body = _json_body(raw)
        assert body["error"] == "body_timeout" and "SVGF_BODY_CHUNK_TIMEOUT" in body["detail"], body


def test_unfinished_headers_and_silent_connections_are_closed(live):
    """Half-open connections (nothing sent, or headers never finished) are closed after the header
    timeout instead of staying open; the server keeps answering."""
    silent = [_connect(live) for _ in range(40)]
    partial = _connect(live)
    partial.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ")
    raw = _read_all(partial)
    assert raw.startswith(b"HTTP/1.1 408"), raw[:200]
    assert _json_body(raw)["error"] == "header_timeout" and "SVGF_HEADER_TIMEOUT" in raw.decode()
    for s in silent:
        _read_all(s)  # closed by the server (raises if still open after 10 s)
        s.close()
    partial.close()
    # an ordinary keep-alive client is not affected: two requests on one connection
    with httpx.Client(base_url=live, timeout=10) as c:
        assert c.get("/healthz").status_code == 200 and c.get("/healthz").status_code == 200


def test_sigterm_drains_readyz_503_while_the_frame_in_flight_finishes(tmp_path: Path):
    gate = tmp_path / "gate"
    gate.mkdir()
    with serve_fake({"SVGF_TEST_GATE": str(gate), "SVGF_DRAIN_TIMEOUT": "20"}) as (url, proc, log):
        sid = _session(url)
        result: dict = {}

        def post():
            result["r"] = httpx.post(f"{url}/v1/sessions/{sid}/frames", content=frame_bytes(W, H), headers=EXR,
                                     timeout=60)

        t = threading.Thread(target=post)
        t.start()
        for _ in range(400):  # the frame is in the denoiser
            if (gate / "entered").exists():
                break
            time.sleep(0.05)
        assert (gate / "entered").exists()
        proc.send_signal(signal.SIGTERM)
        ready = None
        for _ in range(100):  # once the signal is handled /readyz says so; the socket stays open
            ready = httpx.get(url + "/readyz", timeout=10)
            if ready.status_code == 503:
                break
            time.sleep(0.05)
        assert ready.status_code == 503 and ready.json()["error"] == "draining", ready.text
        new = httpx.post(url + "/v1/sessions", json={"width": W, "height": H}, timeout=10)
        assert new.status_code == 503 and new.json()["error"] == "draining"
        assert proc.poll() is None
        (gate / "release").touch()
        t.join(60)
        assert result["r"].status_code == 200, result["r"].text
        proc.wait(30)
        log.seek(0)
        text = log.read()
        assert "event=draining" in text and "event=drained in_flight=0" in text, text[-2000:]
