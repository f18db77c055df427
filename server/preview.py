"""PNG previews of linear HDR frames (the web page shows them; it does not decode EXR) and the ``/ui`` page.

A preview is the RGB of a frame after ``exposure``, through a *view*: ``srgb`` (Reinhard ``x / (1 + x)``
then the sRGB curve, the tonemap every metric and PNG of the project uses) or ``clip`` (the sRGB curve on
the exposed radiance, clipped at 1: what a plain sRGB display shows). PNGs are written with zlib from the
standard library (no image library in the ``[server]`` extra).

Where a preview comes from:

* ``POST /v1/sessions/{id}/frames`` and ``POST /v1/denoise`` answer a PNG of the denoised frame instead
  of the EXR when the request sends ``Accept: image/png`` (before any EXR type) or ``preview=png``;
* ``POST /v1/preview`` turns any EXR body (a canonical or Blender input, a reference, an answer of the
  frames endpoint) into a PNG of its colour;
* ``GET /v1/preview`` lists the views.

The page itself (``server/static/``, package data) is served at ``/ui`` without a token; it calls the
``/v1`` API with the token the user types.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

from denoiser.io import tonemap

VIEWS = {"srgb": "Reinhard tonemap, then sRGB (the project's previews and metrics)",
         "clip": "sRGB of the exposed linear radiance, clipped at 1"}
STATIC_DIR = Path(__file__).resolve().parent / "static"
PNG_TYPE = "image/png"


def view_image(rgb: np.ndarray, exposure: float = 1.0, view: str = "srgb") -> np.ndarray:
    """(H,W,3) uint8 of linear `rgb` at `exposure` through `view` (a key of `VIEWS`)."""
    if view == "srgb":
        x = tonemap(rgb, exposure)
    elif view == "clip":
        x = np.clip(np.nan_to_num(np.asarray(rgb, np.float32) * exposure, posinf=1.0), 0.0, 1.0)
        x = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    else:
        raise ValueError(f"view: {view!r} not one of {', '.join(VIEWS)}")
    return (np.clip(x, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def png_bytes(img: np.ndarray, level: int = 1) -> bytes:
    """An 8-bit RGB PNG of (H,W,3) uint8 `img` (zlib `level`: 1 is ~40 ms for a 1080p frame here)."""
    img = np.ascontiguousarray(img, dtype=np.uint8)
    h, w = img.shape[:2]
    raw = np.zeros((h, 1 + 3 * w), np.uint8)  # filter byte 0 (None) in front of each row
    raw[:, 1:] = img.reshape(h, 3 * w)

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw.tobytes(), level))
            + chunk(b"IEND", b""))


def preview_png(rgb: np.ndarray, exposure: float = 1.0, view: str = "srgb") -> bytes:
    return png_bytes(view_image(rgb, exposure, view))


def wants_png(accept: str | None, preview: str | None) -> bool:
    """True when ``preview=png`` or the Accept header prefers ``image/png`` to every EXR type
    (listed first, or with a higher q)."""
    if preview is not None:
        return preview == "png"
    best: tuple[float, int, str] | None = None
    for pos, part in enumerate((accept or "").split(",")):
        typ, *params = (p.strip() for p in part.split(";"))
        q = 1.0
        for p in params:
            if p.startswith("q="):
                try:
                    q = float(p[2:])
                except ValueError:
                    q = 0.0
        typ = typ.lower()
        if typ in (PNG_TYPE, "image/x-exr", "image/aces", "application/octet-stream") and q > 0:
            key = (q, -pos, typ)
            if best is None or key[:2] > best[:2]:
                best = key
    return best is not None and best[2] == PNG_TYPE
