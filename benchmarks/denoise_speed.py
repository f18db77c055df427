"""Denoiser speed: per-pass and total ms per frame at 640x360, 1280x720, 1920x1080 on the selected
device, with Intel OIDN (pyoidn, balanced, colour + albedo + normal, HDR) on the same frames in the
same run, ms per megapixel, and device memory per pixel. Prints a table, writes JSON and a per-pass bar
chart (``--plot``).

Besides wall time it reports the process's CPU time per frame (both run in this process on the CPU
here: PoCL's and OIDN's threads): on a shared machine wall time depends on the others' load, CPU
time much less, so "cpu ms / cores" estimates the unshared wall time and the CPU-time ratio to OIDN
is the load-independent speed-up.

The sizes are timed in `--rounds` interleaved rounds (each round: every size in turn, SVGF's frames
then OIDN's), and each figure is the median over the rounds: a busy spell of the shared machine lands
in one round of every size instead of in all of one size, which is what skewed the ms-per-megapixel
spread of single runs (360p at 1.4x and 1.7x its usual time in two single runs of six).

    python benchmarks/denoise_speed.py [--sizes 640x360,1280x720,1920x1080] [--frames 8] [--oidn-frames 2]
                                       [--rounds 3]
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from datasets_gen import synthetic
from denoiser import Denoiser, DenoiserSettings, Device
from svgf.jobs.args import parse_size
from svgf.jobs.baselines import oidn_available, oidn_denoise


def prepare(dev, w, h, settings):
    """One size's frames and a warm Denoiser (kernels built, buffers touched)."""
    seq = [synthetic.scene(w, h, t, speed=2.0)[0] for t in range(4)]
    den = Denoiser(w, h, settings, device=dev)
    for f in seq[:2]:  # warm-up: builds, first-touch of buffers
        den.denoise(f)
    den.passes.events.clear()
    return {"w": w, "h": h, "seq": seq, "den": den, "svgf": [], "oidn": [], "events": collections.defaultdict(float),
            "frames": 0, "oidn_warm": False}


def svgf_burst(ctx, frames):
    """`frames` frames of the size's Denoiser: appends (wall ms, CPU ms) per frame, adds the pass times."""
    den, seq = ctx["den"], ctx["seq"]
    c0, t0 = time.process_time(), time.perf_counter()
    for i in range(frames):
        den.denoise(seq[i % len(seq)])
    ctx["svgf"].append(((time.perf_counter() - t0) / frames * 1000, (time.process_time() - c0) / frames * 1000))
    for name, ev in den.passes.events:
        ctx["events"][name] += (ev.profile.end - ev.profile.start) * 1e-6
    den.passes.events.clear()
    ctx["frames"] += frames


def oidn_burst(ctx, frames):
    """`frames` OIDN frames on the same inputs: appends (wall ms, CPU ms) per frame."""
    seq = ctx["seq"]
    if not ctx["oidn_warm"]:
        oidn_denoise(seq[0])  # warm-up
        ctx["oidn_warm"] = True
    c0, t0 = time.process_time(), time.perf_counter()
    for i in range(frames):
        oidn_denoise(seq[i % len(seq)])
    ctx["oidn"].append(((time.perf_counter() - t0) / frames * 1000, (time.process_time() - c0) / frames * 1000))


def row_of(ctx):
    """The size's row: medians over the rounds (wall and CPU each), pass times averaged over every frame."""
    w, h, den = ctx["w"], ctx["h"], ctx["den"]
    wall, cpu = (float(np.median([r[k] for r in ctx["svgf"]])) for k in (0, 1))
    row = {"size": f"{w}x{h}", "megapixels": w * h / 1e6, "ms_per_frame": wall,
           "ms_per_megapixel": wall / (w * h / 1e6),
           "kernel_ms": {k: v / ctx["frames"] for k, v in ctx["events"].items()},
           "cpu_ms_per_frame": cpu, "bytes_per_pixel": den.memory_bytes() / (w * h),
           "oidn_ms_per_frame": None, "oidn_cpu_ms_per_frame": None, "rounds": len(ctx["svgf"]),
           "round_ms_per_frame": [r[0] for r in ctx["svgf"]], "round_cpu_ms_per_frame": [r[1] for r in ctx["svgf"]]}
    if ctx["oidn"]:
        row["oidn_ms_per_frame"], row["oidn_cpu_ms_per_frame"] = (float(np.median([r[k] for r in ctx["oidn"]]))
                                                                  for k in (0, 1))
        row["round_oidn_ms_per_frame"] = [r[0] for r in ctx["oidn"]]
        row["round_oidn_cpu_ms_per_frame"] = [r[1] for r in ctx["oidn"]]
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="640x360,1280x720,1920x1080")
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--oidn-frames", type=int, default=2, help="OIDN frames per round; 0 skips OIDN")
    ap.add_argument("--rounds", type=int, default=3,
                    help="Rounds; each times every size in turn (SVGF then OIDN); the medians are reported")
    ap.add_argument("--device", default=None)
    ap.add_argument("--json", default="benchmarks/results/denoise_speed.json")
    ap.add_argument("--plot", default="benchmarks/results/denoise_speed.png",
                    help="Per-pass bar chart (PNG; '' for none).")
    a = ap.parse_args(argv)
    dev = Device.select(a.device, profiling=True)
    settings = DenoiserSettings()
    if a.rounds < 1 or a.frames < 1:
        raise SystemExit("--rounds and --frames: expected at least 1")
    ctxs = [prepare(dev, *parse_size(size), settings) for size in a.sizes.split(",")]
    use_oidn = a.oidn_frames > 0 and oidn_available()
    for r in range(a.rounds):  # interleaved: a busy spell of a shared machine hits one round of every size
        for ctx in ctxs:
            svgf_burst(ctx, a.frames)
            if use_oidn:
                oidn_burst(ctx, a.oidn_frames)
            print(f"round {r + 1}/{a.rounds} {ctx['w']}x{ctx['h']}: {ctx['svgf'][-1][0]:.1f} ms/frame"
                  + (f", OIDN {ctx['oidn'][-1][0]:.0f}" if use_oidn else ""), flush=True)
    rows = [row_of(ctx) for ctx in ctxs]
    passes = list(rows[0]["kernel_ms"])
    print(f"\ndevice: {dev.describe()}\nsettings: {settings.atrous_iterations} à-trous iterations, "
          f"outlier {settings.outlier_radius * 2 + 1}x{settings.outlier_radius * 2 + 1}\n")
    cores = os.cpu_count() or 1
    print(f"kernel columns: OpenCL event time per frame (ms), mean of all rounds; total, cpu and OIDN: median of "
          f"{a.rounds} rounds of {a.frames} frames (OIDN: {a.oidn_frames}); {cores} cores")
    head = ("| size | " + " | ".join(passes) + " | total ms | ms/MP | cpu ms | cpu/cores | B/px | OIDN ms "
            "| OIDN cpu ms | OIDN/SVGF wall | OIDN/SVGF cpu |")
    print(head)
    print("|" + "---|" * (len(passes) + 10))
    for r in rows:
        o, oc = r["oidn_ms_per_frame"], r["oidn_cpu_ms_per_frame"]
        cells = " | ".join(f"{r['kernel_ms'][p]:.1f}" for p in passes)
        oidn = "- | - | - | -" if o is None else (f"{o:.0f} | {oc:.0f} | {o / r['ms_per_frame']:.1f}x | "
                                                   f"{oc / r['cpu_ms_per_frame']:.1f}x")
        print(f"| {r['size']} | {cells} | {r['ms_per_frame']:.1f} | {r['ms_per_megapixel']:.1f} | "
              f"{r['cpu_ms_per_frame']:.0f} | {r['cpu_ms_per_frame'] / cores:.0f} | {r['bytes_per_pixel']:.1f} "
              f"| {oidn} |")
    mpx = [r["ms_per_megapixel"] for r in rows]
    print(f"\nms per megapixel spread: {min(mpx):.1f} .. {max(mpx):.1f} "
          f"({(max(mpx) / np.mean(mpx) - 1) * 100:+.0f}% / {(min(mpx) / np.mean(mpx) - 1) * 100:+.0f}% of the mean)")
    out = Path(a.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"device": dev.describe(), "host": platform.processor() or platform.machine(),
                               "settings": settings.to_dict(), "rows": rows}, indent=1))
    print(f"wrote {out}")
    if a.plot:
        from svgf.jobs.plots import speed_plot

        speed_plot(rows, a.plot, title=f"OpenCL time per pass: {dev.describe()}")
        print(f"wrote {a.plot}")


if __name__ == "__main__":
    main()
