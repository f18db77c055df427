"""`render_sequence`: render frames of a scene to canonical EXRs (the logic behind ``svgf render``)."""

from __future__ import annotations

import re
import sys
from collections.abc import Callable, Iterable
from pathlib import Path


def parse_frames(spec: str) -> list[int]:
    """``"1-24"``, ``"5"``, ``"1-10,20,30-32"`` or ``"1-24:2"`` (step) -> frame numbers (the same
    syntax as ``svgf denoise --frames``: `denoiser.sequence.parse_frames`)."""
    from denoiser.sequence import parse_frames as parse

    frames = parse(spec)
    if not frames:
        raise ValueError(f"frames: expected e.g. 1-24, 5 or 1-10,20; got {spec!r}")
    return frames


def parse_size(spec: str) -> tuple[int, int]:
    """``"640x360"`` -> (640, 360)."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", spec)
    if not m or int(m.group(1)) < 1 or int(m.group(2)) < 1:
        raise ValueError(f"size: expected WxH like 640x360, got {spec!r}")
    return int(m.group(1)), int(m.group(2))


def frame_path(pattern: str, frame: int) -> Path:
    """Expand ``####`` (zero-padded to the number of #) or ``%04d`` in `pattern` with `frame`."""
    if "%" in pattern:
        return Path(pattern % frame)
    m = list(re.finditer(r"#+", pattern))
    if not m:
        raise ValueError(f"output: {pattern!r} has no frame number placeholder (use frame_####.exr or %04d)")
    last = m[-1]
    return Path(pattern[:last.start()] + f"{frame:0{len(last.group())}d}" + pattern[last.end():])


def render_sequence(scene: str, frames: Iterable[int], output: str, *, spp: int = 1, size=(640, 360),
                    reference_spp: int | None = None, reference_out: str | None = None, device=None,
                    seed: int = 0, max_depth: int = 4, half: bool = False, progress: bool | None = None,
                    echo: Callable[[str], None] | None = None) -> list[Path]:
    """Render `frames` of built-in `scene` with `spp` samples to `output` (a ``####`` pattern).

    With `reference_spp`, also writes an `reference_spp`-sample render of each frame to
    `reference_out` (the same G-buffer, colour averaged over many samples; a different seed so its
    noise is independent of the noisy input). `device`: a `Device`, a spec string or None.
    Progress: a tqdm bar when `progress` (default: stderr is a TTY). Returns the written paths.
    """
    from denoiser.device import Device
    from denoiser.io.canonical import write_canonical
    from tracer import scenes
    from tracer.pathtracer import PathTracer

    frames = list(frames)
    if not frames:
        raise ValueError("frames: nothing to render")
    if reference_spp is not None and not reference_out:
        raise ValueError("reference_out: needed with reference_spp (e.g. ref/frame_####.exr)")
    if reference_out and not reference_spp:
        raise ValueError("reference_spp: needed with reference_out (e.g. 256)")
    for pat in (output, reference_out):
        if pat:
            frame_path(pat, frames[0])  # validate the pattern before any work
    if isinstance(device, str) or device is None:
        device = Device.select(device) if device else Device.default()
    sc = scenes.get(scene)
    w, h = size
    pt = PathTracer(sc, w, h, max_depth=max_depth, seed=seed, device=device)
    ref = None
    if reference_spp:
        ref = PathTracer(sc, w, h, max_depth=max_depth, seed=seed ^ 0x5EED5EED, device=device)
    if echo:
        echo(f"{pt.describe()} on {device.describe()}")
    if progress is None:
        progress = sys.stderr.isatty()
    from tqdm import tqdm

    written: list[Path] = []
    for f in tqdm(frames, desc=f"render {scene}", unit="frame", disable=not progress):
        frame = pt.render(f, spp=spp)
        p = frame_path(output, f)
        write_canonical(p, frame, half=half)
        written.append(p)
        if ref is not None:
            rf = ref.render(f, spp=reference_spp)
            p = frame_path(reference_out, f)
            write_canonical(p, rf, half=half)
            written.append(p)
    return written
