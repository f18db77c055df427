"""Thin wrappers, one per kernel file: set arguments and enqueue. No logic beyond launch geometry.

Every image buffer is planar (one plane of W*H values per channel, row 0 at the top). The
vectorised kernels take VW = ``device.vector_width`` adjacent pixels per work-item.
"""

from __future__ import annotations

import numpy as np

from denoiser.device import Device
from denoiser.frame import MISS_DEPTH
from denoiser.settings import LUMINANCE_WEIGHTS, DenoiserSettings

i32, f32 = np.int32, np.float32


WEIGHT_EXP2_MIN = -50.0
"""log2 of the floor of the edge-stopping exponential: exp(-wz - wl) is at least 2^-50. That is nothing
beside the centre tap's weight (>= 0.1), and it keeps w and w^2 out of the float denormal range, where
x86 arithmetic is ~100x slower (measured: 4x on the whole à-trous pass). Masked taps are still 0."""


def build_defines() -> dict[str, str]:
    """The ``-D`` constants every denoiser kernel is built with (no literals in kernels)."""
    r, g, b = LUMINANCE_WEIGHTS
    return {"MISS_DEPTH": f"{MISS_DEPTH:.1f}f", "LUM_R": f"{r!r}f", "LUM_G": f"{g!r}f", "LUM_B": f"{b!r}f",
            "WEIGHT_EXP2_MIN": f"{WEIGHT_EXP2_MIN:.1f}f"}


class Passes:
    """The denoiser's kernels on one device. Programs come from the device's cache (built once per
    device); the ``cl.Kernel`` objects are this instance's own, so two Denoisers (e.g. two server
    sessions in two threads) never share argument state."""

    def __init__(self, device: Device, width: int, height: int, settings: DenoiserSettings):
        cl = device.cl
        self.device, self.queue = device, device.queue
        self.W, self.H, self.n = width, height, width * height
        vw = device.vector_width
        self.grid_v = (-(-width // vw), height)  # vectorised kernels
        self.grid_2d = (width, height)
        self.grid_1d = (-(-self.n // vw),)  # elementwise kernels: VW pixels per work-item
        d = build_defines()
        # the normal weight's exponent is a build constant (its squaring loop unrolls): one program per value
        filt = {**d, "SIGMA_NORMAL": str(int(settings.sigma_normal))}
        # (pass name, event) of each launch when the device queue has profiling on (benchmarks)
        self.events: list | None = [] if device.profiling else None

        def kernel(file, name, dtypes, defines=d):
            k = cl.Kernel(device.program(file, defines), name)
            k.set_scalar_arg_dtypes(dtypes)
            return k

        B = None  # buffer argument
        self._pack = kernel("pack.cl", "pack_half3", [B, B, i32])
        self._demod = kernel("demodulate.cl", "demodulate", [B] * 5 + [i32, i32, f32, i32])
        self._remod = kernel("remodulate.cl", "remodulate", [B] * 5 + [i32, i32, f32, i32])
        self._outlier = kernel("outlier.cl", "outlier_removal", [B] * 3 + [i32, i32, i32, f32])
        self._temporal = kernel("temporal.cl", "temporal_accumulate",
                                [B] * 12 + [i32] * 5 + [f32] * 7 + [i32, i32, f32])
        self._variance = kernel("variance.cl", "estimate_variance",
                                [B] * 6 + [i32, i32, f32, i32, f32, f32, f32], filt)
        self._atrous = kernel("atrous.cl", "atrous", [B] * 6 + [i32] * 3 + [f32] * 4, filt)
        self.sigma_normal = int(settings.sigma_normal)

    def _run(self, k, grid, *args):
        ev = self.device.enqueue(k, grid, *args)
        if self.events is not None:
            self.events.append((k.function_name, ev))

    # -- step 0: upload helper ---------------------------------------------------------------------
    def pack_half3(self, src, dst):
        """Interleaved (H,W,3) float32 -> planar half."""
        self._run(self._pack, self.grid_1d, src, dst, self.n)

    # -- steps 1 and 7 -----------------------------------------------------------------------------
    def demodulate(self, color, albedo, emission, depth, illum, s: DenoiserSettings):
        self._run(self._demod, self.grid_1d, color, albedo, emission, depth, illum, int(albedo is not None),
                  int(emission is not None), s.albedo_epsilon, self.n)

    def remodulate(self, illum, albedo, emission, depth, out, s: DenoiserSettings):
        self._run(self._remod, self.grid_1d, illum, albedo, emission, depth, out, int(albedo is not None),
                  int(emission is not None), s.albedo_epsilon, self.n)

    # -- step 2 --------------------------------------------------------------------------------------
    def outlier_removal(self, src, depth, dst, s: DenoiserSettings):
        self._run(self._outlier, self.grid_v, src, depth, dst, self.W, self.H, s.outlier_radius, s.outlier_k)

    # -- steps 3-4 -----------------------------------------------------------------------------------
    def temporal_accumulate(self, illum, motion, depth, normal, ids, prev_depth, prev_normal, prev_ids,
                            prev_color, prev_moments, out_color, moments, has_history: bool,
                            s: DenoiserSettings):
        self._run(self._temporal, self.grid_v, illum, motion, depth, normal, ids, prev_depth, prev_normal,
                  prev_ids, prev_color, prev_moments, out_color, moments, self.W, self.H, int(has_history),
                  int(motion is not None), int(ids is not None and prev_ids is not None), s.alpha,
                  s.alpha_moments, float(s.history_cap), s.reproj_depth_tolerance, s.reproj_depth_relative,
                  s.reproj_normal_cos, s.reproj_min_weight, int(s.clamp_history), s.clamp_radius, s.clamp_k)

    # -- step 5 --------------------------------------------------------------------------------------
    def _check_sigma_normal(self, s: DenoiserSettings):
        if int(s.sigma_normal) != self.sigma_normal:
            raise ValueError(f"sigma_normal: these kernels were built for {self.sigma_normal}, got {s.sigma_normal} "
                             "(it is a build constant: make a new Passes/Denoiser)")

    def estimate_variance(self, color, moments, depth, normal, out_color, out_var, s: DenoiserSettings):
        self._check_sigma_normal(s)
        self._run(self._variance, self.grid_v, color, moments, depth, normal, out_color, out_var, self.W, self.H,
                  float(s.variance_min_history), s.variance_radius, s.sigma_depth, s.sigma_luminance, s.eps_depth)

    # -- step 6 --------------------------------------------------------------------------------------
    def atrous(self, color, var, depth, normal, out_color, out_var, step: int, s: DenoiserSettings):
        self._check_sigma_normal(s)
        self._run(self._atrous, self.grid_v, color, var, depth, normal, out_color, out_var, self.W, self.H,
                  step, s.sigma_depth, s.sigma_luminance, s.eps_depth, s.eps_luminance)
