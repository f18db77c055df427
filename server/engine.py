"""`Engine`: the one OpenCL `Device` of the service and the way sessions get a `Denoiser`.

Created once in the app's lifespan; every session's `Denoiser` shares its context, queue and
program cache, so kernels compile once (at warm-up) and per-session cost is buffers only.
"""

from __future__ import annotations

import logging

import numpy as np

from denoiser.errors import DeviceError, is_device_failure
from denoiser.frame import Frame, GBuffer
from denoiser.settings import DenoiserSettings

log = logging.getLogger("svgf.server")


class WorkerLost(RuntimeError):
    """The process that runs this device's OpenCL work died (a native crash) or was killed after a
    kernel ran past its deadline. Every session on it lost its history; the worker restarts, so the
    request may be retried (the front end answers 503 with Retry-After and says the history was reset).

    `history_kept`: the session survives (a session actor on a cluster that Ray restarts, whose
    history the front end rebuilds by replaying frames, see `server.cluster`): 503 with Retry-After,
    but the session keeps its denoiser and no ``X-History-Reset`` is sent."""

    def __init__(self, message: str, retry_after_s: float = 1.0, history_kept: bool = False):
        super().__init__(message)
        self.retry_after_s = retry_after_s
        self.history_kept = history_kept


class RemoteDeviceError(DeviceError):
    """An OpenCL error raised in the worker process (``server.worker``), carried to the front end."""


def is_device_error(exc: BaseException) -> bool:
    """True for OpenCL failures, here (the library's `DeviceError`, or a pyopencl error it let through)
    or in the worker process (`RemoteDeviceError`, itself a `DeviceError`)."""
    return is_device_failure(exc)


def dummy_frame(width: int, height: int) -> Frame:
    """A small flat frame for warm-up (compiles every kernel the settings use)."""
    z = np.full((height, width), 2.0, np.float32)
    n = np.zeros((height, width, 3), np.float32)
    n[..., 2] = 1.0
    c = np.full((height, width, 3), 0.5, np.float32)
    return Frame(c, GBuffer(normal=n, depth=z, albedo=np.full_like(c, 0.8)))


class Engine:
    """Owns the device; `denoiser(w, h, settings)` makes a Denoiser on it."""

    def __init__(self, device):
        self.device = device

    @classmethod
    def open(cls, spec: str | None) -> Engine:
        from denoiser.device import Device

        return cls(Device.select(spec))

    def describe(self) -> str:
        return self.device.describe()

    def denoiser(self, width: int, height: int, settings: DenoiserSettings, preset: str = "realtime"):
        """A denoiser of `preset` (realtime: `Denoiser`; quality: OIDN + the stabiliser) on the device."""
        from denoiser.stabilize import make_denoiser

        return make_denoiser(width, height, preset, settings, self.device)

    def warm_up(self, settings: DenoiserSettings) -> None:
        """Build the programs for `settings` and its spatial-only twin (used by /v1/denoise)."""
        for s in (settings, settings.replace(temporal=False)):
            den = self.denoiser(16, 16, s)
            den.denoise(dummy_frame(16, 16))
            den.denoise(dummy_frame(16, 16), half=True)  # (half answers convert on the device: to_half)
        log.info("kernels compiled on %s", self.describe())
