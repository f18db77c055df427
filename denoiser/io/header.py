"""What an EXR declares, read from its header alone: parts, channels, data windows, decoded size.

Nothing here decodes a pixel, so a file (path or bytes) can be checked before the reader allocates
anything: :func:`check_decode_budget` refuses a file whose decoded channels would exceed a byte limit
(a small ZIP file can declare gigabytes of constant pixels), and :func:`read_header` refuses a header
that cannot describe the file it is in (a data window larger than the chunk offset table the file
can hold: one flipped bit in ``dataWindow``).

    header = check_decode_budget("frame_0001.exr", MAX_DECODED_BYTES)
    header.decoded_bytes   # sum over parts of channels x samples x bytes per sample
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from denoiser.io.canonical import FrameFormatError

MAX_DECODED_BYTES = 4 * 2**30
"""Default limit on the decoded size of one EXR (4 GiB: an 8K frame with every canonical channel in
float, or a 4K Blender frame with ~120 float channels)."""

_MAGIC = b"\x76\x2f\x31\x01"
_TILED, _LONG_NAMES, _NON_IMAGE, _MULTIPART = 0x200, 0x400, 0x800, 0x1000
_SAMPLE_BYTES = {0: 4, 1: 2, 2: 4}  # UINT, HALF, FLOAT
_TYPE_NAMES = {0: "uint", 1: "half", 2: "float"}
# scan lines per chunk by compression id; an id not listed counts 256 (the most of any), so the chunk
# count is never overestimated
_LINES_PER_CHUNK = {0: 1, 1: 1, 2: 1, 3: 16, 4: 32, 5: 16, 6: 32, 7: 32, 8: 32, 9: 256, 10: 256, 11: 32}
_MAX_LINES_PER_CHUNK = 256
_FIRST_READ = 64 * 1024
_MAX_NAME = 255  # attribute, type and channel names (long-name files; 31 otherwise)


class DecodeBudgetError(FrameFormatError):
    """An EXR whose decoded channels would exceed the byte limit (`decoded`, `limit` in bytes)."""

    def __init__(self, source: str, detail: str, decoded: int, limit: int):
        self.source, self.detail, self.decoded, self.limit = source, detail, decoded, limit
        super().__init__(self.explain("max_decoded_bytes"))

    def explain(self, limit_name: str) -> str:
        """The message, naming the limit as `limit_name` (a flag, a config field)."""
        return (f"{self.source}: decoding would take {format_bytes(self.decoded)} ({self.detail}), over the "
                f"limit of {format_bytes(self.limit)} ({limit_name})")


@dataclass(frozen=True)
class ChannelInfo:
    name: str
    pixel_type: int  # 0 uint, 1 half, 2 float
    x_sampling: int = 1
    y_sampling: int = 1

    @property
    def sample_bytes(self) -> int:
        return _SAMPLE_BYTES[self.pixel_type]


@dataclass(frozen=True)
class PartInfo:
    name: str
    storage: str  # scanlineimage, tiledimage, deepscanline, deeptile
    compression: int
    data_window: tuple[int, int, int, int]  # xMin, yMin, xMax, yMax (inclusive)
    channels: tuple[ChannelInfo, ...]
    tile_size: tuple[int, int] | None = None
    chunk_count: int | None = None  # the chunkCount attribute (multi-part files)

    @property
    def width(self) -> int:
        return self.data_window[2] - self.data_window[0] + 1

    @property
    def height(self) -> int:
        return self.data_window[3] - self.data_window[1] + 1

    def samples(self, ch: ChannelInfo) -> int:
        """Samples of `ch` in the data window: x and y multiples of its sampling rates."""
        x0, y0, x1, y1 = self.data_window
        nx = x1 // ch.x_sampling - (x0 - 1) // ch.x_sampling
        ny = y1 // ch.y_sampling - (y0 - 1) // ch.y_sampling
        return max(nx, 0) * max(ny, 0)

    @property
    def decoded_bytes(self) -> int:
        return sum(self.samples(c) * c.sample_bytes for c in self.channels)

    @property
    def min_chunks(self) -> int:
        """The fewest chunks (offset table entries) this part can have: scan-line blocks, or level-0
        tiles of a tiled part (mip/rip levels add more)."""
        if self.tile_size is not None:
            tx, ty = self.tile_size
            return -(-self.width // tx) * -(-self.height // ty)
        lines = _LINES_PER_CHUNK.get(self.compression, _MAX_LINES_PER_CHUNK)
        return -(-self.height // lines)

    @property
    def exact_chunks(self) -> bool:
        """Whether `min_chunks` is the part's chunk count (scan lines with a known compression)."""
        return self.tile_size is None and self.compression in _LINES_PER_CHUNK

    def describe(self) -> str:
        types: dict[str, int] = {}
        for c in self.channels:
            types[_TYPE_NAMES[c.pixel_type]] = types.get(_TYPE_NAMES[c.pixel_type], 0) + 1
        if len(types) == 1:
            kinds = f"{len(self.channels)} {next(iter(types))} channels"
        else:
            kinds = f"{len(self.channels)} channels ({', '.join(f'{n} {t}' for t, n in types.items())})"
        label = f"part {self.name!r}: " if self.name else ""
        return f"{label}{kinds} of {self.width}x{self.height}"


@dataclass(frozen=True)
class ExrHeader:
    parts: tuple[PartInfo, ...]
    file_size: int
    header_end: int  # where the offset tables start

    @property
    def decoded_bytes(self) -> int:
        return sum(p.decoded_bytes for p in self.parts)

    def describe(self) -> str:
        return "; ".join(p.describe() for p in self.parts)


def format_bytes(n: int) -> str:
    for unit, size in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= size:
            return f"{n / size:.2f} {unit}"
    return f"{n} bytes"


class _Source:
    """Random access to a path or a bytes body, without reading more of a file than asked."""

    def __init__(self, src, name: str):
        self.name = name
        self._data = None
        self._fh = None
        if isinstance(src, (bytes, bytearray, memoryview)):
            self._data = memoryview(src).cast("B")
            self.size = len(self._data)
        else:
            try:
                self._fh = open(Path(os.fspath(src)), "rb")  # noqa: SIM115 (closed by close())
                self.size = os.fstat(self._fh.fileno()).st_size
            except OSError as exc:
                raise FrameFormatError(f"{name}: cannot be read ({exc.strerror or exc})") from exc

    def read(self, offset: int, n: int) -> bytes:
        n = max(0, min(n, self.size - offset))
        if self._data is not None:
            return bytes(self._data[offset:offset + n])
        try:
            self._fh.seek(offset)
            return self._fh.read(n)
        except OSError as exc:
            raise FrameFormatError(f"{self.name}: cannot be read ({exc.strerror or exc})") from exc

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()


class _NeedMore(Exception):
    """The header goes on past the bytes read so far: `need` bytes are needed (at most that many unless
    `exact`: a name whose end is not in sight)."""

    def __init__(self, need: int, exact: bool = True):
        super().__init__(need)
        self.need, self.exact = need, exact


class _Corrupt(Exception):
    pass


class _Cursor:
    def __init__(self, buf: bytes, pos: int = 0):
        self.buf, self.pos = buf, pos

    def take(self, n: int) -> bytes:
        if self.pos + n > len(self.buf):
            raise _NeedMore(self.pos + n)
        out = self.buf[self.pos:self.pos + n]
        self.pos += n
        return out

    def cstr(self) -> bytes:
        end = self.buf.find(b"\0", self.pos, self.pos + _MAX_NAME + 1)
        if end < 0:
            if len(self.buf) - self.pos > _MAX_NAME:
                raise _Corrupt(f"a name longer than {_MAX_NAME} bytes at byte {self.pos}")
            raise _NeedMore(self.pos + _MAX_NAME + 1, exact=False)
        out = self.buf[self.pos:end]
        self.pos = end + 1
        return out

    def peek_nul(self) -> bool:
        if self.pos >= len(self.buf):
            raise _NeedMore(self.pos + 1)
        return self.buf[self.pos] == 0


def _parse_headers(buf: bytes, name: str) -> tuple[list[dict], int]:
    """The raw attribute dicts of every part's header, and the offset where the headers end."""
    cur = _Cursor(buf, 4)
    version, = struct.unpack("<I", cur.take(4))
    if version & 0xFF != 2:
        raise FrameFormatError(f"{name}: EXR version {version & 0xFF} is not supported (expected 2)")
    multipart = bool(version & _MULTIPART)
    flags = {"tiled": bool(version & _TILED), "deep": bool(version & _NON_IMAGE)}
    headers = []
    while True:
        if multipart and cur.peek_nul():  # the empty header that ends the list
            cur.take(1)
            break
        attrs: dict[str, tuple[str, bytes]] = {}
        while not cur.peek_nul():
            aname = cur.cstr().decode("latin-1")
            atype = cur.cstr().decode("latin-1")
            size, = struct.unpack("<i", cur.take(4))
            if size < 0:
                raise FrameFormatError(f"{name}: corrupt EXR header (attribute {aname!r} has size {size}, "
                                       "expected >= 0)")
            attrs[aname] = (atype, cur.take(size))
        cur.take(1)
        headers.append({"attrs": attrs, **flags})
        if not multipart:
            break
    return headers, cur.pos


def _channels(value: bytes, name: str, part: str) -> tuple[ChannelInfo, ...]:
    cur = _Cursor(value)
    out = []
    try:
        while not cur.peek_nul():
            cname = cur.cstr().decode("utf-8", "replace")
            ptype, _linear, xs, ys = struct.unpack("<iB3xii", cur.take(16))
            if ptype not in _SAMPLE_BYTES:
                raise FrameFormatError(f"{name}: {part}channel {cname!r} has pixel type {ptype} "
                                       "(expected 0 uint, 1 half or 2 float)")
            if xs < 1 or ys < 1:
                raise FrameFormatError(f"{name}: {part}channel {cname!r} has sampling {xs}x{ys} "
                                       "(expected xSampling, ySampling >= 1)")
            out.append(ChannelInfo(cname, ptype, xs, ys))
    except (_NeedMore, _Corrupt):
        raise FrameFormatError(f"{name}: corrupt EXR header ({part}channel list cut short)") from None
    return tuple(out)


def _part(h: dict, index: int, name: str) -> PartInfo:
    attrs = h["attrs"]
    label = f"part {index}: " if index else ""

    def get(key: str, size: int | None = None) -> bytes:
        if key not in attrs:
            raise FrameFormatError(f"{name}: {label}EXR header without {key} (a required attribute)")
        value = attrs[key][1]
        if size is not None and len(value) < size:
            raise FrameFormatError(f"{name}: {label}corrupt EXR header ({key} is {len(value)} bytes, "
                                   f"expected {size})")
        return value

    pname = attrs["name"][1].rstrip(b"\0").decode("utf-8", "replace") if "name" in attrs else ""
    if "type" in attrs:
        storage = attrs["type"][1].rstrip(b"\0").decode("latin-1")
    else:
        storage = ("deep" if h["deep"] else "") + ("tiledimage" if h["tiled"] else "scanlineimage")
        storage = storage.replace("deeptiledimage", "deeptile").replace("deepscanlineimage", "deepscanline")
    if storage not in ("scanlineimage", "tiledimage", "deepscanline", "deeptile"):
        raise FrameFormatError(f"{name}: {label}unknown EXR part type {storage!r} (expected scanlineimage "
                               "or tiledimage)")
    if storage.startswith("deep"):
        raise FrameFormatError(f"{name}: {label}deep data ({storage}) is not supported (expected a "
                               "scanline or tiled image)")
    x0, y0, x1, y1 = struct.unpack("<iiii", get("dataWindow", 16)[:16])
    if x1 < x0 or y1 < y0:
        raise FrameFormatError(f"{name}: {label}dataWindow ({x0}, {y0}) - ({x1}, {y1}) is empty or inverted "
                               "(expected xMin <= xMax and yMin <= yMax)")
    compression = get("compression", 1)[0]
    tile = None
    if storage == "tiledimage":
        tx, ty = struct.unpack("<II", get("tiles", 8)[:8])
        if tx < 1 or ty < 1:
            raise FrameFormatError(f"{name}: {label}tile size {tx}x{ty} (expected >= 1x1)")
        tile = (tx, ty)
    chunk_count = None
    if "chunkCount" in attrs:
        chunk_count, = struct.unpack("<i", get("chunkCount", 4)[:4])
    return PartInfo(pname, storage, compression, (x0, y0, x1, y1), _channels(get("channels"), name, label),
                    tile, chunk_count)


def read_header(src, name: str | None = None) -> ExrHeader:
    """Parse the headers of the EXR `src` (path or bytes) and check they fit the file.

    FrameFormatError names the file and what was wrong: not an EXR, a cut or corrupt header, an empty
    or inverted data window, a deep part, or a data window that needs more chunks than the file's
    offset table holds (or whose offsets point outside the file).
    """
    from denoiser.io.exr import describe_source

    name = name or describe_source(src)
    source = _Source(src, name)
    try:
        head = source.read(0, 8)
        if len(head) < 8 or head[:4] != _MAGIC:
            raise FrameFormatError(f"{name}: not an EXR file ({source.size} bytes; expected the EXR magic "
                                   "number 76 2f 31 01)")
        n = _FIRST_READ
        while True:
            buf = source.read(0, n)
            try:
                raw, end = _parse_headers(buf, name)
                break
            except _NeedMore as more:
                if len(buf) >= source.size or (more.exact and more.need > source.size):
                    raise FrameFormatError(f"{name}: truncated or corrupt EXR file (its header needs at "
                                           f"least {more.need} bytes, the file has {source.size})") from None
                n = min(max(n * 4, more.need), source.size)
            except _Corrupt as exc:
                raise FrameFormatError(f"{name}: corrupt EXR header ({exc})") from None
        parts = tuple(_part(h, i, name) for i, h in enumerate(raw))
        _check_chunks(source, parts, end, name)
        return ExrHeader(parts, source.size, end)
    finally:
        source.close()


def _check_chunks(source: _Source, parts: tuple[PartInfo, ...], end: int, name: str) -> None:
    """Each part's data window against the offset table the file can hold, before anything is allocated."""
    multi = len(parts) > 1 or any(p.chunk_count is not None for p in parts)
    counts = []
    for i, p in enumerate(parts):
        label = f"part {i} ({p.name}): " if multi else ""
        if p.chunk_count is not None:
            if p.chunk_count < p.min_chunks or (p.exact_chunks and p.chunk_count != p.min_chunks):
                raise FrameFormatError(
                    f"{name}: {label}dataWindow {p.width}x{p.height} needs {p.min_chunks} chunks but chunkCount "
                    f"is {p.chunk_count}: corrupt header (expected a data window that matches the pixel data)")
            counts.append(p.chunk_count)
        else:
            counts.append(p.min_chunks)
    table = 8 * sum(counts)
    if end + table > source.size:
        sizes = ", ".join(f"{p.width}x{p.height}" for p in parts)
        raise FrameFormatError(
            f"{name}: truncated or corrupt EXR file (dataWindow {sizes} needs {sum(counts)} chunks, but the "
            f"file's {source.size} bytes cannot hold their {table}-byte offset table after the {end}-byte "
            "header; expected a data window that matches the pixel data)")
    pos = end
    for i, (p, n) in enumerate(zip(parts, counts, strict=True)):
        offsets = np.frombuffer(source.read(pos, 8 * n), dtype="<u8")
        pos += 8 * n
        bad = np.flatnonzero((offsets < end + table) | (offsets >= source.size))
        if bad.size:
            k = int(bad[0])
            label = f"part {i} ({p.name}): " if multi else ""
            raise FrameFormatError(
                f"{name}: truncated or corrupt EXR file ({label}chunk {k} of {n} is at byte {int(offsets[k])}, "
                f"outside the pixel data at bytes {end + table}-{source.size}; dataWindow {p.width}x{p.height}: "
                "expected a data window that matches the pixel data)")


def check_decode_budget(src, limit: int | None = MAX_DECODED_BYTES, name: str | None = None) -> ExrHeader:
    """The header of `src` (path or bytes), after checking that decoding it takes at most `limit` bytes.

    The decoded size is the sum over parts of channels x samples (honouring x/y sampling) x bytes per
    sample (half 2, float and uint 4), from the header alone. DecodeBudgetError (a FrameFormatError)
    names the file, the size and the limit (`max_decoded_bytes`); None means no limit.
    """
    header = read_header(src, name)
    if limit is not None and header.decoded_bytes > limit:
        from denoiser.io.exr import describe_source

        raise DecodeBudgetError(name or describe_source(src), header.describe(), header.decoded_bytes, limit)
    return header
