"""`svgf render`: scene list, EXR sequence + references in the canonical layout, argument errors."""

from __future__ import annotations

import numpy as np
from click.testing import CliRunner

from svgf.cli import cli


def test_render_list():
    r = CliRunner().invoke(cli, ["render", "--list"])
    assert r.exit_code == 0
    assert "cornell-moving" in r.output and "room" in r.output


def test_render_writes_canonical_sequence_and_references(tmp_path, cl_device):
    from denoiser.io.canonical import read_canonical

    out, ref = tmp_path / "out" / "frame_####.exr", tmp_path / "ref" / "frame_%04d.exr"
    args = ["render", "cornell-moving", "--frames", "2-3", "--size", "24x16", "-o", str(out),
            "--reference-spp", "8", "--reference-out", str(ref), "--quiet"]
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 0, r.output
    for f in (2, 3):
        a = read_canonical(tmp_path / "out" / f"frame_{f:04d}.exr")
        b = read_canonical(tmp_path / "ref" / f"frame_{f:04d}.exr")
        assert a.color.shape == (16, 24, 3)
        assert a.gbuffer.motion is not None and a.gbuffer.object_id is not None
        np.testing.assert_array_equal(a.gbuffer.depth, b.gbuffer.depth)  # same G-buffer
        assert not np.array_equal(a.color, b.color)


def test_render_gbuffer_from_the_colour_sample(tmp_path, cl_device):
    from denoiser.io.canonical import read_canonical
    from tracer.pathtracer import GBUFFER_RAYS

    out, ref = tmp_path / "frame_####.exr", tmp_path / "ref" / "frame_####.exr"
    r = CliRunner().invoke(cli, ["render", "cornell", "--frames", "1", "--size", "32x24", "--depth", "0",
                                 "--seed", "7", "--gbuffer", "sample", "-o", str(out), "--reference-spp", "2",
                                 "--reference-out", str(ref), "--quiet"])
    assert r.exit_code == 0, r.output
    f = read_canonical(tmp_path / "frame_0001.exr")
    np.testing.assert_array_equal(f.color, f.gbuffer.emission)  # depth 0: the colour is what the ray hit
    rf = read_canonical(tmp_path / "ref" / "frame_0001.exr")  # the reference's G-buffer: its own sample 0
    assert (rf.gbuffer.position != f.gbuffer.position).any()
    r = CliRunner().invoke(cli, ["render", "cornell", "--gbuffer", "jittered", "-o", str(out)])
    assert r.exit_code != 0 and "centre" in r.output and "sample" in r.output
    opt = next(p for p in cli.commands["render"].params if p.name == "gbuffer")
    assert tuple(opt.type.choices) == GBUFFER_RAYS


def test_render_argument_errors(tmp_path):
    run = CliRunner().invoke
    assert run(cli, ["render"]).exit_code != 0
    r = run(cli, ["render", "nope"])
    assert r.exit_code != 0 and "have:" in r.output
    r = run(cli, ["render", "cornell", "--size", "big"])
    assert r.exit_code != 0 and "WxH" in r.output
    r = run(cli, ["render", "cornell", "--reference-spp", "4"])
    assert r.exit_code != 0 and "together" in r.output


def test_render_writes_re_shaded_samples_at_1_spp_only(tmp_path, cl_device):
    """1-spp frames carry the tracer's re-shaded samples (reshade.R/G/B, read back as Frame.reshade); more
    samples per pixel cannot be re-shaded (one sample per block is traced again), so those frames have none."""
    from denoiser.io import read_frame

    for spp, carries in ((1, True), (2, False)):
        out = tmp_path / f"spp{spp}"
        r = CliRunner().invoke(cli, ["render", "fence", "--frames", "2", "--size", "24x16", "--spp", str(spp),
                                     "-o", str(out / "frame_####.exr"), "--quiet"])
        assert r.exit_code == 0, r.output
        fr = read_frame(out / "frame_0002.exr")
        assert (fr.reshade is not None) == carries
