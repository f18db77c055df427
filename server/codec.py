"""Frame bodies in and out, in memory: EXR (the default) and the raw format (`server.rawframe`).

Input: a canonical or Blender Cycles layout EXR (``denoiser.io.read_frame`` auto-detects). The
headers are read first, so a body whose data window exceeds the limits (or the session's
resolution), or whose channels would take more than `max_decoded_bytes` decoded (a small ZIP body
can declare gigabytes of constant pixels), is refused before its pixels are decoded.
Output: ``R G B`` (half by default) plus optional single-channel AOVs ``<name>.Y``, the layout of
``denoiser.io.write_image``; half outputs are clamped to ±65504 (NaN -> 0) and the count is reported.
The raw format (``application/x-svgf-frame``, docs/service-raw-format.md) carries the same fields as
planes; its header is checked against the same limits before any sample is converted.
Responses may be gzip-compressed (``Content-Encoding: gzip``) when the client asks; request bodies
may come gzip-compressed, inflated under the body limit.
"""

from __future__ import annotations

import io
import zlib

import numpy as np
import OpenEXR

try:
    from isal import isal_zlib
except ImportError:  # pragma: no cover - isal is an install dependency
    isal_zlib = None

from denoiser.frame import Frame, GBuffer
from denoiser.io import COMPRESSIONS, DecodeBudgetError, FrameFormatError, read_frame
from denoiser.io.canonical import image_channels
from denoiser.io.encode import encode_scanline, fast_encoding
from server import rawframe
from server.errors import ApiError

EXR_MAGIC = b"\x76\x2f\x31\x01"
EXR_TYPE = "image/x-exr"
RAW_TYPE = rawframe.MEDIA_TYPE
EXR_TYPES = (EXR_TYPE, "image/aces", "application/octet-stream")
"""Content types of an EXR body (application/octet-stream: EXR, or raw when it starts with the raw magic)."""
FRAME_TYPES = (*EXR_TYPES, RAW_TYPE)
ENCODINGS = ("identity", "gzip")
"""Content-Encoding of a frame response (``encoding=``) and of a request body."""
GZIP_LEVEL = 1
"""Deflate level of gzip responses: the fastest (frames are noise-like; higher levels gain little). ISA-L's
level 1 when the ``isal`` package is installed (an install dependency), else zlib's."""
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
        # re-shaded samples (reshade.R/G/B) are not read: the worker processes do not carry them
        return read_frame(data, index=index, max_decoded_bytes=budget, reshade_block=None)
    except DecodeBudgetError as exc:
        raise ApiError(422, "frame_too_large", exc.explain("the server's max_decoded_bytes")) from exc
    except FrameFormatError as exc:
        raise ApiError(422, "invalid_frame", str(exc)) from exc
    except ValueError as exc:  # Frame/GBuffer validation names the field
        raise ApiError(422, "invalid_frame", f"body: {exc}") from exc


def encode_image(rgb: np.ndarray, aovs: dict[str, np.ndarray] | None = None, half: bool = True,
                 compression: str = "zip", stats: dict | None = None) -> bytes:
    """An EXR with ``R G B`` (+ ``<aov>.Y``), half unless `half` is False; `compression` is a key of
    ``denoiser.io.COMPRESSIONS`` (at 640x360, ZIP costs ~12 CPU ms with :mod:`denoiser.io.encode`,
    ``none`` ~3 ms, after ~8 ms of half conversion).

    Half values are clamped to ±65504 (NaN -> 0), never written as inf; with a `stats` dict,
    ``stats["clamped"]`` is set to how many values that changed (0 for float output).
    """
    ch, clamped = image_channels(rgb, aovs, half)
    if stats is not None:
        stats["clamped"] = clamped
    if fast_encoding(compression):  # NONE/ZIP/ZIPS: ISA-L deflate, ~3x faster than OpenEXR's ZIP
        return encode_scanline(ch, compression)
    header = {"compression": COMPRESSIONS[compression], "type": OpenEXR.scanlineimage}
    buf = io.BytesIO()
    with OpenEXR.File(header, ch) as f:
        f.write(buf)
    return buf.getvalue()


def body_format(content_type: str | None, data: bytes) -> str:
    """"raw" or "exr": the declared Content-Type, and for application/octet-stream or none the magic."""
    ctype = (content_type or "").split(";")[0].strip().lower()
    if ctype == RAW_TYPE:
        return "raw"
    if ctype in ("", "application/octet-stream") and rawframe.is_raw(data):
        return "raw"
    return "exr"


def decode_raw(data: bytes, index: int, *, max_size: tuple[int, int], expect: tuple[int, int] | None = None,
               max_decoded_bytes: int | None = None) -> Frame:
    """The Frame in raw `data`; ApiError 400 (unparsable) or 422 (too large, wrong size, wrong planes),
    from the header alone, before any sample is converted."""
    budget = default_max_decoded_bytes(max_size) if max_decoded_bytes is None else int(max_decoded_bytes)
    try:
        raw = rawframe.decode_planes(data, max_size=max_size, max_decoded_bytes=budget)
        if expect is not None and (raw.width, raw.height) != expect:
            raise ApiError(422, "resolution_mismatch", f"body: frame is {raw.width}x{raw.height}, this session is "
                           f"{expect[0]}x{expect[1]} (a new resolution needs a new session)")
        f = rawframe.frame_fields(raw)
    except rawframe.RawFormatError as exc:
        raise ApiError(exc.status, exc.kind, exc.detail) from exc
    color = f.pop("color")
    try:
        return Frame(color, GBuffer(**f), index=index)
    except ValueError as exc:  # Frame/GBuffer validation names the field
        raise ApiError(422, "invalid_frame", f"body: {exc}") from exc


def inflate(data: bytes, limit: int) -> bytes:
    """A gzip (or zlib) request body, inflated; ApiError 413 once the result passes `limit` bytes (never
    inflated further), 400 when it is not valid gzip."""
    parts: list[bytes] = []
    size = 0
    rest = data
    while True:  # a gzip body may hold several members (concatenated gzip files): inflate each in turn
        d = zlib.decompressobj(wbits=47)  # 32 + 15: gzip or zlib header, detected
        try:
            out = d.decompress(rest, limit - size + 1)
        except zlib.error as exc:
            raise ApiError(400, "invalid_encoding", f"body: Content-Encoding gzip, but not gzip data ({exc})") from exc
        size += len(out)
        if size > limit or d.unconsumed_tail:
            raise ApiError(413, "body_too_large", f"body: inflates to more than max_body_bytes={limit} "
                           "(SVGF_MAX_BODY_BYTES)")
        if not d.eof:
            raise ApiError(400, "invalid_encoding", "body: Content-Encoding gzip, but the gzip stream is truncated")
        parts.append(out)
        rest = d.unused_data
        if not rest:
            return b"".join(parts)


def gzip_bytes(data: bytes) -> bytes:
    """`data` as one gzip member (RFC 1952) at :data:`GZIP_LEVEL`."""
    lib = zlib if isal_zlib is None else isal_zlib  # ISA-L: ~10x zlib's speed on half-float frames
    c = lib.compressobj(GZIP_LEVEL, lib.DEFLATED, 31)  # 16 + 15: a gzip header and trailer
    return c.compress(data) + c.flush()


def _accept(header: str | None) -> list[tuple[float, int, str]]:
    """(q, -position, lower-cased token) of each entry of an Accept or Accept-Encoding header."""
    out = []
    for pos, part in enumerate((header or "").split(",")):
        token, *params = (p.strip() for p in part.split(";"))
        if not token:
            continue
        q = 1.0
        for p in params:
            if p.lower().startswith("q="):
                try:
                    q = float(p[2:])
                except ValueError:
                    q = 0.0
        out.append((q if q == q else 0.0, -pos, token.lower()))
    return out


def response_format(accept: str | None, png_forced: bool = False) -> str:
    """"exr", "raw" or "png": the type the Accept header prefers (highest q, then first listed) among
    the EXR types, application/x-svgf-frame and image/png; EXR when it names none of them."""
    if png_forced:
        return "png"
    kinds = {**dict.fromkeys(EXR_TYPES, "exr"), RAW_TYPE: "raw", "image/png": "png"}
    best = max(((q, pos, kinds[t]) for q, pos, t in _accept(accept) if t in kinds and q > 0), default=None)
    return best[2] if best is not None else "exr"


def response_encoding(query: str | None, accept_encoding: str | None) -> str:
    """"gzip" or "identity" for a frame response: `query` (``encoding=``) when given; else gzip only when
    Accept-Encoding refuses identity (``identity;q=0``, or ``*;q=0`` without identity) and accepts gzip.
    A mere offer of gzip (httpx, curl --compressed and browsers send one) keeps identity: frames are
    noise-like, gzip saves little and costs CPU on both sides."""
    if query is not None:
        if query not in ENCODINGS:
            raise ApiError(422, "validation_error", f"encoding: {query!r} not one of {', '.join(ENCODINGS)}")
        return query
    entries = {t: q for q, _, t in _accept(accept_encoding)}
    identity = entries.get("identity", entries.get("*", 1.0))
    if identity > 0:
        return "identity"
    if entries.get("gzip", entries.get("*", 0.0)) > 0:
        return "gzip"
    raise ApiError(406, "not_acceptable", f"Accept-Encoding: {accept_encoding!r} refuses identity and gzip; "
                   f"this server answers {' or '.join(ENCODINGS)}")
