"""What the newer passes cost: ms/frame (process CPU and wall) of the default pipeline against the same
pipeline with the albedo history (`albedo_accumulate`), the temporal gradient (`antilag`) or both turned
off, on the same synthetic frames in one run, interleaved (so each configuration sees the same load).

    python benchmarks/feature_cost.py                       # 1280x720, the default device
    python benchmarks/feature_cost.py --size 640x360 --device 1:0 --rounds 5
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from datasets_gen import synthetic
from denoiser import Denoiser, DenoiserSettings, Device

CONFIGS = {
    "defaults": {},
    "albedo_accumulate off": {"albedo_accumulate": False},
    "antilag off": {"antilag": False},
    "both off": {"albedo_accumulate": False, "antilag": False},
}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", default="1280x720")
    ap.add_argument("--device", default=None)
    ap.add_argument("--frames", type=int, default=4, help="frames timed per round and configuration")
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args(argv)
    w, h = (int(v) for v in a.size.lower().split("x"))
    dev = Device.resolve(a.device)
    frames = [synthetic.scene(w, h, t, speed=1.0)[0] for t in range(a.frames + 2)]
    dens = {k: Denoiser(w, h, DenoiserSettings(**kw), device=dev) for k, kw in CONFIGS.items()}
    for d in dens.values():  # build, allocate, fill the history
        d.denoise(frames[0])
        d.denoise(frames[1])
    res: dict[str, list[tuple[float, float]]] = {k: [] for k in CONFIGS}
    for _ in range(a.rounds):
        for k, d in dens.items():
            c0, w0 = time.process_time(), time.perf_counter()
            for f in frames[2:]:
                d.denoise(f)
            res[k].append(((time.process_time() - c0) / a.frames * 1e3, (time.perf_counter() - w0) / a.frames * 1e3))
    base = np.median(np.array(res["both off"]), axis=0)
    print(f"{w}x{h}, {dev.describe()}; median of {a.rounds} rounds of {a.frames} frames")
    print(f"{'configuration':24s} {'CPU ms/frame':>12s} {'wall ms/frame':>13s}  vs both off (CPU, wall)")
    for k, v in res.items():
        cpu, wall = np.median(np.array(v), axis=0)
        print(f"{k:24s} {cpu:12.1f} {wall:13.1f}  {cpu / base[0]:.2f}x, {wall / base[1]:.2f}x")


if __name__ == "__main__":
    main()
