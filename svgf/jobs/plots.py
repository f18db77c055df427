"""Plots where people would rather look than read (matplotlib, imported only when a plot is asked for;
figures are drawn with the Agg canvas, never pyplot, so no display and no global state is involved).

* `metrics_plot`: PSNR, FLIP and temporal error per frame, one line per method (``svgf compare --plot``);
* `heatmap`: FLIP error (H,W) in [0,1] -> uint8 RGB through matplotlib's ``magma`` (256 levels), the
  colours of the contact sheets' heatmap row; `heatmap_legend` is its colour bar as a tile;
* `scoreboard_plots`: the quality scoreboard's per-frame curves and per-class (pixel class, object) bars;
* `speed_plot`: `benchmarks/denoise_speed.py`'s per-pass bars.

Each writes a PNG and returns the `matplotlib.figure.Figure`, whose axes hold the plotted data.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

LABELS = {"psnr": "PSNR dB (tonemapped)", "flip": "FLIP (HDR)", "temporal": "temporal error", "ssim": "SSIM",
          "relmse": "relMSE"}


def _figure(rows: int, cols: int = 1, size=(8.0, 2.4)):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(size[0], size[1] * rows), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False)
    return fig, axes


def _integer_frames(ax) -> None:
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))


def _save(fig, path) -> None:
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(str(path), dpi=100)


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and math.isfinite(v)


def metrics_plot(series: dict[str, list[dict]], path=None, metrics=("psnr", "flip", "temporal"),
                 skip_frames: int = 0, title: str | None = None):
    """One panel per metric, one line per method: ``series[method]`` = rows ``{"frame": n, metric: value}``.

    A value that is None (FLIP not computed on that frame, the first frame's temporal error) or not
    finite is left out, so each line has one point per frame that has the value. The first
    `skip_frames` frames (the warm-up) are shaded.
    """
    fig, axes = _figure(len(metrics))
    for ax, m in zip(axes[:, 0], metrics, strict=True):
        for name, rows in series.items():
            pts = [(r["frame"], r[m]) for r in rows if _finite(r.get(m))]
            if pts:
                xs, ys = zip(*pts, strict=True)
                ax.plot(xs, ys, marker="o", markersize=3, linewidth=1.2, label=name)
        ax.set_ylabel(LABELS.get(m, m))
        ax.grid(alpha=0.3)
        _integer_frames(ax)
        frames = sorted({r["frame"] for rows in series.values() for r in rows})
        if skip_frames and len(frames) > skip_frames:
            ax.axvspan(frames[0] - 0.5, frames[skip_frames] - 0.5, color="0.85", zorder=0, label="_warm-up")
    axes[-1, 0].set_xlabel("frame")
    if series:
        axes[0, 0].legend(fontsize="small", ncols=min(4, len(series)))
    if title:
        fig.suptitle(title)
    _save(fig, path)
    return fig


def _magma() -> np.ndarray:
    from matplotlib import colormaps

    return (colormaps["magma"](np.linspace(0.0, 1.0, 256))[:, :3] * 255.0 + 0.5).astype(np.uint8)


def heatmap(err: np.ndarray) -> np.ndarray:
    """(H,W,3) uint8 of an error map in [0,1] (clipped; NaN as 0): level ``round(255 * e)`` of magma."""
    e = np.nan_to_num(np.asarray(err, np.float32), nan=0.0, posinf=1.0, neginf=0.0)
    idx = np.rint(np.clip(e, 0.0, 1.0) * 255.0).astype(np.intp)
    return _magma()[idx]


def heatmap_legend(h: int, w: int) -> np.ndarray:
    """A colour-bar tile (H,W,3) uint8: error 0 at the bottom to 1 at the top, ticks at 0.25 steps."""
    ramp = np.linspace(1.0, 0.0, h, dtype=np.float32)[:, None]
    bar = heatmap(np.repeat(ramp, max(1, w // 3), axis=1))
    tile = np.full((h, w, 3), 24, np.uint8)
    tile[:, : bar.shape[1]] = bar
    for q in (0.0, 0.25, 0.5, 0.75, 1.0):
        y = min(h - 1, round((1.0 - q) * (h - 1)))
        tile[y, bar.shape[1]: bar.shape[1] + max(2, w // 12)] = 230
    return tile


# --- the scoreboard -----------------------------------------------------------------------------
MAIN_METHODS = ("noisy", "temporal only", "spatial only", "svgf", "quality preset", "oidn")


def scoreboard_plots(result: dict, out_dir, stem: str, methods=MAIN_METHODS) -> dict[str, object]:
    """``<stem>_curves.png`` (PSNR, FLIP, temporal error per frame of `methods`, one column per scene)
    and ``<stem>_classes.png`` (PSNR by pixel class and by object per method, one row per scene) from a
    `benchmarks/quality.py` result. Returns {path: Figure}."""
    out_dir = Path(out_dir)
    seqs = result["sequences"]
    if not seqs:
        raise ValueError("scoreboard_plots: the result has no sequence")
    figs: dict[str, object] = {}
    metrics = ("psnr", "flip", "temporal")
    fig, axes = _figure(len(metrics), len(seqs), size=(5.0, 2.3))
    for c, s in enumerate(seqs):
        for r, m in enumerate(metrics):
            ax = axes[r, c]
            for name in methods:
                rows = s["per_frame"].get(name)
                pts = [(row["frame"], row[m]) for row in rows or () if _finite(row.get(m))]
                if pts:
                    xs, ys = zip(*pts, strict=True)
                    ax.plot(xs, ys, marker="o", markersize=2.5, linewidth=1.0, label=name)
            ax.grid(alpha=0.3)
            _integer_frames(ax)
            if c == 0:
                ax.set_ylabel(LABELS[m])
            if r == 0:
                ax.set_title(f"{s['scene']} ({s['reference_spp']} spp ref)")
            if r == len(metrics) - 1:
                ax.set_xlabel("frame")
    axes[0, 0].legend(fontsize="x-small")
    path = out_dir / f"{stem}_curves.png"
    _save(fig, path)
    figs[str(path)] = fig

    fig, axes = _figure(len(seqs), 2, size=(13.0, 3.6))
    for r, s in enumerate(seqs):
        a = s.get("analysis", {})
        names = [n for n in methods if n in s["mean"]]
        reg = a.get("psnr_by_region", {})
        _bars(axes[r, 0], names, {"< 4 frames of history": [reg.get(n, {}).get("fresh") for n in names],
                                  "the rest": [reg.get(n, {}).get("history") for n in names]})
        axes[r, 0].set_title(f"{s['scene']}: PSNR dB by pixel class", fontsize="medium")
        objs = a.get("psnr_by_object", {})
        _bars(axes[r, 1], names, {f"{k} ({v.get('material', '?')})": [v.get(n) for n in names]
                                  for k, v in objs.items()})
        axes[r, 1].set_title(f"{s['scene']}: PSNR dB by object", fontsize="medium")
    path = out_dir / f"{stem}_classes.png"
    _save(fig, path)
    figs[str(path)] = fig
    return figs


def _bars(ax, names: list[str], groups: dict[str, list]) -> None:
    """Grouped bars: one group per method in `names`, one bar per key of `groups` (None/inf: no bar)."""
    k = max(1, len(groups))
    width = 0.8 / k
    x = np.arange(len(names))
    for i, (label, vals) in enumerate(groups.items()):
        ys = [v if _finite(v) else np.nan for v in vals]
        ax.bar(x + (i - (k - 1) / 2) * width, ys, width, label=label)
    ax.set_xticks(x, names, rotation=25, ha="right", fontsize="small")
    ax.grid(axis="y", alpha=0.3)
    finite = [v for vals in groups.values() for v in vals if _finite(v)]
    if finite:
        ax.set_ylim(min(finite) - 2.0, max(finite) + 1.0)
    if groups:
        ax.legend(fontsize="x-small", loc="upper left", bbox_to_anchor=(1.0, 1.0))


# --- speed --------------------------------------------------------------------------------------
def speed_plot(rows: list[dict], path=None, title: str | None = None):
    """Per-pass OpenCL time (ms per frame) at each size: grouped bars, one group per pass, one bar per size
    (rows of `benchmarks/denoise_speed.py`: ``{"size": "640x360", "kernel_ms": {pass: ms}}``)."""
    fig, axes = _figure(1, size=(8.0, 3.6))
    ax = axes[0, 0]
    passes = list(dict.fromkeys(p for r in rows for p in r["kernel_ms"]))
    _bars(ax, passes, {r["size"]: [r["kernel_ms"].get(p) for p in passes] for r in rows})
    ax.set_ylim(0, None)
    ax.set_ylabel("ms per frame")
    import textwrap

    ax.set_title(textwrap.fill(title or "OpenCL time per pass", 100), fontsize="small")
    _save(fig, path)
    return fig
