"""Thin wrappers, one per kernel file: bind buffers by name, fill the pass's parameter struct
(denoiser/params.py), enqueue. No logic beyond launch geometry.

Every image buffer is planar (one plane of W*H values per channel, row 0 at the top). The
vectorised kernels take VW = ``device.vector_width`` adjacent pixels per work-item.
"""

from __future__ import annotations

from denoiser import params
from denoiser.device import Device
from denoiser.errors import InvalidArgument
from denoiser.frame import MISS_DEPTH
from denoiser.settings import LUMINANCE_WEIGHTS, DenoiserSettings

WEIGHT_EXP2_MIN = -50.0
"""log2 of the floor of the edge-stopping exponential: exp(-wz - wl) is at least 2^-50. That is nothing
beside the centre tap's weight (>= 0.1), and it keeps w and w^2 out of the float denormal range, where
x86 arithmetic is ~100x slower (measured: 4x on the whole à-trous pass). Masked taps are still 0."""


HISTORY_UNORM = 65535.0
"""The colour history's 16-bit fractions: a channel c is kept as rint(c 2^-e HISTORY_UNORM), e the pixel's
shared exponent (pack.cl's pack_history)."""
HISTORY_EXP_MIN, HISTORY_EXP_MAX, HISTORY_EXP_BIAS = -100, 100, 128
"""The shared exponent's range (the largest channel between 2^-101 and 2^100: darker pixels lose bits,
none is that bright below the colour ceiling over the smallest albedo floor), and its bias in the byte."""


ID_HASH = 0x9E37
"""The odd multiplier of the object ids' high half when they are folded to 16 bits (pack.cl's pack_ids):
2^16 over the golden ratio, a multiplicative hash."""


def build_defines() -> dict[str, str]:
    """The ``-D`` constants every denoiser kernel is built with (no literals in kernels)."""
    r, g, b = LUMINANCE_WEIGHTS
    return {"MISS_DEPTH": f"{MISS_DEPTH:.1f}f", "LUM_R": f"{r!r}f", "LUM_G": f"{g!r}f", "LUM_B": f"{b!r}f",
            "WEIGHT_EXP2_MIN": f"{WEIGHT_EXP2_MIN:.1f}f", "HISTORY_UNORM": f"{HISTORY_UNORM:.1f}f",
            "HISTORY_EXP_MIN": str(HISTORY_EXP_MIN), "HISTORY_EXP_MAX": str(HISTORY_EXP_MAX),
            "HISTORY_EXP_BIAS": str(HISTORY_EXP_BIAS), "ID_HASH": f"{ID_HASH}u"}


class Passes:
    """The denoiser's kernels on one device. Programs come from the device's cache (built once per
    device); the ``cl.Kernel`` objects are this instance's own, so two Denoisers (e.g. two server
    sessions in two threads) never share argument state.

    Each wrapper names its buffers as the kernel's `KernelSpec` does (they are bound by name) and
    fills the kernel's parameter struct by field name."""

    def __init__(self, device: Device, width: int, height: int, settings: DenoiserSettings):
        cl = device.cl
        self.device, self.queue = device, device.queue
        self.W, self.H, self.n = width, height, width * height
        vw = device.vector_width
        self.grid_v = (-(-width // vw), height)  # vectorised kernels: VW adjacent pixels of a row
        self.grid_1d = (-(-self.n // vw),)  # elementwise kernels: VW consecutive pixels
        d = build_defines()
        # the normal weight's exponent is a build constant (its squaring loop unrolls): one program per value
        filt = {**d, "SIGMA_NORMAL": str(int(settings.sigma_normal)),
                "SIGMA_NORMAL_BITS": str(int(settings.sigma_normal).bit_length())}
        self.sigma_normal = int(settings.sigma_normal)
        # (pass name, event) of each launch when the device queue has profiling on (benchmarks)
        self.events: list | None = [] if device.profiling else None
        pre = params.prelude()
        self._kernels = {}
        for spec in params.KERNELS:
            k = cl.Kernel(device.program(spec.file, filt if spec in (params.VARIANCE, params.ATROUS) else d, pre),
                          spec.name)
            k.set_scalar_arg_dtypes([None] * (len(spec.buffers) + 1))  # buffers, then the struct by value
            self._kernels[spec.name] = k

    def _launch(self, spec: params.KernelSpec, grid, scope: dict, **values) -> None:
        """Run `spec`'s kernel: its buffers taken from `scope` by name (None: absent), then its struct."""
        args = [scope[b] for b in spec.buffers] + [spec.params.pack(**values)]
        ev = self.device.enqueue(self._kernels[spec.name], grid, *args)
        if self.events is not None:
            self.events.append((spec.name, ev))

    # -- step 0: upload helper ---------------------------------------------------------------------
    def pack_half3(self, src, dst):
        """Interleaved (H,W,3) float32 -> planar half."""
        self._launch(params.PACK, self.grid_1d, locals(), n=self.n)

    def pack_ids(self, src, dst):
        """uint32 object ids -> 16-bit: low half ^ (high half * ID_HASH), truncated (ids below 65536 unchanged)."""
        self._launch(params.PACK_IDS, self.grid_1d, locals(), n=self.n)

    def to_half(self, src, dst, count: int):
        """`count` float32 values -> half (nearest even; beyond half's range inf, NaN kept), same order."""
        vw = self.device.vector_width
        self._launch(params.TO_HALF, (-(-count // vw),), locals(), n=count)

    def pack_history(self, src, dst):
        """Planar float RGB (3 planes) -> the colour history (three 16-bit fraction planes, a byte exponent plane)."""
        self._launch(params.PACK_HISTORY, self.grid_1d, locals(), n=self.n)

    def albedo_accumulate(self, albedo, motion, depth, normal, ids, prev_depth, prev_normal, prev_ids, prev_albedo,
                          prev_moments, has_history: bool, s: DenoiserSettings):
        """The albedo's history, in place: `albedo` (4 half planes) holds this frame's albedo in planes 0-2
        and receives the accumulated R, G, B and its luminance's second moment (albedo.cl)."""
        self._launch(params.ALBEDO, self.grid_v, locals(), W=self.W, H=self.H, has_history=has_history,
                     has_motion=motion is not None, has_ids=ids is not None and prev_ids is not None,
                     alpha=s.alpha_albedo, depth_tol=s.reproj_depth_tolerance, depth_rel=s.reproj_depth_relative,
                     normal_cos=s.reproj_normal_cos, min_weight=s.reproj_min_weight)

    # -- steps 1 and 7 -----------------------------------------------------------------------------
    def subtract_emission(self, color, emission, depth, s: DenoiserSettings):
        """color -= emission on hits, clamped at 0, in place; both interleaved (H,W,3) float32."""
        self._launch(params.SUBTRACT_EMISSION, self.grid_1d, locals(), **self._modulation(None, False, False, s))

    def demodulate(self, color, albedo, depth, illum, s: DenoiserSettings, accumulated: bool = False):
        """Interleaved colour (its emission already subtracted) -> planar illumination. `albedo`: 3 half
        planes, or with `accumulated` albedo.cl's 4 (demodulate by their stable_albedo); None: none."""
        self._launch(params.DEMODULATE, self.grid_1d, locals(), **self._modulation(albedo, accumulated, False, s))

    def remodulate(self, illum, albedo, depth, out, s: DenoiserSettings, out_holds_emission: bool = False,
                   accumulated: bool = False, energy=None):
        """Planar illumination -> interleaved `out`; with `out_holds_emission`, `out` holds the (interleaved
        float32) emission on entry, which is added. `albedo`, `accumulated`: as for demodulate. `energy`: the
        ratios of `energy_blocks` (finish=1) on the energy_block grid, multiplied in first (None: none)."""
        self._launch(params.REMODULATE, self.grid_1d, locals(),
                     **self._modulation(albedo, accumulated, out_holds_emission, s, energy is not None))

    def _modulation(self, albedo, accumulated: bool, has_emission: bool, s: DenoiserSettings,
                    energy: bool = False) -> dict:
        return dict(n=self.n, has_albedo=0 if albedo is None else 2 if accumulated else 1,
                    has_emission=bool(has_emission), albedo_eps=s.albedo_epsilon, max_rel_std=s.albedo_max_rel_std,
                    fade=s.albedo_fade, min_luma=s.albedo_min_luminance, W=self.W,
                    energy_block=int(s.energy_block) if energy else 0)

    # -- step 6b ---------------------------------------------------------------------------------------
    def energy_grid(self, s: DenoiserSettings) -> tuple[int, int]:
        """(blocks across, blocks down) of the energy correction."""
        b = int(s.energy_block)
        return -(-self.W // b), -(-self.H // b)

    def energy_blocks(self, illum, depth, moments, blocks, s: DenoiserSettings, finish: bool):
        """Per energy_block^2 block (energy.cl) of the hits with at least variance_min_history frames (the
        history length plane of `moments`): finish False writes the luminance sum of planar `illum` into
        `blocks` (one float per block); finish True divides the stored sum by that of `illum`, limited to
        [1 / energy_max, energy_max] (1 where either sum is not positive), in place."""
        vw, b = self.device.vector_width, int(s.energy_block)
        grid = (-(-self.W // vw), -(-self.H // b)) if vw > 1 and vw % b == 0 else self.energy_grid(s)
        self._launch(params.ENERGY, grid, locals(), W=self.W, H=self.H, block=b,
                     min_history=s.variance_min_history, max_ratio=s.energy_max, finish=finish)

    # -- step 2 --------------------------------------------------------------------------------------
    def outlier_removal(self, src, depth, dst, s: DenoiserSettings):
        self._launch(params.OUTLIER, self.grid_v, locals(), W=self.W, H=self.H, radius=s.outlier_radius,
                     k=s.outlier_k)

    # -- steps 3-4 -----------------------------------------------------------------------------------
    def gradient_grid(self, s: DenoiserSettings) -> tuple[int, int]:
        """(blocks across, blocks down) of the temporal gradient."""
        b = int(s.antilag_block)
        return -(-self.W // b), -(-self.H // b)

    def temporal_gradient(self, illum, motion, depth, normal, ids, prev_depth, prev_normal, prev_ids, prev_moments,
                          grad, s: DenoiserSettings, has_state: bool = False, reshade=None):
        """lambda, the relighting ratio, then the adaptive gate's change statistic, per block (gradient.cl)
        into `grad` (3 x gradient_grid floats). has_state: its third plane holds the statistic of the last
        frame, on the same block grid (it is read, then updated). reshade: the buffer `reshade_gradient`
        filled (its third plane: the re-shaded samples' lambda), or None."""
        vw, b = self.device.vector_width, int(s.antilag_block)
        grid = (-(-self.W // vw), -(-self.H // b)) if vw > 1 and vw % b == 0 else self.gradient_grid(s)
        self._launch(params.GRADIENT, grid, locals(), W=self.W, H=self.H,
                     has_motion=motion is not None, has_ids=ids is not None and prev_ids is not None,
                     depth_tol=s.reproj_depth_tolerance, depth_rel=s.reproj_depth_relative,
                     normal_cos=s.reproj_normal_cos, min_weight=s.reproj_min_weight, block=s.antilag_block,
                     min_history=s.variance_min_history, noise_k=s.antilag_noise_k, gain=s.antilag_gain,
                     relight_strength=s.antilag_relight_strength, relight_max=s.antilag_relight_max,
                     relight_adaptive=s.antilag_relight_adaptive, has_state=has_state,
                     relight_memory=s.antilag_relight_memory, has_reshade=reshade is not None,
                     reshade_gate=s.antilag_reshade_gate)

    def reshade_gradient(self, samples, s: DenoiserSettings):
        """The re-shaded samples' lambda per block (gradient.cl's reshade_gradient), before temporal_gradient:
        `samples` holds 3 planes on the gradient grid, the two of `Reshade.luminances`, then lambda (written)."""
        gw, gh = self.gradient_grid(s)
        self._launch(params.RESHADE, (gw, gh), locals(), GW=gw, GH=gh, radius=s.antilag_reshade_radius,
                     gain=s.antilag_gain)

    def temporal_accumulate(self, illum, motion, depth, normal, ids, prev_depth, prev_normal, prev_ids,
                            prev_color, prev_moments, out_color, moments, has_history: bool,
                            s: DenoiserSettings, antilag=None):
        self._launch(params.TEMPORAL, self.grid_v, locals(), W=self.W, H=self.H, has_history=has_history,
                     has_motion=motion is not None, has_ids=ids is not None and prev_ids is not None,
                     alpha=s.alpha, alpha_moments=s.alpha_moments, cap=s.history_cap,
                     depth_tol=s.reproj_depth_tolerance, depth_rel=s.reproj_depth_relative,
                     normal_cos=s.reproj_normal_cos, min_weight=s.reproj_min_weight, clamp_history=s.clamp_history,
                     clamp_radius=s.clamp_radius, clamp_k=s.clamp_k, has_antilag=antilag is not None,
                     clamp_gated=s.clamp_gated, history_sigma=s.clamp_history_sigma,
                     history_min=s.clamp_history_min - 0.5, block=s.antilag_block,
                     has_relight=antilag is not None and s.antilag_relight)

    # -- step 5 --------------------------------------------------------------------------------------
    def _check_sigma_normal(self, s: DenoiserSettings):
        if int(s.sigma_normal) != self.sigma_normal:
            raise InvalidArgument(f"sigma_normal: these kernels were built for {self.sigma_normal}, got "
                                  f"{s.sigma_normal} (it is a build constant: make a new Passes/Denoiser)")

    def estimate_variance(self, color, moments, depth, normal, out_color, out_var, s: DenoiserSettings):
        self._check_sigma_normal(s)
        self._launch(params.VARIANCE, self.grid_v, locals(), W=self.W, H=self.H,
                     min_history=s.variance_min_history, radius=s.variance_radius, sigma_depth=s.sigma_depth,
                     sigma_luminance_young=s.sigma_luminance_young, eps_depth=s.eps_depth)

    # -- step 6 --------------------------------------------------------------------------------------
    def atrous(self, color, variance, moments, depth, normal, out_color, out_var, step: int, s: DenoiserSettings):
        """`moments`: the accumulated moments, read for their history lengths (which sigma_l a pixel gets)."""
        self._check_sigma_normal(s)
        self._launch(params.ATROUS, self.grid_v, locals(), W=self.W, H=self.H, step=step, sigma_depth=s.sigma_depth,
                     sigma_luminance=s.sigma_luminance, sigma_luminance_young=s.sigma_luminance_young,
                     min_history=s.variance_min_history, eps_depth=s.eps_depth, eps_luminance=s.eps_luminance)
