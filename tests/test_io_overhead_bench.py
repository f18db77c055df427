"""Smoke test of benchmarks/io_overhead.py at a tiny size: it runs the three configurations through the real
`svgf denoise` loop, writes its JSON, and the streamed run's outputs are the denoiser's frames."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np

from datasets_gen.synthetic import scene
from denoiser.io import read_color

BENCH = Path(__file__).resolve().parent.parent / "benchmarks" / "io_overhead.py"


def _load():
    spec = importlib.util.spec_from_file_location("io_overhead", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_io_overhead_runs_and_reports(tmp_path, capsys):
    out = tmp_path / "r.json"
    code = _load().main(["--size", "40x24", "--frames", "3", "--repeat", "2", "--simulate-ms", "1",
                         "--cost-repeat", "1", "--dir", str(tmp_path / "seq"), "--out", str(out),
                         "--compression", "piz"])
    assert code == 0
    text = capsys.readouterr().out
    assert "overhead of streamed over denoiser alone: wall" in text and "what costs, per frame" in text
    res = json.loads(out.read_text())
    assert (res["width"], res["height"], res["frames"], res["compression"]) == (40, 24, 3, "piz")
    assert {k: len(v) for k, v in res["all_runs"].items()} == {"denoiser alone": 2, "serial r/d/w": 2, "streamed": 2}
    assert all(r["wall_s"] > 0 and r["cpu_s"] >= 0 for v in res["all_runs"].values() for r in v)
    assert "write: write_image, piz" in res["costs"] and "read: EXR decode (read_exr)" in res["costs"]
    # the stand-in returns the noisy colour: the streamed run wrote each frame's own colour, in order
    for t in range(3):
        np.testing.assert_allclose(read_color(tmp_path / "seq" / "out" / f"frame_{t:04d}.exr"),
                                   scene(40, 24, t, speed=2.0)[0].color, rtol=1e-3, atol=1e-3)
