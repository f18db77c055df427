"""EXR bodies in and out, in memory.

Input: a canonical or Blender Cycles layout EXR (``denoiser.io.read_frame`` auto-detects). The
headers are read first, so a body whose data window exceeds the limits (or the session's
resolution), or whose channels would take more than `max_decoded_bytes` decoded (a small ZIP body
can declare gigabytes of constant pixels), is refused before its pixels are decoded.
Output: ``R G B`` (half by default) plus optional single-channel AOVs ``<name>.Y``, the layout of
``denoiser.io.write_image``; half outputs are clamped to ±65504 (NaN -> 0) and the count is reported.
"""

from __future__ import annotations

import io

import numpy as np
import OpenEXR

from denoiser.frame import Frame
from denoiser.io import COMPRESSIONS, DecodeBudgetError, FrameFormatError, read_frame
from denoiser.io.canonical import image_channels
from server.errors import ApiError

EXR_MAGIC = b"\x76\x2f\x31\x01"
CANONICAL_PIXEL_BYTES = 76
"""Bytes per pixel of a canonical frame with every channel (19) in float32."""


def default_max_decoded_bytes(max_size: tuple[int, int]) -> int:
    """The decoded-size budget when none is configured: a full canonical float frame at `max_size`
    (1.19 GiB at 4096x4096), so any frame the size limits allow in the canonical layout fits."""
    return int(max_size[0]) * int(max_size[1]) * CANONICAL_PIXEL_BYTES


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
                 expect: tuple[int, int] | None = None, max_decoded_bytes: int | None = None) -> Frame:
    """The Frame in EXR `data`; ApiError (400 unreadable, 422 too large / wrong size / channels).

    `max_decoded_bytes` bounds what decoding may allocate (channels x pixels x bytes per sample, over
    every part, from the header, before any pixel is decoded): 422 ``frame_too_large`` above it.
    None: :func:`default_max_decoded_bytes` of `max_size`.
    """
    w, h = exr_size(data)
    if w > max_size[0] or h > max_size[1] or w < 1 or h < 1:
        raise ApiError(422, "frame_too_large", f"body: EXR is {w}x{h}, the server's limit is "
                       f"max_width={max_size[0]} x max_height={max_size[1]} (SVGF_MAX_WIDTH/SVGF_MAX_HEIGHT)")
    if expect is not None and (w, h) != expect:
        raise ApiError(422, "resolution_mismatch", f"body: EXR is {w}x{h}, this session is "
                       f"{expect[0]}x{expect[1]} (a new resolution needs a new session)")
    budget = default_max_decoded_bytes(max_size) if max_decoded_bytes is None else int(max_decoded_bytes)
    try:
        return read_frame(data, index=index, max_decoded_bytes=budget)
    except DecodeBudgetError as exc:
        raise ApiError(422, "frame_too_large", exc.explain("the server's max_decoded_bytes")) from exc
    except FrameFormatError as exc:
        raise ApiError(422, "invalid_frame", str(exc)) from exc
    except ValueError as exc:  # Frame/GBuffer validation names the field
        raise ApiError(422, "invalid_frame", f"body: {exc}") from exc


def encode_image(rgb: np.ndarray, aovs: dict[str, np.ndarray] | None = None, half: bool = True,
                 compression: str = "zip", stats: dict | None = None) -> bytes:
    """An EXR with ``R G B`` (+ ``<aov>.Y``), half unless `half` is False; `compression` is a key of
    ``denoiser.io.COMPRESSIONS`` (ZIP costs ~15 ms at 640x360 on one core, ``none`` ~1 ms).

    Half values are clamped to ±65504 (NaN -> 0), never written as inf; with a `stats` dict,
    ``stats["clamped"]`` is set to how many values that changed (0 for float output).
    """
    ch, clamped = image_channels(rgb, aovs, half)
    if stats is not None:
        stats["clamped"] = clamped
    header = {"compression": COMPRESSIONS[compression], "type": OpenEXR.scanlineimage}
    buf = io.BytesIO()
    with OpenEXR.File(header, ch) as f:
        f.write(buf)
    return buf.getvalue()
