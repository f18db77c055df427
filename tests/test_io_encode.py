"""The fast EXR writer (denoiser/io/encode.py): what it writes, OpenEXR and OpenImageIO read back
bit-exact, at every size class, for each compression it writes; NONE is byte-identical to OpenEXR's
own output; bad input is refused before anything is written; without ISA-L the writers fall back to
OpenEXR."""

from __future__ import annotations

import gzip
import io
import struct

import numpy as np
import OpenEXR
import pytest

from denoiser.io import encode, read_exr, read_header, write_image
from denoiser.io.encode import ENCODED, encode_scanline, fast_encoding

SIZES = [(1, 1), (1, 37), (29, 1), (15, 4), (16, 16), (17, 5), (33, 40), (96, 160)]
"""(h, w): single pixel, 1xN and Nx1, under one 16-line chunk, exactly one, one and a line, odd."""

OPENEXR_IDS = {"none": OpenEXR.NO_COMPRESSION, "zip": OpenEXR.ZIP_COMPRESSION, "zips": OpenEXR.ZIPS_COMPRESSION}


def _channels(h: int, w: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    smooth = np.add.outer(np.arange(h), np.arange(w)).astype(np.float32) / max(h + w, 1)
    return {
        "R": smooth.astype(np.float16),  # compressible
        "G": rng.random((h, w)).astype(np.float16),  # noise
        "B": np.zeros((h, w), np.float16),
        "Z": (rng.random((h, w)) * 1e4).astype(np.float32),
        "id": rng.integers(0, 2**32, (h, w), dtype=np.uint32),
        "ViewLayer.Denoised.variance.with.a.long.name.Y": smooth * np.float32(-3.5),  # > 31 bytes: long names
    }


def _read_openexr(data: bytes):
    with OpenEXR.File(io.BytesIO(data), separate_channels=True) as f:
        pixels = {k: np.array(c.pixels) for k, c in f.channels().items()}
        header = dict(f.header())
        return pixels, tuple(int(v) for v in (*header["dataWindow"][0], *header["dataWindow"][1])), \
            tuple(int(v) for v in (*header["displayWindow"][0], *header["displayWindow"][1])), header["compression"]


@pytest.mark.skipif(not fast_encoding("zip"), reason="isal is not installed")
@pytest.mark.parametrize("compression", ENCODED)
@pytest.mark.parametrize("h,w", SIZES)
def test_openexr_reads_back_every_bit(h, w, compression):
    ch = _channels(h, w, seed=h * 1000 + w)
    windows = ((-7, 3, -7 + w - 1, 3 + h - 1), (0, 0, 199, 99))  # an offset data window (overscan)
    data = encode_scanline(ch, compression, windows)
    got, data_window, display_window, comp = _read_openexr(data)
    assert (data_window, display_window) == windows
    assert comp == OPENEXR_IDS[compression]
    assert set(got) == set(ch)
    for name, a in ch.items():
        assert got[name].dtype == a.dtype, name
        assert np.array_equal(got[name].view(np.uint8), a.view(np.uint8)), name  # bit-exact, -0 and NaN too
    assert read_header(data).decoded_bytes == sum(a.nbytes for a in ch.values())


@pytest.mark.skipif(not fast_encoding("zip"), reason="isal is not installed")
@pytest.mark.parametrize("compression", ENCODED)
def test_openimageio_reads_it(tmp_path, compression):
    oiio = pytest.importorskip("OpenImageIO")
    h, w = 33, 40
    ch = _channels(h, w)
    path = tmp_path / "frame.exr"
    path.write_bytes(encode_scanline(ch, compression, ((2, 5, 2 + w - 1, 5 + h - 1), (0, 0, 63, 63))))
    inp = oiio.ImageInput.open(str(path))
    assert inp is not None, oiio.geterror()
    try:
        spec = inp.spec()
        assert (spec.x, spec.y, spec.width, spec.height) == (2, 5, w, h)
        assert (spec.full_width, spec.full_height) == (64, 64)
        pixels = inp.read_image(0, 0, 0, spec.nchannels, "float")
        names = list(spec.channelnames)
    finally:
        inp.close()
    for name in ("R", "G", "B", "Z"):
        assert np.array_equal(pixels[..., names.index(name)], ch[name].astype(np.float32)), name


@pytest.mark.skipif(not fast_encoding("none"), reason="isal is not installed")
def test_uncompressed_output_is_openexrs_to_the_byte():
    """With no deflate stream in the file, every byte (header, offset table, chunks) is OpenEXR's."""
    ch = _channels(21, 13)
    buf = io.BytesIO()
    with OpenEXR.File({"compression": OpenEXR.NO_COMPRESSION, "type": OpenEXR.scanlineimage}, dict(ch)) as f:
        f.write(buf)
    assert encode_scanline(ch, "none") == buf.getvalue()


@pytest.mark.skipif(not fast_encoding("zip"), reason="isal is not installed")
@pytest.mark.parametrize("compression", ENCODED)
def test_lines_encoded_in_groups_give_the_same_file(monkeypatch, compression):
    """The scan lines are encoded GROUP_LINES at a time: any group size writes the same bytes."""
    ch = _channels(75, 19, seed=4)
    whole = encode_scanline(ch, compression)  # 75 lines: one group
    for group in (16, 32, 48):
        monkeypatch.setattr(encode, "GROUP_LINES", group)
        assert encode_scanline(ch, compression) == whole, group
    got, *_ = _read_openexr(whole)
    assert all(np.array_equal(got[k].view(np.uint8), a.view(np.uint8)) for k, a in ch.items())


@pytest.mark.skipif(not fast_encoding("zip"), reason="isal is not installed")
def test_big_endian_arrays_are_written_little_endian():
    ch = {"R": np.arange(60, dtype=">f4").reshape(6, 10), "id": np.arange(60, dtype=">u4").reshape(6, 10)}
    got, *_ = _read_openexr(encode_scanline(ch, "zip"))
    assert np.array_equal(got["R"], ch["R"]) and np.array_equal(got["id"], ch["id"])


def _chunk_sizes(data: bytes, lines: int, h: int) -> list[int]:
    header = read_header(data)
    n = -(-h // lines)
    offsets = struct.unpack_from(f"<{n}Q", data, header.header_end)
    return [struct.unpack_from("<ii", data, o)[1] for o in offsets]


@pytest.mark.skipif(not fast_encoding("zip"), reason="isal is not installed")
def test_zip_chunks_deflate_or_are_stored_as_they_are():
    h, w = 40, 64  # chunks of 16, 16 and 8 lines
    line = w * 2
    smooth = {"Y": np.full((h, w), 0.25, np.float16)}
    assert all(s < 16 * line // 10 for s in _chunk_sizes(encode_scanline(smooth, "zip"), 16, h))
    noise = {"Y": np.random.default_rng(3).integers(0, 2**16, (h, w), dtype=np.uint16).view(np.float16)}
    noise["Y"][np.isnan(noise["Y"])] = 0
    sizes = _chunk_sizes(encode_scanline(noise, "zip"), 16, h)
    assert sizes == [16 * line, 16 * line, 8 * line]  # incompressible: raw, as OpenEXR stores it
    got, *_ = _read_openexr(encode_scanline(noise, "zip"))
    assert np.array_equal(got["Y"].view(np.uint16), noise["Y"].view(np.uint16))


@pytest.mark.parametrize("channels,compression,windows,words", [
    ({}, "zip", None, "at least one channel"),
    ({"R": np.zeros((4, 4), np.float16), "G": np.zeros((4, 5), np.float16)}, "zip", None, "one shape"),
    ({"R": np.zeros((4, 4, 3), np.float16)}, "zip", None, "2-D"),
    ({"R": np.zeros((4, 4), np.float64)}, "zip", None, "float64"),
    ({"R": np.zeros((4, 4), np.float16)}, "piz", None, "'piz' is not one of"),
    ({"R": np.zeros((4, 4), np.float16)}, "zip", ((0, 0, 4, 3), (0, 0, 3, 3)), "5x4, the image 4x4"),
    ({"R": np.zeros((0, 4), np.float16)}, "zip", None, "4x0, an EXR holds at least one pixel"),
    ({"R": np.zeros((3, 0), np.float16)}, "none", None, "0x3, an EXR holds at least one pixel"),
    ({"": np.zeros((2, 2), np.float16)}, "zip", None, "1 to 255 bytes"),
    ({"x" * 256: np.zeros((2, 2), np.float16)}, "zip", None, "1 to 255 bytes"),
    ({"R": np.zeros((2, 2), np.float16)}, "zip", ((0, 0, 1, 1), (0, 0, -1, 5)), "display window"),
    ({"R": np.zeros((2, 2), np.float16)}, "zip", ((2**31 - 1, 0, 2**31, 1), (0, 0, 1, 1)), "int32"),
])
@pytest.mark.skipif(not fast_encoding("zip"), reason="isal is not installed")
def test_bad_input_is_refused(channels, compression, windows, words):
    with pytest.raises(ValueError, match=words.replace("(", r"\(").replace(")", r"\)")):
        encode_scanline(channels, compression, windows)


@pytest.mark.skipif(not fast_encoding("zip"), reason="isal is not installed")
def test_write_image_goes_through_it_and_falls_back_to_openexr(tmp_path, monkeypatch):
    rgb = np.random.default_rng(5).random((24, 30, 3)).astype(np.float32) * 4
    fast = tmp_path / "fast.exr"
    write_image(fast, rgb)
    assert fast.read_bytes() == encode_scanline({c: rgb[..., i].astype(np.float16) for i, c in enumerate("RGB")},
                                                "zip")
    monkeypatch.setattr(encode, "_deflate", None)  # as without the isal package
    assert not fast_encoding("zip")
    with pytest.raises(RuntimeError, match="isal"):
        encode_scanline({"R": rgb[..., 0]}, "zip")
    slow = tmp_path / "slow.exr"
    write_image(slow, rgb)
    assert slow.read_bytes() != fast.read_bytes()  # OpenEXR's deflate stream
    a, b = read_exr(fast), read_exr(slow)
    assert set(a) == set(b) == {"R", "G", "B"}
    for c in "RGB":
        assert np.array_equal(a[c], b[c])
    assert not list(tmp_path.glob("*.part"))


@pytest.mark.parametrize("isal", [True, False])
def test_gzip_answers_are_gzip(monkeypatch, isal):
    from server import codec

    if not isal:
        monkeypatch.setattr(codec, "isal_zlib", None)  # zlib's deflate, as without the isal package
    elif codec.isal_zlib is None:
        pytest.skip("isal is not installed")
    data = np.random.default_rng(2).random(5000).astype(np.float16).tobytes() + bytes(20000)
    packed = codec.gzip_bytes(data)
    assert packed[:2] == b"\x1f\x8b" and len(packed) < len(data)
    assert gzip.decompress(packed) == data
