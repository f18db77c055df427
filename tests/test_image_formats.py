"""Non-EXR images through OpenImageIO: per-AOV inputs at full precision (16-bit PNG, float TIFF, .hdr),
`svgf denoise -o` TIFF / .hdr / PNG outputs read back at their precision, contact sheets downscaled on
linear values."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner

from datasets_gen.synthetic import scene
from denoiser.io import FrameFormatError, images, read_aov_frame, read_color, read_exr, write_canonical
from denoiser.io.images import read_aov_image, write_output
from svgf.cli import cli

oiio = pytest.importorskip("OpenImageIO")

W, H, N = 32, 24, 3


def srgb_decode(v):
    v = np.asarray(v, np.float64)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


def srgb_encode(x):
    x = np.asarray(x, np.float64)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def oiio_write(path, pixels, fmt: str, colorspace: str | None = None):
    """Write `pixels` (H,W,C) with OpenImageIO itself, stored as `fmt` (uint16, float, ...)."""
    pixels = np.ascontiguousarray(pixels)
    spec = oiio.ImageSpec(pixels.shape[1], pixels.shape[0], pixels.shape[2], fmt)
    if colorspace:
        spec.attribute("oiio:ColorSpace", colorspace)
    out = oiio.ImageOutput.create(str(path))
    assert out is not None and out.open(str(path), spec), oiio.geterror()
    assert out.write_image(pixels), out.geterror()
    out.close()


def oiio_read(path):
    """(pixels in their stored type, the spec) as OpenImageIO reads the file."""
    inp = oiio.ImageInput.open(str(path))
    assert inp is not None, oiio.geterror()
    spec = inp.spec()
    px = inp.read_image(0, 0, 0, spec.nchannels, spec.format)
    inp.close()
    return px, spec


def codes16(shape, seed=0):
    """uint16 codes that are not multiples of 257: an 8-bit read cannot give them back."""
    c = np.random.default_rng(seed).integers(0, 65535, size=shape).astype(np.uint16)
    c[c % 257 == 0] += 1
    return c


# --- reading ---------------------------------------------------------------------------------------------
def test_16bit_png_colour_is_read_at_16_bits(tmp_path):
    codes = codes16((H, W, 3))
    oiio_write(tmp_path / "alb.png", codes, "uint16")  # untagged PNG: sRGB
    got = read_aov_image(tmp_path / "alb.png", "albedo")
    want = srgb_decode(codes / 65535.0)
    np.testing.assert_allclose(got, want, rtol=2e-6, atol=1e-7)
    # what an 8-bit read would give is far from it (the test cannot pass on 8 bits)
    eight = srgb_decode(np.round(codes / 257.0) / 255.0)
    assert np.abs(eight - want).max() > 100 * np.abs(got - want).max()


def test_16bit_png_tagged_linear_is_not_decoded(tmp_path):
    codes = codes16((H, W, 3), seed=1)
    oiio_write(tmp_path / "c.png", codes, "uint16", "lin_rec709_scene")  # OpenImageIO writes gAMA 1.0
    got = read_aov_image(tmp_path / "c.png", "color")
    np.testing.assert_allclose(got, codes / 65535.0, rtol=1e-6, atol=1e-8)


def test_gamma_tagged_png_is_decoded_by_its_gamma(tmp_path):
    codes = codes16((4, 5, 3), seed=2)
    oiio_write(tmp_path / "g.png", codes, "uint16", "g22_rec709_scene")
    got = read_aov_image(tmp_path / "g.png", "color")
    np.testing.assert_allclose(got, (codes / 65535.0) ** 2.2, rtol=1e-3, atol=1e-5)


def test_grey_16bit_png_is_repeated_to_rgb(tmp_path):
    codes = codes16((H, W, 1), seed=3)
    oiio_write(tmp_path / "grey.png", codes, "uint16")
    got = read_aov_image(tmp_path / "grey.png", "emission")
    assert got.shape == (H, W, 3)
    np.testing.assert_allclose(got[..., 2], srgb_decode(codes[..., 0] / 65535.0), rtol=2e-6, atol=1e-7)


def test_float_tiff_keeps_hdr_values_exactly(tmp_path):
    rng = np.random.default_rng(4)
    c = (rng.random((H, W, 3)) * 200.0).astype(np.float32)
    c[0, 0] = (1e-6, 37.123457, 65504.5)  # below half precision, odd digits, above the half range
    oiio_write(tmp_path / "c.tif", c, "float")
    np.testing.assert_array_equal(read_aov_image(tmp_path / "c.tif", "color"), c)
    np.testing.assert_array_equal(read_color(tmp_path / "c.tif"), c)  # what compare reads


def test_hdr_keeps_values_above_one_at_rgbe_precision(tmp_path):
    rng = np.random.default_rng(5)
    c = (rng.random((H, W, 3)) * 50.0 + 0.01).astype(np.float32)
    oiio_write(tmp_path / "c.hdr", c, "float")
    got = read_aov_image(tmp_path / "c.hdr", "color")
    assert got.max() > 40  # not clamped, not tonemapped
    # RGBE: 8 bits of mantissa under the exponent of the pixel's largest channel
    assert (np.abs(got - c) <= c.max(axis=-1, keepdims=True) / 128).all()
    assert np.abs(got - c).max() > 0  # it is RGBE, not a float file read back


def test_normals_from_16bit_png_and_float_tiff(tmp_path):
    rng = np.random.default_rng(6)
    n = rng.normal(size=(H, W, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    oiio_write(tmp_path / "n.png", np.round((n * 0.5 + 0.5) * 65535).astype(np.uint16), "uint16")
    np.testing.assert_allclose(read_aov_image(tmp_path / "n.png", "normal"), n, atol=1e-4)  # 8 bits: ~8e-3
    oiio_write(tmp_path / "n.tif", n.astype(np.float32), "float")  # signed, as stored
    np.testing.assert_allclose(read_aov_image(tmp_path / "n.tif", "normal"), n, atol=1e-6)


def test_depth_position_motion_from_float_tiff_only(tmp_path):
    z = np.linspace(0.5, 300.0, H * W, dtype=np.float32).reshape(H, W, 1)
    oiio_write(tmp_path / "z.tif", z, "float")
    np.testing.assert_array_equal(read_aov_image(tmp_path / "z.tif", "depth"), z[..., 0])
    mv = np.random.default_rng(7).normal(size=(H, W, 3)).astype(np.float32)
    oiio_write(tmp_path / "mv.tif", mv, "float")
    np.testing.assert_array_equal(read_aov_image(tmp_path / "mv.tif", "motion"), mv[..., :2])
    oiio_write(tmp_path / "z.png", np.zeros((H, W, 1), np.uint16), "uint16")
    with pytest.raises(FrameFormatError, match=r"z.png: depth cannot be read from a 16-bit integer image "
                                               r"\(no scale\); use an EXR or a float TIFF"):
        read_aov_image(tmp_path / "z.png", "depth")
    oiio_write(tmp_path / "mv.hdr", np.abs(mv), "float")
    with pytest.raises(FrameFormatError, match=r"motion cannot be read from .*\(RGBE\) \(no sign\)"):
        read_aov_image(tmp_path / "mv.hdr", "motion")


def test_aov_frame_from_png_tiff_and_hdr_files(tmp_path):
    """The per-AOV path: a 16-bit PNG albedo, a float TIFF colour, an .hdr emission, a float TIFF depth."""
    fr, _ = scene(W, H, 1)
    write_canonical(tmp_path / "f.exr", fr)
    codes = codes16((H, W, 3), seed=8)
    oiio_write(tmp_path / "alb.png", codes, "uint16")
    oiio_write(tmp_path / "c.tif", fr.color * 3.0, "float")
    em = np.full((H, W, 3), 12.5, np.float32)
    oiio_write(tmp_path / "em.hdr", em, "float")
    oiio_write(tmp_path / "z.tif", fr.gbuffer.depth[..., None] * 2.0, "float")
    out = read_aov_frame({"frame": tmp_path / "f.exr", "albedo": tmp_path / "alb.png", "color": tmp_path / "c.tif",
                          "emission": tmp_path / "em.hdr", "depth": tmp_path / "z.tif"})
    np.testing.assert_allclose(out.gbuffer.albedo, np.clip(srgb_decode(codes / 65535.0), 0, 1), rtol=2e-6,
                               atol=1e-7)
    np.testing.assert_array_equal(out.color, fr.color * 3.0)
    np.testing.assert_allclose(out.gbuffer.emission, em, rtol=1 / 128)
    np.testing.assert_array_equal(out.gbuffer.depth, fr.gbuffer.depth * 2.0)
    np.testing.assert_array_equal(out.gbuffer.normal, fr.gbuffer.normal)  # from the frame file


def test_unreadable_and_missing_images(tmp_path):
    (tmp_path / "bad.png").write_bytes(b"not a png at all")
    with pytest.raises(FrameFormatError, match="bad.png: not a readable image"):
        read_aov_image(tmp_path / "bad.png", "color")
    with pytest.raises(FrameFormatError, match="gone.tif: no such file"):
        read_aov_image(tmp_path / "gone.tif", "color")


def test_without_openimageio_the_error_names_the_install(tmp_path, monkeypatch):
    oiio_write(tmp_path / "c.png", codes16((4, 4, 3)), "uint16")
    monkeypatch.setitem(sys.modules, "OpenImageIO", None)  # import OpenImageIO now raises ImportError
    with pytest.raises(FrameFormatError, match=r"c.png: .*needs OpenImageIO \(pip install 'svgf-denoiser\[cli\]'\)"):
        read_aov_image(tmp_path / "c.png", "color")
    with pytest.raises(FrameFormatError, match=r"pip install 'svgf-denoiser\[cli\]'"):
        write_output(tmp_path / "o.tif", np.zeros((4, 4, 3), np.float32))
    assert not (tmp_path / "o.tif").exists()


def test_the_library_imports_without_openimageio():
    code = ("import sys; sys.modules['OpenImageIO'] = None\n"
            "import denoiser, denoiser.io, denoiser.io.images, denoiser.io.reader\n"
            "print('ok')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr


# --- outputs ---------------------------------------------------------------------------------------------
def run(*args):
    r = CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)
    return r.exit_code, r.output


@pytest.fixture(scope="module")
def shot(tmp_path_factory):
    """A tiny canonical sequence and its denoised colour as float32 EXR (what the other formats hold)."""
    d = tmp_path_factory.mktemp("shot")
    for t in range(1, N + 1):
        fr, _ = scene(W, H, t, speed=1.0)
        fr.color[...] *= 20.0  # values well above 1: a float output must keep them
        write_canonical(d / "in" / f"frame_{t:04d}.exr", fr)
    code, text = run("denoise", d / "in" / "frame_####.exr", "-o", d / "exr" / "d_####.exr", "--reference",
                     "--float", "-q")
    assert code == 0, text
    return d


def denoised(shot, t):
    return read_exr(shot / "exr" / f"d_{t:04d}.exr")


def rgb_of(ch):
    return np.stack([ch[c] for c in "RGB"], axis=-1).astype(np.float32)


@pytest.mark.parametrize("suffix", [".tif", ".tiff"])
def test_tiff_output_is_linear_float32(shot, tmp_path, suffix):
    code, text = run("denoise", shot / "in" / "frame_####.exr", "-o", tmp_path / f"d_####{suffix}", "--reference")
    assert code == 0, text
    assert sorted(os.listdir(tmp_path)) == [f"d_{t:04d}{suffix}" for t in range(1, N + 1)]  # no .part left
    for t in range(1, N + 1):
        px, spec = oiio_read(tmp_path / f"d_{t:04d}{suffix}")
        assert str(spec.format) == "float" and spec.nchannels == 3
        assert images.linear_colorspace(images.read_image(tmp_path / f"d_{t:04d}{suffix}")) == "linear"
        want = rgb_of(denoised(shot, t))
        assert want.max() > 4  # the bright patch survived denoising
        np.testing.assert_array_equal(px, want)


def test_hdr_output_is_rgbe_linear(shot, tmp_path):
    code, text = run("denoise", shot / "in" / "frame_####.exr", "-o", tmp_path / "d_####.hdr", "--reference")
    assert code == 0, text
    px, spec = oiio_read(tmp_path / "d_0002.hdr")
    assert spec.nchannels == 3
    head = (tmp_path / "d_0002.hdr").read_bytes()[:64]
    assert head.startswith(b"#?RADIANCE\n") and b"FORMAT=32-bit_rle_rgbe" in head
    want = rgb_of(denoised(shot, 2))
    big = want.max(axis=-1) > 1e-3  # RGBE: 8 bits of mantissa shared by the pixel's largest channel
    err = np.abs(px - np.maximum(want, 0)).max(axis=-1)
    assert (err[big] <= want.max(axis=-1)[big] / 128).all()
    assert px.max() > 4  # linear, not tonemapped


def test_png_output_is_16bit_reinhard_srgb(shot, tmp_path):
    code, text = run("denoise", shot / "in" / "frame_####.exr", "-o", tmp_path / "d_####.png", "--reference")
    assert code == 0, text
    assert "PNG outputs: Reinhard + sRGB" in text
    px, spec = oiio_read(tmp_path / "d_0003.png")
    assert str(spec.format) == "uint16" and spec.nchannels == 3
    x = np.clip(rgb_of(denoised(shot, 3)).astype(np.float64), 0, None)
    want = np.round(srgb_encode(x / (1 + x)) * 65535)
    assert np.abs(px.astype(np.float64) - want).max() <= 1
    assert (px % 257 != 0).mean() > 0.5  # 16 bits of levels, not 8 bits scaled


OCIO = """ocio_profile_version: 2
roles:
  default: linear
  scene_linear: linear
displays:
  sRGB:
    - !<View> {name: Half, colorspace: half_display}
colorspaces:
  - !<ColorSpace>
    name: linear
  - !<ColorSpace>
    name: half_display
    from_scene_reference: !<MatrixTransform> {matrix: [0.5, 0, 0, 0, 0, 0.5, 0, 0, 0, 0, 0.5, 0, 0, 0, 0, 1]}
"""


def test_png_output_through_an_ocio_view(shot, tmp_path):
    cfg = tmp_path / "config.ocio"
    cfg.write_text(OCIO)
    code, text = run("denoise", shot / "in" / "frame_0001.exr", "-o", tmp_path / "one.png", "--reference",
                     "--ocio-config", cfg, "--view", "Half")
    assert code == 0, text
    px, spec = oiio_read(tmp_path / "one.png")
    assert str(spec.format) == "uint16"
    want = np.round(np.clip(rgb_of(denoised(shot, 1)) * 0.5, 0, 1) * 65535)  # frame 1: no history yet
    assert np.abs(px.astype(np.float64) - want).max() <= 1


def test_image_outputs_refuse_what_needs_an_exr(shot, tmp_path):
    src = shot / "in" / "frame_####.exr"
    for mode in ("layer", "replace"):
        code, text = run("denoise", src, "-o", tmp_path / "d_####.tif", "--reference", "--output-mode", mode)
        assert code == 2 and f"output-mode: {mode} writes a copy of the source EXR, so it needs an .exr" in text
    code, text = run("denoise", src, "-o", tmp_path / "d_####.hdr", "--reference", "--aov", "variance")
    assert code == 2 and "variance: AOV channels need an EXR output" in text
    code, text = run("denoise", src, "-o", tmp_path / "d_####.png", "--reference", "--preview", "png")
    assert code == 2 and "already writes display-referred PNGs" in text
    code, text = run("denoise", src, "-o", tmp_path / "d_####.tif", "--reference", "--compression", "piz")
    assert code == 2 and "'piz' is for EXR outputs (TIFF takes none or zip" in text
    assert not any(tmp_path.iterdir())  # refused before anything was written


def test_blender_layers_to_tiff_are_rgb_per_layer(tmp_path):
    """Blender input defaults to layer mode, but a .tif output is rgb: one TIFF per view layer, each the
    float32 colour an rgb --float EXR of that layer holds."""
    from pathlib import Path

    src = Path(__file__).parent / "data" / "blender" / "b34_two_layers" / "####.exr"
    code, text = run("denoise", src, "--frames", "1", "-o", tmp_path / "t" / "####.tif", "--reference", "-q")
    assert code == 0, text
    code, text = run("denoise", src, "--frames", "1", "-o", tmp_path / "e" / "####.exr", "--reference", "-q",
                     "--output-mode", "rgb", "--float")
    assert code == 0, text
    for layer in ("Props", "ViewLayer"):
        px, spec = oiio_read(tmp_path / "t" / layer / "0001.tif")
        assert str(spec.format) == "float"
        np.testing.assert_array_equal(px, rgb_of(read_exr(tmp_path / "e" / layer / "0001.exr")))


def test_image_outputs_on_a_cluster_are_the_cli_files(shot, tmp_path):
    src = shot / "in" / "frame_####.exr"
    code, text = run("denoise", src, "-o", tmp_path / "ref" / "d_####.tif", "--reference", "-q")
    assert code == 0, text
    code, text = run("denoise", src, "-o", tmp_path / "out" / "d_####.tif", "--reference", "--cluster", "local",
                     "--chunk", "2", "--warmup", "all")
    assert code == 0, text
    ref, out = sorted((tmp_path / "ref").iterdir()), sorted((tmp_path / "out").iterdir())
    assert ref and [p.name for p in ref] == [p.name for p in out]
    for a, b in zip(ref, out, strict=True):  # the pixels (TIFF headers carry the time of writing)
        np.testing.assert_array_equal(oiio_read(a)[0], oiio_read(b)[0])


def test_a_failed_write_leaves_no_part_file(tmp_path, monkeypatch):
    def fail(src, dst):
        raise OSError(28, "No space left on device", str(dst))

    monkeypatch.setattr(images.os, "replace", fail)
    for name in ("o.tif", "o.hdr", "o.png"):
        with pytest.raises(OSError, match="No space left"):
            write_output(tmp_path / name, np.ones((4, 4, 3), np.float32))
    assert not any(tmp_path.iterdir())


# --- contact sheets ----------------------------------------------------------------------------------------
def test_sheet_tiles_are_downscaled_on_linear_values(tmp_path):
    from PIL import Image

    from svgf.jobs.sheet import LABEL_H, MAX_TILE_W, tile, write_sheet

    w, h = 2 * MAX_TILE_W, 16
    yy, xx = np.mgrid[0:h, 0:w]
    board = np.where((xx + yy) % 2 == 0, 100.0, 0.0).astype(np.float32)[..., None].repeat(3, axis=-1)
    t = tile(board)
    assert t.shape == (h // 2, MAX_TILE_W, 3)
    mean = 50.0  # every 2x2 block: two 100s, two 0s
    want = np.round(srgb_encode(mean / (1 + mean)) * 255)
    wrong = np.round((srgb_encode(100 / 101) + srgb_encode(0.0)) / 2 * 255)  # the mean of tonemapped values
    assert abs(want - wrong) > 100
    assert (t == want).all()
    write_sheet(tmp_path / "sheet.png", [("row", [t])], ["checks"])
    with Image.open(tmp_path / "sheet.png") as im:
        sheet = np.asarray(im.convert("RGB"))
    np.testing.assert_array_equal(sheet[2 * LABEL_H:, :], t)
    assert sorted(os.listdir(tmp_path)) == ["sheet.png"]


def test_sheet_downscale_counts_bad_values_as_zero():
    """NaN, inf and negative pixels count as 0 in the mean (as the tonemap maps them), not spreading."""
    from svgf.jobs.sheet import MAX_TILE_W, tile

    img = np.ones((4, 2 * MAX_TILE_W, 3), np.float32)
    img[0, 0], img[0, 3], img[2, 5] = np.nan, np.inf, -5.0
    t = tile(img)
    one, three_quarters = (np.round(srgb_encode(v / (1 + v)) * 255) for v in (1.0, 0.75))
    assert (t[0, 0] == three_quarters).all() and (t[0, 1] == three_quarters).all()
    assert (t[1, 2] == three_quarters).all() and (t[1, 3:] == one).all() and (t[0, 2:] == one).all()


def test_sheet_downscale_is_an_area_mean():
    from svgf.jobs.sheet import downscale

    img = np.arange(6 * 9 * 1, dtype=np.float32).reshape(6, 9, 1)
    out = downscale(img, 3, 2)  # 3x3 blocks
    np.testing.assert_allclose(out[..., 0], img[..., 0].reshape(2, 3, 3, 3).mean(axis=(1, 3)))
    odd = downscale(img, 2, 3)  # 4.5-pixel columns: partial pixels weighted by overlap
    x = img[0:2, :, 0].mean(axis=0)
    np.testing.assert_allclose(odd[0, 0, 0], (x[:4].sum() + 0.5 * x[4]) / 4.5, rtol=1e-6)
