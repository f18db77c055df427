"""I/O share of `svgf denoise` on an EXR sequence on disk (default 640x360, 8 frames).

    python benchmarks/io_overhead.py [--size 640x360] [--frames 8] [--device P:D] [--half-input]
                                     [--io-threads N] [--compression zip]

Writes a synthetic noisy sequence in the canonical layout (float32, ZIP: what a renderer writes),
then measures, on one warm Denoiser (kernels compiled before timing):

* **denoiser alone**: `Denoiser.denoise` on the frames already in memory;
* **serial**: read -> denoise -> write, one after the other (no overlap), per-step times;
* **streamed**: `svgf.jobs.denoise.run_denoise`, the `svgf denoise` loop (reader thread one frame ahead,
  writer thread one behind), half-float ZIP output.

With an OpenCL *CPU* device the denoiser already keeps every core busy, so EXR decoding cannot be
hidden behind it; `--simulate-ms` replaces it by a stand-in that waits without using the CPU, as a
GPU denoiser does from the host's point of view, to show what the overlap buys there.

Overhead = streamed wall / denoiser alone - 1; target: <= 30 %. The share columns are of
each run's own wall time. The three are run `--repeat` times interleaved; the median (or `--best`)
is shown. The machine may be shared: "cpu s" is this process's CPU time over the run, and the CPU
overhead (streamed CPU / denoiser alone CPU - 1) is printed beside the wall one.

**What costs**: each I/O step alone on one frame, in CPU ms (median of `--cost-repeat`): the EXR
decode (`read_exr`), the rest of `read_frame` (channels to a `Frame`: layout, checks, validation), the
half conversion of the output and its encode (`write_image`) with the chosen compression and, for
comparison, with the others. Prints a table, writes benchmarks/results/io_overhead.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def _cpu() -> float:
    return time.process_time()  # every thread of this process, user + system


class _IdleDenoiser:
    """Returns the colour after `seconds` of sleep: the host side of a GPU denoiser (CPU idle, GIL free)."""

    def __init__(self, seconds: float):
        self.seconds = seconds

    def reset(self):
        pass

    def denoise(self, frame):
        time.sleep(self.seconds)
        return frame.color


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="640x360")
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--device", default=None)
    ap.add_argument("--reference", action="store_true", help="numpy ReferenceDenoiser instead of OpenCL")
    ap.add_argument("--simulate-ms", type=float, default=None, metavar="MS",
                    help="stand-in denoiser that sleeps MS per frame (a GPU's view from the host): shows the "
                         "overlap where the denoiser does not compete with EXR decoding for the CPU")
    ap.add_argument("--io-threads", type=int, default=1, help="run_denoise's parallel readers/writers")
    ap.add_argument("--half-input", action="store_true", help="write the input sequence as half floats")
    ap.add_argument("--compression", default="zip", help="output EXR compression (svgf denoise --compression)")
    ap.add_argument("--cost-repeat", type=int, default=5, help="runs of each I/O step alone (0: skip)")
    ap.add_argument("--dir", default=None, help="folder for the sequence (default: a temporary one)")
    ap.add_argument("--repeat", type=int, default=3, help="interleaved runs of each configuration")
    ap.add_argument("--best", action="store_true", help="report the fastest run of each, not the median")
    ap.add_argument("--out", default=str(RESULTS / "io_overhead.json"))
    args = ap.parse_args(argv)

    from datasets_gen.synthetic import scene
    from denoiser.io import read_exr, read_frame, write_canonical, write_image
    from denoiser.io.canonical import COMPRESSIONS, image_channels
    from svgf.jobs.args import parse_size
    from svgf.jobs.denoise import plan_denoise, run_denoise

    w, h = parse_size(args.size)
    n = args.frames
    root = Path(args.dir) if args.dir else Path(tempfile.mkdtemp(prefix="svgf_io_"))
    src, dst = root / "in", root / "out"
    src.mkdir(parents=True, exist_ok=True)
    frames = []
    for t in range(n):
        fr = scene(w, h, t, speed=2.0)[0]
        write_canonical(src / f"frame_{t:04d}.exr", fr, half=args.half_input)
        frames.append(fr)
    in_mb = sum(p.stat().st_size for p in src.glob("*.exr")) / n / 2**20

    if args.simulate_ms is not None:
        den = _IdleDenoiser(args.simulate_ms / 1000.0)
        dev_name = f"stand-in: waits {args.simulate_ms:g} ms per frame without using the CPU (like a GPU)"
    elif args.reference:
        from denoiser import ReferenceDenoiser

        den = ReferenceDenoiser(w, h)
        dev_name = "numpy ReferenceDenoiser"
    else:
        from denoiser import Denoiser
        from denoiser.device import Device

        dev = Device.select(args.device) if args.device else Device.default()
        den = Denoiser(w, h, device=dev)
        dev_name = dev.describe()
    den.denoise(frames[0])  # warm-up: kernel build, first launch

    def run_alone():  # 1. the denoiser alone, frames already in memory
        den.reset()
        t0, c0 = time.perf_counter(), _cpu()
        for fr in frames:
            den.denoise(fr)
        return {"wall_s": time.perf_counter() - t0, "denoise_s": time.perf_counter() - t0, "read_s": 0.0,
                "write_s": 0.0, "cpu_s": _cpu() - c0}

    def run_serial():  # 2. read, denoise, write one after the other
        den.reset()
        shutil.rmtree(dst, ignore_errors=True)
        tr = td = tw = 0.0
        t0, c0 = time.perf_counter(), _cpu()
        for t in range(n):
            a = time.perf_counter()
            fr = read_frame(src / f"frame_{t:04d}.exr", index=t, log_key="bench")
            b = time.perf_counter()
            out = den.denoise(fr)
            c = time.perf_counter()
            write_image(dst / f"frame_{t:04d}.exr", out, compression=args.compression)
            tr, td, tw = tr + b - a, td + c - b, tw + time.perf_counter() - c
        return {"wall_s": time.perf_counter() - t0, "denoise_s": td, "read_s": tr, "write_s": tw,
                "cpu_s": _cpu() - c0}

    def run_streamed():  # 3. the svgf denoise loop
        den.reset()
        shutil.rmtree(dst, ignore_errors=True)
        job = plan_denoise({"frame": str(src / "frame_####.exr")}, str(dst), compression=args.compression)
        c0 = _cpu()
        s = run_denoise(job, lambda _w, _h: den, io_threads=args.io_threads)  # warm already: no warm-up
        return {"wall_s": s.run_s, "denoise_s": s.denoise_s, "read_s": s.read_s, "write_s": s.write_s,
                "cpu_s": _cpu() - c0, "wait_read_s": s.wait_read_s, "wait_write_s": s.wait_write_s}

    runs = {"denoiser alone": [], "serial r/d/w": [], "streamed": []}
    for _ in range(args.repeat):  # interleaved, so a busy neighbour hurts all three alike
        runs["denoiser alone"].append(run_alone())
        runs["serial r/d/w"].append(run_serial())
        runs["streamed"].append(run_streamed())

    def pick(v):
        v = sorted(v, key=lambda r: r["wall_s"])
        return v[0] if args.best else v[len(v) // 2]

    med = {k: pick(v) for k, v in runs.items()}
    out_mb = sum(p.stat().st_size for p in dst.glob("*.exr")) / n / 2**20
    costs = _costs(args, src, dst, frames, den, read_exr, read_frame, write_image, image_channels, COMPRESSIONS)
    if not args.dir:
        shutil.rmtree(root, ignore_errors=True)
    alone, serial, s = med["denoiser alone"]["wall_s"], med["serial r/d/w"]["wall_s"], med["streamed"]
    overhead = s["wall_s"] / alone - 1.0
    a = med["denoiser alone"]
    # a stand-in that sleeps uses no CPU: no CPU ratio then
    cpu_overhead = s["cpu_s"] / a["cpu_s"] - 1.0 if a["cpu_s"] > 0.05 * a["wall_s"] else None
    print(f"io_threads={args.io_threads}; {w}x{h}, {n} frames, "
          f"input {in_mb:.1f} MiB/frame ({'half' if args.half_input else 'float'}, "
          f"zip), output {out_mb:.1f} MiB/frame (half, {args.compression}); device: {dev_name}; "
          f"{os.cpu_count()} cores; load average {os.getloadavg()[0]:.1f}")
    print(f"{'run':16s} {'wall s':>8s} {'ms/frame':>9s} {'denoise s':>10s} {'read s':>8s} {'write s':>8s} "
          f"{'read %':>7s} {'write %':>8s} {'cpu s':>7s}")
    for name, r_ in med.items():
        wall, d, r, wr, cpu = (r_[k] for k in ("wall_s", "denoise_s", "read_s", "write_s", "cpu_s"))
        print(f"{name:16s} {wall:8.3f} {1000 * wall / n:9.1f} {d:10.3f} {r:8.3f} {wr:8.3f} "
              f"{100 * r / wall:6.1f}% {100 * wr / wall:7.1f}% {cpu:7.2f}")
    print(f"streamed: main thread waited {s['wait_read_s']:.3f} s for reads, {s['wait_write_s']:.3f} s for "
          f"writes; {'best' if args.best else 'median'} of {args.repeat} interleaved runs each")
    verdict = "meets" if overhead <= 0.30 else "misses"
    cpu_text = f", CPU {cpu_overhead:+.1%}" if cpu_overhead is not None else ""
    print(f"overhead of streamed over denoiser alone: wall {overhead:+.1%} (ratio {1 + overhead:.2f}; target "
          f"<= +30%: {verdict}){cpu_text}; serial would be {serial / alone - 1:+.1%}")
    if costs:
        print("what costs, per frame, each step alone (CPU ms, wall ms):")
        for name, c in costs.items():
            size = f"  {c['kib']:.0f} KiB" if "kib" in c else ""
            print(f"  {name:34s} {c['cpu_ms']:7.1f} {c['wall_ms']:7.1f}{size}")

    res = {
        "benchmark": "io_overhead", "width": w, "height": h, "frames": n, "device": dev_name,
        "cores": os.cpu_count(), "python": platform.python_version(), "input_mib_per_frame": in_mb,
        "input_half": args.half_input, "io_threads": args.io_threads, "output_mib_per_frame": out_mb,
        "repeat": args.repeat, "statistic": "best" if args.best else "median",
        "compression": args.compression, "load_average": os.getloadavg()[0],
        "denoiser_alone_s": alone, "denoiser_alone_cpu_s": med["denoiser alone"]["cpu_s"],
        "serial": med["serial r/d/w"],
        "streamed": {**s, "read_share": s["read_s"] / s["wall_s"], "write_share": s["write_s"] / s["wall_s"]},
        "all_runs": runs,
        "overhead_vs_denoiser_alone": overhead, "cpu_overhead_vs_denoiser_alone": cpu_overhead,
        "ratio_vs_denoiser_alone": 1.0 + overhead, "serial_overhead": serial / alone - 1.0, "costs": costs,
        "target_overhead": 0.30, "meets_target": overhead <= 0.30,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


def _costs(args, src, dst, frames, den, read_exr, read_frame, write_image, image_channels, compressions) -> dict:
    """CPU and wall ms per frame of each I/O step alone (median of args.cost_repeat runs)."""
    import statistics

    if args.cost_repeat <= 0:
        return {}
    path = src / "frame_0000.exr"
    den.reset()
    rgb = den.denoise(frames[0])
    out = dst / "cost.exr"
    dst.mkdir(parents=True, exist_ok=True)

    def measure(fn):
        walls, cpus = [], []
        for _ in range(args.cost_repeat):
            t, c = time.perf_counter(), _cpu()
            fn()
            walls.append(1000 * (time.perf_counter() - t))
            cpus.append(1000 * (_cpu() - c))
        return {"cpu_ms": statistics.median(cpus), "wall_ms": statistics.median(walls)}

    res = {"read: EXR decode (read_exr)": measure(lambda: read_exr(path)),
           "read: whole read_frame": measure(lambda: read_frame(path, log_key="cost"))}
    res["read: channels to Frame (the rest)"] = {k: res["read: whole read_frame"][k] -
                                                  res["read: EXR decode (read_exr)"][k] for k in ("cpu_ms", "wall_ms")}
    res["write: half conversion"] = measure(lambda: image_channels(rgb, None, True))
    for comp in dict.fromkeys([args.compression, *compressions]):
        r = measure(lambda comp=comp: write_image(out, rgb, compression=comp))
        r["kib"] = out.stat().st_size / 1024
        res[f"write: write_image, {comp}"] = r
    out.unlink()
    return res


if __name__ == "__main__":
    raise SystemExit(main())
