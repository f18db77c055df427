"""The canonical EXR layout (docs/design.md §3.5): one part, scanline, ZIP by default.

``R G B`` noisy colour · ``albedo.R/G/B`` · ``N.X/Y/Z`` · ``Z`` depth · ``P.X/Y/Z`` ·
``motion.X/Y`` (pixels, previous − current) · ``id`` (UINT) · ``emission.R/G/B``.
Misses are written as depth ``inf``. Half outputs are clamped to the half range (±65504, NaN -> 0)
and the writers return how many values that changed.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import OpenEXR

from denoiser.frame import Frame, GBuffer, Reshade
from denoiser.io.encode import encode_scanline, fast_encoding

COMPRESSIONS = {
    "none": OpenEXR.NO_COMPRESSION,
    "zip": OpenEXR.ZIP_COMPRESSION,
    "zips": OpenEXR.ZIPS_COMPRESSION,
    "piz": OpenEXR.PIZ_COMPRESSION,
    "rle": OpenEXR.RLE_COMPRESSION,
    "dwaa": OpenEXR.DWAA_COMPRESSION,
}

# field -> channel names, in the canonical layout
CANONICAL = {
    "color": ("R", "G", "B"),
    "albedo": ("albedo.R", "albedo.G", "albedo.B"),
    "normal": ("N.X", "N.Y", "N.Z"),
    "depth": ("Z",),
    "position": ("P.X", "P.Y", "P.Z"),
    "motion": ("motion.X", "motion.Y"),
    "object_id": ("id",),
    "emission": ("emission.R", "emission.G", "emission.B"),
}

HALF_MAX = 65504.0
"""The largest finite half float: half outputs are clamped to ±HALF_MAX (a larger value would be inf)."""


class FrameFormatError(ValueError):
    """A file that is not a readable frame: names the file and what was wrong."""


RESHADE_BLOCK = 4
"""The block size the tracer's re-shaded samples are rendered and read for by default: the denoiser's default
``antilag_block`` (tests/test_reshade.py checks the two agree)."""

RESHADE_CHANNELS = ("reshade.R", "reshade.G", "reshade.B")
"""The renderer's re-shaded samples (`denoiser.frame.Reshade`), optional, float32 at full resolution: each
sample's radiance in the previous frame's scene at the pixel it was traced for, NaN at every other pixel.
The reader groups them by the denoiser's ``antilag_block`` (at most one sample per block)."""


def reshade_planes(reshade: Reshade, height: int, width: int) -> dict[str, np.ndarray]:
    """`reshade` as the :data:`RESHADE_CHANNELS` planes (NaN where no sample)."""
    img = np.full((height * width, 3), np.nan, np.float32)
    has = reshade.pixel >= 0
    img[reshade.pixel[has]] = reshade.color[has]
    img = img.reshape(height, width, 3)
    return {c: np.ascontiguousarray(img[..., i]) for i, c in enumerate(RESHADE_CHANNELS)}


class ReshadeBlockError(FrameFormatError):
    """Re-shaded samples denser than the block they are read for (rendered for a smaller block)."""


def reshade_from_planes(planes, block: int, source: str = "") -> Reshade:
    """The `Reshade` of the :data:`RESHADE_CHANNELS` planes (R, G, B), one sample per `block` x `block`
    block; FrameFormatError naming `source` when a block holds more than one (the file was rendered for
    a smaller block: set antilag_block to it; ReshadeBlockError) or a sample is finite in some channels only."""
    r, g, b = (np.asarray(p, np.float32) for p in planes)
    h, w = r.shape
    if not 2 <= int(block) <= 16:
        raise FrameFormatError(f"{source}: reshade: block {block}, expected 2..16 (the denoiser's antilag_block)")
    given = [~np.isnan(p) for p in (r, g, b)]  # NaN: no sample (an infinite one is sanitized by Frame)
    has = given[0] | given[1] | given[2]
    if not np.array_equal(has, given[0] & given[1] & given[2]):
        y, x = np.argwhere(has & ~(given[0] & given[1] & given[2]))[0]
        raise FrameFormatError(f"{source}: reshade: pixel ({x}, {y}) has a sample in some of "
                               f"{', '.join(RESHADE_CHANNELS)} only (expected all three set, or all NaN)")
    gh, gw = -(-h // block), -(-w // block)
    ys, xs = np.nonzero(has)
    gy, gx = ys // block, xs // block
    count = np.zeros((gh, gw), np.int32)
    np.add.at(count, (gy, gx), 1)
    if (count > 1).any():
        by, bx = np.argwhere(count > 1)[0]
        raise ReshadeBlockError(f"{source}: reshade: block ({bx}, {by}) of {block}x{block} pixels holds "
                               f"{count[by, bx]} samples (expected at most one: rendered for a smaller block? "
                               "set antilag_block to the renderer's reshade block)")
    pixel = np.full((gh, gw), -1, np.int32)
    pixel[gy, gx] = ys * w + xs
    color = np.zeros((gh, gw, 3), np.float32)
    color[gy, gx] = np.stack([r[ys, xs], g[ys, xs], b[ys, xs]], -1)
    return Reshade(int(block), pixel, color)


def reshade_of(ch, block: int | None, source: str = "") -> Reshade | None:
    """The re-shaded samples in channels `ch` (:data:`RESHADE_CHANNELS`), per `block` block; None where the
    file has none or `block` is None (not read). Raises as :func:`reshade_from_planes`."""
    if block is None or not all(c in ch for c in RESHADE_CHANNELS):
        return None
    return reshade_from_planes([ch[c] for c in RESHADE_CHANNELS], block, source)


def to_half(a: np.ndarray) -> tuple[np.ndarray, int]:
    """`a` as float16, clamped to ±HALF_MAX with NaN set to 0, and how many values that changed.

    Already float16 (``Denoiser.denoise(frame, half=True)``, converted on the device): only its infinite
    and NaN values are set and counted; a value rounded to ±HALF_MAX from just above it is not counted."""
    a = np.asarray(a)
    if a.dtype == np.float16:
        bits = a.view(np.uint16)
        special = (bits & 0x7C00) == 0x7C00  # exponent all ones: ±inf or NaN
        bad = int(np.count_nonzero(special))
        if bad:
            a = a.copy()
            nan = special & ((bits & 0x03FF) != 0)
            a[special] = np.copysign(np.float16(HALF_MAX), a[special])
            a[nan] = 0
        return a, bad
    if a.size and a.dtype.kind == "f" and -HALF_MAX <= a.min() and a.max() <= HALF_MAX:  # NaN fails both
        return a.astype(np.float16), 0  # the common case: two reductions and one cast, no temporaries
    a = np.asarray(a, dtype=np.float32)
    ok = np.abs(a) <= HALF_MAX  # False for NaN and ±inf too
    bad = a.size - int(np.count_nonzero(ok))
    if bad:
        a = np.where(ok, a, np.where(np.isnan(a), 0.0, np.copysign(HALF_MAX, a))).astype(np.float32)
    return a.astype(np.float16), bad


def part_path(path: str | os.PathLike) -> Path:
    """The temporary file an output is written to before it is renamed into place."""
    path = Path(path)
    return path.with_name(path.name + ".part")


def remove_part(path: str | os.PathLike) -> None:
    """Remove `path`'s temporary ``.part`` file if one is there."""
    try:
        part_path(path).unlink()
    except (FileNotFoundError, NotADirectoryError):
        pass


Window = tuple[int, int, int, int]
"""An EXR box: xMin, yMin, xMax, yMax (inclusive)."""


def _write_bytes(path: Path, data: bytes) -> None:
    """Write an encoded file's bytes to `path` (its ``.part``): where the encoder's output meets the disk."""
    with open(path, "wb") as fh:
        fh.write(data)


def _write(path: str | os.PathLike, channels: dict[str, np.ndarray], compression: str,
           windows: tuple[Window, Window] | None = None, num_threads: int = -1) -> None:
    if compression not in COMPRESSIONS:
        raise ValueError(f"compression: {compression!r} is not one of {', '.join(COMPRESSIONS)}")
    header = {"compression": COMPRESSIONS[compression], "type": OpenEXR.scanlineimage}
    if windows is not None:
        (x0, y0, x1, y1), display = windows
        h, w = next(iter(channels.values())).shape
        if (x1 - x0 + 1, y1 - y0 + 1) != (w, h):
            raise ValueError(f"windows: the data window {windows[0]} is {x1 - x0 + 1}x{y1 - y0 + 1}, the image "
                             f"{w}x{h}")
        header["dataWindow"] = (np.array([x0, y0], np.int32), np.array([x1, y1], np.int32))
        header["displayWindow"] = (np.array(display[:2], np.int32), np.array(display[2:], np.int32))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = part_path(path)
    try:
        if fast_encoding(compression):  # NONE/ZIP/ZIPS: our encoder, ISA-L deflate (denoiser.io.encode)
            _write_bytes(tmp, encode_scanline(channels, compression, windows))
        else:
            pixels = {k: np.ascontiguousarray(v) for k, v in channels.items()}
            threads = {} if num_threads < 0 else {"num_threads": num_threads}  # < 0: OpenEXR's global count
            with OpenEXR.File(header, pixels, **threads) as f:
                f.write(str(tmp))
        os.replace(tmp, path)  # a reader never sees a half-written file
    except BaseException:  # disk full, interrupted...: no half-written .part is left behind
        remove_part(path)
        raise


def write_canonical(path, frame: Frame, half: bool = False, compression: str = "zip") -> int:
    """Write `frame` in the canonical layout (float32 unless `half`; depth and motion stay float).

    Returns how many values were clamped to the half range (±65504, NaN -> 0): 0 unless `half`.
    """
    g = frame.gbuffer
    ch: dict[str, np.ndarray] = {}
    clamped = 0
    for name, arr in (("color", frame.color), ("albedo", g.albedo), ("normal", g.normal),
                      ("position", g.position), ("emission", g.emission)):
        if arr is not None:
            for i, c in enumerate(CANONICAL[name]):
                if half:
                    ch[c], n = to_half(arr[..., i])
                    clamped += n
                else:
                    ch[c] = arr[..., i].astype(np.float32)
    ch["Z"] = g.depth.astype(np.float32)
    if g.motion is not None:
        ch["motion.X"] = g.motion[..., 0].astype(np.float32)
        ch["motion.Y"] = g.motion[..., 1].astype(np.float32)
    if g.object_id is not None:
        ch["id"] = g.object_id.astype(np.uint32)
    if frame.reshade is not None:  # float32 always (NaN marks the pixels without a sample)
        ch.update(reshade_planes(frame.reshade, *g.depth.shape))
    _write(path, ch, compression)
    return clamped


def image_channels(rgb: np.ndarray, aovs: dict[str, np.ndarray] | None = None,
                   half: bool = True) -> tuple[dict[str, np.ndarray], int]:
    """The channels of a denoised image (``R G B`` + ``<aov>.Y``) and how many values were clamped to
    the half range (0 unless `half`)."""
    ch, clamped = {}, 0
    if half:  # the colour converted at once (a plane of an interleaved array is a slow strided view)
        rgb, clamped = to_half(rgb)
    ch.update({c: np.ascontiguousarray(rgb[..., i], dtype=None if half else np.float32) for i, c in enumerate("RGB")})
    planes = {f"{name}.Y": a for name, a in (aovs or {}).items()}
    for c, a in planes.items():
        if half:
            ch[c], n = to_half(a)
            clamped += n
        else:
            ch[c] = np.ascontiguousarray(a, dtype=np.float32)
    return ch, clamped


def write_image(path, rgb: np.ndarray, aovs: dict[str, np.ndarray] | None = None, half: bool = True,
                compression: str = "zip", windows: tuple[Window, Window] | None = None,
                num_threads: int = -1) -> int:
    """Write a denoised image: ``R G B`` plus single-channel AOVs as ``<name>.Y`` (e.g. variance.Y).

    Half (the default) clamps to ±65504 and sets NaN to 0; returns how many values that changed.
    `windows` (data window, display window) places the pixels as in the source (overscan, crops); by
    default both are ``(0, 0)-(w-1, h-1)``. `num_threads`: OpenEXR's encoding threads (-1: its global count),
    for the compressions :mod:`denoiser.io.encode` does not write (NONE, ZIP and ZIPS are written there,
    on this thread).
    """
    ch, clamped = image_channels(rgb, aovs, half)
    _write(path, ch, compression, windows, num_threads)
    return clamped


def read_channels(path) -> dict[str, np.ndarray]:
    """Every channel of a one-part EXR as 2-D arrays; FrameFormatError naming the file if unreadable."""
    path = Path(path)
    if not path.is_file():
        raise FrameFormatError(f"{path}: no such file")
    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            return {k: np.array(c.pixels) for k, c in f.channels().items()}
    except Exception as exc:  # OpenEXR raises RuntimeError/IOError with varying texts
        raise FrameFormatError(f"{path}: not a readable EXR file ({exc})") from exc


def frame_from_channels(ch: dict[str, np.ndarray], index: int = 0, source: str = "",
                        reshade_block: int | None = RESHADE_BLOCK) -> Frame:
    """Build a Frame from canonical channel names; FrameFormatError lists what is there if incomplete.
    Re-shaded samples (:data:`RESHADE_CHANNELS`) are read per `reshade_block` block (None: not read)."""

    def get(name, required):
        names = CANONICAL[name]
        have = [c for c in names if c in ch]
        if not have:
            if required:
                raise FrameFormatError(f"{source}: missing channels {', '.join(names)} ({name}); the file has: "
                                       f"{', '.join(sorted(ch))}")
            return None
        if len(have) != len(names):
            raise FrameFormatError(f"{source}: {name} needs {', '.join(names)}, only {', '.join(have)} present")
        if name == "object_id":
            return ch[names[0]].astype(np.uint32)
        arrs = [ch[c].astype(np.float32) for c in names]
        return arrs[0] if len(arrs) == 1 else np.stack(arrs, axis=-1)

    color = get("color", True)
    g = GBuffer(normal=get("normal", True), depth=get("depth", True), albedo=get("albedo", False),
                position=get("position", False), object_id=get("object_id", False),
                motion=get("motion", False), emission=get("emission", False))
    return Frame(color, g, index=index, reshade=reshade_of(ch, reshade_block, source))


def read_canonical(path, index: int = 0, reshade_block: int | None = RESHADE_BLOCK) -> Frame:
    """Read a canonical-layout EXR written by :func:`write_canonical` (or any tool using its names)."""
    return frame_from_channels(read_channels(path), index=index, source=str(path), reshade_block=reshade_block)
