"""Batches in one process (cluster.runner, mode ``local``; no Ray): units write the same bytes as
`svgf denoise`, chunks with ``warmup="all"`` are exact, 8 warm-up frames are within 0.1 dB, I/O errors
are retried, bad input is not, resume writes only what is missing. The helpers are shared with
test_cluster_ray.py."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cluster.plan import plan, shot
from cluster.runner import BatchError, log_path, run_batch
from cluster.unit import gpu_device_spec, run_unit, thread_env

W, H = 64, 48


def write_shot(root: Path, name: str, frames: int, seed: int, cut: int | None = None) -> str:
    """A synthetic sequence (a sliding box; a new scene layout after `cut`); returns its pattern."""
    from datasets_gen.synthetic import scene
    from denoiser.io.canonical import write_canonical

    d = root / name
    d.mkdir(parents=True)
    for t in range(1, frames + 1):
        box = 5.0 if cut is not None and t >= cut else None
        fr, clean = scene(W, H, t, speed=1.0, seed=seed, box_x0=box)
        write_canonical(d / f"f_{t:04d}.exr", fr)
        np.save(d / f"clean_{t:04d}.npy", clean)
    return str(d / "f_####.exr")


def denoise_alone(pattern: str, output: str, reset_at=None) -> list[Path]:
    """The single-process `svgf denoise` path: plan_denoise + run_denoise with the CLI's factory."""
    from svgf.jobs.denoise import make_denoiser_factory, plan_denoise, run_denoise

    job = plan_denoise({"frame": pattern}, output, reset_at=reset_at)
    run_denoise(job, make_denoiser_factory())
    return job.outputs


def outputs_of(pattern: str, frames) -> list[Path]:
    from svgf.jobs.sequence import frame_path

    return [frame_path(pattern, i) for i in frames]


def same_bytes(a: list[Path], b: list[Path]) -> bool:
    assert len(a) == len(b) and a
    return all(x.read_bytes() == y.read_bytes() for x, y in zip(a, b, strict=True))


def mean_psnr(outputs: list[Path], shot_dir: Path) -> float:
    from denoiser.io.canonical import read_channels
    from denoiser.metrics import psnr

    vals = []
    for p in outputs:
        ch = read_channels(p)
        rgb = np.stack([ch["R"], ch["G"], ch["B"]], -1).astype(np.float32)
        i = int(p.stem.split("_")[-1])
        vals.append(psnr(rgb, np.load(shot_dir / f"clean_{i:04d}.npy")))
    return float(np.mean(vals))


@pytest.fixture(scope="module")
def data(tmp_path_factory, cl_device):
    root = tmp_path_factory.mktemp("cluster-local")
    shots = {f"s{k}": write_shot(root, f"s{k}", 6, seed=k, cut=4 if k == 1 else None) for k in range(2)}
    shots["long"] = write_shot(root, "long", 20, seed=7)
    return root, shots


def test_local_units_write_the_cli_bytes(data, tmp_path):
    root, shots = data
    ref = {k: denoise_alone(shots[k], str(tmp_path / f"ref/{k}_####.exr"), reset_at=[4] if k == "s1" else None)
           for k in ("s0", "s1")}
    p = plan([shot(shots["s0"], str(tmp_path / "out/s0_####.exr"), name="s0"),
              shot(shots["s1"], str(tmp_path / "out/s1_####.exr"), name="s1", reset_at=[4])])
    assert [u.id for u in p.units] == ["s0:1-6", "s1:1-3", "s1:4-6"]  # the cut makes two exact units
    summ = run_batch(p, "local", log_dir=tmp_path / "logs")
    assert (summ.done, summ.frames_written, summ.retries, summ.failed) == (3, 12, 0, [])
    for k in ("s0", "s1"):
        assert same_bytes(outputs_of(str(tmp_path / f"out/{k}_####.exr"), range(1, 7)), ref[k])
    text = log_path(tmp_path / "logs", p.units[1]).read_text()
    assert "unit s1:1-3" in text and "done: 3 denoised, 3 written" in text
    assert "3/3 units, 12 frames written" in summ.line()
    assert not list((tmp_path / "out").glob("*.part"))


def test_chunks_with_warmup_all_are_exact_and_8_frames_close(data, tmp_path):
    root, shots = data
    whole = denoise_alone(shots["long"], str(tmp_path / "ref/l_####.exr"))
    exact = plan([shot(shots["long"], str(tmp_path / "all/l_####.exr"), name="l")], chunk=5, warmup="all")
    assert [len(u.frames) for u in exact.units] == [5, 10, 15, 20]
    run_batch(exact, "local")
    assert same_bytes(outputs_of(str(tmp_path / "all/l_####.exr"), range(1, 21)), whole)
    near = plan([shot(shots["long"], str(tmp_path / "w8/l_####.exr"), name="l")], chunk=5, warmup=8)
    assert [u.warmup for u in near.units] == [0, 5, 8, 8]
    run_batch(near, "local")
    chunked = outputs_of(str(tmp_path / "w8/l_####.exr"), range(1, 21))
    d = mean_psnr(chunked, root / "long") - mean_psnr(whole, root / "long")
    assert abs(d) < 0.1, f"8 warm-up frames: {d:+.3f} dB against the unchunked run"


def test_resume_writes_only_the_missing_frames(data, tmp_path):
    root, shots = data
    out = str(tmp_path / "out/l_####.exr")
    p = plan([shot(shots["long"], out, name="l")], chunk=5, warmup=3)
    run_batch(p, "local")
    first = {q: q.read_bytes() for q in outputs_of(out, range(1, 21))}
    gone = outputs_of(out, [7, 8, 20])
    for q in gone:
        q.unlink()
    again = plan([shot(shots["long"], out, name="l")], chunk=5, warmup=3)
    assert [u.id for u in again.units] == ["l:6-10", "l:16-20"]
    assert [[f.index for f in u.written] for u in again.units] == [[7, 8], [20]]
    mtimes = {q: q.stat().st_mtime_ns for q in first if q not in gone}
    summ = run_batch(again, "local")
    assert summ.frames_written == 3 and summ.frames_skipped == 17
    assert all(q.read_bytes() == b for q, b in first.items())
    assert all(q.stat().st_mtime_ns == t for q, t in mtimes.items())  # the others were not rewritten


def test_io_errors_are_retried_and_bad_input_is_not(data, tmp_path):
    root, shots = data
    calls = []

    def flaky(unit, **kw):
        calls.append(unit.id)
        if len(calls) == 1:
            raise OSError(5, "Input/output error")
        return run_unit(unit, **kw)

    p = plan([shot(shots["s0"], str(tmp_path / "a/s0_####.exr"), name="s0")])
    summ = run_batch(p, "local", unit_fn=flaky, retries=1, log_dir=tmp_path / "logs")
    assert calls == ["s0:1-6", "s0:1-6"] and summ.retries == 1 and summ.frames_written == 6
    text = log_path(tmp_path / "logs", p.units[0]).read_text()
    assert "--- attempt 1 ---\nfailed: OSError: [Errno 5] Input/output error\nretrying" in text
    assert "--- attempt 2 ---" in text

    def broken(unit, **kw):
        calls.append("broken")
        raise ValueError("color: expected shape (48, 64, 3)")

    p = plan([shot(shots["s0"], str(tmp_path / "b/s0_####.exr"), name="s0")])
    with pytest.raises(BatchError, match=r"1 of 1 units failed \(s0:1-6\): ValueError: color") as err:
        run_batch(p, "local", unit_fn=broken, retries=3)
    assert calls.count("broken") == 1 and err.value.summary.failed[0][0] == "s0:1-6"


def test_thread_cap_and_gpu_choice():
    assert thread_env(2) == {"POCL_MAX_PTHREAD_COUNT": "2", "POCL_CPU_MAX_CU_COUNT": "2"}
    assert thread_env(0.5) == {"POCL_MAX_PTHREAD_COUNT": "1", "POCL_CPU_MAX_CU_COUNT": "1"}
    assert thread_env(None) == {}

    class D:
        def __init__(self, spec, kind):
            self.spec, self.kind = spec, kind

    devs = [D("0:0", "CPU"), D("1:0", "GPU"), D("1:1", "GPU")]
    assert gpu_device_spec([], devs) is None
    assert gpu_device_spec([1], devs) == "1:1" and gpu_device_spec(["0"], devs) == "1:0"
    with pytest.raises(ValueError, match="gpu id 2: the node has 2 OpenCL GPU devices"):
        gpu_device_spec([2], devs)


def test_pocl_honours_the_thread_cap(cl_device):
    """The CPU runtime reports (and uses) as many compute units as the cap allows."""
    import subprocess
    import sys

    code = ("import pyopencl as cl; print(min(d.max_compute_units for p in cl.get_platforms() "
            "for d in p.get_devices() if d.type & cl.device_type.CPU))")
    import os

    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env={**os.environ, **thread_env(1)})
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "1"


def run_cli(args, capsys) -> tuple[int, str, str]:
    from svgf.cli import main

    with pytest.raises(SystemExit) as ex:
        main(args)
    out = capsys.readouterr()
    return ex.value.code, out.out, out.err


def test_svgf_batch_local(data, tmp_path, capsys):
    import json

    root, shots = data
    ref = denoise_alone(shots["s0"], str(tmp_path / "ref/s0_####.exr"))
    m = tmp_path / "m.json"
    m.write_text(json.dumps([{"name": "a", "input": shots["s0"], "output": "out/a_####.exr"},
                             {"name": "b", "input": shots["long"], "output": "out/b_####.exr", "frames": "1-8"}]))
    code, out, _ = run_cli(["batch", str(m), "--chunk", "4", "--warmup", "2", "--dry-run"], capsys)
    assert code == 0
    assert out.splitlines() == ["a:1-4: denoise 4 frames (1-4), write 4, warm-up 0",
                                "a:5-6: denoise 4 frames (3-6), write 2, warm-up 2",
                                "b:1-4: denoise 4 frames (1-4), write 4, warm-up 0",
                                "b:5-8: denoise 6 frames (3-8), write 4, warm-up 2",
                                "4 units over 2 shots: write 14 of 14 frames (0 done already), denoise 18"]
    assert not (tmp_path / "out").exists()
    code, out, _ = run_cli(["batch", str(m), "--warmup", "all", "--log-dir", str(tmp_path / "logs")], capsys)
    assert code == 0 and out.startswith("batch (local): 2/2 units, 14 frames written"), out
    assert same_bytes(outputs_of(str(tmp_path / "out/a_####.exr"), range(1, 7)), ref)
    assert sorted(p.name for p in (tmp_path / "logs").iterdir()) == ["a_1-6.log", "b_1-8.log"]
    code, out, _ = run_cli(["batch", str(m)], capsys)
    assert (code, out.strip()) == (0, "nothing to do: all 14 outputs exist")
    # one long shot from its pattern, chunked
    code, out, _ = run_cli(["batch", shots["long"], "-o", str(tmp_path / "one/l_####.exr"), "--frames", "1-6",
                            "--chunk", "3", "--warmup", "all", "-q"], capsys)
    assert (code, out) == (0, "")
    assert same_bytes(outputs_of(str(tmp_path / "one/l_####.exr"), range(1, 7)),
                      outputs_of(str(tmp_path / "out/b_####.exr"), range(1, 7)))


@pytest.mark.parametrize("args, code, message", [
    (["--warmup", "some"], 1, "--warmup"),
    (["--chunk", "0"], 1, "--chunk"),
    (["--frames", "1-99", "-o", "X"], 2, "frame 7 is missing"),
    ([], 1, "give -o OUTPUT"),
])
def test_svgf_batch_errors(data, capsys, args, code, message):
    root, shots = data
    got, out, err = run_cli(["batch", shots["s0"], *args], capsys)
    assert got == code and message in err, err


def test_a_cluster_without_ray_names_the_extra(data, tmp_path, capsys, monkeypatch):
    import sys

    root, shots = data
    monkeypatch.setitem(sys.modules, "ray", None)  # as if it were not installed
    code, _, err = run_cli(["batch", shots["s0"], "-o", str(tmp_path / "o_####.exr"), "--cluster", "auto"], capsys)
    assert code == 1 and "pip install 'svgf-denoiser[cluster]'" in err, err
    with pytest.raises(RuntimeError, match=r"needs Ray.*\[cluster\]"):
        run_batch(plan([shot(shots["s0"], str(tmp_path / "o_####.exr"))]), "auto")
    assert not list(tmp_path.glob("o_*"))


def test_render_units_carry_the_gbuffer_ray(tmp_path):
    """A render unit traces with the G-buffer ray it was planned with (svgf render --gbuffer ... --cluster)."""
    from cluster.plan import PlanError, render_units
    from cluster.unit import run_render_unit
    from denoiser.io.canonical import read_canonical

    units = render_units("c", "cornell", [1, 2], str(tmp_path / "f_####.exr"), size=(24, 16), max_depth=0,
                         gbuffer="sample")
    assert [u.gbuffer for u in units] == ["sample"]
    run_render_unit(units[0])
    for f in (1, 2):
        fr = read_canonical(tmp_path / f"f_{f:04d}.exr")
        np.testing.assert_array_equal(fr.color, fr.gbuffer.emission)  # depth 0: the sample's own first hit
    with pytest.raises(PlanError, match="gbuffer: expected one of centre, sample"):
        render_units("c", "cornell", [1], str(tmp_path / "g_####.exr"), size=(24, 16), gbuffer="jitter")
