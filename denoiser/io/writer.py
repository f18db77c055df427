"""Outputs that drop into a comp: a copy of the source EXR with some channels replaced or added.

    chans = source_channels("render/0001.exr")          # from the header alone, no pixel decoded
    write_edited_copy("render/0001.exr", "out/0001.exr",
                      {"ViewLayer.Denoised.R": r, "ViewLayer.Denoised.G": g, "ViewLayer.Denoised.B": b},
                      near={"ViewLayer.Denoised.R": "ViewLayer.Combined.R", ...})

Every channel that is not edited keeps its pixels bit for bit and its pixel type (half, float, uint),
every part keeps its header (every attribute: Cryptomatte manifests, camera matrices, frame, owner...,
the data and display windows, tiling, line order) and its compression, unless that compression is lossy
(B44, B44A, DWAA, DWAB: re-encoding would change the untouched channels again), in which case the copy
is ZIP (lossless), or a compression is asked for. Channel names are those :func:`denoiser.io.read_exr`
gives (in a multi-part file, prefixed with the part's name where the part's own names do not carry
it), so the names a layout plan uses can be edited directly; a new channel goes into the part of the
existing channel it is `near`, named the way that part names its channels, or, in a file that gives each
pass a part of its own (Blender 4.x/5.x: part ``ViewLayer.Combined``), into a new part named after its pass.

Why the OpenEXR binding and not OpenImageIO for this copy (measured on a 640x360, 42-channel
Blender-like frame, one thread each): the binding decodes in 166 ms CPU vs 458 ms and writes in
1116 ms vs 2000 ms, keeps uint32 channels exact (OpenImageIO converts them through float: values
above 2^24 change) and adds no attribute (OpenImageIO's EXR writer adds a ``capDate`` of the time of
writing), so the copy is exact where OpenImageIO's would not be.

Outputs are written to ``<name>.part`` and renamed when complete; nothing is left on error.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import OpenEXR

from denoiser.io.canonical import COMPRESSIONS, FrameFormatError, part_path, remove_part

LOSSY = ("b44", "b44a", "dwaa", "dwab")
"""Compressions that change pixels: a copy of a file that uses one is written as ZIP."""

# every compression of the binding by value: ZIP_COMPRESSION -> "zip" (COMPRESSIONS' names), "htj2k256"...
_NAMES = {int(v): "none" if k == "NO_COMPRESSION" else k.removesuffix("_COMPRESSION").lower()
          for k, v in OpenEXR.Compression.__members__.items()}
_PIXEL_TYPES = {0: "uint", 1: "half", 2: "float"}
_DTYPES = {"uint": np.dtype(np.uint32), "half": np.dtype(np.float16), "float": np.dtype(np.float32)}


@dataclass(frozen=True)
class SourceChannel:
    """One channel of a source EXR: its name as the reader gives it, its part and name there, its type."""

    name: str
    part: int
    channel: str
    pixel_type: str  # "half", "float" or "uint"

    @property
    def dtype(self) -> np.dtype:
        return _DTYPES[self.pixel_type]


def merged_name(part_name: str, channel: str, nparts: int) -> str:
    """The name :func:`denoiser.io.read_exr` gives `channel` of part `part_name` in a file of `nparts`."""
    if nparts <= 1 or not part_name or channel.startswith(part_name + "."):
        return channel
    return f"{part_name}.{channel}"


def source_channels(src: str | os.PathLike) -> dict[str, SourceChannel]:
    """Every channel of the EXR `src` (merged names, see the module doc), read from its header only.

    FrameFormatError naming the file if it is not a readable EXR."""
    from denoiser.io.header import read_header

    hdr = read_header(os.fspath(src))
    out: dict[str, SourceChannel] = {}
    n = len(hdr.parts)
    for pi, part in enumerate(hdr.parts):
        for c in part.channels:
            name = merged_name(part.name, c.name, n)
            out[name] = SourceChannel(name, pi, c.name, _PIXEL_TYPES.get(c.pixel_type, "float"))
    return out


def windows(src: str | os.PathLike, channel: str | None = None) -> tuple[tuple[int, int, int, int],
                                                                       tuple[int, int, int, int]]:
    """The data window and the display window (xMin, yMin, xMax, yMax, inclusive) of the part of `src`
    that holds `channel` (a merged name, see the module doc; None or not found: the first part)."""
    try:
        parts = OpenEXR.File(os.fspath(src), header_only=True).parts
        h = parts[0].header
        if channel is not None and len(parts) > 1:
            for p in parts:
                if any(merged_name(p.name(), c.name, len(parts)) == channel for c in p.header["channels"]):
                    h = p.header
                    break
    except Exception as exc:  # OpenEXR raises RuntimeError/IOError with varying texts
        raise FrameFormatError(f"{src}: not a readable EXR file ({exc})") from exc

    def box(v):
        (x0, y0), (x1, y1) = v
        return int(x0), int(y0), int(x1), int(y1)

    return box(h["dataWindow"]), box(h["displayWindow"])


def _own_part(part, nparts: int, name: str) -> str | None:
    """The part a new channel `name` gets when the file gives each pass a part of its own named after it
    (``ViewLayer.Combined`` holding ``ViewLayer.Combined.R/G/B/A``): ``ViewLayer.Denoised`` for
    ``ViewLayer.Denoised.R``. None where the file does not (one part, or parts that hold several passes)."""
    pname = part.name()
    if nparts <= 1 or not pname or "." not in name:
        return None
    if not all(c.startswith(pname + ".") and "." not in c[len(pname) + 1:] for c in part.channels):
        return None
    own = name.rsplit(".", 1)[0]
    return own if own != pname else None


def copy_compression(source: str, asked: str | None = None) -> str:
    """The compression of a copy of a part compressed with `source`: `asked` if given, else `source`
    unless it is lossy (then ``zip``)."""
    if asked:
        return asked
    return "zip" if source in LOSSY else source


def write_edited_copy(src: str | os.PathLike, dst: str | os.PathLike, edits: Mapping[str, np.ndarray],
                      near: Mapping[str, str] | None = None, compression: str | None = None,
                      num_threads: int = -1) -> list[tuple[str, str]]:
    """Write `dst`: a copy of the EXR `src` with the channels of `edits` replaced (existing names) or
    added (new names, into the part of ``near[name]``), each written in its array's dtype (float16,
    float32 or uint32; 2-D, the part's data window).

    `compression` (a name of :data:`denoiser.io.COMPRESSIONS`) overrides every part's; otherwise each
    part keeps its own, lossy ones becoming ZIP. Returns each part's (source, written) compression.
    FrameFormatError (naming the file) for an unreadable source, an edit whose shape or dtype does not
    fit, or a new channel without an existing `near` channel; the output is then not written."""
    if compression is not None and compression not in COMPRESSIONS:
        raise ValueError(f"compression: {compression!r} is not one of {', '.join(COMPRESSIONS)}")
    near = dict(near or {})
    try:
        f = OpenEXR.File(os.fspath(src), separate_channels=True, num_threads=num_threads)
        parts = list(f.parts)
    except Exception as exc:
        raise FrameFormatError(f"{src}: not a readable EXR file ({exc})") from exc
    if not parts:
        raise FrameFormatError(f"{src}: truncated or corrupt EXR file (its pixel data cannot be read)")
    index: dict[str, tuple[int, str]] = {}
    for pi, p in enumerate(parts):
        for cname in p.channels:
            index[merged_name(p.name(), cname, len(parts))] = (pi, cname)
    added: dict[int, dict[str, object]] = {}  # part index -> new parts beside it (name -> Part)
    for name, arr in edits.items():
        arr = np.asarray(arr)
        if arr.dtype not in _DTYPES.values():
            raise FrameFormatError(f"{dst}: channel {name}: expected float16, float32 or uint32 pixels, got "
                                   f"{arr.dtype.name}")
        if name in index:
            pi, cname = index[name]
            part = parts[pi]
        else:
            anchor = near.get(name)
            if anchor not in index:
                raise FrameFormatError(f"{src}: no channel {anchor!r} to put the new channel {name!r} beside")
            pi, acname = index[anchor]
            part, pname, cname = parts[pi], parts[pi].name(), name
            own = _own_part(part, len(parts), name)
            if own is not None:  # one pass per part (Blender 4.x/5.x): the new pass gets a part of its own
                beside = added.setdefault(pi, {})
                if own not in beside:
                    header = {k: v for k, v in part.header.items() if k not in ("channels", "chunkCount", "name")}
                    beside[own] = OpenEXR.Part(header, {}, name=own)
                part = beside[own]
            elif len(parts) > 1 and pname and not acname.startswith(pname + ".") and name.startswith(pname + "."):
                cname = name[len(pname) + 1:]  # the part names its channels without its own prefix
        shape = (parts[pi].height(), parts[pi].width())  # a new part has the data window of its neighbour
        if arr.shape != shape:
            got = f"{arr.shape[1]}x{arr.shape[0]}" if arr.ndim == 2 else f"of shape {arr.shape}"
            raise FrameFormatError(f"{src}: channel {name}: the new pixels are {got}, the part's data window "
                                   f"is {shape[1]}x{shape[0]}")
        pixels = np.ascontiguousarray(arr)
        if cname in part.channels:
            part.channels[cname].pixels = pixels
        else:
            part.channels[cname] = OpenEXR.Channel(cname, pixels)
    parts = [q for pi, p in enumerate(parts) for q in (p, *added.get(pi, {}).values())]
    written = []
    for p in parts:
        have = _NAMES[int(p.header["compression"])]
        want = copy_compression(have, compression)
        if want != have:
            p.header["compression"] = COMPRESSIONS[want]
        written.append((have, want))
    if added:
        f = OpenEXR.File(parts, num_threads=num_threads)
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = part_path(dst)
    try:
        f.write(str(tmp))
        os.replace(tmp, dst)  # a reader never sees a half-written file
    except BaseException:
        remove_part(dst)
        raise
    return written


__all__ = ["LOSSY", "SourceChannel", "merged_name", "source_channels", "windows", "copy_compression",
           "write_edited_copy"]
