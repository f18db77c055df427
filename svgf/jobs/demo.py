"""`svgf demo`: path-trace a short sequence of a built-in scene, denoise it, write what a user wants to see.

Renders `frames` frames of `scene` (default the moving Cornell box, 320x180, 16 frames) at 1 spp with
the OpenCL tracer plus a `reference_spp`-sample reference of each, denoises them with SVGF (and Intel
OIDN when pyoidn is installed) and writes to OUTPUT:

    noisy/frame_####.exr      1 spp colour + G-buffer + motion (canonical layout: `svgf denoise` reads it)
    svgf/frame_####.exr       SVGF output (half RGB)        oidn/frame_####.exr  OIDN output, if installed
    reference/frame_####.exr  the reference render
    */frame_####.png          tonemapped previews
    sheet.png                 noisy | SVGF | OIDN | reference, first scored frame and last
    metrics.md, metrics.json  PSNR, SSIM, FLIP, relMSE, temporal error after the warm-up frames

The reference has `reference_spp` samples (64 by default, to stay within ~2 minutes on 2 CPU cores): it
is itself a little noisy, which caps the PSNR any method can reach against it. FLIP (the slow metric,
~1.5 CPU-s per 320x180 frame) is computed on the two frames of the sheet.
"""

from __future__ import annotations

import time
from pathlib import Path

from denoiser import metrics
from denoiser.device import Device
from denoiser.io import tonemap, write_canonical, write_image, write_png
from denoiser.pipeline import Denoiser
from denoiser.settings import DenoiserSettings
from svgf.jobs.baselines import oidn_available, oidn_denoise
from svgf.jobs.compare import METRICS, finite_mean, to_json
from svgf.jobs.sheet import tile, write_sheet

WARMUP = 4  # frames left out of the means (history warm-up), as in the scoreboard


def run_demo(output="demo", width: int = 320, height: int = 180, frames: int = 16, device: str | None = None,
             scene: str = "cornell-moving", reference_spp: int = 64, echo=print) -> dict:
    from tracer import reference_seed, scenes
    from tracer.pathtracer import PathTracer

    if frames <= WARMUP:
        raise ValueError(f"frames: need more than the {WARMUP} warm-up frames, got {frames}")
    t_start = time.perf_counter()
    out = Path(output)
    dev = Device.select(device)
    echo(f"device: {dev.describe()}")
    sc = scenes.get(scene)
    pt = PathTracer(sc, width, height, seed=0, device=dev)
    ref_pt = PathTracer(sc, width, height, seed=reference_seed(0), device=dev)
    echo(f"scene {pt.describe()}; {frames} frames at 1 spp + {reference_spp}-spp references")
    den = Denoiser(width, height, DenoiserSettings(), dev)
    use_oidn = oidn_available()
    if not use_oidn:
        echo("pyoidn not installed: OIDN column skipped (pip install pyoidn)")
    names = ["noisy", "svgf"] + (["oidn"] if use_oidn else [])
    rows: dict[str, list[dict]] = {m: [] for m in names}
    secs = {"render": 0.0, "reference": 0.0, "svgf": 0.0, "oidn": 0.0, "metrics": 0.0}
    prev: dict[str, tuple] = {}
    scored = list(range(WARMUP + 1, frames + 1))
    sheet_frames = {scored[0], scored[-1]}
    flip_frames = sheet_frames  # FLIP is the slow metric: the frames on the sheet
    sheet_rows = []
    for i in range(1, frames + 1):
        t0 = time.perf_counter()
        frame = pt.render(i, spp=1)
        t1 = time.perf_counter()
        ref = ref_pt.render(i, spp=reference_spp).color
        t2 = time.perf_counter()
        outs = {"noisy": frame.color, "svgf": den.denoise(frame)}
        t3 = time.perf_counter()
        if use_oidn:
            outs["oidn"] = oidn_denoise(frame, quality="high")
        t4 = time.perf_counter()
        secs["render"] += t1 - t0
        secs["reference"] += t2 - t1
        if i > WARMUP:  # per-frame cost without the first frames' kernel builds
            secs["svgf"] += t3 - t2
            secs["oidn"] += t4 - t3
        if i > WARMUP:
            for name, img in outs.items():
                if i in flip_frames:
                    m = metrics.frame_metrics(img, ref, prev.get(name))
                else:
                    tt, tr = tonemap(img), tonemap(ref)
                    p = prev.get(name)
                    m = {"psnr": metrics.psnr(tt, tr), "ssim": metrics.ssim(tt, tr), "flip": None,
                         "relmse": metrics.relmse(img, ref), "brightness": metrics.brightness(img, ref),
                         "temporal": None if p is None else metrics.temporal_error(tt, tonemap(p[0]), tr,
                                                                                   tonemap(p[1]))}
                rows[name].append({"frame": i, **m})
        for name, img in outs.items():
            prev[name] = (img, ref)
        write_canonical(out / "noisy" / f"frame_{i:04d}.exr", frame)
        for name in names[1:]:
            write_image(out / name / f"frame_{i:04d}.exr", outs[name])
        write_image(out / "reference" / f"frame_{i:04d}.exr", ref)
        for name, img in [*outs.items(), ("reference", ref)]:
            write_png(out / name / f"frame_{i:04d}.png", img)
        if i in sheet_frames:
            r = rows["svgf"][-1]
            sheet_rows.append((f"frame {i}: SVGF PSNR {r['psnr']:.2f} dB" + (
                f", OIDN {rows['oidn'][-1]['psnr']:.2f} dB" if use_oidn else ""),
                [tile(outs[n]) for n in names] + [tile(ref)]))
        secs["metrics"] += time.perf_counter() - t4
        echo(f"frame {i}/{frames}: render {t1 - t0:.2f} s, reference {t2 - t1:.1f} s, SVGF {1000 * (t3 - t2):.0f} ms"
             + (f", OIDN {1000 * (t4 - t3):.0f} ms" if use_oidn else "")
             + (" (warm-up)" if i <= WARMUP else "") + f"  [{time.perf_counter() - t_start:.0f} s]")
    write_sheet(out / "sheet.png", sheet_rows, names + ["reference"])
    summary = {}
    for name, rs in rows.items():
        summary[name] = {k: finite_mean([r[k] for r in rs]) for k in METRICS}
        summary[name]["ms_per_frame"] = None if name == "noisy" else secs[name] / len(scored) * 1000
    wall = time.perf_counter() - t_start
    lines = [f"`{scene}` path-traced at {width}x{height}, 1 spp, {frames} frames; reference {reference_spp} spp. "
             f"Means over frames {scored[0]}-{scored[-1]} (after {WARMUP} warm-up frames); FLIP on frames "
             f"{', '.join(str(f) for f in sorted(flip_frames))}. Device: {dev.describe()}.", "",
             "| method | PSNR dB | SSIM | FLIP | relMSE | temporal err | ms/frame |", "|---|---|---|---|---|---|---|"]

    def fmt(v, nd):
        return "-" if v is None else f"{v:.{nd}f}"

    for name, m in summary.items():
        lines.append(f"| {name} | {fmt(m['psnr'], 2)} | {fmt(m['ssim'], 4)} | {fmt(m['flip'], 4)} "
                     f"| {fmt(m['relmse'], 4)} | {fmt(m['temporal'], 4)} | {fmt(m['ms_per_frame'], 1)} |")
    lines += ["", "PSNR/SSIM/temporal error on Reinhard+sRGB tonemapped images, FLIP (HDR) and relMSE on linear "
              "radiance; temporal error = flicker the output has that the reference does not.",
              f"Time: render {secs['render']:.1f} s, references {secs['reference']:.1f} s, SVGF "
              f"{secs['svgf']:.1f} s, OIDN {secs['oidn']:.1f} s, metrics and I/O {secs['metrics']:.1f} s; "
              f"total {wall:.0f} s."]
    table = "\n".join(lines)
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.md").write_text(table + "\n")
    (out / "metrics.json").write_text(to_json(
        {"scene": scene, "width": width, "height": height, "frames": frames, "reference_spp": reference_spp,
         "warmup": WARMUP, "device": dev.describe(), "seconds": {**secs, "total": wall}, "summary": summary,
         "per_frame": rows}) + "\n")
    echo(table)
    echo(f"wrote {out}/ (noisy/, svgf/, {'oidn/, ' if use_oidn else ''}reference/ EXR + PNG, sheet.png, "
         f"metrics.md, metrics.json)")
    echo(f"next: svgf denoise {out}/noisy/frame_####.exr -o {out}/mine/ && "
         f"svgf compare {out}/mine/frame_####.exr {out}/reference/frame_####.exr --skip {WARMUP}")
    return summary
