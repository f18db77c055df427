"""The endpoints: ``/healthz``, ``/readyz``, ``/metrics`` and the ``/v1`` API.

Authentication and the JSON body limit are checked before a route runs (`server.middleware.Guard`).
Frame bodies are read chunk by chunk, timed (408) and refused (413) as soon as they pass
``max_body_bytes``; decoding, denoising and encoding run in the worker pool; a session's requests
run one at a time in frame_index order (`server.sessions.Turns`), decoding overlapping the previous
frame. A lost worker process (`server.engine.WorkerLost`) is a 503 with Retry-After that resets the
session's history (``X-History-Reset: true``).
"""

from __future__ import annotations

import asyncio
import contextlib
import contextvars
import errno
import functools
import importlib.util
import json
import logging
import math
import time

import numpy as np
from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.responses import PlainTextResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from denoiser.io import COMPRESSIONS
from denoiser.pipeline import AOVS, denoises_half, read_aovs
from denoiser.settings import DenoiserSettings
from server import rawframe
from server.codec import (
    ENCODINGS,
    EXR_TYPE,
    EXR_TYPES,
    FRAME_TYPES,
    RAW_TYPE,
    body_format,
    decode_frame,
    decode_raw,
    encode_image,
    gzip_bytes,
    inflate,
    response_encoding,
    response_format,
)
from server.engine import WorkerLost, dummy_frame, is_device_error
from server.errors import ApiError
from server.middleware import check_token, read_limited, request_id
from server.preview import PNG_TYPE, VIEWS, preview_png
from server.schemas import DeviceOut, ErrorOut, HealthOut, ReadyOut, SessionCreate, SessionOut
from server.sessions import Session

log = logging.getLogger("svgf.server")

COMPRESSION_DOC = ("EXR compression of the response: zip, none, rle, zips, piz, dwaa (default: the server's "
                   "SVGF_OUTPUT_COMPRESSION, zip). none is ~15x cheaper to write at 640x360.")
_BINARY = {"schema": {"type": "string", "format": "binary"}}
EXR_BODY = {"requestBody": {"required": True, "description": "One frame as an EXR file: canonical layout "
                            "(R G B, N.X/Y/Z, Z, optional albedo.*, motion.X/Y, id, ...) or Blender Cycles "
                            "multilayer.", "content": {t: _BINARY for t in EXR_TYPES}}}
FRAME_BODY = {"requestBody": {"required": True, "description": "One frame: an EXR file (canonical layout: "
                              "R G B, N.X/Y/Z, Z, optional albedo.*, motion.X/Y, id, ...; or Blender Cycles "
                              f"multilayer), or the raw format ({RAW_TYPE}: a JSON header and planar half/float32/"
                              "uint32 arrays color, normal, depth, optional albedo, position, motion, object_id, "
                              "emission; see docs/service-raw-format.md). application/octet-stream is read as "
                              "raw when it starts with the raw magic SVGF, else as EXR. Content-Encoding: gzip "
                              "is accepted (inflated under max_body_bytes).",
                              "content": {t: _BINARY for t in FRAME_TYPES}}}
EXR_OUT = {"description": "The denoised frame, in the type Accept prefers (EXR when it names none of these): "
           "EXR with R G B (half unless float=true) and the requested AOVs as <name>.Y (compression=); "
           f"{RAW_TYPE}, the raw format with planes color (3 channels) and the requested AOVs (1 channel), "
           "half unless float=true; or image/png (also with preview=png), a PNG preview of its colour "
           "(8-bit sRGB, at exposure, through view). Content-Encoding: gzip with encoding=gzip, or when "
           "Accept-Encoding refuses identity.",
           "headers": {"Content-Encoding": {"description": "gzip when chosen (encoding=gzip), else absent.",
                                            "schema": {"type": "string"}}},
           "content": {EXR_TYPE: _BINARY, RAW_TYPE: _BINARY, PNG_TYPE: _BINARY}}
PREVIEW_DOC = "png: answer a PNG preview of the denoised colour instead of the EXR (as Accept: image/png)."


# the output options both frame routes take (one definition each)
_FLOAT_Q = Query(False, alias="float", description="Write float32 instead of half.")
_AOV_Q = Query(None, description=f"Extra outputs, comma-separated: {', '.join(AOVS)}.")
_COMPRESSION_Q = Query(None, description=COMPRESSION_DOC)
_PREVIEW_Q = Query(None, pattern="^png$", description=PREVIEW_DOC)
_ENCODING_Q = Query(None, description=f"Content-Encoding of the response: {' or '.join(ENCODINGS)}. Default: "
                    "identity, unless Accept-Encoding refuses it (identity;q=0) and accepts gzip (a mere offer of "
                    "gzip keeps identity). gzip costs ~8-13 ms of CPU a 640x360 frame: for slow links.")
_EXPOSURE_Q = Query(1.0, gt=0, le=1e6, description="PNG previews: multiplies the colour first.")
_VIEW_Q = Query("srgb", description="PNG previews: srgb (Reinhard, then sRGB) or clip (sRGB, clipped).")


def _err(*codes: int) -> dict:
    return {c: {"model": ErrorOut} for c in codes}


router = APIRouter()
v1 = APIRouter(prefix="/v1", responses=_err(401, 422))
_bearer = HTTPBearer(auto_error=False, description="SVGF_API_TOKEN, when the server sets one.")


# --- helpers --------------------------------------------------------------------------------------
async def owner(request: Request, creds: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> str:
    """Digest of the caller's token ("" when authentication is off); 401 if it is missing or wrong.
    `Guard` has checked it already, before the body was read; this declares it in the OpenAPI schema."""
    checked = getattr(request.state, "owner", None)
    if checked is not None:
        return checked
    return check_token(request.headers.get("authorization"), request.app.state.config.tokens)


def _submit(request: Request, fn, *args) -> asyncio.Future:
    """`fn(*args)` in the worker pool, with this request's context (its id in log lines)."""
    ctx = contextvars.copy_context()
    return asyncio.get_running_loop().run_in_executor(request.app.state.pool, functools.partial(ctx.run, fn, *args))


async def _run(request: Request, fn, *args):
    return await _submit(request, fn, *args)


async def _in_order(request: Request, s: Session, work, prepare=None, index=None, barrier=True):
    """Run ``work(await prepare())`` in the pool when it is this request's turn in `s` (`Turns`).

    `prepare` (reading and decoding the body) runs at once, overlapping earlier requests of the
    session. A request that fails or is abandoned (client gone) still passes its turn on, and only
    once its worker, if started, is done: frames of one session never run concurrently.
    """
    turn = s.turns.enter(index, barrier)
    s.busy += 1
    started = False

    def finish(_=None):
        s.busy -= 1
        s.touch()
        s.turns.leave()

    try:
        arg = await prepare() if prepare is not None else None
        if not turn.done():
            await asyncio.wait([turn])  # (unlike `await turn`, a cancellation here leaves it alone)
        fut = _submit(request, work, arg)
        started = True

        def done(f):
            if not f.cancelled():
                f.exception()  # retrieved: no "never retrieved" warning when the client went away
            finish()

        fut.add_done_callback(done)
        return await asyncio.shield(fut)
    finally:
        if not started:
            if turn.done():
                finish()
            else:
                turn.add_done_callback(finish)  # pass the turn on as soon as it comes


async def read_body(request: Request, limit: int, types: tuple[str, ...] = EXR_TYPES,
                    encodings: tuple[str, ...] = ("identity",)) -> bytes:
    """The body, refused with 413 once it passes `limit` bytes (Content-Length first, then while
    streaming: an oversized body is never read to its end), 408 when it pauses longer than
    ``body_chunk_timeout_s`` or takes longer than ``body_timeout_s`` in all; 415 for a Content-Type
    not in `types` or a Content-Encoding not in `encodings` (a gzip body is returned as it came:
    `inflate` it in the pool)."""
    ctype = request.headers.get("content-type")
    if ctype is not None and ctype.split(";")[0].strip().lower() not in types:
        what = "the frame" if RAW_TYPE in types else "the EXR"
        raise ApiError(415, "unsupported_media_type", f"Content-Type: {ctype!r}; send {what} as one of "
                       f"{', '.join(types)}")
    cenc = (request.headers.get("content-encoding") or "identity").strip().lower()
    if cenc not in encodings:
        raise ApiError(415, "unsupported_media_type", f"Content-Encoding: {cenc!r}; send the body as "
                       f"{' or '.join(encodings)}")
    too_big = ApiError(413, "body_too_large", f"body: larger than max_body_bytes={limit} "
                       "(SVGF_MAX_BODY_BYTES)", {"Connection": "close"})
    declared = request.headers.get("content-length")
    if declared is not None:
        try:
            if int(declared) > limit:
                raise too_big
        except ValueError as exc:
            raise ApiError(400, "bad_request", f"Content-Length: {declared!r} is not an integer") from exc
    cfg = request.app.state.config
    buf = await read_limited(request.receive, limit, too_big, cfg.body_chunk_timeout_s, cfg.body_timeout_s)
    if not buf:
        raw = ctype is not None and ctype.split(";")[0].strip().lower() == RAW_TYPE
        raise ApiError(400, "empty_body", f"body: empty; send one {'raw' if raw else 'EXR'} frame")
    return buf


def _parse_aov(aov: str | None) -> tuple[str, ...]:
    names = tuple(dict.fromkeys(a.strip() for a in (aov or "").split(",") if a.strip()))
    bad = [a for a in names if a not in AOVS]
    if bad:
        raise ApiError(422, "validation_error",
                       f"aov: {', '.join(map(repr, bad))} not one of {', '.join(AOVS)}")
    return names


def _compression(name: str | None, cfg) -> str:
    name = cfg.output_compression if name is None else name
    if name not in COMPRESSIONS:
        raise ApiError(422, "validation_error", f"compression: {name!r} not one of {', '.join(COMPRESSIONS)}")
    return name


def _settings(cfg, changes: dict, where: str) -> DenoiserSettings:
    """The server's default settings with `changes`; 422 for a bad field, and for a build constant
    (sigma_normal) outside the allowed set: each distinct value compiles and keeps its own kernels."""
    try:
        s = cfg.settings.replace(**changes)
    except ValueError as exc:
        raise ApiError(422, "invalid_settings", f"{where}.{exc}") from exc
    choices = cfg.sigma_normal_choices
    if s.sigma_normal not in choices:
        raise ApiError(422, "invalid_settings", f"{where}.sigma_normal: {s.sigma_normal} is not one of this "
                       f"server's {', '.join(map(str, choices))} (allowed_sigma_normal, SVGF_ALLOWED_SIGMA_NORMAL; "
                       "each value compiles its own kernels)")
    return s


def _session_out(s: Session, ttl: float) -> SessionOut:
    return SessionOut(id=s.id, width=s.width, height=s.height, frames=s.frames, last_index=s.last_index,
                      next_index=0 if s.last_index is None else s.last_index + 1, resets=s.resets,
                      device_errors=s.device_errors, memory_bytes=s.memory_bytes(),
                      idle_s=round(time.monotonic() - s.last_used, 3), ttl_s=ttl, created=s.created,
                      settings=s.settings.to_dict(), preset=s.preset)


def _denoise_error(exc: Exception, what: str, state=None) -> ApiError:
    if isinstance(exc, ApiError):  # already an answer (a cluster session that ended: 404)
        return exc
    if isinstance(exc, WorkerLost) and exc.history_kept:
        return ApiError(503, "session_restarting", f"while {what}: {exc}",
                        {"Retry-After": str(max(1, math.ceil(exc.retry_after_s)))})
    if isinstance(exc, WorkerLost):
        return ApiError(503, "worker_lost", f"the worker process that runs OpenCL was lost while {what} ({exc}); "
                        "it restarts: retry after Retry-After seconds",
                        {"Retry-After": str(max(1, math.ceil(exc.retry_after_s)))})
    if is_device_error(exc):
        if state is not None:
            state.device_error_streak += 1
            state.last_device_error = f"{what}: {exc}"
        return ApiError(503, "device_error", f"OpenCL error while {what}: {exc}", {"Retry-After": "1"})
    if isinstance(exc, OSError) and exc.errno == errno.ENOSPC:  # the worker's shared memory is full
        return ApiError(503, "out_of_shared_memory", f"while {what}: {exc.strerror}", {"Retry-After": "10"})
    return ApiError(500, "internal_error", f"{type(exc).__name__} while {what}: {exc}")


def _outputs(den, out: np.ndarray, aovs: tuple[str, ...]) -> tuple[dict, float]:
    """The requested debug outputs and the mean history length (X-History-Mean) of `den`'s last frame."""
    extra = read_aovs(den, tuple(dict.fromkeys(("history", *aovs))))
    hist = extra["history"] if "history" in aovs else extra.pop("history")
    return extra, float(hist.mean()) if hist.size else 0.0


def _denoise(den, frame, output: _Output):
    """`den.denoise(frame)`, in half where the answer is half EXR or raw and the denoiser converts it
    (in this process: `Denoiser` on its device); else float32."""
    if output.half and output.kind in ("exr", "raw") and denoises_half(den):
        return den.denoise(frame, half=True)
    return den.denoise(frame)


class _Output:
    """What a frame request asked to get back: `kind` exr | raw | png, half or float, the EXR compression,
    the PNG preview's (exposure, view), the Content-Encoding."""

    def __init__(self, request: Request, cfg, as_float: bool, compression: str | None, preview: str | None,
                 exposure: float, view: str, encoding: str | None):
        if view not in VIEWS:
            raise ApiError(422, "validation_error", f"view: {view!r} not one of {', '.join(VIEWS)}")
        self.compression = _compression(compression, cfg)
        accept = request.headers.get("accept")
        self.kind = response_format(accept, preview == "png")
        self.png = (exposure, view)
        self.half = not as_float
        self.encoding = response_encoding(encoding, request.headers.get("accept-encoding"))
        self.media_type = {"exr": EXR_TYPE, "raw": RAW_TYPE, "png": PNG_TYPE}[self.kind]

    def encode(self, out, extra, enc: dict) -> bytes:
        """The answer's body (in the pool): EXR, raw or a PNG preview of `out`, gzipped if asked."""
        if self.kind == "png":
            body = preview_png(out, *self.png)
        elif self.kind == "raw":
            body = rawframe.encode_image(out, extra, half=self.half, stats=enc, buffer=True)
        else:
            body = encode_image(out, extra, half=self.half, compression=self.compression, stats=enc)
        return gzip_bytes(body) if self.encoding == "gzip" else body


def _decode(request: Request, data: bytes, index: int, cfg, expect=None):
    """The Frame of a frame request's body (in the pool): inflated if gzip, EXR or raw by its type."""
    if (request.headers.get("content-encoding") or "").strip().lower() == "gzip":
        data = inflate(data, cfg.max_body_bytes)
    decode = decode_raw if body_format(request.headers.get("content-type"), data) == "raw" else decode_frame
    return decode(data, index, max_size=(cfg.max_width, cfg.max_height), expect=expect,
                  max_decoded_bytes=cfg.max_decoded_bytes or None)


def _frame_response(body: bytes, idx: int, t0: float, t_denoise: float, hist_mean: float, enc: dict,
                    output: _Output) -> Response:
    """The answer; ``X-Clamped-Values``: output values outside the half range written as ±65504 (NaN as 0;
    from a colour the device rounded to half, those that rounded past ±65504: not the few just above it)."""
    headers = {"X-Frame-Index": str(idx), "X-Elapsed-Ms": f"{(time.perf_counter() - t0) * 1e3:.2f}",
               "X-Denoise-Ms": f"{t_denoise * 1e3:.2f}", "X-History-Mean": f"{hist_mean:.3f}",
               "X-Clamped-Values": str(int(enc.get("clamped", 0))), "Vary": "Accept, Accept-Encoding"}
    if output.encoding == "gzip":
        headers["Content-Encoding"] = "gzip"
    return Response(body, media_type=output.media_type, headers=headers)


# --- service endpoints ----------------------------------------------------------------------------
@router.get("/healthz", response_model=HealthOut, tags=["service"])
async def healthz() -> HealthOut:
    """Liveness: the process answers."""
    return HealthOut(status="ok")


@router.get("/readyz", response_model=ReadyOut, responses=_err(503), tags=["service"])
async def readyz(request: Request):
    """Readiness: device open and kernels compiled (503 with the reason until then)."""
    st = request.app.state
    if st.draining:
        raise ApiError(503, "draining", "shutting down: requests in flight finish, new ones belong elsewhere",
                       {"Retry-After": "1"})
    if not getattr(st, "ready", False):
        raise ApiError(503, "not_ready", getattr(st, "not_ready", "") or "starting", {"Retry-After": "1"})
    worker_ok, why = st.engine.status() if hasattr(st.engine, "status") else (True, "")
    if not worker_ok:
        raise ApiError(503, "worker_restarting", why, {"Retry-After": "1"})
    if st.device_error_streak >= st.config.unready_after_errors:
        raise ApiError(503, "device_failing", f"{st.device_error_streak} consecutive OpenCL errors "
                       f"(unready_after_errors={st.config.unready_after_errors}, SVGF_UNREADY_AFTER_ERRORS); "
                       f"last: {st.last_device_error}; restart the service")
    return ReadyOut(status="ready", device=st.engine.describe(), sessions=len(st.store))


@router.get("/metrics", response_class=PlainTextResponse, tags=["service"])
async def metrics(request: Request) -> PlainTextResponse:
    """Prometheus text format: frames, latency histogram, sessions, errors by kind."""
    st = request.app.state
    text = st.metrics.render(len(st.store), st.store.device_bytes(), st.in_flight)
    return PlainTextResponse(text, media_type="text/plain; version=0.0.4; charset=utf-8")


# --- /v1 ------------------------------------------------------------------------------------------
@v1.get("/devices", response_model=list[DeviceOut], tags=["service"])
async def devices(request: Request, _owner: str = Depends(owner)) -> list[DeviceOut]:
    """Every OpenCL device; `selected` marks the one this server uses."""
    from denoiser.device import list_devices

    info = getattr(getattr(request.app.state.engine, "device", None), "info", None)
    rows = await _run(request, list_devices)
    return [DeviceOut(spec=r.spec, platform=r.platform, name=r.name, kind=r.kind, version=r.version,
                      compute_units=r.compute_units, global_mem_bytes=r.global_mem_bytes,
                      selected=info is not None and r.spec == info.spec) for r in rows]


@v1.post("/sessions", status_code=201, response_model=SessionOut, responses=_err(408, 413, 429, 503), tags=["sessions"])
async def create_session(body: SessionCreate, request: Request, response: Response,
                         who: str = Depends(owner)) -> SessionOut:
    """Start a temporal session (one stream): its history lives on the device until DELETE or TTL.

    With warm-up on (SVGF_WARMUP) the new denoiser runs one dummy frame first, so the device's
    first launch at this size (slow on PoCL CPU devices) happens here, not on frame 0.
    """
    st = request.app.state
    cfg = st.config
    if st.draining:
        raise ApiError(503, "draining", "shutting down: create the session on another instance",
                       {"Retry-After": "1"})
    for name, v, lim in (("width", body.width, cfg.max_width), ("height", body.height, cfg.max_height)):
        if v > lim:
            raise ApiError(422, "limit_exceeded", f"{name}: {v} exceeds the server's max_{name}={lim} "
                           f"(SVGF_MAX_{name.upper()})")
    changes = body.settings.model_dump(exclude_none=True) if body.settings is not None else {}
    settings = _settings(cfg, changes, "settings")
    if body.preset == "quality" and importlib.util.find_spec("pyoidn") is None:
        raise ApiError(422, "preset_unavailable", "preset: quality needs Intel OIDN (pyoidn) on the server, which "
                       "is not installed (pip install 'svgf-denoiser[quality]'); use preset realtime")
    st.store.reserve()

    def build():
        if hasattr(st.engine, "session_denoiser"):  # a cluster: the session is an actor that owns it all
            return st.engine.session_denoiser(who, body.width, body.height, settings, preset=body.preset)
        den = st.engine.denoiser(body.width, body.height, settings, preset=body.preset)
        if cfg.warmup:  # first launch at a new size is slow on PoCL (kernels specialise): not on frame 0
            den.denoise(dummy_frame(body.width, body.height))
            den.reset()
        return den

    try:
        den = await _run(request, build)
    except Exception as exc:
        raise _denoise_error(exc, f"allocating a {body.width}x{body.height} session", st) from exc
    finally:
        st.store.release()
    s = st.store.add(who, body.width, body.height, settings, den, body.preset, sid=getattr(den, "session_id", None))
    st.metrics.session_created()
    response.headers["Location"] = f"/v1/sessions/{s.id}"
    return _session_out(s, cfg.session_ttl_s)


async def _session(request: Request, session_id: str, who: str) -> Session:
    """The session `session_id` of the caller: this front end's, or (on a cluster) one that another front
    end made, looked up by its actor's name (404 exactly as for an unknown id otherwise)."""
    st = request.app.state
    try:
        return st.store.get(session_id, who)
    except ApiError as exc:
        attach = getattr(st.engine, "attach", None)
        if attach is None or exc.status != 404:
            raise
        try:
            found = await _run(request, attach, session_id, who)
        except WorkerLost as lost:  # its actor is restarting: retry
            raise _denoise_error(lost, "looking the session up", st) from lost
        if found is None:
            raise
        info, den = found
        return st.store.adopt(session_id, who, info, den)


def _is_actor(s: Session) -> bool:
    """A session whose state lives in a cluster actor (server.cluster)."""
    return s.actor


@v1.get("/sessions/{session_id}", response_model=SessionOut, responses=_err(404), tags=["sessions"])
async def get_session(session_id: str, request: Request, who: str = Depends(owner)) -> SessionOut:
    """Frames, last index, device memory and settings of a session."""
    st = request.app.state
    s = await _session(request, session_id, who)
    if _is_actor(s):  # frames may have come through other front ends
        try:
            s.sync(await _run(request, s.denoiser.refresh))
        except Exception as exc:
            raise _denoise_error(exc, "reading the session", st) from exc
    return _session_out(s, st.config.session_ttl_s)


@v1.delete("/sessions/{session_id}", status_code=204, responses=_err(404), tags=["sessions"])
async def delete_session(session_id: str, request: Request, who: str = Depends(owner)) -> Response:
    """End a session and free its device memory (a frame in flight finishes first; on a cluster the
    session's actor ends at once and a frame in flight gets 404)."""
    st = request.app.state
    s = await _session(request, session_id, who)
    st.store.remove(s)
    if _is_actor(s):  # ends the actor, for every front end
        await _run(request, s.denoiser.close)
    return Response(status_code=204)


@v1.post("/sessions/{session_id}/reset", response_model=SessionOut, responses=_err(404, 503),
         tags=["sessions"])
async def reset_session(session_id: str, request: Request, who: str = Depends(owner)) -> SessionOut:
    """Drop the history (a cut): the next frame may have any frame_index."""
    st = request.app.state
    s = await _session(request, session_id, who)

    def work(_):
        _check_open(s)
        _reset(s)
        s.cut()

    await _in_order(request, s, work)
    return _session_out(s, st.config.session_ttl_s)


def _check_open(s: Session) -> None:
    if s.closed:
        raise ApiError(404, "session_not_found", f"session {s.id!r}: deleted or evicted")


def _reset(s: Session) -> None:
    """Drop `s`'s history; if the denoiser cannot even reset, a new one is made on the next frame."""
    s.resets += 1
    s.last_index = None
    if s.actor:  # the actor's denoiser is the session: never replaced (errors are the request's)
        s.denoiser.reset()
        return
    try:
        if s.denoiser is not None:
            s.denoiser.reset()
    except Exception:
        s.denoiser = None


@v1.post("/sessions/{session_id}/frames", response_class=Response, openapi_extra=FRAME_BODY,
         responses={200: EXR_OUT, **_err(400, 404, 406, 408, 409, 413, 415, 429, 503)}, tags=["sessions"])
async def post_frame(
    session_id: str, request: Request, who: str = Depends(owner),
    frame_index: int | None = Query(None, ge=0, le=2**53, description="Must exceed the last frame's "
                                    "index (409 otherwise). Default: last + 1. A frame ahead of the next "
                                    "expected index (0 for a new session) waits up to reorder_wait_s "
                                    "(SVGF_REORDER_WAIT) for the frames before it."),
    reset: bool = Query(False, description="Drop the history first (a cut); any frame_index is accepted."),
    as_float: bool = _FLOAT_Q, aov: str | None = _AOV_Q, compression: str | None = _COMPRESSION_Q,
    preview: str | None = _PREVIEW_Q, exposure: float = _EXPOSURE_Q, view: str = _VIEW_Q,
    encoding: str | None = _ENCODING_Q,
) -> Response:
    """Denoise the next frame of a session: EXR or raw in, the denoised frame out (EXR unless Accept asks
    for application/x-svgf-frame, or image/png for a preview).

    Headers: ``X-Frame-Index``; ``X-Elapsed-Ms`` (server time after the body arrived: decode, wait for
    the session's previous frame, denoise, encode); ``X-Denoise-Ms`` (the denoiser alone);
    ``X-History-Mean`` (mean history length in frames: 1 after a reset or cut). After a 503 or 500 the
    session's history is reset (as by /reset; the response has ``X-History-Reset: true``) and the frame
    may be resent. A frame that failed is not waited for: frames already sent after it run without it.
    """
    st = request.app.state
    cfg = st.config
    s = await _session(request, session_id, who)
    aovs = _parse_aov(aov)
    output = _Output(request, cfg, as_float, compression, preview, exposure, view, encoding)
    if s.busy >= cfg.max_queued_frames:
        raise ApiError(429, "too_many_queued", f"session {s.id[:8]}…: {s.busy} requests already in flight "
                       f"(max_queued_frames={cfg.max_queued_frames}, SVGF_MAX_QUEUED_FRAMES); wait for an answer "
                       "before sending more", {"Retry-After": "1"})
    t0 = 0.0

    async def prepare():  # overlaps the session's previous frame
        nonlocal t0
        try:
            data = await read_body(request, cfg.max_body_bytes, FRAME_TYPES, ENCODINGS)
            t0 = time.perf_counter()
            label = frame_index if frame_index is not None else 0
            return await _run(request, _decode, request, data, label, cfg, (s.width, s.height))
        except BaseException:  # (client gone included) frames after it must not wait for it
            if frame_index is not None:
                s.give_up(frame_index)
            raise

    def work(frame):
        _check_open(s)
        if reset:
            _reset(s)
        idx = frame_index if frame_index is not None else (0 if s.last_index is None else s.last_index + 1)
        if not s.actor and s.last_index is not None and idx <= s.last_index:  # (an actor judges it itself)
            raise ApiError(409, "frame_out_of_order", f"frame_index: {idx} is not after this session's "
                           f"last frame {s.last_index}; send >= {s.last_index + 1}, or reset=true "
                           "for a new sequence")
        t1 = time.perf_counter()
        recovery = None
        try:
            if s.denoiser is None:
                s.denoiser = st.engine.denoiser(s.width, s.height, s.settings, preset=s.preset)
            if _is_actor(s):  # the actor orders frames by index, across front ends
                out = s.denoiser.denoise(frame, index=idx, aovs=aovs)
                recovery, s.denoiser.recovery = s.denoiser.recovery, None
            else:
                out = _denoise(s.denoiser, frame, output)
            extra, hist_mean = _outputs(s.denoiser, out, aovs)
        except ApiError as exc:  # the session's actor refused it (409: another front end ran a later frame)
            s.give_up(idx)
            if exc.status == 404 and s.actor:  # its actor has ended (deleted elsewhere, or its TTL)
                st.store.remove(s)
            raise exc
        except Exception as exc:
            if s.actor and s.closed:  # deleted while this frame ran (DELETE ends the actor at once)
                raise ApiError(404, "session_not_found", f"session {s.id!r}: deleted") from exc
            if isinstance(exc, WorkerLost) and exc.history_kept:  # the actor restarts; the session stays
                err = _denoise_error(exc, f"denoising frame {idx}", st)
                log.warning("event=frame_failed request_id=%s session=%s frame_index=%d error=%s history=kept "
                            "detail=%r", request_id.get(), s.id[:8], idx, err.error, str(exc))
                s.give_up(idx)
                raise err from exc
            if s.actor:  # an OpenCL error on the actor's node, a failed AOV read: its history is reset too
                s.device_errors += is_device_error(exc)
                with contextlib.suppress(Exception):
                    _reset(s)
            elif isinstance(exc, WorkerLost):  # its history died with the worker: a new denoiser next frame
                s.denoiser = None
                s.resets += 1
                s.last_index = None
            else:
                s.device_errors += is_device_error(exc)
                _reset(s)
            err = _denoise_error(exc, f"denoising frame {idx}", st)
            log.warning("event=frame_failed request_id=%s session=%s frame_index=%d error=%s exception=%s "
                        "history=reset detail=%r", request_id.get(), s.id[:8], idx, err.error,
                        type(exc).__name__, str(exc))
            err.detail += ("; this session's history was reset (as by /reset): resend the frame (with reset=true "
                           "if a later frame of this session has run since)")
            err.headers["X-History-Reset"] = "true"
            s.give_up(idx)  # (before the turn passes on) frames already queued behind it go on
            raise err from exc
        t_den = time.perf_counter() - t1
        st.device_error_streak = 0
        s.last_index = idx
        s.ran(idx)
        s.frames += 1
        return out, extra, idx, t_den, hist_mean, recovery

    out, extra, idx, t_den, hist_mean, recovery = await _in_order(request, s, work, prepare, index=frame_index,
                                                                  barrier=reset or frame_index is None)
    # encoding runs after the session's turn is passed on: it overlaps the next frame's denoising
    enc: dict = {}
    body = await _run(request, output.encode, out, extra, enc)
    resp = _frame_response(body, idx, t0, t_den, hist_mean, enc, output)
    if recovery is not None:  # the session's actor had restarted: its history was rebuilt by a replay
        resp.headers["X-History-Replayed"] = str(recovery["replayed"])
        if not recovery["complete"]:
            resp.headers["X-History-Reset"] = "true"
    st.metrics.frame("session", time.perf_counter() - t0)
    return resp


@v1.post("/denoise", response_class=Response, openapi_extra=FRAME_BODY,
         responses={200: EXR_OUT, **_err(400, 406, 408, 413, 415, 429, 503)}, tags=["stateless"])
async def denoise_one(
    request: Request, who: str = Depends(owner),
    settings: str | None = Query(None, description="JSON object of DenoiserSettings fields to override."),
    as_float: bool = _FLOAT_Q, aov: str | None = _AOV_Q, compression: str | None = _COMPRESSION_Q,
    preview: str | None = _PREVIEW_Q, exposure: float = _EXPOSURE_Q, view: str = _VIEW_Q,
    encoding: str | None = _ENCODING_Q,
) -> Response:
    """One frame without a session: spatial filtering only (no history). EXR or raw in; out as Accept
    prefers (EXR, application/x-svgf-frame, or image/png for a preview)."""
    st = request.app.state
    cfg = st.config
    aovs = _parse_aov(aov)
    output = _Output(request, cfg, as_float, compression, preview, exposure, view, encoding)
    changes: dict = {}
    if settings:
        try:
            changes = json.loads(settings)
        except ValueError as exc:
            raise ApiError(422, "invalid_settings", f"settings: not JSON ({exc})") from exc
        if not isinstance(changes, dict):
            raise ApiError(422, "invalid_settings",
                           "settings: expected a JSON object of DenoiserSettings fields")
    changes.update(temporal=False, spatial=True)
    s_eff = _settings(cfg, changes, "settings")
    if st.denoise_running >= cfg.max_denoise_concurrency:
        raise ApiError(429, "too_many_requests", f"/v1/denoise: {st.denoise_running} requests in progress "
                       f"(max_denoise_concurrency={cfg.max_denoise_concurrency}, SVGF_MAX_DENOISE_CONCURRENCY); "
                       "retry after Retry-After seconds, or use a session", {"Retry-After": "1"})
    st.denoise_running += 1  # until the pool is done with it, even if the client goes away
    handed_over = False

    def release(_=None):
        st.denoise_running -= 1

    def work():
        frame = _decode(request, data, 0, cfg)
        t1 = time.perf_counter()
        try:
            den = st.engine.denoiser(frame.width, frame.height, s_eff)
            out = _denoise(den, frame, output)
            extra, hist_mean = _outputs(den, out, aovs)
        except Exception as exc:
            raise _denoise_error(exc, "denoising a stateless frame", st) from exc
        t_den = time.perf_counter() - t1
        st.device_error_streak = 0
        enc: dict = {}
        body = output.encode(out, extra, enc)
        return body, t_den, hist_mean, enc

    try:
        data = await read_body(request, cfg.max_body_bytes, FRAME_TYPES, ENCODINGS)
        t0 = time.perf_counter()
        fut = _submit(request, work)
        handed_over = True
        fut.add_done_callback(release)
        body, t_den, hist_mean, enc = await asyncio.shield(fut)
    finally:
        if not handed_over:
            release()
    resp = _frame_response(body, 0, t0, t_den, hist_mean, enc, output)
    st.metrics.frame("stateless", time.perf_counter() - t0)
    return resp

