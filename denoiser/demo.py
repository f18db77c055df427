"""`svgf demo`: denoise a built-in sequence and write what a user wants to look at.

Until the path tracer's scenes drive it, the sequence is the synthetic scene of
`denoiser.synthetic` (known clean image, 1-spp-like noise with fireflies, a sliding box).
Writes to OUTPUT: ``noisy/``, ``svgf/`` and ``reference/`` EXRs + PNG previews, ``sheet.png``
(noisy | SVGF | OIDN if installed | reference, last frame), ``metrics.md`` and ``metrics.json``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from denoiser import metrics
from denoiser.baselines import oidn_available, oidn_denoise
from denoiser.device import Device
from denoiser.io import write_canonical, write_image, write_png
from denoiser.io.sheet import tile, write_sheet
from denoiser.pipeline import Denoiser
from denoiser.settings import DenoiserSettings
from denoiser.synthetic import sequence

WARMUP = 4  # frames skipped by the mean metrics (history warm-up)


def run_demo(output, width: int = 320, height: int = 180, frames: int = 16, device: str | None = None,
             echo=print) -> dict:
    out = Path(output)
    dev = Device.select(device)
    echo(f"device: {dev.describe()}")
    seq = sequence(width, height, frames, speed=1.5, seed=1)
    methods = {"svgf": Denoiser(width, height, DenoiserSettings(), dev),
               "temporal only": Denoiser(width, height, DenoiserSettings.temporal_only(), dev),
               "spatial only": Denoiser(width, height, DenoiserSettings.spatial_only(), dev)}
    use_oidn = oidn_available()
    if not use_oidn:
        echo("pyoidn not installed: OIDN column skipped (pip install pyoidn)")
    rows: dict[str, list[dict]] = {m: [] for m in ["noisy", *methods] + (["oidn"] if use_oidn else [])}
    times: dict[str, float] = {m: 0.0 for m in rows}
    prev: dict[str, tuple] = {}
    last = {}
    for f, clean in seq:
        t0 = time.perf_counter()
        outs = {"noisy": f.color}
        for name, den in methods.items():
            t = time.perf_counter()
            outs[name] = den.denoise(f)
            times[name] += time.perf_counter() - t
        if use_oidn:
            t = time.perf_counter()
            outs["oidn"] = oidn_denoise(f)
            times["oidn"] += time.perf_counter() - t
        for name, img in outs.items():
            rows[name].append(metrics.frame_metrics(img, clean, prev.get(name)))
            prev[name] = (img, clean)
        i = f.index
        write_canonical(out / "noisy" / f"frame_{i:04d}.exr", f)
        write_image(out / "svgf" / f"frame_{i:04d}.exr", outs["svgf"])
        write_image(out / "reference" / f"frame_{i:04d}.exr", clean)
        for name, img in (("noisy", f.color), ("svgf", outs["svgf"]), ("reference", clean)):
            write_png(out / name / f"frame_{i:04d}.png", img)
        last = outs | {"reference": clean}
        echo(f"frame {i + 1}/{frames} ({(time.perf_counter() - t0) * 1000:.0f} ms incl. metrics and I/O)")
    cols = ["noisy", "svgf"] + (["oidn"] if use_oidn else []) + ["reference"]
    write_sheet(out / "sheet.png", [(f"frame {frames - 1}", [tile(last[c]) for c in cols])], cols)
    summary = {}
    for name, rs in rows.items():
        used = rs[WARMUP:] if len(rs) > WARMUP else rs
        summary[name] = {k: float(np.mean([r[k] for r in used if r[k] is not None]))
                         for k in ("psnr", "ssim", "flip", "relmse")}
        temporal = [r["temporal"] for r in used if r["temporal"] is not None]
        summary[name]["temporal"] = float(np.mean(temporal)) if temporal else None
        summary[name]["ms_per_frame"] = times[name] / frames * 1000 if name != "noisy" else None
    lines = [f"Synthetic sequence {width}x{height}, {frames} frames, means after {WARMUP} warm-up frames "
             f"(device: {dev.describe()})", "",
             "| method | PSNR dB | SSIM | FLIP | relMSE | temporal err | ms/frame |", "|---|---|---|---|---|---|---|"]
    for name, m in summary.items():
        tmp = "-" if m["temporal"] is None else f"{m['temporal']:.4f}"
        ms = "-" if m["ms_per_frame"] is None else f"{m['ms_per_frame']:.1f}"
        lines.append(f"| {name} | {m['psnr']:.2f} | {m['ssim']:.4f} | {m['flip']:.4f} | {m['relmse']:.4f} "
                     f"| {tmp} | {ms} |")
    table = "\n".join(lines)
    (out / "metrics.md").write_text(table + "\n")
    (out / "metrics.json").write_text(json.dumps({"summary": summary, "per_frame": rows}, indent=1))
    echo(table)
    echo(f"wrote {out}/ (noisy/, svgf/, reference/ EXR + PNG, sheet.png, metrics.md, metrics.json)")
    return summary
