"""``--cluster`` on ``svgf denoise``, ``svgf render`` and ``svgf datasets build``: on a real local Ray
cluster of two raylets (the fixture of test_cluster_ray.py, one per module) each writes the bytes the
command writes without ``--cluster``; what the units cannot do yet is refused naming the flag; without
Ray the error is the one ``svgf batch`` gives. The refusals and the in-process (``--cluster local``)
checks need no Ray."""

from __future__ import annotations

import importlib.util
import logging
from pathlib import Path

import numpy as np
import pytest
from test_cluster_local import outputs_of, run_cli, same_bytes

W, H, N = 32, 24, 6
needs_ray = pytest.mark.skipif(importlib.util.find_spec("ray") is None,
                               reason="ray is not installed (pip install 'svgf-denoiser[cluster]')")
if importlib.util.find_spec("ray") is not None:
    from test_cluster_ray import ray_cluster  # noqa: F401  (the module's cluster: a fixture)


def _write_shot(d: Path, seed: int = 3, overscan: int = 0) -> str:
    """A 32x24 synthetic shot of 6 frames (a sliding box); with `overscan`, its data window is that
    many pixels inside a larger display window (as a crop or an overscan render)."""
    import OpenEXR

    from datasets_gen.synthetic import scene
    from denoiser.io.canonical import read_channels, write_canonical

    d.mkdir(parents=True)
    for t in range(1, N + 1):
        fr, _ = scene(W, H, t, speed=1.0, seed=seed)
        p = d / f"f_{t:04d}.exr"
        write_canonical(p, fr)
        if overscan:
            ch = read_channels(p)
            o = overscan
            header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage,
                      "dataWindow": (np.array([o, o], np.int32), np.array([o + W - 1, o + H - 1], np.int32)),
                      "displayWindow": (np.array([0, 0], np.int32), np.array([W + 2 * o - 1, H + 2 * o - 1],
                                                                             np.int32))}
            with OpenEXR.File(header, {k: np.ascontiguousarray(v) for k, v in ch.items()}) as f:
                f.write(str(p))
    return str(d / "f_####.exr")


@pytest.fixture(scope="module")
def shot(tmp_path_factory, cl_device) -> str:
    return _write_shot(tmp_path_factory.mktemp("cluster-cli") / "shot")


def _ok(args, capsys) -> str:
    code, out, err = run_cli(args, capsys)
    assert code == 0, err
    return out


# --- on the cluster -----------------------------------------------------------------------------------
@needs_ray
def test_denoise_on_the_cluster_writes_the_cli_bytes(ray_cluster, shot, tmp_path, capsys):  # noqa: F811
    frames = range(1, N + 1)
    ref, cut = str(tmp_path / "ref/f_####.exr"), str(tmp_path / "refcut/f_####.exr")
    _ok(["denoise", shot, "-o", ref, "-q"], capsys)
    _ok(["denoise", shot, "-o", cut, "--reset-at", "4", "-q"], capsys)
    out = str(tmp_path / "out/f_####.exr")
    line = _ok(["denoise", shot, "-o", out, "--cluster", "auto", "--chunk", "2", "--warmup", "all"], capsys)
    assert line.startswith("batch (auto): 3/3 units, 6 frames written (12 denoised with warm-up"), line
    assert "2 nodes" in line, line
    assert same_bytes(outputs_of(out, frames), outputs_of(ref, frames))
    # no chunks: the cut makes two units, each exact
    outcut = str(tmp_path / "outcut/f_####.exr")
    line = _ok(["denoise", shot, "-o", outcut, "--reset-at", "4", "--cluster", "auto"], capsys)
    assert line.startswith("batch (auto): 2/2 units, 6 frames written (6 denoised"), line
    assert same_bytes(outputs_of(outcut, frames), outputs_of(cut, frames))
    # an output that exists is finished: a second run writes only the missing frame, the same bytes
    gone = outputs_of(out, [5])[0]
    gone.unlink()
    kept = {p: p.stat().st_mtime_ns for p in outputs_of(out, [1, 2, 3, 4, 6])}
    line = _ok(["denoise", shot, "-o", out, "--cluster", "auto", "--chunk", "2", "--warmup", "all"], capsys)
    assert "1/1 units, 1 frames written (5 denoised with warm-up, 5 done already)" in line, line
    assert gone.read_bytes() == outputs_of(ref, [5])[0].read_bytes()
    assert {p: p.stat().st_mtime_ns for p in kept} == kept


@needs_ray
def test_render_on_the_cluster_is_svgf_render(ray_cluster, tmp_path, capsys):  # noqa: F811
    common = ["render", "cornell-moving", "--frames", "1-5", "--size", f"{W}x{H}", "--reference-spp", "4",
              "--seed", "7"]
    _ok(common + ["-o", str(tmp_path / "a/f_####.exr"), "--reference-out", str(tmp_path / "a/r_####.exr"), "-q"],
        capsys)
    line = _ok(common + ["-o", str(tmp_path / "b/f_####.exr"), "--reference-out", str(tmp_path / "b/r_####.exr"),
                         "--cluster", "auto", "--chunk", "2"], capsys)
    assert "wrote 10 files" in line and "in 3 units" in line and "2 nodes" in line, line
    names = sorted(p.name for p in (tmp_path / "a").iterdir())
    assert names == sorted(p.name for p in (tmp_path / "b").iterdir()) and len(names) == 10
    assert all((tmp_path / "a" / n).read_bytes() == (tmp_path / "b" / n).read_bytes() for n in names)


@needs_ray
def test_datasets_build_on_the_cluster_writes_the_local_files(ray_cluster, tmp_path, capsys):  # noqa: F811
    import json

    _ok(["datasets", "build", "ci-tiny", "--root", str(tmp_path / "a"), "-q"], capsys)
    out = _ok(["datasets", "build", "ci-tiny", "--root", str(tmp_path / "b"), "--cluster", "auto", "--chunk", "4"],
              capsys)
    assert "8 frames traced (noisy + reference) in 2 units" in out and "2 nodes" in out, out
    a, b = tmp_path / "a/ci-tiny", tmp_path / "b/ci-tiny"
    files = sorted(p.relative_to(a) for p in a.rglob("*.exr"))
    assert len(files) == 16 and files == sorted(p.relative_to(b) for p in b.rglob("*.exr"))
    assert all((a / f).read_bytes() == (b / f).read_bytes() for f in files)
    ma, mb = (json.loads((d / "manifest.json").read_text()) for d in (a, b))
    sa, sb = ma["sequences"][0], mb["sequences"][0]
    assert mb["complete"] and sb["frames_done"] == 8 and sb["tracer"] == sa["tracer"]
    assert sb["mean_motion_px"] == pytest.approx(sa["mean_motion_px"])
    assert sorted(sb["per_frame"]) == sorted(sa["per_frame"]) and all("noisy_s" in v for v in sb["per_frame"].values())
    again = _ok(["datasets", "build", "ci-tiny", "--root", str(tmp_path / "b"), "--cluster", "auto"], capsys)
    assert "units" not in again and "8/8 frames" in again, again  # nothing missing: no unit runs


# --- in this process, no Ray --------------------------------------------------------------------------
def test_units_keep_the_source_windows(tmp_path, capsys, cl_device):
    """An input whose data window lies inside a larger display window: the units place the outputs as
    svgf denoise does (the header's windows, so the bytes)."""
    src = _write_shot(tmp_path / "over", overscan=3)
    _ok(["denoise", src, "-o", str(tmp_path / "a/f_####.exr"), "-q"], capsys)
    _ok(["denoise", src, "-o", str(tmp_path / "b/f_####.exr"), "--cluster", "local", "--chunk", "3", "--warmup",
         "all", "-q"], capsys)
    a, b = outputs_of(str(tmp_path / "a/f_####.exr"), range(1, N + 1)), outputs_of(str(tmp_path / "b/f_####.exr"),
                                                                                   range(1, N + 1))
    from denoiser.io.writer import windows

    assert windows(b[0]) == ((3, 3, W + 2, H + 2), (0, 0, W + 5, H + 5))
    assert same_bytes(b, a)


@pytest.mark.parametrize("extra", [
    ["--aov", "variance", "--reference"],
    pytest.param(["--preset", "quality"], marks=pytest.mark.skipif(importlib.util.find_spec("pyoidn") is None,
                                                                   reason="pyoidn is not installed")),
    ["--float", "--compression", "piz", "--sigma-luminance", "2", "--frames", "2-6", "--reset-at", "4"],
])
def test_units_honour_the_denoise_options(shot, tmp_path, capsys, extra):
    _ok(["denoise", shot, "-o", str(tmp_path / "a/f_####.exr"), "-q", *extra], capsys)
    _ok(["denoise", shot, "-o", str(tmp_path / "b/f_####.exr"), "--cluster", "local", "--chunk", "2", "--warmup",
         "all", "-q", *extra], capsys)
    a = sorted((tmp_path / "a").iterdir())
    assert [p.name for p in a] == [p.name for p in sorted((tmp_path / "b").iterdir())] and a
    assert same_bytes(sorted((tmp_path / "b").iterdir()), a)


def test_per_aov_files_to_a_folder_on_the_cluster(tmp_path, capsys, cl_device):
    """One file per AOV (--color, --normal ...) and a folder as output (the colour's names kept)."""
    import OpenEXR

    from datasets_gen.synthetic import scene

    a = tmp_path / "aov"
    a.mkdir()
    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    for t in range(1, N + 1):
        fr = scene(W, H, t, speed=1.0, seed=5)[0]
        g = fr.gbuffer
        for name, chans in (("beauty", {c: fr.color[..., i] for i, c in enumerate("RGB")}),
                            ("albedo", {c: g.albedo[..., i] for i, c in enumerate("RGB")}),
                            ("normal", {c: g.normal[..., i] for i, c in enumerate("XYZ")}),
                            ("depth", {"Z": g.depth}),
                            ("motion", {"X": g.motion[..., 0], "Y": g.motion[..., 1]})):
            with OpenEXR.File(hdr, {k: np.ascontiguousarray(v) for k, v in chans.items()}) as f:
                f.write(str(a / f"{name}_{t:04d}.exr"))
    args = ["denoise", *[x for k in ("color", "albedo", "normal", "depth", "motion")
                         for x in (f"--{k}", str(a / f"{'beauty' if k == 'color' else k}_####.exr"))], "-q"]
    _ok([*args, "-o", str(tmp_path / "o1")], capsys)
    _ok([*args, "-o", str(tmp_path / "o2"), "--cluster", "local", "--chunk", "3", "--warmup", "all"], capsys)
    one = sorted((tmp_path / "o1").iterdir())
    assert [p.name for p in one] == [f"beauty_{t:04d}.exr" for t in range(1, N + 1)]
    assert same_bytes(sorted((tmp_path / "o2").iterdir()), one)


def test_a_skipped_frame_is_a_cut_on_the_cluster(tmp_path, capsys, cl_device):
    """--skip-missing: svgf denoise drops the history after the gap; the units start there."""
    src = _write_shot(tmp_path / "gap")
    (tmp_path / "gap/f_0003.exr").unlink()
    _ok(["denoise", src, "-o", str(tmp_path / "a/f_####.exr"), "--frames", "1-6", "--skip-missing", "-q"], capsys)
    line = _ok(["denoise", src, "-o", str(tmp_path / "b/f_####.exr"), "--frames", "1-6", "--skip-missing",
                "--cluster", "local"], capsys)
    assert "2/2 units, 5 frames written" in line, line
    a = outputs_of(str(tmp_path / "a/f_####.exr"), [1, 2, 4, 5, 6])
    assert same_bytes(outputs_of(str(tmp_path / "b/f_####.exr"), [1, 2, 4, 5, 6]), a)
    assert not outputs_of(str(tmp_path / "b/f_####.exr"), [3])[0].exists()


def test_quiet_units_keep_their_info_lines_to_themselves(shot, tmp_path, capsys, caplog, request):
    """-q: the reader's INFO lines go to the unit's log, not to the user (as svgf denoise -q); at INFO
    (-v) they are shown."""
    io = logging.getLogger("svgf.io")
    level = io.level
    io.setLevel(logging.NOTSET)  # a svgf denoise without -q in this process set it to INFO
    request.addfinalizer(lambda: io.setLevel(level))
    _ok(["denoise", shot, "-o", str(tmp_path / "q/f_####.exr"), "--cluster", "local", "-q"], capsys)
    assert not [r for r in caplog.records if r.name.startswith(("svgf", "denoiser")) and r.levelno < logging.WARNING]
    caplog.set_level(logging.INFO, logger="svgf")  # as -v does
    _ok(["denoise", shot, "-o", str(tmp_path / "v/f_####.exr"), "--cluster", "local", "-q"], capsys)
    assert any("canonical: color <- R,G,B" in r.getMessage() for r in caplog.records)


def test_io_threads_are_refused_on_a_cluster(shot, tmp_path, capsys):
    code, out, err = run_cli(["denoise", shot, "-o", str(tmp_path / "o/f_####.exr"), "--cluster", "local",
                              "--io-threads", "2"], capsys)
    assert code == 1 and "Error: --io-threads: not with --cluster" in err, err
    assert not (tmp_path / "o").exists()


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("extra", [
    [],  # Blender input: layer mode, the source's channels plus the denoised layer
    ["--output-mode", "replace"],
    ["--output-mode", "rgb", "--preview", "png"],
    ["--output-mode", "rgb", "--max-decoded-mb", "64"],
])
def test_blender_input_on_a_cluster_writes_the_cli_bytes(tmp_path, capsys, cl_device, extra):
    """Units that run the command's own job on their frames: chunks with every earlier frame as warm-up
    write the files of one `svgf denoise`, in every output mode, previews included."""
    from blender_like import write_sequence

    src = write_sequence(tmp_path / "bl", 5, 16, 12)
    _ok(["denoise", src, "-o", str(tmp_path / "ref"), "-q", *extra], capsys)
    line = _ok(["denoise", src, "-o", str(tmp_path / "out"), "--cluster", "local", "--chunk", "2", "--warmup", "all",
                *extra], capsys)
    assert line.startswith("batch (local): 3/3 units, 5 frames written (11 denoised with warm-up"), line
    ref, out = _tree(tmp_path / "ref"), _tree(tmp_path / "out")
    assert len(ref) >= 5 and ref == out
    # resume: one deleted output is the only unit's only written frame
    gone = sorted((tmp_path / "out").rglob("*.0004.*"))[-1]  # (a layer's file, or a preview)
    gone.unlink()
    line = _ok(["denoise", src, "-o", str(tmp_path / "out"), "--cluster", "local", "--chunk", "2", "--warmup", "all",
                *extra], capsys)
    assert "1/1 units, 1 frames written (4 denoised with warm-up, 4 done already)" in line, line
    assert _tree(tmp_path / "out") == ref


def test_real_blender_view_layers_on_a_cluster_are_the_cli_files(tmp_path, capsys, cl_device):
    """A real two-layer Blender 3.4 render: every view layer, its own history, the same bytes."""
    src = str(Path(__file__).parent / "data" / "blender" / "b34_two_layers" / "####.exr")
    _ok(["denoise", src, "-o", str(tmp_path / "ref"), "-q", "--layers", "all"], capsys)
    _ok(["denoise", src, "-o", str(tmp_path / "out"), "-q", "--layers", "all", "--cluster", "local"], capsys)
    ref = _tree(tmp_path / "ref")
    assert ref and ref == _tree(tmp_path / "out")


@needs_ray
def test_blender_input_on_the_ray_cluster_writes_the_cli_bytes(ray_cluster, tmp_path, capsys):  # noqa: F811
    src = str(Path(__file__).parent / "data" / "blender" / "b50_pan" / "####.exr")
    _ok(["denoise", src, "-o", str(tmp_path / "ref"), "-q"], capsys)
    line = _ok(["denoise", src, "-o", str(tmp_path / "out"), "--cluster", "auto", "--chunk", "2", "--warmup",
                "all"], capsys)
    assert line.startswith("batch (auto): 2/2 units, 4 frames written"), line
    ref = _tree(tmp_path / "ref")
    assert len(ref) == 4 and ref == _tree(tmp_path / "out")


@pytest.mark.parametrize("args, message", [
    (["denoise", "SHOT", "-o", "OUT", "--chunk", "2"], "--chunk: only with --cluster"),
    (["denoise", "SHOT", "-o", "OUT", "--retries", "1", "--gpus-per-unit", "1"],
     "--retries, --gpus-per-unit: only with --cluster"),
    (["denoise", "SHOT", "-o", "OUT", "--cluster", "local", "--warmup", "2"], "--warmup: only with --chunk"),
    (["denoise", "SHOT", "-o", "OUT", "--cluster", "local", "--chunk", "2", "--warmup", "some"],
     "--warmup"),
    (["render", "cornell-moving", "-o", "OUT", "--chunk", "0", "--cluster", "local"], "--chunk"),
    (["render", "cornell-moving", "-o", "OUT", "--cpus-per-unit", "2"], "--cpus-per-unit: only with --cluster"),
    (["datasets", "build", "blender-small", "--root", "ROOT", "--cluster", "local"],
     "dataset blender-small is rendered by blender"),
])
def test_bad_cluster_flags_are_usage_errors(shot, tmp_path, capsys, args, message):
    args = [str(tmp_path / "o/f_####.exr") if a == "OUT" else shot if a == "SHOT" else
            str(tmp_path / "root") if a == "ROOT" else a for a in args]
    code, out, err = run_cli(args, capsys)
    assert code == 1 and message in err, err
    assert not (tmp_path / "o").exists() and not (tmp_path / "root").exists()


@pytest.mark.parametrize("args", [
    ["denoise", "SHOT", "-o", "OUT"],
    ["render", "cornell-moving", "-o", "OUT"],
    ["datasets", "build", "ci-tiny", "--root", "OUT"],
])
def test_without_ray_the_error_is_the_one_batch_gives(shot, tmp_path, capsys, monkeypatch, args):
    import importlib.util as iu

    real = iu.find_spec
    monkeypatch.setattr(iu, "find_spec", lambda name, *a: None if name == "ray" else real(name, *a))
    out_pat = str(tmp_path / "o/f_####.exr")
    code, _, batch_err = run_cli(["batch", shot, "-o", out_pat, "--cluster", "auto"], capsys)
    assert code == 1 and "pip install 'svgf-denoiser[cluster]'" in batch_err, batch_err
    args = [out_pat if a == "OUT" else shot if a == "SHOT" else a for a in args]
    code, _, err = run_cli([*args, "--cluster", "auto"], capsys)
    command = "svgf " + " ".join(args[:2] if args[0] == "datasets" else args[:1])
    assert code == 1 and err == batch_err.replace("svgf batch", command), err
    assert not (tmp_path / "o").exists()


@needs_ray
def test_relative_paths_reach_the_units_on_other_nodes(ray_cluster, shot, tmp_path, capsys, monkeypatch):  # noqa: F811
    """Paths as a user types them, relative to where the command runs: units run in Ray workers whose
    working folder is another one, so the plan hands them absolute paths."""
    import shutil

    shutil.copytree(Path(shot).parent, tmp_path / "plates")
    monkeypatch.chdir(tmp_path)
    _ok(["denoise", "plates/f_####.exr", "-o", "ref/f_####.exr", "-q"], capsys)
    _ok(["denoise", "plates/f_####.exr", "-o", "den/f_####.exr", "--cluster", "auto", "--chunk", "3", "--warmup",
         "all"], capsys)
    assert same_bytes(outputs_of(str(tmp_path / "den/f_####.exr"), range(1, N + 1)),
                      outputs_of(str(tmp_path / "ref/f_####.exr"), range(1, N + 1)))
    _ok(["batch", "plates/f_####.exr", "-o", "bat/f_####.exr", "--cluster", "auto", "--chunk", "3", "--warmup",
         "all"], capsys)
    assert same_bytes(outputs_of(str(tmp_path / "bat/f_####.exr"), range(1, N + 1)),
                      outputs_of(str(tmp_path / "ref/f_####.exr"), range(1, N + 1)))
