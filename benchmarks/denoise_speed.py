"""Denoiser speed: per-pass and total ms per frame at 640x360, 1280x720, 1920x1080 on the selected
device, with Intel OIDN (pyoidn, balanced, colour + albedo + normal, HDR) on the same frames in the
same run, ms per megapixel, and device memory per pixel. Prints a table, writes JSON and a per-pass bar
chart (``--plot``).

Besides wall time it reports the process's CPU time per frame (both run in this process on the CPU
here: PoCL's and OIDN's threads): on a shared machine wall time depends on the others' load, CPU
time much less, so "cpu ms / cores" estimates the unshared wall time and the CPU-time ratio to OIDN
is the load-independent speed-up.

    python benchmarks/denoise_speed.py [--sizes 640x360,1280x720,1920x1080] [--frames 8] [--oidn-frames 2]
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


def bench_size(dev, w, h, frames, oidn_frames, settings):
    seq = [synthetic.scene(w, h, t, speed=2.0)[0] for t in range(4)]
    den = Denoiser(w, h, settings, device=dev)
    for f in seq[:2]:  # warm-up: builds, first-touch of buffers
        den.denoise(f)
    den.passes.events.clear()
    c0, t0 = time.process_time(), time.perf_counter()
    for i in range(frames):
        den.denoise(seq[i % len(seq)])
    wall = (time.perf_counter() - t0) / frames * 1000
    cpu = (time.process_time() - c0) / frames * 1000
    per_pass = collections.defaultdict(float)
    for name, ev in den.passes.events:
        per_pass[name] += (ev.profile.end - ev.profile.start) * 1e-6 / frames
    row = {"size": f"{w}x{h}", "megapixels": w * h / 1e6, "ms_per_frame": wall,
           "ms_per_megapixel": wall / (w * h / 1e6), "kernel_ms": dict(per_pass),
           "cpu_ms_per_frame": cpu, "bytes_per_pixel": den.memory_bytes() / (w * h),
           "oidn_ms_per_frame": None, "oidn_cpu_ms_per_frame": None}
    if oidn_frames and oidn_available():
        oidn_denoise(seq[0])  # warm-up
        c0, t0 = time.process_time(), time.perf_counter()
        for i in range(oidn_frames):
            oidn_denoise(seq[i % len(seq)])
        row["oidn_ms_per_frame"] = (time.perf_counter() - t0) / oidn_frames * 1000
        row["oidn_cpu_ms_per_frame"] = (time.process_time() - c0) / oidn_frames * 1000
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="640x360,1280x720,1920x1080")
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--oidn-frames", type=int, default=2, help="0 skips OIDN")
    ap.add_argument("--device", default=None)
    ap.add_argument("--json", default="benchmarks/results/denoise_speed.json")
    ap.add_argument("--plot", default="benchmarks/results/denoise_speed.png",
                    help="Per-pass bar chart (PNG; '' for none).")
    a = ap.parse_args(argv)
    dev = Device.select(a.device, profiling=True)
    settings = DenoiserSettings()
    rows = []
    for size in a.sizes.split(","):
        w, h = parse_size(size)
        rows.append(bench_size(dev, w, h, a.frames, a.oidn_frames, settings))
        r = rows[-1]
        print(f"{r['size']}: {r['ms_per_frame']:.1f} ms/frame", flush=True)
    passes = list(rows[0]["kernel_ms"])
    print(f"\ndevice: {dev.describe()}\nsettings: {settings.atrous_iterations} à-trous iterations, "
          f"outlier {settings.outlier_radius * 2 + 1}x{settings.outlier_radius * 2 + 1}\n")
    cores = os.cpu_count() or 1
    print(f"kernel columns: OpenCL event time per frame (ms); {cores} cores")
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
