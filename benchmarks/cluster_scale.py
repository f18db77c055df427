"""Batch throughput on 1, 2 and 4 local Ray workers: the same batch of synthetic shots (one unit per
shot, one CPU per unit, the OpenCL runtime capped at one thread per unit), frames per second and the
ratio to one worker; the engine's overhead: per unit (batch wall time minus the time the units spent in
their tasks, over the units, with one worker), per frame, and an empty task's round trip. The
in-process ``local`` mode on the same batch is the no-engine baseline.

The service's sessions on the cluster (``svgf serve --cluster``): ms per frame of one session's actor
(`server.cluster.RayEngine`, what a front end calls) against a `Denoiser` in this process, same frames,
at ``--session-size`` (640x360): the difference is what the actor costs a frame (the object-store copy
of the planes each way, the call's round trip).

Each worker count gets a fresh single-node Ray instance on the loopback address (no dashboard, no
usage stats) and a warm-up batch first (worker processes started, kernels built), so the timed batch
measures steady state. On a machine with C cores the ceiling of the ratio is C (2 here).

    python benchmarks/cluster_scale.py [--shots 8] [--frames 16] [--size 128x96] [--workers 1,2,4]

Prints a table, writes benchmarks/results/cluster_scale.json. Needs ``pip install 'svgf-denoiser[cluster]'``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import secrets
import shutil
import tempfile
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")  # "this machine" is 127.0.0.1


def make_shots(root: Path, shots: int, frames: int, w: int, h: int) -> list[str]:
    from datasets_gen.synthetic import scene
    from denoiser.io.canonical import write_canonical

    pats = []
    for s in range(shots):
        d = root / f"in/sh{s:03d}"
        d.mkdir(parents=True)
        for t in range(1, frames + 1):
            write_canonical(d / f"f_{t:04d}.exr", scene(w, h, t, speed=1.0, seed=s)[0])
        pats.append(str(d / "f_####.exr"))
    return pats


def batch_plan(pats: list[str], out: Path):
    from cluster.plan import plan, shot

    return plan([shot(p, str(out / f"sh{k:03d}_####.exr"), name=f"sh{k:03d}") for k, p in enumerate(pats)],
                force=True)


def session_cost(w: int, h: int, n: int) -> dict:
    """ms per frame (wall, mean over `n` after 3 warm-up frames) of a session actor and of a Denoiser here."""
    import numpy as np

    from denoiser import Denoiser, DenoiserSettings
    from denoiser.device import Device
    from denoiser.frame import Frame, GBuffer
    from server.cluster import RayEngine

    rng = np.random.default_rng(1)
    z = np.full((h, w), 3.0, np.float32)
    nrm = np.zeros((h, w, 3), np.float32)
    nrm[..., 2] = 1
    frames = [Frame(rng.random((h, w, 3), np.float32), GBuffer(normal=nrm, depth=z, albedo=np.full((h, w, 3), 0.7,
                    np.float32), motion=np.zeros((h, w, 2), np.float32)), index=t) for t in range(n + 3)]
    settings = DenoiserSettings()
    eng = RayEngine("auto", cpus_per_session=os.cpu_count(), warmup=True)
    remote = eng.session_denoiser("", w, h, settings)
    local = Denoiser(w, h, settings, Device.select(None))
    out = {"size": [w, h], "frames": n}
    try:
        for name, den in (("actor", remote), ("local", local)):
            for f in frames[:3]:
                den.denoise(f)
            t = time.perf_counter()
            for f in frames[3:]:
                den.denoise(f)
            out[f"{name}_ms"] = (time.perf_counter() - t) / n * 1e3
    finally:
        remote.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shots", type=int, default=8)
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--size", default="128x96")
    ap.add_argument("--workers", default="1,2,4")
    ap.add_argument("--noop-tasks", type=int, default=200)
    ap.add_argument("--session-size", default="640x360")
    ap.add_argument("--session-frames", type=int, default=20)
    ap.add_argument("--out", default=str(RESULTS / "cluster_scale.json"))
    args = ap.parse_args()

    import ray

    from cluster.runner import run_batch
    from svgf.jobs.args import parse_size

    w, h = parse_size(args.size)
    workers = [int(v) for v in args.workers.split(",")]
    root = Path(tempfile.mkdtemp(prefix="cluster-scale-"))
    res = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "ray": ray.__version__},
           "batch": {"shots": args.shots, "frames_per_shot": args.frames, "size": [w, h]}, "runs": []}
    try:
        pats = make_shots(root, args.shots, args.frames, w, h)
        warm = pats[: max(workers)]
        frames = args.shots * args.frames

        # no engine: this process, one unit after the other (all cores to the OpenCL runtime)
        run_batch(batch_plan(pats[:1], root / "warm-local"), "local")
        s = run_batch(batch_plan(pats, root / "out-local"), "local")
        res["local"] = {"wall_s": s.wall_s, "fps": frames / s.wall_s, "unit_s": s.unit_s}

        os.environ.setdefault("RAY_AUTH_TOKEN", secrets.token_hex(16))
        for n in workers:
            ray.init(num_cpus=n, include_dashboard=False, logging_level="WARNING", log_to_driver=False,
                     object_store_memory=100 * 2**20)
            try:
                run_batch(batch_plan(warm[:n], root / f"warm-{n}"), "auto")  # n workers started, kernels built
                t = time.perf_counter()
                s = run_batch(batch_plan(pats, root / f"out-{n}"), "auto")
                wall = time.perf_counter() - t
                run = {"workers": n, "wall_s": wall, "fps": frames / wall, "unit_s": s.unit_s,
                       "processes": len(s.processes), "retries": s.retries}
                if n == workers[0]:
                    noop = ray.remote(lambda: None).options(num_cpus=0)
                    ray.get([noop.remote() for _ in range(10)])
                    t = time.perf_counter()
                    for _ in range(args.noop_tasks):
                        ray.get(noop.remote())
                    run["noop_roundtrip_ms"] = (time.perf_counter() - t) / args.noop_tasks * 1e3
                    over = max(wall - s.unit_s, 0.0) if n == 1 else None
                    if over is not None:
                        run["overhead_per_unit_ms"] = over / len(s.results) * 1e3
                        run["overhead_per_frame_ms"] = over / frames * 1e3
                res["runs"].append(run)
            finally:
                ray.shutdown()
        # a session's actor with every CPU (as the in-process Denoiser has them)
        ray.init(num_cpus=os.cpu_count(), include_dashboard=False, logging_level="WARNING", log_to_driver=False,
                 object_store_memory=200 * 2**20)
        try:
            res["session"] = session_cost(*parse_size(args.session_size), args.session_frames)
        finally:
            ray.shutdown()
    finally:
        shutil.rmtree(root, ignore_errors=True)

    base = res["runs"][0]["fps"]
    for r in res["runs"]:
        r["ratio"] = r["fps"] / base
    print(f"batch: {args.shots} shots x {args.frames} frames at {w}x{h}, {os.cpu_count()} CPUs, Ray {ray.__version__}")
    print(f"{'workers':>8} {'wall s':>8} {'frames/s':>9} {'ratio':>6} {'in units s':>11} {'processes':>9}")
    loc = res["local"]
    print(f"{'local':>8} {loc['wall_s']:8.2f} {loc['fps']:9.1f} {'':>6} {loc['unit_s']:11.2f} {1:9d}")
    for r in res["runs"]:
        print(f"{r['workers']:8d} {r['wall_s']:8.2f} {r['fps']:9.1f} {r['ratio']:6.2f} {r['unit_s']:11.2f} "
              f"{r['processes']:9d}")
    r1 = res["runs"][0]
    if "overhead_per_unit_ms" in r1:
        print(f"engine overhead (1 worker, wall minus time in units): {r1['overhead_per_unit_ms']:.1f} ms per unit, "
              f"{r1['overhead_per_frame_ms']:.2f} ms per frame; empty task round trip "
              f"{r1['noop_roundtrip_ms']:.2f} ms")
    if "session" in res:
        se = res["session"]
        print(f"session at {se['size'][0]}x{se['size'][1]}: actor {se['actor_ms']:.1f} ms/frame, in process "
              f"{se['local_ms']:.1f} ms/frame: the actor adds {se['actor_ms'] - se['local_ms']:.1f} ms a frame")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
