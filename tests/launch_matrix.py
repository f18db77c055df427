"""Launch every kernel at a list of frame sizes on one OpenCL device, in this process.

Run by tests/test_launch_sizes.py in a subprocess, so a native crash in a kernel (a segfault takes
the whole process with it) fails that test instead of killing pytest. Prints ``start WxH <what>``
before each launch group and ``ok WxH <what>`` after it, so the parent can say where it died.

    python tests/launch_matrix.py --device 0:0 --sizes 512x512,1x4096 [--tracer-max-pixels N] [--repeat 2]

Per size: --frames frames through the full pipeline (every kernel: pack, demodulate, outlier removal,
back projection + accumulation with motion, ids, albedo and emission, the temporal gradient with
re-shaded samples, variance, à-trous, remodulate; the last frame's output converted to half),
then a spatial-only frame without albedo, ids or motion (the kernels' "buffer absent" paths), then
two frames through the quality preset's stabiliser, then (up to --tracer-max-pixels) the path
tracer's G-buffer, path (with and without the specular split) and re-shading kernels. Outputs must be finite.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np


def parse_sizes(spec: str) -> list[tuple[int, int]]:
    return [tuple(int(v) for v in s.lower().split("x")) for s in spec.split(",") if s]


def reshade_samples(w: int, h: int, color: np.ndarray, t: int, block: int = 4):
    """One re-shaded sample per block (reshade_gradient's input), its previous-scene colour a block-varying
    fraction of the frame's own; every tenth block has none."""
    from denoiser.frame import Reshade

    gh, gw = -(-h // block), -(-w // block)
    by, bx = np.indices((gh, gw))
    x = np.minimum(bx * block + (bx + t) % block, w - 1)
    y = np.minimum(by * block + (by + 2 * t) % block, h - 1)
    pixel = np.where((bx + 3 * by) % 10 == 0, -1, y * w + x).astype(np.int32)
    scale = (0.5 + 0.1 * ((bx + by) % 6)).astype(np.float32)
    old = color.reshape(-1, 3)[np.maximum(pixel, 0)] * scale[..., None]
    return Reshade(block, pixel, np.ascontiguousarray(old, dtype=np.float32))


def frames(w: int, h: int, count: int, rng):
    from denoiser import Frame, GBuffer

    ys, xs = np.meshgrid(np.arange(h, dtype=np.float32), np.arange(w, dtype=np.float32), indexing="ij")
    depth = (2.0 + 0.01 * xs + 0.02 * ys).astype(np.float32)
    depth[(xs.astype(int) // 7 + ys.astype(int) // 5) % 11 == 0] = np.inf  # sky islands
    normal = np.zeros((h, w, 3), np.float32)
    normal[..., 2] = 1.0
    normal[np.isinf(depth)] = 0.0
    ids = np.where(np.isinf(depth), 0, 1 + (xs.astype(np.uint32) // 9) % 3).astype(np.uint32)
    albedo = np.full((h, w, 3), 0.6, np.float32)
    emission = np.zeros((h, w, 3), np.float32)
    emission[::13, ::17] = 4.0
    noise = rng.random((h, w, 3), dtype=np.float32) * 2.0
    for t in range(count):
        motion = np.empty((h, w, 2), np.float32)
        motion[..., 0] = 1.25 + 0.5 * np.sin(ys / 7.0 + t)  # mostly coherent, fractional
        motion[..., 1] = -0.75
        color = np.roll(noise, 3 * t, axis=1)
        yield Frame(color, GBuffer(normal=normal, depth=depth, albedo=albedo, emission=emission, object_id=ids,
                                   motion=motion), index=t, reshade=reshade_samples(w, h, color, t))


def check(out: np.ndarray, w: int, h: int, what: str) -> None:
    if out.shape != (h, w, 3) or not np.isfinite(out).all():
        raise SystemExit(f"bad output {w}x{h} {what}: shape {out.shape}, finite {np.isfinite(out).mean():.4f}")


def run_size(dev, w: int, h: int, tracer_max_pixels: int, count: int, iterations: int) -> None:
    from denoiser import Denoiser, DenoiserSettings, Frame, GBuffer

    rng = np.random.default_rng(w * 7919 + h)
    step = f"{w}x{h} pipeline"
    print("start", step, flush=True)
    den = Denoiser(w, h, DenoiserSettings(clamp_history=True, atrous_iterations=iterations), device=dev)
    for k, f in enumerate(frames(w, h, count, rng)):
        check(den.denoise(f, half=k == count - 1), w, h, step)  # the last frame's output converted to half
    print("ok", step, flush=True)

    step = f"{w}x{h} spatial, no albedo/ids/motion"
    print("start", step, flush=True)
    f = next(frames(w, h, 1, rng))
    bare = Frame(f.color, GBuffer(normal=f.gbuffer.normal, depth=f.gbuffer.depth))
    den = Denoiser(w, h, DenoiserSettings.spatial_only(atrous_iterations=iterations), device=dev)
    check(den.denoise(bare), w, h, step)
    print("ok", step, flush=True)

    step = f"{w}x{h} stabiliser"  # the quality preset's three kernels (reprojection, block ratio, blend)
    print("start", step, flush=True)
    from denoiser.stabilize import Stabilizer

    stab = Stabilizer(w, h, device=dev)
    for f in frames(w, h, min(count, 2), rng):
        check(stab.step(f, f.color), w, h, step)
    print("ok", step, flush=True)

    if w * h <= tracer_max_pixels:
        from tracer import PathTracer, scenes

        step = f"{w}x{h} tracer"
        print("start", step, flush=True)
        pt = PathTracer(scenes.get("cornell"), w, h, max_depth=1, device=dev)
        fr = pt.render(1, reshade_block=4)  # the G-buffer, path and re-shading kernels
        check(fr.color, w, h, step)
        if fr.reshade.color.shape[:2] != (-(-h // 4), -(-w // 4)) or not np.isfinite(fr.reshade.color).all():
            raise SystemExit(f"bad re-shaded samples {w}x{h}: shape {fr.reshade.color.shape}")
        fr, spec, _ = pt.render_split(1)  # the specular split's path of the same kernel
        check(spec, w, h, step)
        print("ok", step, flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", required=True, help="P:D of the device")
    ap.add_argument("--sizes", required=True, help="comma-separated WxH")
    ap.add_argument("--tracer-max-pixels", type=int, default=1 << 20)
    ap.add_argument("--repeat", type=int, default=1, help="run the whole list this many times")
    ap.add_argument("--frames", type=int, default=3, help="pipeline frames per size (the second is the first "
                    "with history)")
    ap.add_argument("--iterations", type=int, default=2, help="à-trous iterations (each is the same launch)")
    a = ap.parse_args(argv)
    from denoiser.device import Device

    dev = Device.select(a.device)
    print("device", dev.describe(), "local sizes", getattr(dev, "local_sizes", "runtime"), flush=True)
    for _ in range(a.repeat):
        for w, h in parse_sizes(a.sizes):
            run_size(dev, w, h, a.tracer_max_pixels, a.frames, a.iterations)
    print("all ok", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
