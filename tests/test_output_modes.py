"""`svgf denoise --output-mode replace|layer|rgb`: copies of the source EXR in which every channel but the
denoised colour, every header attribute, both windows, the pixel types and the compression survive bit for
bit; the denoised pixels land where the source's were (overscan)."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import OpenEXR
import pytest
from blender_like import LAYERS, OVERSCAN, exr, same_header_value, write_blender_like, write_sequence
from click.testing import CliRunner

from datasets_gen.synthetic import scene
from denoiser.io import read_exr, write_canonical
from denoiser.io.writer import source_channels, write_edited_copy
from svgf.cli import cli

W, H, N = 24, 16, 3


def run(*args):
    r = CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)
    return r.exit_code, r.output


@pytest.fixture(scope="module")
def shot(tmp_path_factory):
    d = tmp_path_factory.mktemp("blender")
    return write_sequence(d / "in", N, W, H)


@pytest.fixture(scope="module")
def rgb_per_layer(shot, tmp_path_factory):
    """The float rgb-mode output of each layer alone: what the copies' denoised channels must hold."""
    out = {}
    for lay in LAYERS:
        d = tmp_path_factory.mktemp("rgb")
        code, text = run("denoise", shot, "-o", d, "--reference", "--float", "--output-mode", "rgb",
                         "--layers", lay, "-q")
        assert code == 0, text
        out[lay] = d
    return out


def assert_survives(src, dst, changed=(), added=(), compression_changed=False):
    """Every part's header and every channel of `src` is in `dst` unchanged, except `changed` channels
    (same type, new pixels) and the channel lists; `dst` has the `added` channels and no others (in the
    same parts or, one pass per part, in new parts with their neighbour's header). Returns `dst`'s headers
    and channels, part by part."""
    hs, cs = exr(src)
    hd, cd = exr(dst)
    by_name = {h.get("name", i): i for i, h in enumerate(hd)}
    src_of = {}  # dst part -> its src part
    for i, (a, ca) in enumerate(zip(hs, cs, strict=True)):
        j = by_name[a.get("name", i)]
        src_of[j] = i
        b, cb = hd[j], cd[j]
        skip = {"channels"} | ({"compression"} if compression_changed else set())
        assert set(a) == set(b), (set(a) ^ set(b))
        bad = [k for k in a if k not in skip and not same_header_value(a[k], b[k])]
        assert bad == [], bad
        for k, px in ca.items():
            assert cb[k].dtype == px.dtype, k
            if k in changed:
                assert cb[k].tobytes() != px.tobytes(), f"{k} was not replaced"
            else:
                assert cb[k].tobytes() == px.tobytes(), f"{k} changed"
    new = set()
    for j, (b, cb) in enumerate(zip(hd, cd, strict=True)):
        old = cs[src_of[j]] if j in src_of else {}
        part = b.get("name", "") if len(hd) > 1 else ""
        new |= {k if not part or k.startswith(part + ".") else f"{part}.{k}" for k in cb if k not in old}
        if j not in src_of:  # a new part: its neighbour's header, its own name
            assert any(all(same_header_value(b[k], a[k]) for k in a if k not in ("channels", "name", "chunkCount"))
                       for a in hs)
    assert new == set(added), new ^ set(added)
    return hd, cd


def test_layer_mode_is_the_blender_default_and_keeps_everything(shot, rgb_per_layer, tmp_path):
    code, text = run("denoise", shot, "-o", tmp_path / "out", "--reference", "-q")
    assert code == 0, text
    src = shot.replace("####", "0003")
    added = [f"{lay}.Denoised.{c}" for lay in LAYERS for c in "RGB"]
    _, (ch,) = assert_survives(src, tmp_path / "out" / "shot.0003.exr", added=added)
    assert set(added) <= set(ch)
    for j, lay in enumerate(LAYERS):
        # the source's colour type: the first layer is float, the second half
        assert ch[f"{lay}.Denoised.R"].dtype == (np.float32 if j == 0 else np.float16)
        ref = read_exr(rgb_per_layer[lay] / "shot.0003.exr")
        for c in "RGB":
            np.testing.assert_allclose(ch[f"{lay}.Denoised.{c}"].astype(np.float32), ref[c],
                                       rtol=2e-3, atol=1e-4)
    noisy = read_exr(src)["ViewLayer.Combined.R"]
    assert np.abs(ch["ViewLayer.Denoised.R"] - noisy).mean() > 1e-3  # it is the denoised colour


def test_replace_mode_replaces_combined_rgb_only(shot, rgb_per_layer, tmp_path):
    code, text = run("denoise", shot, "-o", tmp_path / "out", "--reference", "--output-mode", "replace",
                     "--aov", "variance", "-q")
    assert code == 0, text
    src = shot.replace("####", "0002")
    changed = [f"{lay}.Combined.{c}" for lay in LAYERS for c in "RGB"]
    added = [f"{lay}.variance.Y" for lay in LAYERS]
    _, (ch,) = assert_survives(src, tmp_path / "out" / "shot.0002.exr", changed=changed, added=added)
    assert set(added) <= set(ch)  # AOVs beside the layer's passes
    ref = read_exr(rgb_per_layer["ViewLayer"] / "shot.0002.exr")
    np.testing.assert_allclose(ch["ViewLayer.Combined.G"], ref["G"], rtol=2e-3, atol=1e-4)


def test_replace_writes_combined_when_noisy_image_was_read(tmp_path):
    pat = write_sequence(tmp_path / "in", 2, W, H, layers=("ViewLayer",), noisy_image=True)
    code, text = run("denoise", pat, "-o", tmp_path / "out", "--reference", "--output-mode", "replace", "-q")
    assert code == 0, text
    changed = [f"ViewLayer.Combined.{c}" for c in "RGB"]
    assert_survives(pat.replace("####", "0002"), tmp_path / "out" / "shot.0002.exr", changed=changed)


def _window(h: dict, key: str = "dataWindow") -> tuple:
    (x0, y0), (x1, y1) = h[key]
    return int(x0), int(y0), int(x1), int(y1)


def _on_display(px: np.ndarray, h: dict) -> np.ndarray:
    """The pixels of a channel inside the display window, placed by the file's data window."""
    x0, y0, _, _ = _window(h)
    d0, e0, d1, e1 = _window(h, "displayWindow")
    return px[e0 - y0:e1 - y0 + 1, d0 - x0:d1 - x0 + 1]


def test_rgb_mode_keeps_the_windows_so_pixels_land_where_they_were(shot, rgb_per_layer, tmp_path):
    (hs,), _ = exr(shot.replace("####", "0003"))
    (hd,), (cd,) = exr(rgb_per_layer["ViewLayer"] / "shot.0003.exr")
    assert _window(hd) == _window(hs) == (-OVERSCAN, -OVERSCAN, W - 1 + OVERSCAN, H - 1 + OVERSCAN)
    assert _window(hd, "displayWindow") == _window(hs, "displayWindow") == (0, 0, W - 1, H - 1)
    # on the display, the rgb output is where the layer-mode copy (the source's window) has it
    code, text = run("denoise", shot, "-o", tmp_path / "out", "--reference", "--float", "--layers", "ViewLayer",
                     "-q")
    assert code == 0, text
    (hl,), (cl,) = exr(tmp_path / "out" / "shot.0003.exr")
    for c in "RGB":
        np.testing.assert_array_equal(_on_display(cd[c], hd), _on_display(cl[f"ViewLayer.Denoised.{c}"], hl))


def test_lossy_source_is_copied_as_zip_with_a_warning(tmp_path, caplog):
    src = tmp_path / "in" / "shot.0001.exr"
    src.parent.mkdir()
    write_blender_like(src, 1, W, H, layers=("ViewLayer",), compression=OpenEXR.DWAA_COMPRESSION)
    caplog.set_level(logging.WARNING, logger="svgf.sequence")
    code, text = run("denoise", src, "-o", tmp_path / "o.exr", "--reference", "-q")
    assert code == 0, text
    assert "dwaa is lossy: the copies are written with ZIP" in caplog.text
    (h,), _ = assert_survives(src, tmp_path / "o.exr", added=[f"ViewLayer.Denoised.{c}" for c in "RGB"],
                              compression_changed=True)
    assert h["compression"] == OpenEXR.ZIP_COMPRESSION
    code, text = run("denoise", src, "-o", tmp_path / "p.exr", "--reference", "-q", "--compression", "piz")
    assert code == 0, text
    assert exr(tmp_path / "p.exr")[0][0]["compression"] == OpenEXR.PIZ_COMPRESSION


@pytest.mark.parametrize("kind", ["tiled", "multipart", "piz"])
def test_tiled_multipart_and_compression_survive(tmp_path, kind):
    src = tmp_path / "in" / "shot.0001.exr"
    src.parent.mkdir()
    write_blender_like(src, 1, W, H, tiled=kind == "tiled", multipart=kind == "multipart",
                       compression=OpenEXR.PIZ_COMPRESSION if kind == "piz" else OpenEXR.ZIP_COMPRESSION)
    code, text = run("denoise", src, "-o", tmp_path / "o.exr", "--reference", "-q")
    assert code == 0, text
    hd, cd = assert_survives(src, tmp_path / "o.exr", added=[f"{lay}.Denoised.{c}" for lay in LAYERS for c in "RGB"])
    if kind == "multipart":  # each layer's denoised colour in that layer's part, named like its passes
        for part, lay in zip(cd, LAYERS, strict=True):
            assert {f"{lay}.Denoised.{c}" for c in "RGB"} <= set(part)
    if kind == "tiled":
        assert hd[0]["type"] == OpenEXR.tiledimage and hd[0]["tiles"].xSize == 16


def test_canonical_layer_mode_adds_denoised_rgb_and_keeps_uint_ids(tmp_path):
    fr = scene(W, H, 1)[0]
    fr.gbuffer.object_id[:] = np.uint32(2**32 - 7)  # exact only if uint32 is copied as uint32
    fr.gbuffer.object_id[: H // 2] = np.uint32(2**24 + 1)
    src = tmp_path / "frame_0001.exr"
    write_canonical(src, fr)
    code, text = run("denoise", src, "-o", tmp_path / "o.exr", "--reference", "--output-mode", "layer", "-q")
    assert code == 0, text
    _, (ch,) = assert_survives(src, tmp_path / "o.exr", added=["denoised.R", "denoised.G", "denoised.B"])
    assert ch["id"].dtype == np.uint32 and ch["denoised.R"].dtype == np.float32
    code, text = run("denoise", src, "-o", tmp_path / "r.exr", "--reference", "--output-mode", "replace", "-q")
    assert code == 0, text
    assert_survives(src, tmp_path / "r.exr", changed=["R", "G", "B"])


def test_copies_never_overwrite_an_input_and_leave_no_part(shot, tmp_path, monkeypatch):
    import shutil
    from pathlib import Path

    folder = Path(shot).parent
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    code, text = run("denoise", shot, "-o", folder, "--reference", "--force", "-q")  # same names, same folder
    assert code == 2 and "is an input file; refusing to overwrite it" in text
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before
    # a write that fails half-way leaves no .part and names the file
    one = tmp_path / "in" / "shot.0001.exr"
    one.parent.mkdir()
    shutil.copy(shot.replace("####", "0001"), one)
    real = OpenEXR.File.write

    def full_disk(self, path):
        real(self, path)
        raise OSError(28, "No space left on device", path)

    monkeypatch.setattr(OpenEXR.File, "write", full_disk)
    code, text = run("denoise", one, "-o", tmp_path / "o" / "x.exr", "--reference", "-q")
    assert code == 2 and "x.exr: cannot be written (No space left on device)" in text
    assert list((tmp_path / "o").iterdir()) == []


def test_write_edited_copy_errors_name_what_is_wrong(shot, tmp_path):
    src = shot.replace("####", "0001")
    dw = (W + 2 * OVERSCAN, H + 2 * OVERSCAN)
    with pytest.raises(ValueError, match="does not fit|data window is 28x20"):
        write_edited_copy(src, tmp_path / "o.exr", {"ViewLayer.Combined.R": np.zeros((H, W), np.float32)})
    with pytest.raises(ValueError, match="no channel 'Nope.R' to put the new channel"):
        write_edited_copy(src, tmp_path / "o.exr", {"X.R": np.zeros(dw[::-1], np.float32)}, near={"X.R": "Nope.R"})
    with pytest.raises(ValueError, match="expected float16, float32 or uint32"):
        write_edited_copy(src, tmp_path / "o.exr", {"ViewLayer.Combined.R": np.zeros(dw[::-1], np.float64)})
    assert not (tmp_path / "o.exr").exists() and not (tmp_path / "o.exr.part").exists()
    chans = source_channels(src)
    assert chans["ViewLayer.Combined.R"].pixel_type == "float" and chans["Back.Layer.Combined.R"].pixel_type == "half"


def test_output_mode_errors(shot, tmp_path):
    png = tmp_path / "beauty_0001.png"
    from PIL import Image

    Image.fromarray(np.zeros((H + 4, W + 4, 3), np.uint8)).save(png)
    code, text = run("denoise", "--color", png, "--normal", shot.replace("####", "0001"),
                     "--depth", shot.replace("####", "0001"), "-o", tmp_path / "o.exr", "--output-mode", "layer")
    assert code == 2 and "--output-mode: layer writes a copy of the source EXR" in text
    code, text = run("denoise", shot, "-o", tmp_path / "o", "--output-mode", "nope")
    assert code != 0 and "nope" in text


DATA = Path(__file__).parent / "data" / "blender"


@pytest.mark.parametrize("folder,layers", [("b34_pan", ("ViewLayer",)), ("b50_pan", ("ViewLayer",)),
                                           ("b34_two_layers", ("Props", "ViewLayer"))])
@pytest.mark.parametrize("mode", ["layer", "replace"])
def test_real_blender_renders_round_trip_every_channel(folder, layers, mode, tmp_path):
    """Blender 3.4 (one part) and 5.0 (one part per pass) renders: the copy holds every channel, header,
    window, type and compression of the render, the denoised colour as asked."""
    src = DATA / folder / "0001.exr"
    code, text = run("denoise", DATA / folder / "####.exr", "--frames", "1", "-o", tmp_path / "out", "--reference",
                     "--output-mode", mode, "--aov", "variance")
    assert code == 0, text
    assert f"denoising {', '.join(repr(x) for x in layers)}" in text
    added = {f"{lay}.variance.Y" for lay in layers}
    changed = ()
    if mode == "layer":
        added |= {f"{lay}.Denoised.{c}" for lay in layers for c in "RGB"}
    else:
        changed = [f"{lay}.Combined.{c}" for lay in layers for c in "RGB"]
    assert_survives(src, tmp_path / "out" / "0001.exr", changed=changed, added=added)
    ch = read_exr(tmp_path / "out" / "0001.exr")
    name = "Denoised" if mode == "layer" else "Combined"
    assert ch[f"ViewLayer.{name}.R"].dtype == np.float16  # Blender wrote half colour: so do we


def test_windows_are_those_of_the_colours_part(tmp_path):
    from denoiser.io.writer import windows

    def part(name, x0):
        hdr = {"type": OpenEXR.scanlineimage, "compression": OpenEXR.ZIP_COMPRESSION,
               "dataWindow": (np.array([x0, 0], np.int32), np.array([x0 + 7, 3], np.int32)),
               "displayWindow": (np.array([0, 0], np.int32), np.array([9, 3], np.int32))}
        return OpenEXR.Part(hdr, {f"{name}.Combined.R": np.zeros((4, 8), np.float32)}, name=name)

    OpenEXR.File([part("A", 0), part("B", 2)]).write(str(tmp_path / "mp.exr"))
    assert windows(tmp_path / "mp.exr", "B.Combined.R") == ((2, 0, 9, 3), (0, 0, 9, 3))
    assert windows(tmp_path / "mp.exr", "A.Combined.R")[0] == (0, 0, 7, 3)
    assert windows(tmp_path / "mp.exr")[0] == (0, 0, 7, 3)
