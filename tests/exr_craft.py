"""Hand-made EXR files for the header tests: decompression bombs and corrupted headers, built in
milliseconds without encoding gigabytes."""

from __future__ import annotations

import io
import struct

import numpy as np
import OpenEXR

_DW = b"dataWindow\0box2i\0" + struct.pack("<i", 16)


def _header_end(data: bytes) -> int:
    """Where the offset table of a one-chunk file starts: the entry that points right past itself."""
    start = data.index(_DW)
    for p in range(start, len(data) - 8):
        if struct.unpack_from("<Q", data, p)[0] == p + 8:
            return p
    raise AssertionError("no offset table found")


def zip_bomb(width: int, height: int, channels: int, dtype=np.float32) -> bytes:
    """A valid ZIP scanline EXR of `channels` constant (zero) channels of width x height.

    One 16-line chunk is encoded by OpenEXR and repeated for every block of 16 lines, so a file that
    decodes to gigabytes is built (and is) a few MB. `height` must be a multiple of 16.
    """
    assert height % 16 == 0
    strip = np.zeros((16, width), dtype)
    buf = io.BytesIO()
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                      {f"c{i:03d}": strip for i in range(channels)}) as f:
        f.write(buf)
    small = buf.getvalue()
    end = _header_end(small)
    chunk = small[end + 8:]
    header = bytearray(small[:end])
    for key in (b"dataWindow", b"displayWindow"):
        at = header.index(key + b"\0box2i\0") + len(key) + 7 + 4
        struct.pack_into("<iiii", header, at, 0, 0, width - 1, height - 1)
    n = height // 16
    base = end + 8 * n
    table = np.arange(n, dtype="<u8") * len(chunk) + base
    body = b"".join(struct.pack("<i", 16 * i) + chunk[4:] for i in range(n))
    return bytes(header) + table.tobytes() + body


def data_window_at(data: bytes) -> int:
    """Byte offset of the (xMin, yMin, xMax, yMax) int32s of the first dataWindow attribute."""
    return data.index(_DW) + len(_DW)


def flip_bit(data: bytes, byte: int, bit: int) -> bytes:
    out = bytearray(data)
    out[byte] ^= 1 << bit
    return bytes(out)
