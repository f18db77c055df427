"""Path tracer speed: ms per 1-spp frame and Mrays/s per scene (default 640x360, depth 4).

    python benchmarks/tracer_speed.py [--size 640x360] [--repeat 5] [--scenes room,cornell]

Prints a table and writes benchmarks/results/tracer_speed.json. Times are wall-clock medians of
`--repeat` colour passes (`PathTracer.render_color`, 1 spp) after one warm-up; the G-buffer pass
(one ray per pixel) is included in "frame" = colour + G-buffer + read-back. The machine may be
shared: "cpu ms" (this process's CPU time over the pass) / cores estimates the uncontended time. Rays count
primary, bounce and shadow rays. Target: room <= 500 ms per frame on the 2-core CPU.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path


def _cpu() -> float:
    t = os.times()
    return t.user + t.system


RESULTS = Path(__file__).resolve().parent / "results"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="640x360")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--depth", type=int, default=4)
    ap.add_argument("--scenes", default="cornell,cornell-moving,room,fence")
    ap.add_argument("--device", default=None)
    ap.add_argument("--out", default=str(RESULTS / "tracer_speed.json"))
    args = ap.parse_args(argv)

    from denoiser.device import Device
    from svgf.jobs.args import parse_size
    from tracer import PathTracer, scenes

    w, h = parse_size(args.size)
    ncpu = os.cpu_count() or 1
    dev = Device.select(args.device) if args.device else Device.default()
    rows = []
    for name in args.scenes.split(","):
        pt = PathTracer(scenes.get(name), w, h, max_depth=args.depth, device=dev)
        frame = scenes.get(name).frames[0] + 6
        pt.render(frame)  # warm-up: kernel build and first launch
        t_color, t_frame, c_color = [], [], []
        rays = 0
        for _ in range(args.repeat):
            t0, c0 = time.perf_counter(), _cpu()
            pt.render_color(frame, 1)
            t_color.append(time.perf_counter() - t0)
            c_color.append(_cpu() - c0)
            rays = pt.last_rays
            t0 = time.perf_counter()
            pt.render(frame)
            t_frame.append(time.perf_counter() - t0)
        tc, tf, cc = statistics.median(t_color), statistics.median(t_frame), statistics.median(c_color)
        rows.append({"scene": name, "width": w, "height": h, "depth": args.depth, "triangles": pt.n_triangles,
                     "build_s": round(pt.build_seconds, 3), "rays_per_frame": rays,
                     "rays_per_pixel": round(rays / (w * h), 2), "color_ms": round(tc * 1e3, 1),
                     "frame_ms": round(tf * 1e3, 1),
                     "color_cpu_ms": round(cc * 1e3, 1),
                     "color_ms_if_idle": round(cc / ncpu * 1e3, 1), "mrays_per_s": round(rays / tc / 1e6, 2)})
    hdr = (f"{'scene':16s} {'tris':>6s} {'rays/px':>8s} {'Mrays/s':>8s} {'color ms':>9s} {'frame ms':>9s} "
           f"{'cpu ms':>8s} {'idle ms':>8s}")
    print(f"device: {dev.describe()}  size {w}x{h}  depth {args.depth}  1 spp  median of {args.repeat}")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        print(f"{r['scene']:16s} {r['triangles']:6d} {r['rays_per_pixel']:8.2f} {r['mrays_per_s']:8.2f} "
              f"{r['color_ms']:9.1f} {r['frame_ms']:9.1f} {r['color_cpu_ms']:8.1f} "
              f"{r['color_ms_if_idle']:8.1f}")
    print("cpu ms: CPU time of this process during the colour pass (all threads); idle ms = cpu ms / "
          f"{ncpu} cores, the wall time the pass takes when nothing else runs (the machine is shared)")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"benchmark": "tracer_speed", "device": dev.describe(), "host": platform.node(),
                               "time": time.strftime("%Y-%m-%dT%H:%M:%S"), "rows": rows}, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
