"""One unit of a batch in the current process: read its frames in order, denoise them from a fresh
history, write the ones it owns (atomically, as ``svgf denoise`` does: same reader, same writer, same
bytes). The next frame is read and the previous output written on background threads.

`limit_threads` caps the CPU OpenCL runtime at the unit's CPUs; it must run before the process first
opens OpenCL (the Ray runner also sets the variables in the worker's environment). The PoCL versions
this project ships with honour ``POCL_MAX_PTHREAD_COUNT`` (the device then reports that many compute
units); newer ones read ``POCL_CPU_MAX_CU_COUNT``: both are set. `gpu_device_spec` turns the GPU ids a
scheduler gave the unit into the OpenCL device to open.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

from cluster.plan import RenderUnit, Unit

THREAD_VARS = ("POCL_MAX_PTHREAD_COUNT", "POCL_CPU_MAX_CU_COUNT")


@dataclass
class UnitResult:
    unit: str
    frames: int = 0  # denoised (warm-up included)
    written: int = 0
    wall_s: float = 0.0
    setup_s: float = 0.0  # building the denoiser
    denoise_s: float = 0.0
    device: str = ""
    host: str = ""
    node: str = ""  # the cluster node (Ray node id) it ran on; "" in this process
    pid: int = 0
    clamped: int = 0
    log: list[str] = field(default_factory=list)
    tracer: str = ""  # render units: the tracer's description
    stats: dict = field(default_factory=dict)  # render units: frame -> {mean_motion_px, noisy_s, reference_s}


def thread_env(cpus: float | int | None) -> dict[str, str]:
    """The environment that caps the CPU OpenCL runtime at `cpus` threads (at least 1)."""
    if not cpus:
        return {}
    n = str(max(1, int(cpus)))
    return {v: n for v in THREAD_VARS}


def limit_threads(cpus: float | int | None) -> None:
    for k, v in thread_env(cpus).items():
        os.environ[k] = v


def gpu_device_spec(gpu_ids: Sequence, devices: Sequence) -> str | None:
    """The device spec (``P:D``) of the first GPU the scheduler gave this unit, among `devices`
    (`denoiser.device.list_devices()`), counting GPUs in their listed order: GPU id N is the N-th GPU
    device (per the scheduler's numbering of the node's GPUs, which Ray takes from the driver's order).
    None when no GPU was given; ValueError naming the id when there is no such OpenCL GPU."""
    if not gpu_ids:
        return None
    gpus = [d for d in devices if d.kind == "GPU"]
    gid = int(gpu_ids[0])
    if gid >= len(gpus):
        raise ValueError(f"gpu id {gid}: the node has {len(gpus)} OpenCL GPU devices")
    return gpus[gid].spec


class _Capture(logging.Handler):
    """The unit's log lines (INFO and up). The loggers it listens on stop propagating meanwhile; a
    record is handed on to the root's handlers only when its logger would have passed it before
    (`shown`: top logger name -> the level it had), so INFO lines the user did not ask for stay in the
    unit's log."""

    def __init__(self, lines: list[str], shown: dict[str, int]):
        super().__init__(logging.INFO)
        self.lines = lines
        self.shown = shown

    def emit(self, record):
        self.lines.append(f"{record.name}: {record.getMessage()}")
        lg = logging.getLogger(record.name)  # its own level, else the nearest one set below the top logger
        while lg.level == logging.NOTSET and lg.parent is not None and lg.name not in self.shown:
            lg = lg.parent
        level = self.shown[lg.name] if lg.name in self.shown else lg.level
        if record.levelno >= level:
            logging.getLogger().handle(record)


def _capture(lines: list[str]):
    """Send the svgf/denoiser log lines (INFO and up) into `lines` (see `_Capture`); returns the undo."""
    loggers = [logging.getLogger(n) for n in ("svgf", "denoiser")]
    old = [(lg, lg.level, lg.propagate) for lg in loggers]
    cap = _Capture(lines, {lg.name: lg.getEffectiveLevel() if lg.propagate else logging.CRITICAL + 1
                           for lg in loggers})
    for lg in loggers:
        lg.addHandler(cap)
        lg.propagate = False
        if lg.getEffectiveLevel() > logging.INFO:
            lg.setLevel(logging.INFO)

    def restore() -> None:
        for lg, lvl, prop in old:
            lg.removeHandler(cap)
            lg.setLevel(lvl)
            lg.propagate = prop

    return restore


def frames_spec(indices: Sequence[int]) -> str:
    """``1-5,8,10-12`` for the ascending `indices`: a --frames value that names exactly them."""
    runs: list[list[int]] = []
    for i in indices:
        if runs and i == runs[-1][1] + 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    return ",".join(f"{a}-{b}" if b > a else str(a) for a, b in runs)


def run_job_unit(unit: Unit, job: dict, settings=None, device: str | None = None, reference: bool = False,
                 cpus: float | int | None = None, gpu_ids: Sequence = (), preset: str = "realtime") -> UnitResult:
    """A unit of ``svgf denoise --cluster`` run by the command's own job (`svgf.jobs.denoise`): Blender
    multilayer input (every view layer, its own history), ``--output-mode layer|replace``, image
    outputs, previews. `job`: `plan_denoise`'s keyword arguments for the whole shot; the unit plans it
    again for its frames only, denoises the warm-up ones without writing them and writes the rest with
    the command's writer (the same bytes as ``svgf denoise``)."""
    import socket

    from denoiser.io.reader import reshade_block_for
    from svgf.jobs.denoise import make_denoiser_factory, plan_denoise, run_denoise

    limit_threads(cpus)
    res = UnitResult(unit.id, host=socket.gethostname(), pid=os.getpid())
    restore = _capture(res.log)
    t0 = time.perf_counter()
    try:
        res.log.append(f"unit {unit.id} on {res.host} pid {res.pid}: {len(unit.frames)} frames "
                       f"({unit.warmup} warm-up), cpus {cpus}, gpus {list(gpu_ids)}, the command's job ("
                       f"{job.get('output_mode') or 'default'} output)")
        if device is None and gpu_ids:
            from denoiser.device import list_devices

            device = gpu_device_spec(gpu_ids, list_devices())
        plan = plan_denoise(**{**job, "frames": frames_spec([f.index for f in unit.frames]), "force": True,
                               "reshade_block": reshade_block_for(settings)})
        make = make_denoiser_factory(settings, device=device, reference=reference, preset=preset)
        summ = run_denoise(plan, make, write_only={f.index for f in unit.frames if f.output is not None})
    finally:
        restore()
    res.frames, res.written = summ.frames, len(unit.written)
    res.setup_s, res.denoise_s, res.clamped = summ.setup_s, summ.denoise_s, summ.clamped
    res.wall_s = time.perf_counter() - t0
    res.log.append(f"done: {res.frames} denoised, {res.written} written in {res.wall_s:.3f} s "
                   f"(setup {res.setup_s:.3f} s, denoise {res.denoise_s:.3f} s)")
    return res


def run_unit(unit: Unit, settings=None, device: str | None = None, reference: bool = False,
             cpus: float | int | None = None, gpu_ids: Sequence = (), preset: str = "realtime") -> UnitResult:
    """Denoise `unit` here; a `UnitResult` with its log lines. Errors propagate (OSError for I/O:
    worth a retry; FrameFormatError / SequenceError for bad input: not). The outputs are placed in
    their source's data and display windows, as ``svgf denoise`` places rgb outputs."""
    import socket
    from pathlib import Path

    from denoiser.io.canonical import remove_part, write_image
    from denoiser.io.reader import read_aov_frame, read_frame, reshade_block_for
    from denoiser.io.writer import windows
    from denoiser.pipeline import read_aovs
    from svgf.jobs.denoise import make_denoiser_factory

    limit_threads(cpus)
    res = UnitResult(unit.id, host=socket.gethostname(), pid=os.getpid())
    lines = res.log
    restore = _capture(lines)
    t0 = time.perf_counter()
    lines.append(f"unit {unit.id} on {res.host} pid {res.pid}: {len(unit.frames)} frames "
                 f"({unit.warmup} warm-up), cpus {cpus}, gpus {list(gpu_ids)}, "
                 + ", ".join(f"{k}={os.environ.get(k)}" for k in THREAD_VARS))
    if device is None and gpu_ids:
        from denoiser.device import list_devices

        device = gpu_device_spec(gpu_ids, list_devices())
    log_key = f"unit-{unit.id}-{time.monotonic_ns()}"

    def read(k: int):
        f = unit.frames[k]
        if set(f.inputs) == {"frame"}:
            return read_frame(f.inputs["frame"], index=f.index, mapping=unit.mapping, log_key=log_key,
                              reshade_block=reshade_block_for(settings))
        return read_aov_frame(f.inputs, index=f.index, mapping=unit.mapping, log_key=log_key)

    def write(f, rgb, aov):
        src = f.inputs.get("color") or f.inputs.get("frame")
        win = windows(src) if src is not None and Path(src).suffix.lower() == ".exr" else None
        return write_image(f.output, rgb, aov, half=unit.half, compression=unit.compression, windows=win)

    den = None
    size = (0, 0)
    pending = None
    try:
        with ThreadPoolExecutor(1, thread_name_prefix="unit-read") as rd, \
                ThreadPoolExecutor(1, thread_name_prefix="unit-write") as wr:
            nxt = rd.submit(read, 0)
            for k, f in enumerate(unit.frames):
                fr = nxt.result()
                if k + 1 < len(unit.frames):
                    nxt = rd.submit(read, k + 1)
                if den is None:
                    t = time.perf_counter()
                    den = make_denoiser_factory(settings, device=device, reference=reference,
                                               preset=preset)(fr.width, fr.height)
                    res.setup_s = time.perf_counter() - t
                    dev = getattr(den, "device", None)
                    res.device = (f"{dev.describe()}, {dev.info.compute_units} compute units" if dev is not None
                                  else "numpy reference")
                    lines.append(f"device {res.device}; setup {res.setup_s:.3f} s")
                    size = (fr.width, fr.height)
                elif (fr.width, fr.height) != size:
                    from svgf.jobs.sequence import SequenceError, lead_path

                    raise SequenceError(f"{lead_path(f.inputs)}: resolution {fr.width}x{fr.height} differs from "
                                        f"the shot's {size[0]}x{size[1]}")
                t = time.perf_counter()
                rgb = den.denoise(fr)
                aov = read_aovs(den, unit.aovs)
                res.denoise_s += time.perf_counter() - t
                res.frames += 1
                if f.output is not None:
                    if pending is not None:
                        res.clamped += pending.result()
                    pending = wr.submit(write, f, rgb, aov)
                    res.written += 1
            if pending is not None:
                res.clamped += pending.result()
    finally:
        for out in unit.outputs:
            remove_part(out)
        restore()
    res.wall_s = time.perf_counter() - t0
    lines.append(f"done: {res.frames} denoised, {res.written} written in {res.wall_s:.3f} s "
                 f"(setup {res.setup_s:.3f} s, denoise {res.denoise_s:.3f} s)")
    return res


def run_render_unit(unit: RenderUnit, settings=None, device: str | None = None, reference: bool = False,
                    cpus: float | int | None = None, gpu_ids: Sequence = (), preset: str = "realtime") -> UnitResult:
    """Trace `unit`'s frames here (as ``svgf render`` does: same tracer, seeds and writer, so the same
    bytes) and write each noisy frame (and its reference) atomically. `settings`, `reference` and
    `preset` are the denoiser's and not used. Errors propagate (OSError: worth a retry)."""
    import socket

    from datasets_gen.build import mean_motion
    from denoiser.device import Device, list_devices
    from denoiser.io.canonical import RESHADE_BLOCK, remove_part, write_canonical
    from tracer import reference_seed, scenes
    from tracer.pathtracer import PathTracer

    limit_threads(cpus)
    res = UnitResult(unit.id, host=socket.gethostname(), pid=os.getpid())
    lines = res.log
    t0 = time.perf_counter()
    lines.append(f"render unit {unit.id} on {res.host} pid {res.pid}: {len(unit.frames)} frames of {unit.scene} "
                 f"at {unit.size[0]}x{unit.size[1]}, {unit.spp} spp"
                 + (f", reference {unit.reference_spp} spp" if unit.reference_spp else "")
                 + f", cpus {cpus}, gpus {list(gpu_ids)}, "
                 + ", ".join(f"{k}={os.environ.get(k)}" for k in THREAD_VARS))
    if device is None and gpu_ids:
        device = gpu_device_spec(gpu_ids, list_devices())
    try:
        dev = Device.select(device) if device else Device.default()
        sc = scenes.get(unit.scene)
        w, h = unit.size
        pt = PathTracer(sc, w, h, max_depth=unit.max_depth, seed=unit.seed, gbuffer=unit.gbuffer, device=dev)
        ref = (PathTracer(sc, w, h, max_depth=unit.max_depth, seed=reference_seed(unit.seed), gbuffer=unit.gbuffer,
                          device=dev)
               if unit.reference_spp else None)
        res.setup_s = time.perf_counter() - t0
        res.device = dev.describe()
        res.tracer = pt.describe()
        lines.append(f"{res.tracer} on {res.device}, {dev.info.compute_units} compute units; setup "
                     f"{res.setup_s:.3f} s")
        for k, f in enumerate(unit.frames):
            t = time.perf_counter()
            frame = pt.render(f.index, spp=unit.spp, reshade_block=RESHADE_BLOCK if unit.spp == 1 else 0)
            t1 = time.perf_counter()
            write_canonical(f.output, frame, half=unit.half)
            stat = {"mean_motion_px": mean_motion(frame), "noisy_s": round(t1 - t, 3)}
            if ref is not None:
                t2 = time.perf_counter()
                rf = ref.render(f.index, spp=unit.reference_spp)
                stat["reference_s"] = round(time.perf_counter() - t2, 3)
                write_canonical(unit.references[k], rf, half=unit.half)
            res.denoise_s += time.perf_counter() - t
            res.stats[f.index] = stat
            res.frames += 1
            res.written += 1
    finally:
        for out in unit.outputs:
            remove_part(out)
    res.wall_s = time.perf_counter() - t0
    lines.append(f"done: {res.written} frames traced in {res.wall_s:.3f} s (setup {res.setup_s:.3f} s)")
    return res


__all__ = ["UnitResult", "run_unit", "run_render_unit", "thread_env", "limit_threads", "gpu_device_spec", "THREAD_VARS"]
