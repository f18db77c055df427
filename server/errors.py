"""JSON errors: every failure is ``{"error": <kind>, "detail": <what was wrong>}``.

``error`` is a stable machine-readable kind (also the ``kind`` label of ``svgf_errors_total``);
``detail`` names the field, channel or limit involved.
"""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

log = logging.getLogger("svgf.server")


class ApiError(Exception):
    """An error response: HTTP `status`, `error` kind, `detail` text, optional extra headers."""

    def __init__(self, status: int, error: str, detail: str, headers: dict[str, str] | None = None):
        super().__init__(detail)
        self.status = status
        self.error = error
        self.detail = detail
        self.headers = headers or {}


def response(state, status: int, error: str, detail: str, headers=None) -> JSONResponse:
    """The JSON error response, counted in `state.metrics` (also used by the ASGI middleware, which
    answers before a route, and so before these handlers, runs)."""
    metrics = getattr(state, "metrics", None)
    if metrics is not None:
        metrics.error(error)
    return JSONResponse({"error": error, "detail": detail}, status_code=status, headers=headers)


def _respond(request: Request, status: int, error: str, detail: str, headers=None) -> JSONResponse:
    return response(request.app.state, status, error, detail, headers)


def _loc(loc) -> str:
    parts = [str(p) for p in loc if p not in ("body", "query", "path", "header")]
    return ".".join(parts) or "body"


_HTTP_KINDS = {404: "not_found", 405: "method_not_allowed", 401: "unauthorized", 408: "body_timeout",
               413: "body_too_large"}


def install(app: FastAPI) -> None:
    """Register the handlers that turn every exception into the JSON error shape."""

    @app.exception_handler(ApiError)
    async def _api(request: Request, exc: ApiError):
        return _respond(request, exc.status, exc.error, exc.detail, exc.headers)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        msgs = []
        for e in exc.errors():
            msgs.append(f"{_loc(e.get('loc', ()))}: {e.get('msg', 'invalid')}")
        return _respond(request, 422, "validation_error", "; ".join(msgs) or "invalid request")

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        kind = _HTTP_KINDS.get(exc.status_code, "http_error")
        detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        if exc.status_code == 404 and detail == "Not Found":
            detail = f"no route {request.method} {request.url.path} (the API is under /v1; see /docs)"
        if exc.status_code == 405:
            detail = f"{request.method} is not allowed on {request.url.path}"
        return _respond(request, exc.status_code, kind, detail, getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception):  # pragma: no cover - defensive
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return _respond(request, 500, "internal_error", f"{type(exc).__name__}: {exc}")
