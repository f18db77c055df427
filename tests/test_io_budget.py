"""Headers before pixels: the decoded-size budget (a small ZIP file declaring gigabytes) and corrupt data
windows are refused from the EXR header, before anything is decoded, by the CLI's reader and the server."""

from __future__ import annotations

import io
import struct
import tracemalloc

import numpy as np
import OpenEXR
import pytest
from exr_craft import data_window_at, flip_bit, zip_bomb

from datasets_gen.synthetic import scene
from denoiser.io import (
    MAX_DECODED_BYTES,
    DecodeBudgetError,
    FrameFormatError,
    check_decode_budget,
    read_exr,
    read_frame,
    read_header,
    write_canonical,
)
from denoiser.io.header import ChannelInfo, PartInfo

_REAL_FILE = OpenEXR.File


@pytest.fixture
def no_decode(monkeypatch):
    """Fail the test if OpenEXR is asked to decode pixels (reading only a header is allowed)."""
    calls = []

    def spy(*args, **kw):
        if not kw.get("header_only") and not isinstance(args[0] if args else None, (dict, list)):
            calls.append(args)
            raise AssertionError("pixels were decoded before the header was checked")
        return _REAL_FILE(*args, **kw)

    monkeypatch.setattr(OpenEXR, "File", spy)
    return calls


def _exr(channels, compression=OpenEXR.ZIP_COMPRESSION) -> bytes:
    buf = io.BytesIO()
    with _REAL_FILE({"compression": compression, "type": OpenEXR.scanlineimage}, channels) as f:
        f.write(buf)
    return buf.getvalue()


# --- the helper makes real files ------------------------------------------------------------------------
def test_zip_bomb_helper_builds_a_valid_exr():
    data = zip_bomb(96, 64, 3)
    ch = read_exr(data)
    assert sorted(ch) == ["c000", "c001", "c002"]
    assert all(a.shape == (64, 96) and a.dtype == np.float32 and not a.any() for a in ch.values())


# --- what the header declares ---------------------------------------------------------------------------
def test_decoded_bytes_count_channels_pixels_and_sample_sizes():
    a = np.zeros((10, 7), np.float32)
    data = _exr({"R": a, "G": a.astype(np.float16), "id": a.astype(np.uint32)})
    h = read_header(data)
    assert h.decoded_bytes == 10 * 7 * (4 + 2 + 4)
    assert "3 channels (" in h.describe() and "7x10" in h.describe()


def test_decoded_bytes_sum_over_parts():
    a = np.zeros((20, 30), np.float32)
    parts = [OpenEXR.Part({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                          {"R": a, "G": a, "B": a}, name="View.Combined"),
             OpenEXR.Part({"compression": OpenEXR.PIZ_COMPRESSION, "type": OpenEXR.scanlineimage},
                          {"Z": a.astype(np.float16)}, name="View.Depth")]
    buf = io.BytesIO()
    with _REAL_FILE(parts) as f:
        f.write(buf)
    h = read_header(buf.getvalue())
    assert [p.name for p in h.parts] == ["View.Combined", "View.Depth"]
    assert h.decoded_bytes == 20 * 30 * (3 * 4 + 2)


def test_sampling_is_honoured():
    """Sub-sampled channels hold a sample at x, y multiples of their rates inside the window."""
    window = (-3, -2, 8, 5)
    for xs, ys in ((1, 1), (2, 2), (2, 3), (4, 1), (5, 7)):
        ch = ChannelInfo("C", 1, xs, ys)
        part = PartInfo("", "scanlineimage", 3, window, (ch,))
        want = sum(1 for y in range(-2, 6) for x in range(-3, 9) if x % xs == 0 and y % ys == 0)
        assert part.samples(ch) == want
        assert part.decoded_bytes == 2 * want


@pytest.mark.parametrize("compression", range(14))
def test_every_compression_header_passes_and_counts_its_chunks(compression):
    """No false alarm on valid files: the chunk count from the header never exceeds the file's table."""
    a = np.random.default_rng(0).random((70, 20)).astype(np.float32)
    data = _exr({"R": a, "Y": a.astype(np.float16)}, OpenEXR.Compression(compression))
    h = read_header(data)
    first = struct.unpack_from("<Q", data, h.header_end)[0]
    table = (first - h.header_end) // 8
    p = h.parts[0]
    assert p.min_chunks == table if p.exact_chunks else p.min_chunks <= table
    assert read_exr(data)["R"].shape == (70, 20)


@pytest.mark.parametrize("length", [65000, 65400, 65530, 300000])
def test_headers_longer_than_the_first_read_parse(length):
    """A long attribute (a comment) puts names across the first 64 KiB read: still one clean parse."""
    a = np.zeros((5, 4), np.float32)
    buf = io.BytesIO()
    with _REAL_FILE({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage,
                     "comment": "x" * length}, {"R": a}) as f:
        f.write(buf)
    h = read_header(buf.getvalue())
    assert h.header_end > length and h.decoded_bytes == 5 * 4 * 4


# --- the budget -----------------------------------------------------------------------------------------
def test_bomb_is_refused_from_its_header(no_decode):
    """27 float channels of 4096x4096 in a ~2 MB ZIP file: 1.69 GiB decoded, refused without decoding."""
    data = zip_bomb(4096, 4096, 27)
    assert len(data) < 4 * 2**20
    tracemalloc.start()
    try:
        with pytest.raises(DecodeBudgetError) as err:
            check_decode_budget(data, 2**30)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 32 * 2**20  # nothing near the decoded size was allocated
    text = str(err.value)
    assert "1.69 GiB" in text and "27 float channels of 4096x4096" in text
    assert "over the limit of 1.00 GiB (max_decoded_bytes)" in text
    assert err.value.decoded == 27 * 4096 * 4096 * 4 and err.value.limit == 2**30
    assert isinstance(err.value, FrameFormatError)
    assert not no_decode


def test_read_frame_refuses_a_bomb_naming_the_file(tmp_path, no_decode):
    path = tmp_path / "bomb.exr"
    path.write_bytes(zip_bomb(4096, 4096, 27))
    with pytest.raises(DecodeBudgetError, match=r"bomb\.exr: decoding would take 1\.69 GiB"):
        read_frame(path, max_decoded_bytes=2**30)
    # the default limit (4 GiB) refuses a bigger one
    path.write_bytes(zip_bomb(4096, 4096, 70))
    assert 70 * 4096 * 4096 * 4 > MAX_DECODED_BYTES
    with pytest.raises(DecodeBudgetError, match="over the limit of 4.00 GiB"):
        read_frame(path)
    assert not no_decode


def test_budget_allows_what_fits(tmp_path):
    data = zip_bomb(64, 32, 3)
    assert check_decode_budget(data, 64 * 32 * 3 * 4).decoded_bytes == 64 * 32 * 3 * 4
    with pytest.raises(DecodeBudgetError):
        check_decode_budget(data, 64 * 32 * 3 * 4 - 1)
    assert check_decode_budget(data, None).decoded_bytes == 64 * 32 * 12


# --- corrupt data windows -------------------------------------------------------------------------------
@pytest.fixture
def canonical_bytes(tmp_path):
    write_canonical(tmp_path / "f.exr", scene(64, 64, 1)[0])
    return (tmp_path / "f.exr").read_bytes()


@pytest.mark.parametrize("bit", [6, 10, 16, 20, 26, 30])
def test_flipped_bit_in_data_window_height_is_refused_before_decoding(tmp_path, canonical_bytes, no_decode, bit):
    at = data_window_at(canonical_bytes) + 12  # yMax
    path = tmp_path / "flipped.exr"
    path.write_bytes(flip_bit(canonical_bytes, at + bit // 8, bit % 8))
    tracemalloc.start()
    try:
        with pytest.raises(FrameFormatError) as err:
            read_frame(path)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    text = str(err.value)
    assert text.startswith(f"{path}: truncated or corrupt EXR file")
    assert f"dataWindow 64x{64 + (1 << bit)}" in text
    assert "expected a data window that matches the pixel data" in text
    assert peak < 32 * 2**20
    assert not no_decode


def test_flipped_bit_in_data_window_width_is_refused_by_the_budget(tmp_path, canonical_bytes, no_decode):
    at = data_window_at(canonical_bytes) + 8  # xMax
    path = tmp_path / "wide.exr"
    path.write_bytes(flip_bit(canonical_bytes, at + 3, 2))  # bit 26: 64 + 2**26 pixels wide
    with pytest.raises(DecodeBudgetError, match=rf"wide\.exr: decoding would take .* of {64 + 2**26}x64"):
        read_frame(path)
    assert not no_decode


def test_inverted_data_window_is_refused(canonical_bytes, no_decode):
    at = data_window_at(canonical_bytes)
    data = bytearray(canonical_bytes)
    struct.pack_into("<i", data, at + 12, -5)  # yMax < yMin
    with pytest.raises(FrameFormatError, match=r"dataWindow \(0, 0\) - \(63, -5\) is empty or inverted "
                                               r"\(expected xMin <= xMax and yMin <= yMax\)"):
        read_frame(bytes(data))
    assert not no_decode


def test_corrupt_header_sizes_are_clean_errors(canonical_bytes):
    at = canonical_bytes.index(b"channels\0chlist\0") + len(b"channels\0chlist\0")
    data = bytearray(canonical_bytes)
    struct.pack_into("<i", data, at, 2**30)  # an attribute far longer than the file
    with pytest.raises(FrameFormatError, match="truncated or corrupt EXR file .*header needs at least"):
        read_frame(bytes(data))
    struct.pack_into("<i", data, at, -4)
    with pytest.raises(FrameFormatError, match=r"attribute 'channels' has size -4"):
        read_frame(bytes(data))


# --- the server -----------------------------------------------------------------------------------------
def test_server_refuses_a_bomb_within_the_size_limits(no_decode):
    from server.codec import decode_frame, default_max_decoded_bytes
    from server.errors import ApiError

    data = zip_bomb(4096, 4096, 27)
    with pytest.raises(ApiError) as err:
        decode_frame(data, 0, max_size=(4096, 4096))
    assert err.value.status == 422 and err.value.error == "frame_too_large"
    assert "decoding would take 1.69 GiB" in err.value.detail and "max_decoded_bytes" in err.value.detail
    assert default_max_decoded_bytes((4096, 4096)) == 4096 * 4096 * 19 * 4  # a full canonical float frame
    with pytest.raises(ApiError, match="over the limit of 1.00 MiB"):
        decode_frame(zip_bomb(256, 256, 8), 0, max_size=(4096, 4096), max_decoded_bytes=2**20)
    assert not no_decode


def test_server_budget_admits_a_full_canonical_float_frame(tmp_path):
    from server.codec import decode_frame, default_max_decoded_bytes

    fr = scene(24, 16, 1)[0]
    write_canonical(tmp_path / "f.exr", fr)
    data = (tmp_path / "f.exr").read_bytes()
    assert read_header(data).decoded_bytes <= default_max_decoded_bytes((24, 16))
    got = decode_frame(data, 3, max_size=(24, 16))
    assert got.index == 3 and got.width == 24
