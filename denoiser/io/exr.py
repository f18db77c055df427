"""Read every channel of an EXR from a path or from bytes (an HTTP body), with errors that name the file.

Multi-part files are merged: a part's channels keep their names, prefixed with the part's name
(``<part>.<channel>``) when they do not already carry it, so Blender's multi-part multilayer files and
single-part ones look the same to :mod:`denoiser.io.layout`.

The header is read and checked first (:mod:`denoiser.io.header`): a data window the file cannot hold,
or channels whose decoded size exceeds `max_decoded_bytes`, is refused before any pixel is decoded.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np
import OpenEXR

from denoiser.io.canonical import FrameFormatError
from denoiser.io.header import MAX_DECODED_BYTES, check_decode_budget

_MAGIC = b"\x76\x2f\x31\x01"


def describe_source(src) -> str:
    """How a path or a bytes body is named in messages."""
    if isinstance(src, (bytes, bytearray, memoryview)):
        return f"<{len(src)} bytes>"
    return str(src)


def _check_magic(head: bytes, name: str) -> None:
    if len(head) < 4:
        raise FrameFormatError(f"{name}: not an EXR file (only {len(head)} bytes)")
    if head[:4] != _MAGIC:
        raise FrameFormatError(f"{name}: not an EXR file (bad magic number {head[:4]!r})")


def read_exr(src, max_decoded_bytes: int | None = MAX_DECODED_BYTES) -> dict[str, np.ndarray]:
    """Every channel of the EXR `src` (path or bytes) as a 2-D array (float16/float32/uint32).

    Raises FrameFormatError naming the file: missing, not an EXR, truncated or corrupt (a header that
    does not fit the file is found before decoding), channels of different resolutions (sub-sampled
    channels are not supported); DecodeBudgetError (a FrameFormatError) if its channels would take more
    than `max_decoded_bytes` decoded (default 4 GiB, None: no limit), checked from the header alone.
    """
    name = describe_source(src)
    if isinstance(src, (bytes, bytearray, memoryview)):
        data = bytes(src)
        _check_magic(data[:4], name)
        opener = io.BytesIO(data)
    else:
        path = Path(os.fspath(src))
        if not path.exists():
            raise FrameFormatError(f"{name}: no such file")
        if not path.is_file():
            raise FrameFormatError(f"{name}: not a file")
        try:
            with open(path, "rb") as fh:
                _check_magic(fh.read(4), name)
        except OSError as exc:
            raise FrameFormatError(f"{name}: cannot be read ({exc.strerror or exc})") from exc
        opener = str(path)
    check_decode_budget(src, max_decoded_bytes, name)
    try:
        with OpenEXR.File(opener, separate_channels=True) as f:
            parts = f.parts
            if not parts:  # OpenEXR prints a warning and yields no parts when pixel data is cut short
                raise FrameFormatError(f"{name}: truncated or corrupt EXR file "
                                       "(its pixel data cannot be read)")
            out: dict[str, np.ndarray] = {}
            for part in parts:
                pname = part.name() if len(parts) > 1 else ""
                for cname, ch in part.channels.items():
                    key = cname if not pname or cname.startswith(pname + ".") else f"{pname}.{cname}"
                    out[key] = np.asarray(ch.pixels)
    except FrameFormatError:
        raise
    except Exception as exc:  # OpenEXR raises RuntimeError/ValueError with varying texts
        raise FrameFormatError(f"{name}: truncated or corrupt EXR file ({exc})") from exc
    if not out:
        raise FrameFormatError(f"{name}: the EXR file has no channels")
    shapes = {a.shape for a in out.values()}
    if len(shapes) != 1:
        listing = ", ".join(f"{k} {v.shape[1]}x{v.shape[0]}" for k, v in sorted(out.items()))
        raise FrameFormatError(f"{name}: channels of different resolutions (sub-sampled channels are not "
                               f"supported): {listing}")
    return out
