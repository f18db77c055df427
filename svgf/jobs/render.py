"""``svgf render``: render frames of a built-in scene to canonical EXRs (`render_sequence`)."""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterable
from pathlib import Path

from svgf.jobs.sequence import frame_path


def render_sequence(scene: str, frames: Iterable[int], output: str, *, spp: int = 1, size=(640, 360),
                    reference_spp: int | None = None, reference_out: str | None = None, device=None,
                    seed: int = 0, max_depth: int = 4, half: bool = False, gbuffer: str = "centre",
                    progress: bool | None = None, echo: Callable[[str], None] | None = None) -> list[Path]:
    """Render `frames` of built-in `scene` with `spp` samples to `output` (a ``####`` pattern).

    With `reference_spp`, also writes an `reference_spp`-sample render of each frame to
    `reference_out` (colour averaged over many samples, seeded `tracer.reference_seed(seed)` so its
    noise is independent of the noisy input; the same G-buffer with ``gbuffer="centre"``, its own
    sample 0's with ``"sample"``). `device`: a
    `Device`, a spec string or None. `gbuffer`: ``"centre"`` or ``"sample"`` (`tracer.PathTracer`).
    ValueError (naming the argument) for a bad one.
    Progress: a tqdm bar when `progress` (default: stderr is a TTY). Returns the written paths.
    """
    from denoiser.device import Device
    from denoiser.io.canonical import RESHADE_BLOCK, write_canonical
    from tracer import reference_seed, scenes
    from tracer.pathtracer import PathTracer

    frames = list(frames)
    if not frames:
        raise ValueError("frames: nothing to render")
    if reference_spp is not None and not reference_out:
        raise ValueError("reference_out: needed with reference_spp (e.g. ref/frame_####.exr)")
    if reference_out and not reference_spp:
        raise ValueError("reference_spp: needed with reference_out (e.g. 256)")
    for name, pat in (("output", output), ("reference_out", reference_out)):
        if pat:
            frame_path(pat, frames[0], name)  # validate the pattern before any work
    if isinstance(device, str) or device is None:
        device = Device.select(device) if device else Device.default()
    sc = scenes.get(scene)
    w, h = size
    pt = PathTracer(sc, w, h, max_depth=max_depth, seed=seed, gbuffer=gbuffer, device=device)
    ref = None
    if reference_spp:
        ref = PathTracer(sc, w, h, max_depth=max_depth, seed=reference_seed(seed), gbuffer=gbuffer, device=device)
    if echo:
        echo(f"{pt.describe()} on {device.describe()}")
    if progress is None:
        progress = sys.stderr.isatty()
    from tqdm import tqdm

    written: list[Path] = []
    for f in tqdm(frames, desc=f"render {scene}", unit="frame", disable=not progress):
        frame = pt.render(f, spp=spp, reshade_block=RESHADE_BLOCK if spp == 1 else 0)  # (1 spp only)
        p = frame_path(output, f)
        write_canonical(p, frame, half=half)
        written.append(p)
        if ref is not None:
            rf = ref.render(f, spp=reference_spp)
            p = frame_path(reference_out, f)
            write_canonical(p, rf, half=half)
            written.append(p)
    return written
