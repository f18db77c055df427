"""A fast writer for the EXRs this project makes: one part, scanline, NONE / ZIP / ZIPS compression.

The denoiser's outputs (``R G B`` + AOVs, the canonical layout, the service's answers) are plain
single-part scanline images with no other attributes, so they need only a small part of OpenEXR. What
OpenEXR's own writer spends its time on is deflate: its ZIP encoder runs libdeflate at level 4, about
40 CPU ms for a 640x360 half RGB frame, more than the half conversion and the rest of the write
together. This module writes the same bytes OpenEXR would except for the deflate stream, which comes
from ISA-L (the ``isal`` package) at its level 1: about 3x faster, files about 9% larger, and any EXR
reader decodes them (a deflate stream's level is not part of the format).

Without ``isal`` installed, :func:`fast_encoding` is False and callers use OpenEXR's writer.

What is written (OpenEXR file layout, version 2, single part):

* the magic number and version (flag 0x400 "long names" when a channel name exceeds 31 bytes);
* the header: ``channels`` (sorted by name, as OpenEXR stores them), ``compression``,
  ``dataWindow``, ``displayWindow``, ``lineOrder`` (increasing Y), ``pixelAspectRatio`` 1,
  ``screenWindowCenter`` (0, 0), ``screenWindowWidth`` 1, ``type`` (scanlineimage), then a null byte;
* the offset table, one uint64 per chunk (16 scan lines for ZIP, 1 for ZIPS and NONE);
* the chunks: int32 y, int32 byte count, data. A scan line holds each channel's samples in turn,
  little-endian. ZIP and ZIPS data is the chunk's bytes split into the even-indexed then the
  odd-indexed ones, delta-coded (``d[i] = t[i] - t[i-1] + 128`` modulo 256, the first byte kept),
  then deflated in a zlib stream; a chunk that would not shrink is stored as it is, as OpenEXR does.
"""

from __future__ import annotations

import struct

import numpy as np

try:
    from isal import isal_zlib as _deflate
except ImportError:  # pragma: no cover - isal is an install dependency; OpenEXR's writer is the fallback
    _deflate = None

ZIP_LEVEL = 1
"""ISA-L's compression level for ZIP chunks (0-3; 1 compresses about as well as zlib's level 1)."""

GROUP_LINES = 256
"""Scan lines converted and deflated at a time (whole chunks: a multiple of 16)."""

_MAGIC = b"\x76\x2f\x31\x01"
_LONG_NAMES = 0x400
_MAX_NAME = 255  # bytes of a channel name in a long-name file (31 otherwise)
_COMPRESSION_IDS = {"none": 0, "zips": 2, "zip": 3}
_LINES = {"none": 1, "zips": 1, "zip": 16}
_PIXEL_TYPES = {np.dtype(np.uint32): 0, np.dtype(np.float16): 1, np.dtype(np.float32): 2}

ENCODED = tuple(_COMPRESSION_IDS)
"""The compressions this module writes."""


def fast_encoding(compression: str) -> bool:
    """Whether :func:`encode_scanline` writes `compression` (ISA-L installed, a compression it knows)."""
    return _deflate is not None and compression in _COMPRESSION_IDS


def _attr(name: str, kind: str, value: bytes) -> bytes:
    return name.encode() + b"\0" + kind.encode() + b"\0" + struct.pack("<i", len(value)) + value


def _header(names: list[str], types: list[int], compression: str, data_window, display_window) -> bytes:
    chlist = b"".join(n.encode() + b"\0" + struct.pack("<iB3xii", t, 0, 1, 1)  # type, pLinear, sampling 1x1
                      for n, t in zip(names, types, strict=True))
    attrs = [
        _attr("channels", "chlist", chlist + b"\0"),
        _attr("compression", "compression", bytes([_COMPRESSION_IDS[compression]])),
        _attr("dataWindow", "box2i", struct.pack("<4i", *data_window)),
        _attr("displayWindow", "box2i", struct.pack("<4i", *display_window)),
        _attr("lineOrder", "lineOrder", b"\0"),
        _attr("pixelAspectRatio", "float", struct.pack("<f", 1.0)),
        _attr("screenWindowCenter", "v2f", struct.pack("<2f", 0.0, 0.0)),
        _attr("screenWindowWidth", "float", struct.pack("<f", 1.0)),
        _attr("type", "string", b"scanlineimage"),
    ]
    long_names = any(len(n.encode()) > 31 for n in names)
    version = 2 | (_LONG_NAMES if long_names else 0)
    return _MAGIC + struct.pack("<I", version) + b"".join(attrs) + b"\0"


def _zip_rows(blocks: np.ndarray) -> np.ndarray:
    """Each row of `blocks` (uint8, one chunk per row) split into even then odd bytes and delta-coded."""
    n = blocks.shape[1]
    t = np.empty_like(blocks)
    half = (n + 1) // 2
    t[:, :half] = blocks[:, 0::2]
    t[:, half:] = blocks[:, 1::2]
    d = np.empty_like(t)
    d[:, 0] = t[:, 0]
    np.subtract(t[:, 1:], t[:, :-1], out=d[:, 1:])
    d[:, 1:] += np.uint8(128)  # modulo 256: uint8 arithmetic wraps
    return d


def encode_scanline(channels: dict[str, np.ndarray], compression: str = "zip",
                    windows: tuple[tuple[int, int, int, int], tuple[int, int, int, int]] | None = None) -> bytes:
    """The bytes of a single-part scanline EXR holding `channels` (name -> 2-D float16, float32 or
    uint32 array, all one shape), compressed with `compression` (one of :data:`ENCODED`).

    `windows` (data window, display window; xMin, yMin, xMax, yMax inclusive) place the pixels; by
    default both are (0, 0)-(w-1, h-1). ValueError for an empty channel set or image, a channel name
    that is empty or over 255 bytes, mixed shapes, another dtype or compression, a data window of
    another size than the arrays or a window outside int32 or upside down; RuntimeError when ISA-L is
    not installed (see :func:`fast_encoding`). The scan lines are converted and deflated
    :data:`GROUP_LINES` at a time, so the memory taken beside the arrays is the output's plus a few
    such groups."""
    if _deflate is None:
        raise RuntimeError("the isal package is not installed: write with OpenEXR instead")
    if compression not in _COMPRESSION_IDS:
        raise ValueError(f"compression: {compression!r} is not one of {', '.join(_COMPRESSION_IDS)}")
    if not channels:
        raise ValueError("channels: an EXR needs at least one channel")
    names = sorted(channels)
    for n in names:
        if not 1 <= len(n.encode()) <= _MAX_NAME:
            raise ValueError(f"channel {n!r}: a channel name takes 1 to {_MAX_NAME} bytes")
    arrays = [np.asarray(channels[n]) for n in names]
    shapes = {a.shape for a in arrays}
    if len(shapes) != 1 or len(arrays[0].shape) != 2:
        raise ValueError(f"channels: expected 2-D arrays of one shape, got {sorted(shapes)}")
    for n, a in zip(names, arrays, strict=True):
        if a.dtype.newbyteorder("=") not in _PIXEL_TYPES:  # either byte order: written little-endian
            raise ValueError(f"channel {n}: expected float16, float32 or uint32 pixels, got {a.dtype.name}")
    h, w = arrays[0].shape
    if h < 1 or w < 1:
        raise ValueError(f"channels: the image is {w}x{h}, an EXR holds at least one pixel")
    if windows is None:
        windows = ((0, 0, w - 1, h - 1), (0, 0, w - 1, h - 1))
    data_window, display_window = (tuple(int(v) for v in b) for b in windows)
    for name, box in (("data", data_window), ("display", display_window)):
        if len(box) != 4 or not all(-2**31 <= v < 2**31 for v in box) or box[2] < box[0] or box[3] < box[1]:
            raise ValueError(f"windows: the {name} window {box} is not (xMin, yMin, xMax, yMax) with "
                             "xMin <= xMax, yMin <= yMax in int32")
    if (data_window[2] - data_window[0] + 1, data_window[3] - data_window[1] + 1) != (w, h):
        raise ValueError(f"windows: the data window {data_window} is {data_window[2] - data_window[0] + 1}x"
                         f"{data_window[3] - data_window[1] + 1}, the image {w}x{h}")
    types = [_PIXEL_TYPES[a.dtype.newbyteorder("=")] for a in arrays]
    header = _header(names, types, compression, data_window, display_window)

    arrays = [a.astype(a.dtype.newbyteorder("<"), copy=False) for a in arrays]
    widths = [w * a.dtype.itemsize for a in arrays]
    line = sum(widths)
    lines = _LINES[compression]
    group = max(lines, GROUP_LINES - GROUP_LINES % lines)  # whole chunks per group
    chunks: list[bytes] = []
    for g0 in range(0, h, group):
        g1 = min(g0 + group, h)
        raw = np.empty((g1 - g0, line), np.uint8)  # scan line by scan line, each channel's samples in turn
        x = 0
        for a, nb in zip(arrays, widths, strict=True):
            raw[:, x:x + nb] = np.ascontiguousarray(a[g0:g1]).view(np.uint8).reshape(g1 - g0, nb)
            x += nb
        if compression == "none":
            chunks += [raw[y].tobytes() for y in range(g1 - g0)]
            continue
        full = (g1 - g0) // lines
        coded = [] if full == 0 else list(_zip_rows(raw[:full * lines].reshape(full, lines * line)))
        if full * lines < g1 - g0:
            coded += list(_zip_rows(raw[full * lines:].reshape(1, -1)))
        for i, d in enumerate(coded):
            packed = _deflate.compress(d, ZIP_LEVEL)
            chunks.append(packed if len(packed) < d.size else raw[i * lines:(i + 1) * lines].tobytes())

    offsets = np.empty(len(chunks), "<u8")
    parts = [header, b"", *([b""] * (2 * len(chunks)))]
    pos = len(header) + 8 * len(chunks)
    for i, c in enumerate(chunks):
        offsets[i] = pos
        parts[2 + 2 * i] = struct.pack("<ii", data_window[1] + i * lines, len(c))
        parts[3 + 2 * i] = c
        pos += 8 + len(c)
    parts[1] = offsets.tobytes()
    return b"".join(parts)


__all__ = ["ENCODED", "GROUP_LINES", "ZIP_LEVEL", "encode_scanline", "fast_encoding"]
