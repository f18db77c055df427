"""End to end: `svgf denoise` and `svgf compare` on tiny sequences (canonical, Blender, per-AOV)."""

from __future__ import annotations

import json

import numpy as np
import OpenEXR
import pytest
from click.testing import CliRunner

from datasets_gen.synthetic import scene
from denoiser.io import read_color, read_exr, write_canonical, write_image
from svgf.cli import cli

W, H, N = 32, 24, 4


def run(*args):
    r = CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)
    return r.exit_code, r.output


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    """A canonical noisy sequence (box sliding 1 px/frame) and its clean references."""
    d = tmp_path_factory.mktemp("seq")
    (d / "in").mkdir()
    for t in range(1, N + 1):
        fr, clean = scene(W, H, t, speed=1.0)
        write_canonical(d / "in" / f"frame_{t:04d}.exr", fr)
        write_image(d / "ref" / f"frame_{t:04d}.exr", clean, half=False)
    return d


def test_denoise_then_compare_opencl(seq, tmp_path, caplog, cl_device):
    out = tmp_path / "out"
    caplog.set_level("INFO", logger="svgf.io")
    code, text = run("denoise", seq / "in" / "frame_####.exr", "-o", out, "--aov", "variance,history",
                     "--preview", "png", "--sigma-luminance", "4", "--io-threads", "2")
    assert code == 0, text
    assert f"denoised {N} frames ({W}x{H})" in text  # summary line
    assert "canonical: color <- R,G,B; albedo" in caplog.text  # the mapping line
    ch = read_exr(out / "frame_0002.exr")
    assert {"R", "G", "B", "variance.Y", "history.Y"} <= set(ch) and ch["R"].dtype == np.float16
    assert ch["history.Y"].max() >= 1  # second frame reused the first
    assert (out / "frame_0004.png").is_file()

    code, text = run("compare", out / "frame_####.exr", seq / "ref" / "frame_####.exr", "--skip", "1",
                     "--json", tmp_path / "m.json", "--sheet", tmp_path / "sheet.png",
                     "--noisy", seq / "in" / "frame_####.exr")
    assert code == 0, text
    res = json.loads((tmp_path / "m.json").read_text())
    assert len(res["frames"]) == N and res["frames"][0]["warmup"] and res["frames"][0]["temporal"] is None
    code, _ = run("compare", seq / "in" / "frame_####.exr", seq / "ref" / "frame_####.exr", "--skip", "1",
                  "--json", tmp_path / "noisy.json")
    noisy = json.loads((tmp_path / "noisy.json").read_text())
    # the denoiser must beat its input on every metric
    assert res["mean"]["psnr"] > noisy["mean"]["psnr"] + 3
    assert res["mean"]["flip"] < noisy["mean"]["flip"]
    assert res["mean"]["relmse"] < noisy["mean"]["relmse"]
    assert res["mean"]["temporal"] < noisy["mean"]["temporal"]
    from PIL import Image

    with Image.open(tmp_path / "sheet.png") as im:
        assert im.width == 3 * W and im.height > 6 * H  # noisy | denoised | reference, 3 frames + heatmap rows
    # --fail-psnr: exit 2 below the threshold
    code, text = run("compare", out / "frame_####.exr", seq / "ref" / "frame_####.exr", "--fail-psnr", "99")
    assert code == 2 and "below --fail-psnr 99" in text


def test_settings_flags_reach_the_denoiser(seq, tmp_path):
    a, b = tmp_path / "a.exr", tmp_path / "b.exr"
    src = seq / "in" / "frame_0001.exr"
    assert run("denoise", src, "-o", a, "--reference", "--float", "-q")[0] == 0
    assert run("denoise", src, "-o", b, "--reference", "--float", "-q", "--sigma-luminance-young", "0.05")[0] == 0
    assert not np.array_equal(read_color(a), read_color(b))  # a first frame: every history is young
    pat, outs = seq / "in" / "frame_####.exr", [tmp_path / "d_####.exr", tmp_path / "e_####.exr"]
    for out, extra in zip(outs, ([], ["--sigma-luminance", "0.05"]), strict=True):
        assert run("denoise", pat, "-o", out, "--reference", "--float", "-q", "--frames", "1-3", *extra)[0] == 0
    assert not np.array_equal(read_color(tmp_path / "d_0003.exr"), read_color(tmp_path / "e_0003.exr"))
    code, text = run("denoise", src, "-o", tmp_path / "c.exr", "--reference", "--alpha", "5")
    assert code != 0 and "alpha" in text and "outside its range" in text


def test_existing_output_needs_force_and_input_never_overwritten(seq, tmp_path):
    pat = seq / "in" / "frame_####.exr"
    code, text = run("denoise", pat, "-o", seq / "in", "--reference", "--force")
    assert code == 2 and "is an input file; refusing to overwrite it" in text
    out = tmp_path / "o_####.exr"
    assert run("denoise", pat, "-o", out, "--reference", "-q", "--frames", "2-3")[0] == 0
    assert sorted(p.name for p in tmp_path.glob("o_*.exr")) == ["o_0002.exr", "o_0003.exr"]
    code, text = run("denoise", pat, "-o", out, "--reference", "-q", "--frames", "2-3")
    assert code == 2 and "o_0002.exr: already exists (pass --force" in text
    assert run("denoise", pat, "-o", out, "--reference", "-q", "--frames", "2-3", "--force")[0] == 0


def _copy_seq(seq, dst, idx):
    dst.mkdir()
    for i in idx:
        (dst / f"f_{i:04d}.exr").write_bytes((seq / "in" / f"frame_{i:04d}.exr").read_bytes())


def test_missing_frame_and_skip_missing(seq, tmp_path):
    _copy_seq(seq, tmp_path / "in", [1, 2, 4])
    pat = tmp_path / "in" / "f_%04d.exr"
    code, text = run("denoise", pat, "-o", tmp_path / "o", "--reference")
    assert code == 2 and "f_0003.exr: frame 3 is missing" in text
    code, text = run("denoise", pat, "-o", tmp_path / "o2", "--reference", "--frames", "1-5")
    assert code == 2 and "f_0003.exr: frame 3 is missing" in text
    code, text = run("denoise", pat, "-o", tmp_path / "o3", "--reference", "--skip-missing")
    assert code == 0 and "f_0003.exr: missing, skipped" in text and "denoised 3 frames" in text


def test_resolution_change_truncated_and_missing_channel(seq, tmp_path):
    _copy_seq(seq, tmp_path / "in", [1, 2, 3])
    write_canonical(tmp_path / "in" / "f_0003.exr", scene(16, 16, 3)[0])
    code, text = run("denoise", tmp_path / "in" / "f_####.exr", "-o", tmp_path / "o", "--reference")
    assert code == 2 and "f_0003.exr: resolution 16x16 differs from the sequence's 32x24" in text

    data = (tmp_path / "in" / "f_0002.exr").read_bytes()
    (tmp_path / "in" / "f_0002.exr").write_bytes(data[: len(data) // 2])
    code, text = run("denoise", tmp_path / "in" / "f_####.exr", "-o", tmp_path / "o2", "--reference")
    assert code == 2 and "f_0002.exr: truncated or corrupt EXR" in text

    fr = scene(W, H, 1)[0]
    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    chans = {c: fr.color[..., i] for i, c in enumerate("RGB")}  # no normal, and no depth to rebuild it from
    with OpenEXR.File(hdr, chans) as f:
        f.write(str(tmp_path / "nonormal.exr"))
    code, text = run("denoise", tmp_path / "nonormal.exr", "-o", tmp_path / "x.exr", "--reference")
    assert code == 2 and "nonormal.exr: missing normal" in text and "the file has: B, G, R" in text


def _write_blender(path, fr, new_names=False):
    g = fr.gbuffer
    p = "ViewLayer."
    ch = {}
    for i, c in enumerate("RGB"):
        ch[p + "Combined." + c] = fr.color[..., i]
        ch[p + "Denoising Albedo." + c] = g.albedo[..., i]
    ch[p + "Combined.A"] = np.ones((fr.height, fr.width), np.float32)
    for i, c in enumerate("XYZ"):
        ch[p + "Normal." + c] = g.normal[..., i]
    ch[p + ("Denoising Depth" if new_names else "Depth") + ".Z"] = np.where(np.isinf(g.depth), 1e10, g.depth)
    vx, vy = g.motion[..., 0], -g.motion[..., 1]  # Cycles: raster y up
    for c, a in zip("XYZW", (vx, vy, -vx, -vy), strict=True):
        ch[p + "Vector." + c] = a.astype(np.float32)
    ch[p + ("Object Index" if new_names else "IndexOB") + ".X"] = g.object_id.astype(np.float32)
    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(hdr, {k: np.ascontiguousarray(v) for k, v in ch.items()}) as f:
        f.write(str(path))


@pytest.mark.parametrize("new_names", [False, True], ids=["3.x", "4.x-5.x"])
def test_blender_sequence_matches_canonical(seq, tmp_path, new_names, caplog):
    """The same frames as a Cycles multilayer EXR sequence give the same output as the canonical ones."""
    caplog.set_level("INFO", logger="svgf.io")
    (tmp_path / "bl").mkdir()
    for t in range(1, N + 1):
        _write_blender(tmp_path / "bl" / f"shot.{t:04d}.exr", scene(W, H, t, speed=1.0)[0], new_names)
    code, text = run("denoise", tmp_path / "bl" / "shot.####.exr", "-o", tmp_path / "ob", "--reference",
                     "--float", "--output-mode", "rgb")
    assert code == 0, text
    assert "blender" in caplog.text and "motion <- ViewLayer.Vector.X,-ViewLayer.Vector.Y" in caplog.text
    code, text = run("denoise", seq / "in" / "frame_####.exr", "-o", tmp_path / "oc", "--reference",
                     "--float")
    assert code == 0, text
    canonical = read_color(tmp_path / "oc" / "frame_0004.exr")
    np.testing.assert_allclose(read_color(tmp_path / "ob" / "shot.0004.exr"), canonical, rtol=1e-5, atol=1e-6)
    # Blender input's default output is the source with the denoised colour as a layer of its own
    code, text = run("denoise", tmp_path / "bl" / "shot.####.exr", "-o", tmp_path / "ol", "--reference", "--float")
    assert code == 0, text
    ch = read_exr(tmp_path / "ol" / "shot.0004.exr")
    assert "ViewLayer.Normal.X" in ch
    np.testing.assert_allclose(np.stack([ch[f"ViewLayer.Denoised.{c}"] for c in "RGB"], -1), canonical,
                               rtol=1e-5, atol=1e-6)


def test_per_aov_set(seq, tmp_path):
    (tmp_path / "a").mkdir()
    for t in range(1, N + 1):
        fr = scene(W, H, t, speed=1.0)[0]
        g = fr.gbuffer
        hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
        for name, chans in (("beauty", {c: fr.color[..., i] for i, c in enumerate("RGB")}),
                            ("albedo", {c: g.albedo[..., i] for i, c in enumerate("RGB")}),
                            ("normal", {c: g.normal[..., i] for i, c in enumerate("XYZ")}),
                            ("depth", {"Z": g.depth}),
                            ("motion", {"X": g.motion[..., 0], "Y": g.motion[..., 1]}),
                            ("id", {"id": g.object_id})):
            with OpenEXR.File(hdr, {k: np.ascontiguousarray(v) for k, v in chans.items()}) as f:
                f.write(str(tmp_path / "a" / f"{name}_{t:04d}.exr"))
    a = tmp_path / "a"
    code, text = run("denoise", "--color", a / "beauty_####.exr", "--albedo", a / "albedo_####.exr",
                     "--normal", a / "normal_####.exr", "--depth", a / "depth_####.exr",
                     "--motion", a / "motion_####.exr", "--object-id", a / "id_####.exr",
                     "-o", tmp_path / "o", "--reference", "--float")
    assert code == 0, text
    assert (tmp_path / "o" / "beauty_0004.exr").is_file()
    code, text = run("denoise", seq / "in" / "frame_####.exr", "-o", tmp_path / "oc", "--reference",
                     "--float")
    np.testing.assert_allclose(read_color(tmp_path / "o" / "beauty_0004.exr"),
                               read_color(tmp_path / "oc" / "frame_0004.exr"), rtol=1e-5, atol=1e-6)
    code, text = run("denoise", "--color", a / "beauty_####.exr", "--normal", a / "normal_####.exr",
                     "-o", tmp_path / "o2", "--reference")
    assert code == 2 and "no file gives depth" in text


def test_compare_identical_and_json_stdout(seq):
    code, text = run("compare", seq / "ref" / "frame_####.exr", seq / "ref" / "frame_####.exr", "--json", "-")
    assert code == 0, text
    res = json.loads(text)
    assert res["mean"]["psnr"] == "inf" and res["mean"]["flip"] == 0.0 and res["mean"]["temporal"] == 0.0
    assert res["mean"]["ssim"] == pytest.approx(1.0)
    code, text = run("compare", seq / "ref" / "frame_####.exr", seq / "in" / "nope_####.exr")
    assert code == 2 and "nope_0001.exr: frame 1 is missing" in text
