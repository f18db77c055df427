"""EXR bodies in and out, in memory.

Input: a canonical or Blender Cycles layout EXR (``denoiser.io.read_frame`` auto-detects). The
headers are read first, so a body whose data window exceeds the limits (or the session's
resolution) is refused before its pixels are decoded.
Output: ``R G B`` (half by default) plus optional single-channel AOVs ``<name>.Y``, the layout of
``denoiser.io.write_image``.
"""

from __future__ import annotations

import io

import numpy as np
import OpenEXR

from denoiser.frame import Frame
from denoiser.io import COMPRESSIONS, FrameFormatError, read_frame
from server.errors import ApiError

EXR_MAGIC = b"\x76\x2f\x31\x01"


def exr_size(data: bytes) -> tuple[int, int]:
    """(width, height) of the largest part's data window; ApiError 400 if `data` is not an EXR."""
    if len(data) < 8 or data[:4] != EXR_MAGIC:
        raise ApiError(400, "invalid_exr", f"body: not an OpenEXR file ({len(data)} bytes, "
                       "expected the EXR magic number 76 2f 31 01)")
    try:
        with OpenEXR.File(io.BytesIO(data), header_only=True) as f:
            windows = [p.header["dataWindow"] for p in f.parts]
    except Exception as exc:  # OpenEXR raises RuntimeError with varying texts
        raise ApiError(400, "invalid_exr", f"body: unreadable EXR header ({exc})") from exc
    if not windows:
        raise ApiError(400, "invalid_exr", "body: EXR without a readable part")
    sizes = [(int(hi[0] - lo[0] + 1), int(hi[1] - lo[1] + 1)) for lo, hi in windows]
    return max(sizes, key=lambda s: s[0] * s[1])


def decode_frame(data: bytes, index: int, *, max_size: tuple[int, int],
                 expect: tuple[int, int] | None = None) -> Frame:
    """The Frame in EXR `data`; ApiError (400 unreadable, 422 too large / wrong size / channels)."""
    w, h = exr_size(data)
    if w > max_size[0] or h > max_size[1] or w < 1 or h < 1:
        raise ApiError(422, "frame_too_large", f"body: EXR is {w}x{h}, the server's limit is "
                       f"max_width={max_size[0]} x max_height={max_size[1]} (SVGF_MAX_WIDTH/SVGF_MAX_HEIGHT)")
    if expect is not None and (w, h) != expect:
        raise ApiError(422, "resolution_mismatch", f"body: EXR is {w}x{h}, this session is "
                       f"{expect[0]}x{expect[1]} (a new resolution needs a new session)")
    try:
        return read_frame(data, index=index)
    except FrameFormatError as exc:
        raise ApiError(422, "invalid_frame", str(exc)) from exc
    except ValueError as exc:  # Frame/GBuffer validation names the field
        raise ApiError(422, "invalid_frame", f"body: {exc}") from exc


def encode_image(rgb: np.ndarray, aovs: dict[str, np.ndarray] | None = None, half: bool = True,
                 compression: str = "zip") -> bytes:
    """An EXR with ``R G B`` (+ ``<aov>.Y``), half unless `half` is False; `compression` is a key of
    ``denoiser.io.COMPRESSIONS`` (ZIP costs ~15 ms at 640x360 on one core, ``none`` ~1 ms)."""
    fdt = np.float16 if half else np.float32
    ch = {c: np.ascontiguousarray(rgb[..., i], dtype=np.float32).astype(fdt) for i, c in enumerate("RGB")}
    for name, a in (aovs or {}).items():
        ch[f"{name}.Y"] = np.ascontiguousarray(a, dtype=np.float32).astype(fdt)
    header = {"compression": COMPRESSIONS[compression], "type": OpenEXR.scanlineimage}
    buf = io.BytesIO()
    with OpenEXR.File(header, ch) as f:
        f.write(buf)
    return buf.getvalue()
