"""OpenCL device selection and the per-device program cache.

Selection is explicit and predictable:

1. ``spec`` argument, else the ``SVGF_DEVICE`` environment variable: either ``P:D`` (platform and
   device index as listed by ``svgf devices``) or a case-insensitive substring of
   ``"<platform name> <device name>"``;
2. else the first GPU;
3. else the best CPU platform: the highest PoCL version (Debian's PoCL 3.1 beats the pip wheel's
   3.0, measured ~2x on the same kernel), then the most compute units.

The chosen device is logged at INFO level and reported by :meth:`Device.describe`.
"""

from __future__ import annotations

import logging
import os
import re
import threading
from dataclasses import dataclass

import kernels

log = logging.getLogger("svgf.device")

INSTALL_HINT = (
    "no OpenCL platform found. Install a CPU runtime with "
    "'pip install pyopencl pocl-binary-distribution' (the project's install command does this), "
    "or Debian's 'apt-get install pocl-opencl-icd', or a GPU vendor's OpenCL driver."
)


def _cl():
    try:
        import pyopencl as cl
    except ImportError as exc:  # pragma: no cover - pyopencl is a hard dependency
        raise RuntimeError("pyopencl is not installed: " + INSTALL_HINT) from exc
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
        raise RuntimeError(INSTALL_HINT)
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
        raise ValueError(f"device spec {spec!r} (SVGF_DEVICE or --device) matches no device; have: {listing}")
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
        plat = _platforms(cl)[info.platform_index]
        self.device = plat.get_devices()[info.device_index]
        self.context = cl.Context([self.device])
        props = cl.command_queue_properties.PROFILING_ENABLE if profiling else 0
        self.queue = cl.CommandQueue(self.context, self.device, properties=props)
        self.profiling = profiling
        self._programs: dict[tuple[str, tuple[str, ...]], object] = {}
        self._lock = threading.Lock()
        # Pixels per work-item in the vectorised kernels: explicit float16 on CPUs (PoCL does not
        # vectorise the tap loops by itself), one pixel per work-item on GPUs. SVGF_VECTOR_WIDTH
        # (1, 4, 8 or 16) overrides it, e.g. to run the GPU code path on a CPU.
        vw = vector_width if vector_width is not None else os.environ.get("SVGF_VECTOR_WIDTH")
        if vw is None:
            vw = 16 if info.kind == "CPU" else 1
        if str(vw) not in ("1", "4", "8", "16"):
            raise ValueError(f"vector width (SVGF_VECTOR_WIDTH): expected 1, 4, 8 or 16, got {vw!r}")
        self.vector_width = int(vw)
        log.info("OpenCL device %s: %s / %s (%s, %s, %d compute units, vector width %d)", info.spec,
                 info.platform, info.name, info.kind, info.version, info.compute_units, self.vector_width)

    @classmethod
    def select(cls, spec: str | None = None, profiling: bool = False, vector_width: int | None = None) -> Device:
        """A new Device from `spec`, else ``SVGF_DEVICE``, else GPU, else the best CPU platform.
        `profiling` enables OpenCL event timing (for benchmarks: per-pass times)."""
        spec = spec if spec is not None else os.environ.get("SVGF_DEVICE") or None
        return cls(choose(list_devices(), spec), profiling=profiling, vector_width=vector_width)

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

    def program(self, name: str, defines: dict[str, object] | None = None):
        """The built program of kernel file `name` with ``-D`` `defines`, cached per device."""
        opts = [f"-I{kernels.include_dir()}", f"-DVW={self.vector_width}", "-cl-mad-enable"]
        for k, v in sorted((defines or {}).items()):
            opts.append(f"-D{k}={v}")
        key = (name, tuple(opts))
        with self._lock:
            prog = self._programs.get(key)
            if prog is None:
                src = kernels.source(name)
                try:
                    prog = self.cl.Program(self.context, src).build(options=opts)
                except self.cl.RuntimeError as exc:
                    raise RuntimeError(f"OpenCL build of {name} failed on {self.describe()}: {exc}") from exc
                self._programs[key] = prog
            return prog

    def __repr__(self) -> str:
        return f"Device({self.describe()})"
