"""Half-float outputs: values beyond ±65504 are clamped (never written as inf), NaN becomes 0, and every
writer says how many values it changed (the CLI's writers and the server's encoder)."""

from __future__ import annotations

import numpy as np

from datasets_gen.synthetic import scene
from denoiser.io import read_exr, write_canonical, write_image
from denoiser.io.canonical import HALF_MAX, to_half


def _hot(h=6, w=8):
    rgb = np.ones((h, w, 3), np.float32)
    rgb[0, 0] = (1e5, -3e38, np.inf)  # 3 over the range
    rgb[1, 1, 0] = np.nan  # 1 NaN
    rgb[2, 2] = (65504.0, -65504.0, 65519.0)  # the largest half, and one that rounds down to it
    return rgb


def test_to_half_clamps_and_counts():
    h, n = to_half(_hot())
    assert h.dtype == np.float16 and np.isfinite(h).all()
    assert n == 5  # 1e5, -3e38, inf, NaN, 65519
    assert h[0, 0].tolist() == [HALF_MAX, -HALF_MAX, HALF_MAX] and h[1, 1, 0] == 0
    assert h[2, 2].tolist() == [HALF_MAX, -HALF_MAX, HALF_MAX]
    same, none = to_half(np.full((3, 3), 2.5, np.float32))
    assert none == 0 and (same == 2.5).all()


def test_to_half_of_a_half_array_fixes_only_inf_and_nan():
    """A colour the device converted already (Denoiser.denoise(half=True)): ±inf to ±HALF_MAX and NaN to 0,
    counted; the same values as converting the float colour, except that 65519 (it rounds to HALF_MAX)
    is not counted."""
    rgb = _hot()
    with np.errstate(over="ignore", invalid="ignore"):
        pre = rgb.astype(np.float16)
    h, n = to_half(pre)
    want, _ = to_half(rgb)
    assert h.dtype == np.float16 and n == 4
    np.testing.assert_array_equal(h.view(np.uint16), want.view(np.uint16))
    assert np.isinf(pre).sum() == 3 and np.isnan(pre).sum() == 1  # the input is left as it was
    clean = np.full((4, 5, 3), 0.25, np.float16)[:, ::2]  # a strided view is read in place
    same, none = to_half(clean)
    assert none == 0 and same is clean


def test_write_image_half_never_writes_inf(tmp_path):
    rgb = _hot()
    n = write_image(tmp_path / "o.exr", rgb, {"variance": np.full(rgb.shape[:2], 1e9, np.float32)})
    ch = read_exr(tmp_path / "o.exr")
    assert all(np.isfinite(a).all() for a in ch.values())
    assert ch["R"][0, 0] == HALF_MAX and ch["G"][0, 0] == -HALF_MAX and ch["B"][0, 0] == HALF_MAX
    assert ch["R"][1, 1] == 0
    assert (ch["variance.Y"] == HALF_MAX).all()
    assert n == 5 + rgb.shape[0] * rgb.shape[1]
    # float output keeps the values as they are and reports nothing
    assert write_image(tmp_path / "f.exr", rgb, half=False) == 0
    assert read_exr(tmp_path / "f.exr")["R"][0, 0] == np.float32(1e5)


def test_write_canonical_half_clamps(tmp_path):
    fr = scene(8, 6, 1)[0]
    fr.color[0, 0, 0] = 7e4
    assert write_canonical(tmp_path / "c.exr", fr, half=True) == 1
    assert read_exr(tmp_path / "c.exr")["R"][0, 0] == HALF_MAX
    assert write_canonical(tmp_path / "d.exr", fr) == 0


def test_server_encode_image_clamps_and_reports():
    from server.codec import encode_image

    rgb = _hot()
    body = encode_image(rgb, None, half=True, compression="zip")  # the existing call: bytes
    assert isinstance(body, bytes)
    ch = read_exr(body)
    assert np.isfinite(ch["R"]).all() and ch["R"][0, 0] == HALF_MAX and ch["B"][0, 0] == HALF_MAX
    stats = {}
    again = encode_image(rgb, {"history": np.ones(rgb.shape[:2], np.float32)}, half=True, stats=stats)
    assert stats == {"clamped": 5} and isinstance(again, bytes)
    stats = {}
    encode_image(rgb, half=False, compression="none", stats=stats)
    assert stats == {"clamped": 0}
