"""Each pass's kernel interface, declared once: its buffers by name and its scalars as a struct.

A `ParamStruct` is a numpy structured dtype of int32/float32 fields (4-byte fields only, so the C
layout has no padding). `c_typedef()` generates the ``typedef struct {...} <Name>;`` that every
denoiser kernel source is built with (see `prelude`), and each kernel takes its buffers followed by
one ``const <Name> p`` by value. The host fills one record per launch by field name (`pack`:
a missing or unknown field is an error), so a scalar is never mirrored in a positional list.

A `KernelSpec` names the kernel, its file, the order of its buffer arguments and its struct;
tests check the order against the kernel's signature in the source.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

i32, f32 = np.int32, np.float32
_C_TYPES = {np.dtype(i32): "int", np.dtype(f32): "float"}


class ParamStruct:
    """One pass's scalar parameters: (field, numpy type, description) rows."""

    def __init__(self, name: str, fields: list[tuple[str, type, str]]):
        self.name = name
        self.docs = {f: doc for f, _, doc in fields}
        self.dtype = np.dtype([(f, t) for f, t, _ in fields])
        bad = [f for f, t, _ in fields if np.dtype(t) not in _C_TYPES]
        if bad:
            raise TypeError(f"{name}: fields {bad} must be int32 or float32")

    def c_typedef(self) -> str:
        rows = [f"    {_C_TYPES[self.dtype.fields[f][0]]} {f}; /* {self.docs[f]} */" for f in self.dtype.names]
        return "typedef struct {\n" + "\n".join(rows) + f"\n}} {self.name};\n"

    def pack(self, **values) -> np.ndarray:
        """One record (a 0-d structured array, passed to the kernel by value)."""
        names = set(self.dtype.names)
        missing, unknown = names - values.keys(), values.keys() - names
        if missing or unknown:
            raise TypeError(f"{self.name}: missing {sorted(missing)}, unknown {sorted(unknown)}")
        rec = np.zeros((), self.dtype)
        for k, v in values.items():
            rec[k] = v
        return rec


def _image(extra: list[tuple[str, type, str]]) -> list[tuple[str, type, str]]:
    return [("W", i32, "image width in pixels"), ("H", i32, "image height in pixels"), *extra]


ELEMENT_PARAMS = ParamStruct("ElementParams", [("n", i32, "pixels (W * H)")])
MODULATE_PARAMS = ParamStruct("ModulateParams", [
    ("n", i32, "pixels (W * H)"),
    ("has_albedo", i32, "0: no albedo; 1: by the albedo as given (3 half planes); 2: by stable_albedo of the "
                        "accumulated albedo (albedo.cl's 4 half planes)"),
    ("has_emission", i32, "remodulate: 1 = `out` holds the emission on entry, add it; 0: no emission"),
    ("albedo_eps", f32, "albedo floor (DenoiserSettings.albedo_epsilon)"),
    ("max_rel_std", f32, "relative albedo deviation of full demodulation (DenoiserSettings.albedo_max_rel_std)"),
    ("fade", f32, "width of the fade past it, in units of max_rel_std (DenoiserSettings.albedo_fade)"),
    ("min_luma", f32, "albedo luminance below which demodulation fades out (DenoiserSettings.albedo_min_luminance)"),
    ("W", i32, "remodulate: image width in pixels (to place each pixel on the energy grid)"),
    ("energy_block", i32, "remodulate: block size of the energy ratios to multiply by, 0: none "
                          "(DenoiserSettings.energy_block)"),
])
OUTLIER_PARAMS = ParamStruct("OutlierParams", _image([
    ("radius", i32, "window radius (DenoiserSettings.outlier_radius)"),
    ("k", f32, "clamp to mu +- k sigma (DenoiserSettings.outlier_k)"),
]))
TEMPORAL_PARAMS = ParamStruct("TemporalParams", _image([
    ("has_history", i32, "0 on the first frame and after a reset"),
    ("has_motion", i32, "0: zero motion, the motion buffer is not read"),
    ("has_ids", i32, "0: no object ids this frame or the last: the id test is skipped"),
    ("alpha", f32, "colour blend floor (DenoiserSettings.alpha)"),
    ("alpha_moments", f32, "moments blend floor (DenoiserSettings.alpha_moments)"),
    ("cap", f32, "history length cap (DenoiserSettings.history_cap)"),
    ("depth_tol", f32, "depth test: times the depth gradient (DenoiserSettings.reproj_depth_tolerance)"),
    ("depth_rel", f32, "depth test: times the depth (DenoiserSettings.reproj_depth_relative)"),
    ("normal_cos", f32, "normal test: least cosine (DenoiserSettings.reproj_normal_cos)"),
    ("min_weight", f32, "least bilinear weight before the 3x3 fallback (DenoiserSettings.reproj_min_weight)"),
    ("clamp_history", i32, "1: clamp the history to the current neighbourhood (DenoiserSettings.clamp_history)"),
    ("clamp_radius", i32, "its window radius (DenoiserSettings.clamp_radius)"),
    ("clamp_k", f32, "its mu +- k sigma box (DenoiserSettings.clamp_k)"),
    ("has_antilag", i32, "1: raise the blend by the temporal gradient's lambda (the antilag buffer)"),
    ("clamp_gated", i32, "1: clamp only as far as lambda (0 without the gradient) (DenoiserSettings.clamp_gated)"),
    ("block", i32, "the gradient's block size in pixels (DenoiserSettings.antilag_block)"),
    ("has_relight", i32, "1: scale the history by the gradient's ratio plane (DenoiserSettings.antilag_relight)"),
    ("history_sigma", f32, "the box's half-widths are at least this times the history's sigma, 0: no "
                           "(DenoiserSettings.clamp_history_sigma)"),
    ("history_min", f32, "from this interpolated history length on: DenoiserSettings.clamp_history_min - 0.5, "
                         "so that a bilinear mix of integer lengths does not hang on its rounding"),
]))
GRADIENT_PARAMS = ParamStruct("GradientParams", _image([
    ("has_motion", i32, "0: zero motion, the motion buffer is not read"),
    ("has_ids", i32, "0: no object ids this frame or the last: the id test is skipped"),
    ("depth_tol", f32, "depth test: times the depth gradient (DenoiserSettings.reproj_depth_tolerance)"),
    ("depth_rel", f32, "depth test: times the depth (DenoiserSettings.reproj_depth_relative)"),
    ("normal_cos", f32, "normal test: least cosine (DenoiserSettings.reproj_normal_cos)"),
    ("min_weight", f32, "least bilinear weight of a pixel's passing taps (DenoiserSettings.reproj_min_weight)"),
    ("block", i32, "block size in pixels (DenoiserSettings.antilag_block)"),
    ("min_history", f32, "least history length of a counted pixel (DenoiserSettings.variance_min_history)"),
    ("noise_k", f32, "change ignored up to this many standard errors (DenoiserSettings.antilag_noise_k)"),
    ("gain", f32, "lambda per unit of relative change (DenoiserSettings.antilag_gain)"),
    ("relight_strength", f32, "ratio = 1 + strength (C - H) / H, times the gate (antilag_relight_strength)"),
    ("relight_max", f32, "the ratio's limit (DenoiserSettings.antilag_relight_max)"),
    ("relight_adaptive", i32, "1: the strength is scaled by q / (q + r) (DenoiserSettings.antilag_relight_adaptive)"),
    ("has_state", i32, "1: the grad buffer's third plane holds last frame's change statistic (< 0: none)"),
    ("relight_memory", f32, "decay of the change statistic per frame (DenoiserSettings.antilag_relight_memory)"),
    ("has_reshade", i32, "1: plane 2 of the reshade buffer holds the re-shaded samples' lambda (reshade_gradient)"),
    ("reshade_gate", f32, "their lambda that opens the relighting gate fully, 0: none (antilag_reshade_gate)"),
]))
RESHADE_PARAMS = ParamStruct("ReshadeParams", [
    ("GW", i32, "blocks across (ceil(W / antilag_block))"),
    ("GH", i32, "blocks down (ceil(H / antilag_block))"),
    ("radius", i32, "blocks on each side summed per block (DenoiserSettings.antilag_reshade_radius)"),
    ("gain", f32, "lambda per unit of relative change (DenoiserSettings.antilag_gain)"),
])
ALBEDO_PARAMS = ParamStruct("AlbedoParams", _image([
    ("has_history", i32, "0 on the first frame and after a reset"),
    ("has_motion", i32, "0: zero motion, the motion buffer is not read"),
    ("has_ids", i32, "0: no object ids this frame or the last: the id test is skipped"),
    ("alpha", f32, "albedo blend floor (DenoiserSettings.alpha_albedo)"),
    ("depth_tol", f32, "depth test: times the depth gradient (DenoiserSettings.reproj_depth_tolerance)"),
    ("depth_rel", f32, "depth test: times the depth (DenoiserSettings.reproj_depth_relative)"),
    ("normal_cos", f32, "normal test: least cosine (DenoiserSettings.reproj_normal_cos)"),
    ("min_weight", f32, "least bilinear weight before the 3x3 fallback (DenoiserSettings.reproj_min_weight)"),
]))
VARIANCE_PARAMS = ParamStruct("VarianceParams", _image([
    ("min_history", f32, "frames of history below which the estimate is spatial (variance_min_history)"),
    ("radius", i32, "spatial window radius (DenoiserSettings.variance_radius)"),
    ("sigma_depth", f32, "DenoiserSettings.sigma_depth"),
    ("sigma_luminance_young", f32, "the spatial estimate's luminance stop (DenoiserSettings.sigma_luminance_young)"),
    ("eps_depth", f32, "DenoiserSettings.eps_depth"),
]))
ENERGY_PARAMS = ParamStruct("EnergyParams", _image([
    ("block", i32, "block size in pixels (DenoiserSettings.energy_block)"),
    ("min_history", f32, "least history length of a counted pixel (DenoiserSettings.variance_min_history)"),
    ("max_ratio", f32, "the ratio's limit (DenoiserSettings.energy_max)"),
    ("finish", i32, "0: write each block's luminance sum; 1: turn the stored sums into ratios"),
]))
ATROUS_PARAMS = ParamStruct("AtrousParams", _image([
    ("step", i32, "tap spacing of this iteration (1, 2, 4, ...)"),
    ("sigma_depth", f32, "DenoiserSettings.sigma_depth"),
    ("sigma_luminance", f32, "sigma_l where the history holds min_history frames (DenoiserSettings.sigma_luminance)"),
    ("sigma_luminance_young", f32, "sigma_l at younger histories (DenoiserSettings.sigma_luminance_young)"),
    ("min_history", f32, "history length from which the variance is temporal (variance_min_history)"),
    ("eps_depth", f32, "DenoiserSettings.eps_depth"),
    ("eps_luminance", f32, "DenoiserSettings.eps_luminance"),
]))


@dataclass(frozen=True)
class KernelSpec:
    """A kernel: its source file, its name, its buffer arguments in order, then its struct."""

    file: str
    name: str
    buffers: tuple[str, ...]
    params: ParamStruct


PACK = KernelSpec("pack.cl", "pack_half3", ("src", "dst"), ELEMENT_PARAMS)
PACK_HISTORY = KernelSpec("pack.cl", "pack_history", ("src", "dst"), ELEMENT_PARAMS)
PACK_IDS = KernelSpec("pack.cl", "pack_ids", ("src", "dst"), ELEMENT_PARAMS)
TO_HALF = KernelSpec("pack.cl", "to_half", ("src", "dst"), ELEMENT_PARAMS)
SUBTRACT_EMISSION = KernelSpec("demodulate.cl", "subtract_emission", ("color", "emission", "depth"),
                               MODULATE_PARAMS)
DEMODULATE = KernelSpec("demodulate.cl", "demodulate", ("color", "albedo", "depth", "illum"), MODULATE_PARAMS)
REMODULATE = KernelSpec("remodulate.cl", "remodulate", ("illum", "albedo", "depth", "energy", "out"),
                        MODULATE_PARAMS)
ENERGY = KernelSpec("energy.cl", "energy_blocks", ("illum", "depth", "moments", "blocks"), ENERGY_PARAMS)
OUTLIER = KernelSpec("outlier.cl", "outlier_removal", ("src", "depth", "dst"), OUTLIER_PARAMS)
TEMPORAL = KernelSpec("temporal.cl", "temporal_accumulate",
                        ("illum", "motion", "depth", "normal", "ids", "prev_depth", "prev_normal", "prev_ids",
                         "prev_color", "prev_moments", "antilag", "out_color", "moments"), TEMPORAL_PARAMS)
GRADIENT = KernelSpec("gradient.cl", "temporal_gradient",
                      ("illum", "motion", "depth", "normal", "ids", "prev_depth", "prev_normal", "prev_ids",
                       "prev_moments", "grad", "reshade"), GRADIENT_PARAMS)
RESHADE = KernelSpec("gradient.cl", "reshade_gradient", ("samples",), RESHADE_PARAMS)
ALBEDO = KernelSpec("albedo.cl", "albedo_accumulate",
                      ("albedo", "motion", "depth", "normal", "ids", "prev_depth", "prev_normal", "prev_ids",
                       "prev_albedo", "prev_moments"), ALBEDO_PARAMS)
VARIANCE = KernelSpec("variance.cl", "estimate_variance",
                        ("color", "moments", "depth", "normal", "out_color", "out_var"), VARIANCE_PARAMS)
ATROUS = KernelSpec("atrous.cl", "atrous",
                    ("color", "variance", "moments", "depth", "normal", "out_color", "out_var"), ATROUS_PARAMS)
KERNELS = (PACK, PACK_HISTORY, PACK_IDS, TO_HALF, ALBEDO, SUBTRACT_EMISSION, DEMODULATE, REMODULATE, OUTLIER,
           GRADIENT, RESHADE, TEMPORAL, VARIANCE, ATROUS, ENERGY)
"""The SVGF pipeline's kernels (built by every `Passes`)."""

STABILIZE_PARAMS = ParamStruct("StabilizeParams", _image([
    ("has_history", i32, "0 on the first frame and after a reset"),
    ("has_motion", i32, "0: zero motion, the motion buffer is not read"),
    ("has_ids", i32, "0: no object ids this frame or the last: the id test is skipped"),
    ("alpha", f32, "blend floor toward the current frame (StabilizerSettings.alpha)"),
    ("cap", f32, "history length cap (StabilizerSettings.history_cap)"),
    ("depth_tol", f32, "depth test: times the depth gradient (DenoiserSettings.reproj_depth_tolerance)"),
    ("depth_rel", f32, "depth test: times the depth (DenoiserSettings.reproj_depth_relative)"),
    ("normal_cos", f32, "normal test: least cosine (DenoiserSettings.reproj_normal_cos)"),
    ("min_weight", f32, "least bilinear weight of the passing taps (DenoiserSettings.reproj_min_weight)"),
    ("box_radius", i32, "clamp box window radius (StabilizerSettings.box_radius)"),
    ("box_k", f32, "clamp box mu +- k sigma (StabilizerSettings.box_k)"),
    ("gate_threshold", f32, "relative change the gate ignores (StabilizerSettings.gate_threshold)"),
    ("gate_gain", f32, "slope of the gate past it (StabilizerSettings.gate_gain)"),
    ("relight_block", i32, "block size of the relighting ratio, 0: off (StabilizerSettings.relight_block)"),
    ("relight_tolerance", f32, "relative change the ratio ignores (StabilizerSettings.relight_tolerance)"),
    ("relight_max", f32, "the ratio's limit (StabilizerSettings.relight_max)"),
]))
STABILIZE_REPROJECT = KernelSpec("stabilize.cl", "stabilize_reproject",
                                 ("prev_out", "prev_len", "motion", "depth", "normal", "ids", "prev_depth",
                                  "prev_normal", "prev_ids", "hist"), STABILIZE_PARAMS)
STABILIZE_RATIO = KernelSpec("stabilize.cl", "stabilize_ratio", ("cur", "hist", "ratio"), STABILIZE_PARAMS)
STABILIZE = KernelSpec("stabilize.cl", "stabilize", ("cur", "hist", "ratio", "depth", "out", "out_len"),
                       STABILIZE_PARAMS)
STABILIZER_KERNELS = (STABILIZE_REPROJECT, STABILIZE_RATIO, STABILIZE)
"""The quality preset's stabiliser (built by every `Stabilizer`)."""
ALL_KERNELS = (*KERNELS, *STABILIZER_KERNELS)


def prelude() -> str:
    """The typedefs of every struct: prepended to each denoiser kernel source at build time."""
    structs = dict.fromkeys(k.params for k in ALL_KERNELS)
    return "/* generated from denoiser/params.py */\n" + "\n".join(s.c_typedef() for s in structs)
