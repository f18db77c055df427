"""``svgf compare TEST REF``: per-frame and mean quality of a denoised sequence against references.

Frames are matched by number. TEST drives the list (`frames` or what is on disk); each needs
its REF (and NOISY, when a contact sheet with a noisy column is asked for). The first `skip` frames
are listed but left out of the means (temporal warm-up). Metrics: :mod:`denoiser.metrics`; their
names and units, as every report lists them: :data:`METRICS`, :data:`UNITS`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from denoiser import metrics
from denoiser.io.reader import read_color
from svgf.jobs.args import parse_frames, parse_index_list
from svgf.jobs.plots import heatmap, heatmap_legend, metrics_plot
from svgf.jobs.sequence import SequenceError, resolve
from svgf.jobs.sheet import tile, write_sheet

METRICS = ("psnr", "ssim", "flip", "relmse", "temporal", "brightness")
UNITS = {"psnr": "dB", "ssim": "", "flip": "", "relmse": "", "temporal": "", "brightness": ""}


def finite_mean(vals: list[float | None]) -> float | None:
    """Mean of the values that are not None; inf if one is +inf (identical images), nan if -inf and +inf mix."""
    vals = [v for v in vals if v is not None]
    if not vals:
        return None
    if any(math.isinf(v) for v in vals):
        return math.inf if all(v > 0 for v in vals if math.isinf(v)) else math.nan
    return float(np.mean(vals))


def compare_sequences(test: str, ref: str, frames: str | None = None, skip: int = 0, noisy: str | None = None,
                      sheet: str | None = None, sheet_frames: str | None = None, exposure: float = 1.0,
                      mapping=None, on_frame: Callable[[dict], None] | None = None, plot: str | None = None) -> dict:
    """Compare TEST with REF frame by frame; returns ``{"frames": [...], "mean": {...}, ...}``.

    Writes a contact sheet of `sheet_frames` (default: first after the warm-up, middle, last) to `sheet`
    if given: per frame a row noisy | denoised | reference and under it a heatmap row, the FLIP error of
    each against the reference (`svgf.jobs.plots.heatmap`) and a colour bar. With `plot`, a PNG of PSNR,
    FLIP and temporal error per frame (of TEST, and of NOISY when given: its metrics are then computed too,
    under ``"noisy_frames"``). SequenceError / FrameFormatError name the file.
    """
    if skip < 0:
        raise SequenceError(f"skip: {skip} must be >= 0")
    pats = {"color": test, "ref": ref}
    if noisy:
        pats["noisy"] = noisy
    items, _ = resolve(pats, parse_frames(frames))
    if skip >= len(items):
        raise SequenceError(f"skip: {skip} leaves no frame to score (the sequence has only {len(items)} frames)")
    idx = [i for i, _ in items]
    chosen = parse_index_list(sheet_frames, "sheet_frames") if sheet_frames else None
    if sheet and not chosen:
        rest = idx[skip:]
        chosen = {rest[0], rest[len(rest) // 2], rest[-1]}
    if sheet and chosen and not (chosen & set(idx)):
        raise SequenceError(f"sheet_frames: none of {sorted(chosen)} is among the compared frames")
    rows, per_frame, noisy_rows = [], [], []
    prev = prev_noisy = None
    shape = None
    key = f"compare-{id(items)}"
    for k, (i, paths) in enumerate(items):
        t = read_color(paths["color"], mapping=mapping, log_key=key + "t")
        r = read_color(paths["ref"], final=True, log_key=key + "r")
        if t.shape != r.shape:
            raise SequenceError(f"{paths['ref']}: resolution {r.shape[1]}x{r.shape[0]} differs from the test "
                                f"frame's {t.shape[1]}x{t.shape[0]} ({paths['color']})")
        if shape is None:
            shape = t.shape
        elif t.shape != shape:
            raise SequenceError(f"{paths['color']}: resolution {t.shape[1]}x{t.shape[0]} differs from the "
                                f"sequence's {shape[1]}x{shape[0]}")
        on_sheet = bool(sheet) and i in chosen
        m = metrics.frame_metrics(t, r, prev=prev, exposure=exposure, error_map=on_sheet)
        ferr = m.pop("flip_error", None)
        nimg = read_color(paths["noisy"], mapping=mapping) if noisy and (on_sheet or plot) else None
        nerr = None
        if nimg is not None and plot:
            nm = metrics.frame_metrics(nimg, r, prev=prev_noisy, exposure=exposure, error_map=on_sheet)
            nerr = nm.pop("flip_error", None)
            noisy_rows.append({"frame": i, "warmup": k < skip, **nm})
            prev_noisy = (nimg, r)
        elif nimg is not None:
            nerr = metrics.flip(nimg, r, error_map=True)[1]
        row = {"frame": i, "test": str(paths["color"]), "ref": str(paths["ref"]), "warmup": k < skip, **m}
        per_frame.append(row)
        if on_frame is not None:
            on_frame(row)
        if on_sheet:
            tiles, heat = [], []
            if noisy:
                tiles.append(tile(nimg, exposure=exposure))
                heat.append(heatmap(nerr))
            tiles += [tile(t, exposure=exposure), tile(r, exposure=exposure)]
            heat += [heatmap(ferr), heatmap_legend(*ferr.shape)]
            rows.append((f"frame {i}: PSNR {m['psnr']:.2f} dB, FLIP {m['flip']:.4f}", tiles))
            rows.append((f"frame {i}: FLIP vs reference (0 black .. 1 yellow; right: the scale)", heat))
        prev = (t, r)
    used = [row for row in per_frame if not row["warmup"]]
    mean = {name: finite_mean([row[name] for row in used]) for name in METRICS}
    result = {"test": test, "ref": ref, "frames_compared": len(per_frame), "skip": skip,
              "width": shape[1], "height": shape[0], "mean": mean, "frames": per_frame,
              "notes": "psnr/ssim/temporal on Reinhard+sRGB tonemapped images; flip (HDR) and relmse "
                       "(eps 1e-2) on linear radiance; means exclude the first `skip` frames"}
    if sheet:
        cols = (["noisy"] if noisy else []) + ["denoised", "reference"]
        write_sheet(sheet, rows, cols)
        result["sheet"] = str(sheet)
    if noisy_rows:
        result["noisy_frames"] = noisy_rows
    if plot:
        series = {Path(test).parent.name or "test": per_frame, **({"noisy": noisy_rows} if noisy_rows else {})}
        metrics_plot(series, plot, skip_frames=skip, title=f"{test} vs {ref}")
        result["plot"] = str(plot)
    return result


def _fmt(v, name: str) -> str:
    if v is None:
        return "-"
    if isinstance(v, float) and math.isinf(v):
        return "inf"
    return f"{v:.2f}" if name == "psnr" else f"{v:.4f}"


def table(result: dict, per_frame: bool = True) -> str:
    """A plain-text table of the result (per frame, then the mean)."""
    head = f"{'frame':>7} " + " ".join(f"{n + (' ' + UNITS[n] if UNITS[n] else ''):>10}" for n in METRICS)
    lines = [head]
    if per_frame:
        for row in result["frames"]:
            mark = "*" if row["warmup"] else " "
            lines.append(f"{row['frame']:>6}{mark} " + " ".join(f"{_fmt(row[n], n):>10}" for n in METRICS))
    lines.append(f"{'mean':>7} " + " ".join(f"{_fmt(result['mean'][n], n):>10}" for n in METRICS))
    if result["skip"] and per_frame:
        lines.append(f"(* warm-up: first {result['skip']} frames left out of the mean)")
    return "\n".join(lines)


def _jsonable(x):
    if isinstance(x, float) and not math.isfinite(x):
        return "inf" if x > 0 else ("-inf" if x < 0 else "nan")
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_jsonable(v) for v in x]
    return x


def to_json(result: dict) -> str:
    """Strict JSON (non-finite numbers, e.g. PSNR of identical images, become the strings "inf"/"nan")."""
    return json.dumps(_jsonable(result), indent=2)


def write_json(path, result: dict) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(to_json(result) + "\n")
