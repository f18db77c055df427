"""Plots and heatmaps on known inputs: the FLIP heatmap row of the contact sheet pixel for pixel, the
per-frame chart of `svgf compare --plot` point for point, the scoreboard's and the speed benchmark's charts."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

pytest.importorskip("matplotlib")

from datasets_gen.synthetic import scene  # noqa: E402
from denoiser import metrics  # noqa: E402
from denoiser.io import write_image  # noqa: E402
from svgf.cli import cli  # noqa: E402
from svgf.jobs import compare as compare_job  # noqa: E402
from svgf.jobs.plots import heatmap, heatmap_legend, metrics_plot, scoreboard_plots, speed_plot  # noqa: E402
from svgf.jobs.sheet import LABEL_H  # noqa: E402

W, H = 32, 24


def magma(k: int) -> np.ndarray:
    from matplotlib import colormaps

    return (np.asarray(colormaps["magma"](k / 255.0))[:3] * 255.0 + 0.5).astype(np.uint8)


def test_heatmap_is_magma_level_by_level():
    err = np.arange(256, dtype=np.float32).reshape(16, 16) / 255.0
    got = heatmap(err)
    assert got.shape == (16, 16, 3) and got.dtype == np.uint8
    for k in range(256):
        np.testing.assert_array_equal(got.reshape(-1, 3)[k], magma(k))
    np.testing.assert_array_equal(heatmap(np.array([[-1.0, 2.0, np.nan, 0.5]])),
                                  [[magma(0), magma(255), magma(0), magma(128)]])
    leg = heatmap_legend(H, W)
    np.testing.assert_array_equal(leg[0, 0], magma(255))
    np.testing.assert_array_equal(leg[-1, 0], magma(0))


@pytest.fixture
def seq(tmp_path):
    """Frames 1-4: references; tests equal to them on frames 1-2, a bright square of error on 3-4."""
    for t in range(1, 5):
        fr, clean = scene(W, H, t, speed=1.0)
        write_image(tmp_path / "ref" / f"frame_{t:04d}.exr", clean, half=False)
        test = clean.copy()
        if t >= 3:
            test[4:12, 6:18] += 2.0
        write_image(tmp_path / "test" / f"frame_{t:04d}.exr", test, half=False)
        write_image(tmp_path / "noisy" / f"frame_{t:04d}.exr", fr.color, half=False)
    return tmp_path


def _tile(sheet: np.ndarray, row: int, col: int) -> np.ndarray:
    y = LABEL_H + row * (H + LABEL_H) + LABEL_H
    return sheet[y:y + H, col * W:(col + 1) * W]


def test_sheet_heatmap_row_pixel_exact(seq):
    from PIL import Image

    from denoiser.io import read_color

    out = seq / "sheet.png"
    compare_job.compare_sequences(str(seq / "test" / "frame_####.exr"), str(seq / "ref" / "frame_####.exr"),
                                  sheet=str(out), sheet_frames="2,3")
    with Image.open(out) as im:
        sheet = np.asarray(im.convert("RGB"))
    assert sheet.shape == (LABEL_H + 4 * (H + LABEL_H), 2 * W, 3)  # denoised | reference; 2 frames x 2 rows
    # frame 2: the test is the reference: zero error, every heatmap pixel is magma's first colour
    np.testing.assert_array_equal(_tile(sheet, 1, 0), np.broadcast_to(magma(0), (H, W, 3)))
    np.testing.assert_array_equal(_tile(sheet, 1, 1), heatmap_legend(H, W))
    # frame 3: the known error, coloured level by level from FLIP's own error map
    t3, r3 = read_color(seq / "test" / "frame_0003.exr"), read_color(seq / "ref" / "frame_0003.exr")
    err = metrics.flip(t3, r3, error_map=True)[1]
    assert err[8, 12] > 0.5 and err[-1, -1] < 0.05  # the square, and far from it
    np.testing.assert_array_equal(_tile(sheet, 3, 0), heatmap(err))


def test_compare_plot_has_a_point_per_frame(seq, monkeypatch):
    figs = []

    def keep(*a, **k):
        figs.append(metrics_plot(*a, **k))
        return figs[-1]

    monkeypatch.setattr(compare_job, "metrics_plot", keep)
    out = seq / "metrics.png"
    r = CliRunner().invoke(cli, ["compare", str(seq / "test" / "frame_####.exr"), str(seq / "ref" / "frame_####.exr"),
                                 "--noisy", str(seq / "noisy" / "frame_####.exr"), "--plot", str(out), "--skip", "1"],
                           catch_exceptions=False)
    assert r.exit_code == 0, r.output
    assert f"per-frame chart: {out}" in r.output and out.stat().st_size > 5000
    (fig,) = figs
    psnr_ax, flip_ax, temporal_ax = fig.axes
    assert [ln.get_label() for ln in psnr_ax.lines] == ["test", "noisy"]
    # PSNR of frames 1-2 is inf (test == reference): no point; FLIP on every frame; temporal from frame 2
    assert list(psnr_ax.lines[0].get_xdata()) == [3, 4] and list(psnr_ax.lines[1].get_xdata()) == [1, 2, 3, 4]
    assert [len(ln.get_xdata()) for ln in flip_ax.lines] == [4, 4]
    assert list(flip_ax.lines[0].get_ydata()[:2]) == [0.0, 0.0]
    assert [list(ln.get_xdata()) for ln in temporal_ax.lines] == [[2, 3, 4], [2, 3, 4]]


def test_scoreboard_plots_curves_and_class_bars(tmp_path):
    def rows(n, base, flip_every=2):
        return [{"frame": f, "psnr": base + f, "flip": 0.1 if (f - 5) % flip_every == 0 else None,
                 "temporal": 0.01} for f in range(5, 5 + n)]

    seqs = []
    for name in ("a", "b"):
        seqs.append({"scene": name, "reference_spp": 64, "mean": {"noisy": {}, "svgf": {}, "oidn": {}},
                     "per_frame": {"noisy": rows(6, 20), "svgf": rows(6, 30), "oidn": rows(6, 31)},
                     "analysis": {"psnr_by_region": {m: {"fresh": 25.0 + i, "history": 30.0 + i}
                                                     for i, m in enumerate(("noisy", "svgf", "oidn"))},
                                  "psnr_by_object": {"floor": {"material": "diffuse", "noisy": 20, "svgf": 30,
                                                               "oidn": 31},
                                                     "ball": {"material": "metal", "noisy": 18, "svgf": None,
                                                              "oidn": 29}}}})
    figs = scoreboard_plots({"sequences": seqs}, tmp_path, "q")
    curves, classes = (figs[str(tmp_path / f"q_{k}.png")] for k in ("curves", "classes"))
    assert (tmp_path / "q_curves.png").stat().st_size > 5000
    axes = curves.axes
    assert len(axes) == 6  # 3 metrics x 2 scenes
    psnr_a = axes[0]
    assert [ln.get_label() for ln in psnr_a.lines] == ["noisy", "svgf", "oidn"]
    assert all(len(ln.get_xdata()) == 6 for ln in psnr_a.lines)
    flip_a = axes[2]  # row 1, column 0
    assert all(list(ln.get_xdata()) == [5, 7, 9] for ln in flip_a.lines)
    region_a = classes.axes[0]
    heights = [p.get_height() for p in region_a.patches]
    assert heights == [25.0, 26.0, 27.0, 30.0, 31.0, 32.0]  # fresh then history, per method
    obj_a = classes.axes[1]
    assert len(obj_a.patches) == 6 and np.isnan(obj_a.patches[4].get_height())  # ball, svgf: no value


def test_speed_plot_bars_per_pass_and_size(tmp_path):
    rows = [{"size": "640x360", "kernel_ms": {"temporal": 2.0, "atrous": 8.0, "variance": 1.0}},
            {"size": "1280x720", "kernel_ms": {"temporal": 8.0, "atrous": 32.0, "variance": 4.0}}]
    fig = speed_plot(rows, tmp_path / "s.png")
    ax = fig.axes[0]
    assert [p.get_height() for p in ax.patches] == [2.0, 8.0, 1.0, 8.0, 32.0, 4.0]
    assert [t.get_text() for t in ax.get_xticklabels()] == ["temporal", "atrous", "variance"]
    assert (tmp_path / "s.png").stat().st_size > 3000
