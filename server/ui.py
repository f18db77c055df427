"""The web page at ``/ui`` (static files in ``server/static/``) and ``/v1/preview`` (EXR -> PNG).

See `server.preview` for the views and where previews come from.
"""

from __future__ import annotations

import time

from fastapi import APIRouter, Depends, FastAPI, Query, Request, Response
from fastapi.responses import RedirectResponse
from fastapi.staticfiles import StaticFiles

from denoiser.io import DecodeBudgetError, FrameFormatError
from denoiser.io.reader import read_color
from server.codec import default_max_decoded_bytes, exr_size
from server.errors import ApiError
from server.preview import PNG_TYPE, STATIC_DIR, VIEWS, preview_png
from server.routes import EXR_BODY, _err, _run, owner, read_body

PNG_OUT = {"description": "A PNG preview (8-bit sRGB) of the frame's colour at `exposure` through `view`.",
           "content": {PNG_TYPE: {"schema": {"type": "string", "format": "binary"}}}}
EXPOSURE_DOC = "Multiplies the linear colour before the view (1 = as rendered)."
VIEW_DOC = "srgb: Reinhard tonemap then sRGB (default); clip: sRGB of the exposed radiance, clipped at 1."

router = APIRouter(prefix="/v1", responses=_err(401, 422), tags=["preview"])


def view_param(view: str) -> str:
    if view not in VIEWS:
        raise ApiError(422, "validation_error", f"view: {view!r} not one of {', '.join(VIEWS)}")
    return view


@router.get("/preview")
async def preview_views(_owner: str = Depends(owner)) -> dict:
    """The views a preview can use (``view=``), with what each does; also a cheap token check."""
    return {"views": VIEWS, "default": "srgb"}


@router.post("/preview", response_class=Response, openapi_extra=EXR_BODY,
             responses={200: PNG_OUT, **_err(400, 408, 413, 415)})
async def preview(request: Request, _owner: str = Depends(owner),
                  exposure: float = Query(1.0, gt=0, le=1e6, description=EXPOSURE_DOC),
                  view: str = Query("srgb", description=VIEW_DOC),
                  final: bool = Query(False, description="Blender files: Combined (the final image, for a "
                                      "reference) rather than Noisy Image.")) -> Response:
    """A PNG preview of any EXR's colour: a canonical or Blender input, a reference, a denoised answer.

    Headers ``X-Width`` and ``X-Height`` give the frame's size (the page sizes its session from them).
    """
    view = view_param(view)
    cfg = request.app.state.config
    data = await read_body(request, cfg.max_body_bytes)
    t0 = time.perf_counter()

    def work():
        w, h = exr_size(data)
        if w > cfg.max_width or h > cfg.max_height:
            raise ApiError(422, "frame_too_large", f"body: EXR is {w}x{h}, the server's limit is max_width="
                           f"{cfg.max_width} x max_height={cfg.max_height} (SVGF_MAX_WIDTH/SVGF_MAX_HEIGHT)")
        budget = cfg.max_decoded_bytes or default_max_decoded_bytes((cfg.max_width, cfg.max_height))
        try:
            rgb = read_color(data, final=final, max_decoded_bytes=budget)
        except DecodeBudgetError as exc:
            raise ApiError(422, "frame_too_large", exc.explain("the server's max_decoded_bytes")) from exc
        except FrameFormatError as exc:
            raise ApiError(422, "invalid_frame", str(exc)) from exc
        return preview_png(rgb, exposure, view), rgb.shape

    body, shape = await _run(request, work)
    return Response(body, media_type=PNG_TYPE, headers={
        "X-Width": str(shape[1]), "X-Height": str(shape[0]),
        "X-Elapsed-Ms": f"{(time.perf_counter() - t0) * 1e3:.2f}"})


def install(app: FastAPI) -> None:
    """``/v1/preview`` and the page at ``/ui`` (no token: the page asks for one)."""
    app.include_router(router)

    @app.get("/ui", include_in_schema=False)
    async def ui_root() -> RedirectResponse:
        return RedirectResponse("/ui/")

    app.mount("/ui/", StaticFiles(directory=STATIC_DIR, html=True), name="ui")
