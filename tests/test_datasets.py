"""datasets_gen: named deterministic datasets, the manifest, resuming builds; the quality scoreboard on
`ci-tiny` end to end; the real-render `svgf demo` at a tiny size."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from datasets_gen import Dataset, Sequence, build, get, load_manifest, names
from svgf.cli import cli

ROOT = Path(__file__).resolve().parents[1]


def _quality():
    spec = importlib.util.spec_from_file_location("quality_bench", ROOT / "benchmarks" / "quality.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def ci_tiny(tmp_path_factory, cl_device):
    root = tmp_path_factory.mktemp("datasets")
    return root, build("ci-tiny", root=root, device=cl_device)


def test_registry_has_the_issue_datasets():
    assert {"ci-tiny", "bench-small", "bench-720p"} <= set(names())
    t = get("ci-tiny")
    assert (t.width, t.height, len(t.frames), t.sequences[0].reference_spp) == (64, 64, 8, 64)
    b = get("bench-small")
    assert (b.width, b.height, len(b.frames)) == (320, 180, 32)
    assert set(b.scenes) == {"cornell-moving", "room", "fence"}
    assert (get("bench-720p").width, len(get("bench-720p").frames)) == (1280, 16)
    with pytest.raises(KeyError, match="have:"):
        get("nope")


def test_build_writes_frames_and_manifest(ci_tiny):
    root, m = ci_tiny
    assert m["complete"] and m["width"] == 64 and m["frames"] == list(range(1, 9))
    assert load_manifest("ci-tiny", root) == json.loads((root / "ci-tiny" / "manifest.json").read_text())
    (seq,) = m["sequences"]
    assert seq["scene"] == "cornell-moving" and seq["reference_spp"] == 64 and seq["frames_done"] == 8
    assert seq["mean_motion_px"] > 0.01  # the camera pans and the sphere moves
    assert seq["render_seconds"]["reference"] > 0
    for f in range(1, 9):
        assert (root / "ci-tiny" / "cornell-moving" / "noisy" / f"frame_{f:04d}.exr").exists()
        assert (root / "ci-tiny" / "cornell-moving" / "reference" / f"frame_{f:04d}.exr").exists()


def test_build_is_deterministic_and_skips_what_exists(ci_tiny, cl_device):
    from denoiser.io import read_canonical
    from tracer import scenes
    from tracer.pathtracer import PathTracer

    root, m = ci_tiny
    p = root / "ci-tiny" / "cornell-moving" / "noisy" / "frame_0003.exr"
    again = PathTracer(scenes.get("cornell-moving"), 64, 64, seed=0, device=cl_device).render(3, spp=1)
    np.testing.assert_array_equal(read_canonical(p).color, again.color)  # same name, same pixels
    mtime = p.stat().st_mtime_ns
    m2 = build("ci-tiny", root=root, device=cl_device)
    assert p.stat().st_mtime_ns == mtime  # nothing rendered again
    assert m2["sequences"][0]["render_seconds"] == m["sequences"][0]["render_seconds"]
    p.unlink()  # an interrupted build: only the missing frame is rendered
    m3 = build("ci-tiny", root=root, device=cl_device)
    assert p.exists() and m3["complete"]
    np.testing.assert_array_equal(read_canonical(p).color, again.color)


def test_changed_definition_renders_again(tmp_path, cl_device):
    from denoiser.io import read_canonical

    d = Dataset("t", "test", 16, 12, (1, 2), (Sequence("cornell", 2),))
    build(d, root=tmp_path, device=cl_device)
    ref = tmp_path / "t" / "cornell" / "reference" / "frame_0002.exr"
    a = read_canonical(ref).color
    m = build(Dataset("t", "test", 16, 12, (1, 2), (Sequence("cornell", 16),)), root=tmp_path, device=cl_device)
    assert m["sequences"][0]["reference_spp"] == 16 and m["complete"]
    assert not np.array_equal(read_canonical(ref).color, a)


def test_scoreboard_on_ci_tiny_end_to_end(ci_tiny, tmp_path, cl_device):
    q = _quality()
    root, _ = ci_tiny
    res = q.run("ci-tiny", root=root, out=tmp_path, device=cl_device, flip_every=2, echo=lambda s: None)
    for f in ("quality_ci-tiny.md", "quality_ci-tiny.json", "quality_ci-tiny_cornell-moving.png"):
        assert (tmp_path / f).stat().st_size > 0, f
    (s,) = res["sequences"]
    labels = [n for n, _ in q.methods(oidn=q.oidn_available())]
    assert list(s["mean"]) == labels
    assert {"noisy", "temporal only", "spatial only", "svgf"} <= set(labels)
    for word in ("outlier", "clamping", "demodulation", "iterations"):  # labels follow the current defaults
        assert sum(word in n for n in labels) == 1, word
    assert sum("feedback tap" in n for n in labels) == 2
    assert s["scored"] == list(range(5, 9))  # 4 warm-up frames
    for name, m in s["mean"].items():
        for k in ("psnr", "ssim", "flip", "relmse", "temporal"):
            assert m[k] is not None and math.isfinite(m[k]), (name, k)
    mean = s["mean"]
    assert mean["svgf"]["psnr"] > mean["noisy"]["psnr"] + 3  # denoising helps, even at 64x64
    assert mean["svgf"]["temporal"] < mean["noisy"]["temporal"]
    for name in labels[4:]:  # every ablation reaches the denoiser
        if name != "oidn":
            assert s["per_frame"][name] != s["per_frame"]["svgf"], name
    md = (tmp_path / "quality_ci-tiny.md").read_text()
    assert "| svgf |" in md and "SVGF beats temporal only" in md
    if q.oidn_available():  # the reference's own flicker, from OIDN on the reference frames, and flicker above it
        a = s["analysis"]
        assert 0 < a["reference_flicker"] < min(mean["noisy"]["temporal"], mean["oidn"]["temporal"])
        assert 0 < a["excess_temporal_vs_oidn"]["svgf"] < a["excess_temporal_vs_oidn"]["noisy"]
        assert "SVGF excess flicker <= 0.6x OIDN's" in md and "The references' own flicker" in md
    js = json.loads((tmp_path / "quality_ci-tiny.json").read_text())
    assert js["sequences"][0]["per_frame"]["svgf"][0]["frame"] == 5


def test_scoreboard_unbuilt_dataset_is_an_error(tmp_path):
    q = _quality()
    assert q.main(["--dataset", "ci-tiny", "--root", str(tmp_path), "--out", str(tmp_path / "o"), "-q"]) == 2


def test_cli_datasets_list_and_build(ci_tiny, tmp_path):
    root, _ = ci_tiny
    r = CliRunner().invoke(cli, ["datasets", "list", "--root", str(root)])
    assert r.exit_code == 0, r.output
    assert "ci-tiny" in r.output and "bench-small" in r.output and "[built" in r.output
    r = CliRunner().invoke(cli, ["datasets", "build", "ci-tiny", "--root", str(root)])
    assert r.exit_code == 0, r.output
    assert "8/8 frames" in r.output
    r = CliRunner().invoke(cli, ["datasets", "build", "nope", "--root", str(tmp_path)])
    assert r.exit_code != 0 and "have:" in r.output
    r = CliRunner().invoke(cli, ["datasets", "build", "ci-tiny", "--root", str(tmp_path), "--scenes", "room"])
    assert r.exit_code != 0 and "no scene room" in r.output


def test_demo_renders_denoises_and_writes_outputs(tmp_path, cl_device):
    from svgf.jobs.demo import run_demo

    lines = []
    summary = run_demo(tmp_path / "demo", width=40, height=24, frames=6, reference_spp=4, echo=lines.append)
    out = tmp_path / "demo"
    for f in ("metrics.md", "metrics.json", "sheet.png", "noisy/frame_0001.exr", "svgf/frame_0006.exr",
              "svgf/frame_0006.png", "reference/frame_0006.exr", "noisy/frame_0006.png"):
        assert (out / f).stat().st_size > 0, f
    assert any(line.startswith("frame 6/6") for line in lines)  # progress
    assert summary["svgf"]["psnr"] > summary["noisy"]["psnr"]
    assert "| svgf |" in (out / "metrics.md").read_text()
    with pytest.raises(ValueError, match="warm-up"):
        run_demo(tmp_path / "x", width=8, height=8, frames=3, echo=lambda s: None)


def test_noisy_frames_carry_re_shaded_samples_and_old_ones_get_them(ci_tiny, cl_device):
    """The tracer's datasets store its re-shaded samples in the noisy EXRs; a frame written before that
    (no reshade channels) gets them on the next build, its colour unchanged and its reference untouched."""
    from denoiser.io import read_canonical, write_canonical
    from denoiser.io.canonical import RESHADE_BLOCK
    from tracer import scenes
    from tracer.pathtracer import PathTracer

    root, _ = ci_tiny
    seq = root / "ci-tiny" / "cornell-moving"
    p, r = seq / "noisy" / "frame_0004.exr", seq / "reference" / "frame_0004.exr"
    want = PathTracer(scenes.get("cornell-moving"), 64, 64, seed=0, device=cl_device).render(
        4, spp=1, reshade_block=RESHADE_BLOCK)
    got = read_canonical(p, index=4)
    assert got.reshade is not None and got.reshade.block == RESHADE_BLOCK
    np.testing.assert_array_equal(got.reshade.pixel, want.reshade.pixel)
    np.testing.assert_array_equal(got.reshade.color, want.reshade.color)
    bare = read_canonical(p, index=4, reshade_block=None)
    assert bare.reshade is None
    write_canonical(p, bare)  # as an older build wrote it
    ref_mtime = r.stat().st_mtime_ns
    build("ci-tiny", root=root, device=cl_device)
    again = read_canonical(p, index=4)
    np.testing.assert_array_equal(again.color, got.color)
    np.testing.assert_array_equal(again.reshade.color, want.reshade.color)
    assert r.stat().st_mtime_ns == ref_mtime
