"""OpenCL device selection and the per-device program cache.

Selection is explicit and predictable:

1. ``spec`` argument, else the ``SVGF_DEVICE`` environment variable: either ``P:D`` (platform and
   device index as listed by ``svgf devices``) or a case-insensitive substring of
   ``"<platform name> <device name>"``;
2. else the first GPU;
3. else the best CPU platform: the highest PoCL version, then the most compute units. PoCL 3.1
   (Debian's) inlines its built-in library into every kernel; 3.0 (the pip wheel's) inlines none of
   it, and kernels/denoise/builtins.h writes the built-ins the kernels use per tap inline so that
   both run the same code (docs/design.md §6.2). 3.1 stays first: the fewer calls left, the better.

The chosen device is logged at INFO level and reported by :meth:`Device.describe`.

Failures of the OpenCL runtime (no platform, context or queue creation, a build, a launch) raise
:class:`~denoiser.errors.DeviceError`; a bad spec or setting raises
:class:`~denoiser.errors.InvalidArgument` (a ``ValueError``).
"""

from __future__ import annotations

import collections
import logging
import os
import re
import threading
from dataclasses import dataclass

import numpy as np

import kernels
from denoiser.errors import BuildError, DeviceError, InvalidArgument, device_errors

log = logging.getLogger("svgf.device")

BUILD_OPTIONS = ("-cl-mad-enable",)
"""Options every program is built with besides its include folder, VW and defines (docs/design.md §6.1)."""

DENOISE_BUILD_OPTIONS = ("-cl-no-signed-zeros",)
"""Added for the denoiser's kernels (kernels/denoise/): none of them tells -0 from +0, and it made à-trous
2-4% faster on both CPU PoCLs. Not for the tracer, where the sign of a zero ray-direction component picks
the side of a slab test."""

PROGRAM_CACHE_SIZE = 32
"""Built programs kept per device, least recently used evicted first. One denoiser configuration
uses 7 (the filter programs once per sigma_normal value, a build constant), the tracer 1; each costs
~1.5 s to build and ~15 MiB, so a client sweeping a build constant cannot grow a process without bound."""

LOCAL_SIZES: dict[str, dict[int, tuple[int, ...]]] = {
    "CPU": {1: (64,), 2: (32, 8)},
    "GPU": {1: (128,), 2: (16, 8)},
    "OTHER": {1: (64,), 2: (32, 8)},
}
"""Work-group shape of every kernel launch, by device kind and grid dimensions; SVGF_LOCAL_SIZE
(``64`` or ``8x8``; both may be given, ``64,8x8``) overrides it, capped at the device's maximum.

Launches never leave the local size to the runtime: PoCL's CPU device then picks the largest
work-group that divides the grid (up to 4096 work-items) and its work-group function crashed
(segfault, exit 139) in ``temporal_accumulate`` at 256x256, 512x512, 1024x1024, 4096x4096 on PoCL
3.0 and 3.1, and with 2048-item groups in the full pipeline at 1280x720. On CPUs a work-item is VW = 16
pixels, so 32x8 work-items are 512 pixels wide and 8 rows (720p: 270 groups for 2 threads; wide rows
measured 20-25% less CPU time than 2x32 in one run, and about the runtime's own choice); on GPUs 16x8
one-pixel work-items (128, a multiple of NVIDIA's 32 and AMD's 64 lanes). The global size is rounded up to a multiple of
the local size; every kernel returns early for work-items past the image."""

INSTALL_HINT = (
    "no OpenCL platform found. Install a CPU runtime with "
    "'pip install pyopencl pocl-binary-distribution' (the project's install command does this), "
    "or Debian's 'apt-get install pocl-opencl-icd', or a GPU vendor's OpenCL driver."
)


def _cl():
    try:
        import pyopencl as cl
    except ImportError as exc:  # pragma: no cover - pyopencl is a hard dependency
        raise DeviceError("pyopencl is not installed: " + INSTALL_HINT) from exc
    return cl


@dataclass(frozen=True)
class DeviceInfo:
    """One row of :func:`list_devices`."""

    platform_index: int
    device_index: int
    platform: str
    platform_version: str
    name: str
    version: str
    kind: str  # "GPU", "CPU" or "OTHER"
    compute_units: int
    global_mem_bytes: int

    @property
    def spec(self) -> str:
        return f"{self.platform_index}:{self.device_index}"


def _kind(cl, dev) -> str:
    if dev.type & cl.device_type.GPU:
        return "GPU"
    if dev.type & cl.device_type.CPU:
        return "CPU"
    return "OTHER"


def _platforms(cl):
    try:
        return cl.get_platforms()
    except cl.Error:  # "clGetPlatformIDs failed: PLATFORM_NOT_FOUND_KHR" and the like
        return []


def list_devices() -> list[DeviceInfo]:
    """Every OpenCL device on every platform, in ``P:D`` order."""
    cl = _cl()
    rows = []
    for pi, plat in enumerate(_platforms(cl)):
        try:
            devs = plat.get_devices()
        except cl.Error:
            devs = []
        with device_errors(f"listing the devices of OpenCL platform {pi}"):
            for di, dev in enumerate(devs):
                rows.append(DeviceInfo(pi, di, plat.name.strip(), plat.version.strip(), dev.name.strip(),
                                       dev.version.strip(), _kind(cl, dev), int(dev.max_compute_units),
                                       int(dev.global_mem_size)))
    return rows


def _pocl_version(platform_version: str) -> tuple[int, int]:
    m = re.search(r"PoCL\s+(\d+)\.(\d+)", platform_version)
    return (int(m.group(1)), int(m.group(2))) if m else (0, 0)


def choose(rows: list[DeviceInfo], spec: str | None) -> DeviceInfo:
    """Pick a device row following the module's rules (pure function: testable without OpenCL)."""
    if not rows:
        raise DeviceError(INSTALL_HINT)
    if spec:
        spec = spec.strip()
        m = re.fullmatch(r"(\d+):(\d+)", spec)
        if m:
            want = (int(m.group(1)), int(m.group(2)))
            for r in rows:
                if (r.platform_index, r.device_index) == want:
                    return r
        else:
            for r in rows:
                if spec.lower() in f"{r.platform} {r.name}".lower():
                    return r
        listing = "; ".join(f"{r.spec} {r.platform} / {r.name}" for r in rows)
        raise InvalidArgument(f"device spec {spec!r} (SVGF_DEVICE or --device) matches no device; have: {listing}")
    gpus = [r for r in rows if r.kind == "GPU"]
    if gpus:
        return gpus[0]
    cpus = [r for r in rows if r.kind == "CPU"] or rows
    return max(cpus, key=lambda r: (_pocl_version(r.platform_version), r.compute_units, -r.platform_index))


class Device:
    """An OpenCL context + in-order queue on one device, with a program cache.

    Programs are built once per (source name, build options) and reused by every pass and every
    :class:`~denoiser.Denoiser` that shares this ``Device``.
    """

    _default: Device | None = None
    _default_lock = threading.Lock()

    def __init__(self, info: DeviceInfo, profiling: bool = False, vector_width: int | None = None):
        cl = _cl()
        self.cl = cl
        self.info = info
        with device_errors(f"opening OpenCL device {info.spec} ({info.platform} / {info.name})"):
            plats = _platforms(cl)
            devs = plats[info.platform_index].get_devices() if info.platform_index < len(plats) else []
            if info.device_index >= len(devs):
                raise DeviceError(f"OpenCL device {info.spec} ({info.platform} / {info.name}) is gone: "
                                  f"see 'svgf devices' for the devices present now")
            self.device = devs[info.device_index]
            self.context = cl.Context([self.device])
            props = cl.command_queue_properties.PROFILING_ENABLE if profiling else 0
            self.queue = cl.CommandQueue(self.context, self.device, properties=props)
        self.profiling = profiling
        self._programs: collections.OrderedDict[tuple[str, tuple[str, ...], str], object] = collections.OrderedDict()
        self._lock = threading.Lock()
        # Pixels per work-item in the vectorised kernels: explicit float16 on CPUs (PoCL does not
        # vectorise the tap loops by itself), one pixel per work-item on GPUs. SVGF_VECTOR_WIDTH
        # (1, 4, 8 or 16) overrides it, e.g. to run the GPU code path on a CPU.
        vw = vector_width if vector_width is not None else os.environ.get("SVGF_VECTOR_WIDTH")
        if vw is None:
            vw = 16 if info.kind == "CPU" else 1
        if str(vw) not in ("1", "4", "8", "16"):
            raise InvalidArgument(f"vector width (SVGF_VECTOR_WIDTH): expected 1, 4, 8 or 16, got {vw!r}")
        self.vector_width = int(vw)
        with device_errors(f"querying OpenCL device {info.spec}"):
            max_items = int(self.device.max_work_group_size)
        self.local_sizes = _local_sizes(info.kind, os.environ.get("SVGF_LOCAL_SIZE"), max_items)
        log.info("OpenCL device %s: %s / %s (%s, %s, %d compute units, vector width %d)", info.spec,
                 info.platform, info.name, info.kind, info.version, info.compute_units, self.vector_width)

    @classmethod
    def select(cls, spec: str | None = None, profiling: bool = False, vector_width: int | None = None) -> Device:
        """A new Device from `spec`, else ``SVGF_DEVICE``, else GPU, else the best CPU platform.
        `profiling` enables OpenCL event timing (for benchmarks: per-pass times)."""
        spec = spec if spec is not None else os.environ.get("SVGF_DEVICE") or None
        return cls(choose(list_devices(), spec), profiling=profiling, vector_width=vector_width)

    @classmethod
    def resolve(cls, device: Device | str | None) -> Device:
        """`device` itself; a new Device for a spec string (as SVGF_DEVICE); the process default for None."""
        if device is None:
            return cls.default()
        if isinstance(device, Device):
            return device
        if isinstance(device, str):
            return cls.select(device)
        raise TypeError(f"device: expected a Device, a spec string or None, got {type(device).__name__}")

    @classmethod
    def default(cls) -> Device:
        """The process-wide device (created on first use with :meth:`select`)."""
        with cls._default_lock:
            if cls._default is None:
                cls._default = cls.select()
            return cls._default

    def describe(self) -> str:
        i = self.info
        return f"{i.spec} {i.platform} / {i.name} ({i.kind}, {i.version}, vector width {self.vector_width})"

    def program(self, name: str, defines: dict[str, object] | None = None, prelude: str = ""):
        """The built program of kernel file `name` with ``-D`` `defines`, cached per device; `prelude`
        (generated declarations, e.g. the parameter structs of denoiser/params.py) goes before the source."""
        folder = kernels.include_dir(name)
        opts = [f"-I{folder}", f"-DVW={self.vector_width}", *BUILD_OPTIONS,
                *(DENOISE_BUILD_OPTIONS if folder.name == "denoise" else ())]
        for k, v in sorted((defines or {}).items()):
            opts.append(f"-D{k}={v}")
        key = (name, tuple(opts), prelude)
        with self._lock:
            prog = self._programs.get(key)
            if prog is not None:
                self._programs.move_to_end(key)
                return prog
            prog = self._build(name, prelude + kernels.build_source(name), opts)
            self._programs[key] = prog
            while len(self._programs) > PROGRAM_CACHE_SIZE:  # kernels made from an evicted program keep it alive
                self._programs.popitem(last=False)
            return prog

    def _build(self, name: str, src: str, opts: list[str]):
        """Compile `src`; a failure is a `BuildError` naming the file and the device, with the log."""
        cl = self.cl
        prog = None
        try:
            prog = cl.Program(self.context, src)
            return prog.build(options=opts)
        except cl.Error as exc:
            build_log = ""
            if prog is not None:
                try:
                    build_log = str(prog.get_build_info(self.device, cl.program_build_info.LOG) or "").strip()
                except cl.Error:
                    pass
            raise BuildError(f"OpenCL build of {name} failed on {self.describe()}: {exc}", build_log) from exc

    def launch_shape(self, grid: tuple[int, ...]) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """(global, local) work sizes for a kernel over `grid` work-items (see :data:`LOCAL_SIZES`)."""
        local = self.local_sizes[len(grid)]
        return tuple(-(-max(int(g), 1) // l) * l for g, l in zip(grid, local, strict=True)), local

    def enqueue(self, kernel, grid: tuple[int, ...], *args):
        """Launch `kernel` over `grid` work-items with this device's explicit local size; returns the event.
        `args` set the kernel's arguments first (none: they were set with ``set_args``)."""
        glob, local = self.launch_shape(grid)
        try:
            if args:
                kernel.set_args(*args)
            return self.cl.enqueue_nd_range_kernel(self.queue, kernel, glob, local)
        except self.cl.Error as exc:
            raise DeviceError(f"launch of kernel {_kernel_name(kernel)} over {tuple(grid)} "
                              f"(global {glob}, local {local}) on {self.describe()}: {exc}") from exc

    def __repr__(self) -> str:
        return f"Device({self.describe()})"


def _local_sizes(kind: str, override: str | None, max_items: int) -> dict[int, tuple[int, ...]]:
    """The work-group shapes for a device of `kind`: :data:`LOCAL_SIZES`, then SVGF_LOCAL_SIZE."""
    sizes = dict(LOCAL_SIZES.get(kind, LOCAL_SIZES["OTHER"]))
    for part in (override or "").replace(" ", "").split(","):
        if not part:
            continue
        try:
            shape = tuple(int(v) for v in part.lower().split("x"))
        except ValueError:
            shape = ()
        if not 1 <= len(shape) <= 2 or min(shape) < 1:
            raise InvalidArgument(f"local size (SVGF_LOCAL_SIZE): expected e.g. 64 or 8x8, got {part!r}")
        sizes[len(shape)] = shape
    for dims, shape in sizes.items():  # a device with smaller work-groups: shrink the first axis
        while int(np.prod(shape)) > max_items and shape[0] > 1:
            shape = (shape[0] // 2, *shape[1:])
        while int(np.prod(shape)) > max_items:
            shape = (shape[0], *(max(1, v // 2) for v in shape[1:]))
        sizes[dims] = shape
    return sizes


def _kernel_name(kernel) -> str:
    try:
        return str(kernel.function_name)
    except Exception:  # the kernel object itself may be what is broken
        return "?"


class BufferPool:
    """Device buffers of one owner (a Denoiser, a Stabilizer), for ``memory_bytes()``."""

    def __init__(self, device: Device):
        self.device = device
        self.buffers: list = []

    def alloc(self, nbytes: int):
        """A new read-write buffer of `nbytes` (at least 4)."""
        cl = self.device.cl
        b = cl.Buffer(self.device.context, cl.mem_flags.READ_WRITE, size=max(int(nbytes), 4))
        self.buffers.append(b)
        return b

    def free(self, buf) -> None:
        """Release one of this pool's buffers (a buffer whose size no longer fits the settings)."""
        self.buffers = [b for b in self.buffers if b is not buf]
        buf.release()

    def nbytes(self) -> int:
        return int(sum(b.size for b in self.buffers))
