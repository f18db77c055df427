"""`Guard`: the ASGI layer in front of every route; what it refuses costs no body read.

In order, for each HTTP request: a request id (the client's ``X-Request-Id`` when it is a short
token, else a new one) and the server instance id go on every response (``X-Request-Id``,
``X-Server-Instance``); on ``/v1`` the bearer token is checked (401 before any byte of the body is
read); a body to any route but the two frame routes is read here, refused from its Content-Length
or while streaming once it passes ``max_json_bytes`` (413), and timed (408), before the route
parses it. Frame bodies are read by their route with `read_limited` (``max_body_bytes``).
One ``key=value`` log line per ``/v1`` request: request id, method, route, session, status, time.
"""

from __future__ import annotations

import asyncio
import contextvars
import hashlib
import hmac
import logging
import re
import secrets
import time

from starlette.requests import ClientDisconnect

from server import errors
from server.errors import ApiError

log = logging.getLogger("svgf.server")

request_id: contextvars.ContextVar[str] = contextvars.ContextVar("svgf_request_id", default="-")
"""The id of the request being handled ("-" outside one); `server.routes._run` carries it into the pool."""

FRAME_ROUTE = re.compile(r"^/v1/(sessions/[^/]+/frames|denoise|preview)/?$")
"""Routes whose (EXR) body the route itself reads, under ``max_body_bytes``."""
_SESSION = re.compile(r"^/v1/sessions/([^/]+)")
_CLIENT_ID = re.compile(r"^[A-Za-z0-9._:-]{1,64}$")


def check_token(authorization: str | None, tokens: tuple[str, ...]) -> str:
    """Digest of the bearer token in an ``Authorization`` header value ("" when `tokens` is empty:
    authentication off); ApiError 401 when it is missing, not a bearer token, or not accepted."""
    if not tokens:
        return ""
    scheme, _, cred = (authorization or "").strip().partition(" ")
    given = cred.strip().encode() if scheme.lower() == "bearer" else b""
    if not given or not any(hmac.compare_digest(given, t.encode()) for t in tokens):
        what = "missing" if not given else "not accepted"
        raise ApiError(401, "unauthorized", f"Authorization: Bearer token {what} (the server requires "
                       "SVGF_API_TOKEN)", {"WWW-Authenticate": "Bearer"})
    return hashlib.sha256(given).hexdigest()


async def read_limited(receive, limit: int, too_big: ApiError, chunk_timeout_s: float,
                       total_timeout_s: float) -> bytes:
    """The whole body from ASGI `receive`: `too_big` once it passes `limit` bytes (never read to its
    end), ApiError 408 when no data came for `chunk_timeout_s` or the body is not complete after
    `total_timeout_s`; ClientDisconnect if the client went away.

    The chunks (uvicorn hands over up to 256 KiB at a time) are joined once at the end, and each wait
    is bounded by one timer that cancels this task, not by a task per chunk (`asyncio.wait_for`):
    receiving an 11 MiB frame costs a few ms less of CPU that way.
    """
    loop = asyncio.get_running_loop()
    task = asyncio.current_task()
    deadline = loop.time() + total_timeout_s
    chunks: list[bytes] = []
    size = 0
    expired: list[bool] = []

    def expire():
        expired.append(True)
        task.cancel()

    while True:
        left = deadline - loop.time()
        wait = min(chunk_timeout_s, left)
        timer = loop.call_later(wait, expire) if wait > 0 else None
        try:
            if timer is None:
                raise asyncio.TimeoutError
            msg = await receive()
        except (asyncio.TimeoutError, asyncio.CancelledError):
            if timer is not None and not expired:
                raise  # cancelled from outside (client gone, shutdown): not a timeout
            if expired and hasattr(task, "uncancel"):
                task.uncancel()  # (3.11+) the cancellation was ours and is handled here
            if wait < chunk_timeout_s:
                detail = (f"body: not complete after {total_timeout_s:g} s (body_timeout_s, SVGF_BODY_TIMEOUT; "
                          f"{size} bytes arrived)")
            else:
                detail = (f"body: no data for {chunk_timeout_s:g} s (body_chunk_timeout_s, SVGF_BODY_CHUNK_TIMEOUT; "
                          f"{size} bytes arrived); send the body without pauses")
            raise ApiError(408, "body_timeout", detail, {"Connection": "close"}) from None
        finally:
            if timer is not None:
                timer.cancel()
        if msg["type"] == "http.disconnect":
            raise ClientDisconnect()
        chunk = msg.get("body", b"")
        if chunk:
            chunks.append(chunk)
            size += len(chunk)
        if size > limit:
            raise too_big
        if not msg.get("more_body", False):
            return chunks[0] if len(chunks) == 1 else b"".join(chunks)


def _replay(body: bytes, receive):
    """An ASGI receive that gives `body` once, then defers to `receive` (disconnect detection)."""
    given = False

    async def replay():
        nonlocal given
        if not given:
            given = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return replay


class Guard:
    """ASGI middleware (outermost: see `server.app`); `state` is the app's state (config, metrics,
    ``instance_id``, ``in_flight``: requests to /v1 in progress)."""

    def __init__(self, app, state):
        self.app = app
        self.state = state

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = {}
        for k, v in scope.get("headers", ()):
            headers.setdefault(k.decode("latin-1").lower(), v.decode("latin-1"))
        given = headers.get("x-request-id", "")
        rid = given if _CLIENT_ID.match(given) else secrets.token_hex(8)
        ctx = request_id.set(rid)
        extra = [(b"x-server-instance", self.state.instance_id.encode()), (b"x-request-id", rid.encode())]
        status = 0

        async def send_with_ids(msg):
            nonlocal status
            if msg["type"] == "http.response.start":
                status = msg["status"]
                msg = {**msg, "headers": [*msg.get("headers", ()), *extra]}
            await send(msg)

        path = scope.get("path", "")
        api = path == "/v1" or path.startswith("/v1/")
        t0 = time.perf_counter()
        if api:
            self.state.in_flight += 1
        try:
            await self._guarded(scope, receive, send_with_ids, headers, path, api)
        finally:
            if api:
                self.state.in_flight -= 1
                m = _SESSION.match(path)
                log.log(logging.INFO if status >= 400 or status == 0 else logging.DEBUG,
                        "event=request request_id=%s method=%s route=%s session=%s status=%s ms=%.1f",
                        rid, scope.get("method", "-"), _SESSION.sub("/v1/sessions/{id}", path),
                        m.group(1)[:8] if m else "-", status or "none", (time.perf_counter() - t0) * 1e3)
            request_id.reset(ctx)

    async def _guarded(self, scope, receive, send, headers, path, api):
        cfg = self.state.config
        try:
            if api:
                owner = check_token(headers.get("authorization"), cfg.tokens)
                scope.setdefault("state", {})["owner"] = owner
            if not FRAME_ROUTE.match(path) and ("content-length" in headers or "transfer-encoding" in headers):
                limit = cfg.max_json_bytes
                too_big = ApiError(413, "body_too_large", f"body: larger than max_json_bytes={limit} "
                                   "(SVGF_MAX_JSON_BYTES)", {"Connection": "close"})
                declared = headers.get("content-length")
                if declared is not None:
                    try:
                        n = int(declared)
                    except ValueError:
                        raise ApiError(400, "bad_request", f"Content-Length: {declared!r} is not an integer",
                                       {"Connection": "close"}) from None
                    if n > limit:
                        raise too_big
                body = await read_limited(receive, limit, too_big, cfg.body_chunk_timeout_s, cfg.body_timeout_s)
                receive = _replay(body, receive)
        except ApiError as exc:
            resp = errors.response(self.state, exc.status, exc.error, exc.detail, exc.headers)
            await resp(scope, receive, send)
            return
        except ClientDisconnect:
            return
        await self.app(scope, receive, send)
