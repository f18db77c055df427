"""The raw frame body, ``application/x-svgf-frame``: a JSON header and planar arrays (docs/service-raw-format.md).

For clients that do not need EXR: nothing to compress or decompress, half or float32 samples as they
are in memory. This module needs only numpy and the standard library (no FastAPI, no OpenEXR), so a
client can ``from server.rawframe import encode_frame, decode_image`` without the service's extras.

Layout (every integer and sample little-endian)::

    offset 0   4 bytes   magic  b"SVGF"
    offset 4   uint16    version (1)
    offset 6   uint16    flags (0; no flag is defined in version 1)
    offset 8   uint32    header_len: bytes of the JSON header that follows
    offset 12  header_len bytes: the header, a UTF-8 JSON object
               padding to the next multiple of 64 (its bytes are ignored; writers write zeros)
    data       the planes, each at its "offset" from the start of data

    header = {"width": W, "height": H,
              "planes": [{"name": "color", "dtype": "half" | "float32" | "uint32",
                          "channels": C, "offset": BYTES}, ...]}

A plane is an (H, W, C) C-order array (row 0 at the top, channels interleaved within the plane): one
array per field, as numpy holds it. Its offset is a multiple of its sample size (writers use 64);
planes do not overlap and the body ends where the last plane ends.
"""

from __future__ import annotations

import json
import reprlib
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

MEDIA_TYPE = "application/x-svgf-frame"
MAGIC = b"SVGF"
VERSION = 1
PREFIX = struct.Struct("<4sHHI")  # magic, version, flags, header_len
ALIGN = 64
"""The data section starts at a multiple of this many bytes; writers also align each plane to it."""
MAX_HEADER_BYTES = 64 * 1024
"""Longest JSON header a reader accepts (a header names at most a few planes)."""

DTYPES = {"half": np.dtype("<f2"), "float32": np.dtype("<f4"), "uint32": np.dtype("<u4")}
FLOAT_DTYPES = ("half", "float32")

FRAME_PLANES = {"color": 3, "normal": 3, "depth": 1, "albedo": 3, "position": 3, "motion": 2,
                "object_id": 1, "emission": 3}
"""Planes of a request (a noisy frame): name -> channels; the Frame/GBuffer field of the same name."""
REQUIRED_PLANES = ("color", "normal", "depth")
IMAGE_PLANES = {"color": 3, "variance": 1, "history": 1}
"""Planes of a response (a denoised frame): the colour and the optional AOVs."""
HALF_MAX = 65504.0


class RawFormatError(ValueError):
    """A body that is not a valid raw frame. `status`: 400 when it cannot be parsed (magic, version,
    lengths, header), 422 when it parses but does not describe an acceptable frame (planes, sizes);
    `kind`: the service's error kind; the message names what was wrong and what was expected."""

    def __init__(self, status: int, kind: str, detail: str):
        super().__init__(detail)
        self.status, self.kind, self.detail = status, kind, detail


def _bad(detail: str) -> RawFormatError:
    return RawFormatError(400, "invalid_raw_frame", f"body: {detail}")


@dataclass
class RawFrame:
    """A decoded body: its size and planes ({name: (H, W, C) array in its wire dtype, read-only views
    of the body where the byte order allows})."""

    width: int
    height: int
    planes: dict[str, np.ndarray] = field(default_factory=dict)
    dtypes: dict[str, str] = field(default_factory=dict)


def _align(n: int, to: int = ALIGN) -> int:
    return -(-n // to) * to


def _dtype_name(a: np.ndarray) -> str:
    k = np.dtype(a.dtype)
    if k.kind == "f":
        return "half" if k.itemsize == 2 else "float32"
    if k.kind in "ui":
        return "uint32"
    raise TypeError(f"a {k} plane: expected half, float32 or uint32 samples")


def encode_planes(width: int, height: int, planes: Mapping[str, np.ndarray],
                  dtypes: Mapping[str, str] | None = None, *, buffer: bool = False) -> bytes | memoryview:
    """A raw body holding `planes` ({name: (H, W) or (H, W, C) array}) in `dtypes` ({name: half |
    float32 | uint32}; default: each array's own, float64 as float32). Values are cast as they are
    (a float above 65504 becomes inf in half): see :func:`encode_frame` and :func:`encode_image`.
    `buffer`: return a memoryview of the body instead of bytes (no final copy; for servers)."""
    dtypes = dict(dtypes or {})
    width, height = int(width), int(height)
    entries, arrays, off = [], [], 0
    for name, a in planes.items():
        a = np.asarray(a)
        if a.ndim == 2:
            a = a[..., None]
        if a.ndim != 3 or a.shape[:2] != (height, width):
            raise ValueError(f"plane {name!r}: shape {a.shape}, expected ({height}, {width}[, C])")
        dt = dtypes.get(name) or ("float32" if a.dtype == np.float64 else _dtype_name(a))
        if dt not in DTYPES:
            raise ValueError(f"plane {name!r}: dtype {dt!r}, expected one of {', '.join(DTYPES)}")
        entries.append({"name": name, "dtype": dt, "channels": int(a.shape[2]), "offset": off})
        arrays.append((off, a, DTYPES[dt]))
        off = _align(off + a.size * DTYPES[dt].itemsize)
    header = json.dumps({"width": width, "height": height, "planes": entries},
                        separators=(",", ":")).encode()
    start = _align(PREFIX.size + len(header))
    end = max((o + a.size * dt.itemsize for o, a, dt in arrays), default=0)
    out = bytearray(start + end)  # zeros: the padding
    PREFIX.pack_into(out, 0, MAGIC, VERSION, 0, len(header))
    out[PREFIX.size:PREFIX.size + len(header)] = header
    for o, a, dt in arrays:  # each plane cast as it is copied in (one pass)
        view = np.frombuffer(out, dt, a.size, start + o).reshape(a.shape)
        with np.errstate(over="ignore", invalid="ignore"):
            np.copyto(view, a, casting="unsafe")
    return memoryview(out) if buffer else bytes(out)


def encode_frame(frame, dtype: str | Mapping[str, str] = "float32") -> bytes:
    """A request body for a noisy frame: a `denoiser.frame.Frame`, or a mapping of plane names
    (:data:`FRAME_PLANES`: color, normal, depth, optional albedo, position, motion, object_id,
    emission) to arrays. `dtype`: half or float32 for every float plane, or a {name: dtype} mapping;
    object_id is always uint32. Half holds values up to 65504: a larger depth becomes inf (a miss),
    so keep depth float32 for scenes farther than that."""
    if isinstance(frame, Mapping):
        fields = {k: v for k, v in frame.items() if v is not None}
    else:
        g = frame.gbuffer
        fields = {"color": frame.color, **{k: getattr(g, k) for k in FRAME_PLANES if k != "color"
                                          and getattr(g, k, None) is not None}}
    bad = [k for k in fields if k not in FRAME_PLANES]
    if bad:
        raise ValueError(f"planes {', '.join(map(repr, bad))}: expected names among {', '.join(FRAME_PLANES)}")
    h, w = np.asarray(fields["color"]).shape[:2]
    per = dict(dtype) if isinstance(dtype, Mapping) else {k: dtype for k in fields}
    per["object_id"] = "uint32"
    return encode_planes(w, h, fields, {k: per.get(k, "float32") for k in fields})


def encode_image(rgb: np.ndarray, aovs: Mapping[str, np.ndarray] | None = None, half: bool = True,
                 stats: dict | None = None, *, buffer: bool = False) -> bytes | memoryview:
    """A response body: ``color`` (H, W, 3) plus single-channel AOVs (variance, history), half unless
    `half` is False. Half values are clamped to ±65504 (NaN -> 0) as the EXR answers are; with a
    `stats` dict, ``stats["clamped"]`` is how many values that changed. `buffer`: as :func:`encode_planes`."""
    rgb = np.asarray(rgb)
    clamped = 0
    if half and rgb.dtype == np.float16:  # converted by the denoiser already: only inf and NaN to set
        from denoiser.io.canonical import to_half  # (the server's side only: clients send float arrays)

        rgb, clamped = to_half(rgb)
    else:
        rgb = np.asarray(rgb, np.float32)
    planes = {"color": rgb, **{k: np.asarray(v, np.float32) for k, v in (aovs or {}).items()}}
    if half:
        for k, a in planes.items():
            if a.dtype == np.float16:
                continue
            lo, hi = (a.min(), a.max()) if a.size else (0.0, 0.0)
            if -HALF_MAX <= lo and hi <= HALF_MAX:  # (False when NaN: min/max propagate it)
                continue
            ok = np.abs(a) <= HALF_MAX  # False for NaN and inf
            clamped += a.size - int(np.count_nonzero(ok))
            planes[k] = np.where(ok, a, np.where(np.isnan(a), 0.0, np.copysign(HALF_MAX, a))).astype(np.float32)
    if stats is not None:
        stats["clamped"] = clamped
    dt = "half" if half else "float32"
    h, w = planes["color"].shape[:2]
    return encode_planes(w, h, planes, {k: dt for k in planes}, buffer=buffer)


MAX_INT = 2 ** 62
"""Largest width, height, channel count or offset a header may hold (beyond it: 400, before any arithmetic)."""
_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxstring, _REPR.maxother, _REPR.maxlist, _REPR.maxdict = 2, 40, 40, 4, 4


def _show(v) -> str:
    """A short repr of a header value for an error message: nested values and long strings cut, and
    nothing (an integer past Python's digit limit, a deep nesting) that fails to print."""
    try:
        return _REPR.repr(v)
    except (ValueError, RecursionError):
        return f"a JSON {type(v).__name__}"


def _int(header: dict, key: str, where: str) -> int:
    v = header.get(key)
    if isinstance(v, bool) or not isinstance(v, int):
        raise _bad(f"{where}{key}: {_show(v)}, expected an integer")
    if abs(v) > MAX_INT:
        raise _bad(f"{where}{key}: an integer of {v.bit_length()} bits, expected at most 2^62")
    return v


def decode_planes(data: bytes | bytearray | memoryview, *, max_size: tuple[int, int] | None = None,
                  max_decoded_bytes: int | None = None) -> RawFrame:
    """Parse a raw body; RawFormatError naming what was wrong. Nothing is decoded or allocated before
    the header has been checked: the size against `max_size` (width, height), and what the planes would
    take as float32/uint32 samples against `max_decoded_bytes`."""
    buf = memoryview(data).cast("B")
    n = len(buf)
    if n < PREFIX.size:
        raise _bad(f"{n} bytes, shorter than the {PREFIX.size}-byte prefix (magic SVGF, version, flags, "
                   "header length)")
    magic, version, flags, hlen = PREFIX.unpack_from(buf, 0)
    if magic != MAGIC:
        raise _bad(f"magic {magic.hex(' ')}, expected {MAGIC.hex(' ')} ({MAGIC.decode()!r}) for {MEDIA_TYPE}")
    if version != VERSION:
        raise _bad(f"version {version}, this server reads version {VERSION}")
    if flags != 0:
        raise _bad(f"flags {flags:#06x}, expected 0 (version {VERSION} defines no flag)")
    if hlen > MAX_HEADER_BYTES:
        raise _bad(f"header_len {hlen}, expected at most {MAX_HEADER_BYTES}")
    if PREFIX.size + hlen > n:
        raise _bad(f"header_len {hlen} runs past the body's end ({n} bytes; the header starts at byte "
                   f"{PREFIX.size}): truncated?")

    def no_constant(name):
        raise ValueError(f"{name} is not a number JSON allows")

    try:
        header = json.loads(bytes(buf[PREFIX.size:PREFIX.size + hlen]).decode("utf-8"), parse_constant=no_constant)
    except (UnicodeDecodeError, ValueError) as exc:
        raise _bad(f"the header is not UTF-8 JSON ({exc})") from None
    except RecursionError:
        raise _bad("the header nests JSON arrays or objects too deeply (a header is a flat object)") from None
    if not isinstance(header, dict):
        raise _bad(f"the header is a JSON {type(header).__name__}, expected an object with width, height, planes")
    extra = sorted(set(header) - {"width", "height", "planes"})
    if extra:
        raise _bad(f"header: unknown key(s) {', '.join(map(_show, extra))}; expected width, height, planes")
    w, h = _int(header, "width", "header."), _int(header, "height", "header.")
    if w < 1 or h < 1:
        raise _bad(f"header: width {w} x height {h}, expected both >= 1")
    if max_size is not None and (w > max_size[0] or h > max_size[1]):
        raise RawFormatError(422, "frame_too_large", f"body: frame is {w}x{h}, the server's limit is max_width="
                             f"{max_size[0]} x max_height={max_size[1]} (SVGF_MAX_WIDTH/SVGF_MAX_HEIGHT)")
    planes = header.get("planes")
    if not isinstance(planes, list) or not planes:
        raise _bad(f"header.planes: {_show(planes)}, expected a non-empty list of {{name, dtype, channels, offset}}")
    start = _align(PREFIX.size + hlen)
    rows, decoded = [], 0
    for i, p in enumerate(planes):
        where = f"header.planes[{i}]."
        if not isinstance(p, dict):
            raise _bad(f"header.planes[{i}]: {_show(p)}, expected an object with name, dtype, channels, offset")
        extra = sorted(set(p) - {"name", "dtype", "channels", "offset"})
        if extra:
            raise _bad(f"{where[:-1]}: unknown key(s) {', '.join(map(_show, extra))}; expected name, dtype, "
                       "channels, offset")
        name, dt = p.get("name"), p.get("dtype")
        if not isinstance(name, str) or not name:
            raise _bad(f"{where}name: {_show(name)}, expected a plane name")
        if not isinstance(dt, str) or dt not in DTYPES:  # (a list or object is unhashable: no `in` test)
            raise _bad(f"{where}dtype: {_show(dt)} (plane {_show(name)}), expected one of {', '.join(DTYPES)}")
        ch, off = _int(p, "channels", where), _int(p, "offset", where)
        if not 1 <= ch <= 4:
            raise _bad(f"{where}channels: {ch} (plane {_show(name)}), expected 1 to 4")
        size = DTYPES[dt].itemsize
        if off < 0 or off % size:
            raise _bad(f"{where}offset: {off} (plane {_show(name)}), expected a non-negative multiple of {size} "
                       f"(the size of a {dt} sample)")
        nbytes = w * h * ch * size
        decoded += w * h * ch * 4
        rows.append((off, off + nbytes, name, dt, ch))
    if max_decoded_bytes is not None and decoded > max_decoded_bytes:
        raise RawFormatError(422, "frame_too_large", f"body: the planes would take {decoded} bytes decoded "
                             f"({w}x{h}, {sum(r[4] for r in rows)} channels as 4-byte samples), over the "
                             f"limit of {max_decoded_bytes} bytes (the server's max_decoded_bytes)")
    names = [r[2] for r in rows]
    twice = sorted({x for x in names if names.count(x) > 1})
    if twice:
        raise RawFormatError(422, "invalid_frame", f"body: plane(s) {', '.join(map(_show, twice))} appear more "
                             "than once; expected each plane once")
    rows.sort()
    end_a, name_a = 0, ""
    for off_b, end_b, name_b, *_ in rows:
        if off_b < end_a:
            raise _bad(f"planes {_show(name_a)} and {_show(name_b)} overlap ({_show(name_b)} starts at {off_b}, inside "
                       f"{_show(name_a)}, which ends at {end_a}); expected disjoint planes")
        if end_b > end_a:
            end_a, name_a = end_b, name_b
    end = max(r[1] for r in rows)
    if start + end != n:
        raise _bad(f"{n} bytes, but the planes end at byte {start + end} (data starts at {start}: the "
                   f"{PREFIX.size}-byte prefix and the {hlen}-byte header, padded to a multiple of {ALIGN}; the "
                   f"last plane ends {end} bytes later): " + ("truncated?" if n < start + end else
                                                              "expected no bytes after the last plane"))
    out = RawFrame(w, h)
    for off, _, name, dt, ch in rows:
        a = np.frombuffer(buf, DTYPES[dt], w * h * ch, start + off).reshape(h, w, ch)
        out.planes[name] = a
        out.dtypes[name] = dt
    return out


def _check(raw: RawFrame, expect: Mapping[str, int], kinds: Mapping[str, tuple[str, ...]], required) -> None:
    for name, a in raw.planes.items():
        if name not in expect:
            raise RawFormatError(422, "invalid_frame", f"body: plane {_show(name)} is not one of "
                                 f"{', '.join(expect)}")
        if a.shape[2] != expect[name]:
            raise RawFormatError(422, "invalid_frame", f"body: plane {_show(name)} has {a.shape[2]} channels, "
                                 f"expected {expect[name]}")
        if raw.dtypes[name] not in kinds[name]:
            raise RawFormatError(422, "invalid_frame", f"body: plane {_show(name)} is {raw.dtypes[name]}, expected "
                                 f"{' or '.join(kinds[name])}")
    missing = [k for k in required if k not in raw.planes]
    if missing:
        raise RawFormatError(422, "invalid_frame", f"body: missing plane(s) {', '.join(missing)}; a frame needs "
                             f"{', '.join(required)} (the body has {', '.join(raw.planes) or 'none'})")


def frame_fields(raw: RawFrame) -> dict[str, np.ndarray]:
    """The Frame fields of a request body: float planes as float32 (H, W, C), depth (H, W), object_id
    (H, W) uint32; RawFormatError 422 for an unknown plane, a wrong channel count or dtype, a missing
    colour, normal or depth."""
    kinds = {k: ("uint32",) if k == "object_id" else FLOAT_DTYPES for k in FRAME_PLANES}
    _check(raw, FRAME_PLANES, kinds, REQUIRED_PLANES)
    out = {}
    for name, a in raw.planes.items():
        a = a.astype(np.float32) if raw.dtypes[name] == "half" else a.astype(np.dtype(a.dtype).newbyteorder("="),
                                                                             copy=False)
        out[name] = a[..., 0] if FRAME_PLANES[name] == 1 else a
    return out


def decode_frame(data, index: int = 0, **limits):
    """A `denoiser.frame.Frame` from a request body (`limits`: as :func:`decode_planes`)."""
    from denoiser.frame import Frame, GBuffer

    f = frame_fields(decode_planes(data, **limits))
    color = f.pop("color")
    return Frame(color, GBuffer(**f), index=index)


def decode_image(data) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(colour (H, W, 3) float32, {aov: (H, W) float32}) of a response body."""
    raw = decode_planes(data)
    _check(raw, IMAGE_PLANES, dict.fromkeys(IMAGE_PLANES, FLOAT_DTYPES), ("color",))
    out = {k: a.astype(np.float32) for k, a in raw.planes.items()}
    rgb = out.pop("color")
    return rgb, {k: a[..., 0] for k, a in out.items()}


def is_raw(data) -> bool:
    """True when `data` starts with the raw format's magic."""
    return bytes(data[:len(MAGIC)]) == MAGIC


__all__ = ["MEDIA_TYPE", "RawFormatError", "RawFrame", "decode_frame", "decode_image", "decode_planes",
           "encode_frame", "encode_image", "encode_planes", "frame_fields", "is_raw"]
