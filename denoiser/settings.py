"""`DenoiserSettings`: every constant the kernels use, with its default and its range.

Each field is documented as ``[lo; hi]`` (NRD style). The kernels receive these as arguments or
``-D`` build options; no tuning constant lives in a kernel.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields

from denoiser.errors import InvalidArgument

LUMINANCE_WEIGHTS = (0.2126, 0.7152, 0.0722)
"""Rec. 709 luminance of linear RGB, used for moments, outlier removal and edge-stopping."""


def _f(default, lo, hi, doc):
    return field(default=default, metadata={"range": (lo, hi), "doc": doc})


def validate_fields(obj) -> None:
    """Check every field of the frozen settings dataclass `obj` against its type and ``[lo; hi]``
    range (InvalidArgument naming the field) and store ints as int, numbers as float."""
    for f in fields(obj):
        v = getattr(obj, f.name)
        if f.type in ("bool", bool):
            if not isinstance(v, bool):
                raise InvalidArgument(f"{f.name}: expected a bool, got {v!r}")
            continue
        if "choices" in f.metadata:
            if v not in f.metadata["choices"]:
                raise InvalidArgument(f"{f.name}: {v!r} is not one of {', '.join(f.metadata['choices'])}")
            continue
        lo, hi = f.metadata["range"]
        want_int = f.type in ("int", int)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (want_int and not float(v).is_integer()):
            kind = "an int" if want_int else "a number"
            raise InvalidArgument(f"{f.name}: expected {kind} in [{lo}; {hi}], got {v!r}")
        if not (lo <= v <= hi):
            raise InvalidArgument(f"{f.name}: {v!r} is outside its range [{lo}; {hi}]")
        object.__setattr__(obj, f.name, int(v) if want_int else float(v))


@dataclass(frozen=True)
class DenoiserSettings:
    # --- modes -----------------------------------------------------------------------------------
    temporal: bool = field(default=True, metadata={"doc": "Reuse history (back projection + accumulation). "
                                                          "False = spatial only (a per-frame à-trous)."})
    spatial: bool = field(default=True, metadata={"doc": "Run the à-trous wavelet filter. False = temporal "
                                                         "accumulation only."})
    demodulate: bool = field(default=True, metadata={"doc": "Divide out albedo before filtering and multiply it "
                                                            "back after (needs an albedo buffer)."})
    outlier_removal: bool = field(default=True, metadata={"doc": "Clamp fireflies before they enter history."})
    albedo_accumulate: bool = field(default=True, metadata={"doc": "Accumulate the albedo over time and "
                                   "demodulate only where it is stable (kernels/denoise/albedo.cl): a 1-spp "
                                   "albedo that followed a mirror or a jittered edge is not divided by."})
    antilag: bool = field(default=True, metadata={"doc": "Temporal gradient (kernels/denoise/gradient.cl): where "
                          "a block's mean changed by more than noise explains, raise the blend factor and shorten "
                          "the history (a moving light, a sweeping shadow converge in a frame or two)."})
    clamp_history: bool = field(default=True, metadata={"doc": "Clamp reprojected colour history to the current "
                                                               "frame's YCoCg neighbourhood (mu +- k sigma)."})

    # --- temporal accumulation -------------------------------------------------------------------
    alpha: float = _f(0.2, 0.01, 1.0, "Colour blend factor: new = lerp(history, current, max(alpha, 1/(n+1))).")
    alpha_moments: float = _f(0.2, 0.01, 1.0, "Blend factor of the luminance moments.")
    history_cap: int = _f(32, 1, 255, "Largest history length n (frames).")

    # --- back projection -------------------------------------------------------------------------
    reproj_depth_tolerance: float = _f(4.0, 0.0, 1000.0, "A history tap passes the depth test when "
                                       "|z_prev - z| <= t * (|dz/dx| + |dz/dy|) + r * z: this is t.")
    reproj_depth_relative: float = _f(0.03, 0.0, 1.0, "The r of the depth test: tolerated relative depth change "
                                      "between frames (camera or object motion along the view axis).")
    reproj_normal_cos: float = _f(0.5, -1.0, 1.0, "A history tap passes the normal test when dot(n, n_prev) >= "
                                  "this (0.5: 60 degrees). A 1-sample G-buffer's normal on thin or curved geometry "
                                  "(Blender's, jittered) turns by more than 25 degrees between frames where the "
                                  "surface does not change, and 0.9 threw that history away: pan-thin 29.83 vs 29.59 "
                                  "dB (quality preset 31.62 vs 31.52), 3% less flicker; mirrors -0.02 dB, the other "
                                  "four unchanged; 0.0 gained pan-thin 0.07 dB more and cost room 0.03.")
    reproj_min_weight: float = _f(0.01, 0.0, 1.0, "Bilinear weight sum of the passing taps below which the 2x2 "
                                  "footprint counts as failed (then the 3x3 fallback is tried).")

    # --- temporal gradient (anti-lag) ---------------------------------------------------------------
    antilag_block: int = _f(4, 2, 16, "Block size (pixels per side) of the temporal gradient: its means of this "
                            "frame's and the reprojected history's luminance are compared per block.")
    antilag_noise_k: float = _f(2.0, 0.0, 100.0, "A block's change is ignored up to this many standard errors of "
                                "its current mean (what 1-spp noise alone would give). Lower scores better under "
                                "a moving light (1: blender-small's light-sweep +0.34 dB, the other five scenes "
                                "within 0.02) but lets noise through on a still scene: at 1 its RMSE is 1.20x "
                                "the gradient-off one (tests/test_antilag.py allows 1.15x), at 1.5-1.75 its "
                                "brightness moves 5.1-6.0% (allowed 5%). Lowering it only where the relighting "
                                "gate is open (k scaled by the gate or its square) still moved that brightness "
                                "5.1-5.4%.")
    antilag_gain: float = _f(1.0, 0.0, 100.0, "lambda = clamp(gain * excess / max(C, H), 0, 1): the blend factor "
                             "goes toward 1 by lambda, the history length shrinks by (1 - lambda).")
    antilag_relight: bool = field(default=True, metadata={"doc": "Relight the history by the temporal gradient "
                                  "(kernels/denoise/gradient.cl): each block's reprojected history (colour and "
                                  "first moment; the second by the square) is scaled by 1 + s (C - H) / H, "
                                  "bilinear between block centres, before the clamp and the blend, so the block "
                                  "means follow a moving light faster than the per-pixel blend. s = "
                                  "antilag_relight_strength, times the adaptive gate below when "
                                  "antilag_relight_adaptive is on. Needs antilag."})
    antilag_relight_strength: float = _f(0.75, 0.0, 1.0, "The largest strength s of the relighting: 1 would "
                                         "move a block's history mean all the way to this frame's (with the "
                                         "adaptive gate fully open). Linear in this frame's mean, so no drift on "
                                         "a still scene: a noise threshold instead made the skewed 1-spp block "
                                         "means drift up to 20% too bright. 1: light-sweep +0.3 dB, fence +0.1, "
                                         "but a still synthetic scene's brightness moves up to 6.8% in a frame "
                                         "(0.75: 4.2%); 0.5: light-sweep -0.5 dB, fence -0.2.")
    antilag_relight_adaptive: bool = field(default=True, metadata={"doc": "Scale the relighting strength per "
                                           "block by q / (q + r), a Kalman-style gain: r = the block mean's "
                                           "noise variance (the standard error squared), q = max(e - r, 0), e = "
                                           "a running mean of past squared block changes (C - H)^2 over the "
                                           "earlier frames only, so the gate does not depend on this frame's "
                                           "noise (no drift). Where the lighting keeps changing, e >> r and the "
                                           "block follows at once; on a still scene e ~ r and the history keeps "
                                           "its length. Off (with strength 0.5, as it first shipped): light-sweep "
                                           "31.15 vs 31.13 dB on, fence 29.80 vs 29.59, but temporal error up to "
                                           "9% higher and a still synthetic 1-spp scene's RMSE 1.47x the "
                                           "gradient's without relighting, against 1.05x with the gate."})
    antilag_relight_memory: float = _f(0.7, 0.0, 0.99, "Per-frame decay of the adaptive gate's running mean e "
                                       "of squared block changes: e = m e + (1 - m) (C - H)^2 after it is used. "
                                       "0.5 (at strength 1, numpy twin): light-sweep +0.04 dB, still-scene RMSE "
                                       "1.18x instead of 1.09x; 0.85: light-sweep -0.2 dB, fence -0.15.")
    antilag_relight_max: float = _f(4.0, 1.0, 1000.0, "The ratio is limited to [1 / max, max] (a dark block's "
                                    "history against one lucky 1-spp path).")
    antilag_reshade: bool = field(default=True, metadata={"doc": "Where a frame carries the renderer's re-shaded "
                                  "samples (Frame.reshade: one sample per antilag_block^2 block traced again "
                                  "through the previous frame's scene with the same random numbers, as "
                                  "tracer.PathTracer.render(reshade_block=...) makes them), raise each block's "
                                  "lambda to theirs (kernels/denoise/gradient.cl's reshade_gradient, A-SVGF's "
                                  "true gradients: a change the block means' noise test misses is seen) and "
                                  "open the relighting gate by it (antilag_reshade_gate). bench-quick, lambda "
                                  "alone: fence +0.30 dB, cornell-moving +0.03, room 0; with the gate: fence "
                                  "+0.57, cornell-moving 0. The relighting ratio stays the block means' (from "
                                  "the samples it cost up to 0.8 dB). Needs antilag."})
    antilag_reshade_gate: float = _f(0.05, 0.0, 1.0, "Re-shaded gradients also open the relighting gate "
                                     "(antilag_relight_adaptive): to at least min(lambda_s / g, 1), lambda_s the "
                                     "samples' lambda, g this (0: they leave the gate alone). A change the samples "
                                     "see is no noise, so the history is relit at once instead of after the gate's "
                                     "memory has learned it. bench-quick against 0: fence 30.49 vs 30.22 dB, "
                                     "cornell-moving 33.89 vs 33.92 with 3% more flicker, room unchanged; 0.1: "
                                     "fence 30.44; 0.2: fence 30.38, cornell-moving 33.90.")
    antilag_reshade_radius: int = _f(1, 0, 4, "Re-shaded gradients: each block's lambda sums the samples of the "
                                     "(2 r + 1)^2 blocks around it (one sample per block is too few). 0: "
                                     "cornell-moving -0.05 dB, fence -0.01; 2: cornell-moving +0.02, fence -0.02.")

    # --- outlier removal and history clamping ---------------------------------------------------
    outlier_radius: int = _f(3, 1, 3, "Window radius of outlier removal: 1 = 3x3, 3 = 7x7 (centre excluded).")
    outlier_k: float = _f(20.0, 0.0, 100.0, "Luminance is clamped to mu +- k sigma of the window. 1-spp noise is so "
                          "skewed that a small k clips the ordinary tail (k = 3 on 3x3 darkened a synthetic test "
                          "scene by 32%): this only catches fireflies.")
    clamp_radius: int = _f(1, 1, 3, "Window radius of history clamping (1 = 3x3).")
    clamp_gated: bool = field(default=False, metadata={"doc": "Clamp the history only as far as the temporal "
                              "gradient's lambda says the signal changed (no clamp without it): the 3x3 box of a "
                              "1-spp frame is darker than its mean, so an always-on clamp darkens static scenes."})
    clamp_k: float = _f(0.75, 0.0, 100.0, "History is clamped to mu +- k sigma of the current window (YCoCg). "
                        "0.75 rather than 1.5, together with clamp_history_sigma: a tighter box follows a moving "
                        "shadow and a thin object's edge sooner, and the history's own sigma keeps it from "
                        "darkening still pixels (both together, against 1.5 alone, on bench-quick and blender-small: "
                        "light-sweep +1.05 dB, mirrors +0.44, pan-thin +0.40, cornell-moving +0.11, room +0.01, "
                        "fence -0.02; 0.75 alone lost 0.1-0.3 dB on the tracer's three scenes).")
    clamp_history_sigma: float = _f(0.5, 0.0, 100.0, "Each of the clamp box's half-widths (Y, Co, Cg) is at least "
                                    "this times the reprojected history's own standard deviation, sqrt(m2 - m1^2) of "
                                    "its luminance moments (the spread of the single samples it accumulated), where "
                                    "that history holds at least clamp_history_min frames; 0 = the window's spread "
                                    "only. A 1-spp window of mostly dark samples has a small spread and pulls a "
                                    "correct history down; the history's spread does not shrink with it. 0.35-1.0 "
                                    "measured within 0.1 dB of 0.5 on five scenes (light-sweep: 0.5 best); widening "
                                    "the luma alone gave cornell-moving 0.12 dB less.")
    clamp_history_min: int = _f(4, 1, 255, "History length (frames) from which clamp_history_sigma applies (an "
                                "interpolated length from this - 0.5 on): a younger history's moments are too few "
                                "samples to give a spread (2: fence -0.11 dB; 8: cornell-moving and room -0.1, their "
                                "histories seldom get that long).")

    # --- variance -------------------------------------------------------------------------------
    variance_min_history: int = _f(2, 1, 255, "Below this history length the variance is estimated spatially "
                                   "(bilateral) instead of from the temporal moments, and boosted by "
                                   "variance_min_history / n. The temporal gradient and the energy correction count "
                                   "only pixels with at least this many frames. 2 rather than SVGF's 4: under changing "
                                   "light the gradient keeps histories short, and 4 left those pixels to a 4x-boosted "
                                   "spatial estimate and out of the block statistics (with variance_radius 2: "
                                   "light-sweep +0.32 dB and 8% less flicker, fence +0.19, room +0.15, mirrors +0.08, "
                                   "cornell-moving +0.05, pan-thin 0; 3: about half that; 5: worse).")
    variance_radius: int = _f(2, 1, 5, "Radius of the spatial variance estimate (2 = 5x5; with variance_min_history "
                              "2, 3 scored within 0.02 dB of it and 1 within 0.01).")

    # --- à-trous edge-stopping ------------------------------------------------------------------
    atrous_iterations: int = _f(4, 0, 8, "À-trous iterations (steps 1, 2, 4, ...).")
    feedback_tap: int = _f(-1, -1, 7, "Output of this iteration becomes the next frame's colour history; "
                           "-1 = the unfiltered accumulated colour (measured best: the filter's bias towards the "
                           "dark samples of 1-spp noise accumulates when fed back).")
    sigma_depth: float = _f(1.0, 0.0, 1000.0, "sigma_z of w_z = |dz| / (sigma_z |grad z . dp| + eps_depth).")
    sigma_normal: int = _f(64, 0, 1024, "Integer exponent of w_n = max(0, n . n')^sigma_n (repeated squaring). 64 "
                           "rather than Schied et al.'s 128: a 1-sample, jittered normal (Blender's) on curved or "
                           "thin geometry cut the filter off there; on blender-small 64 gained 0.08-0.14 dB "
                           "(mirrors, light-sweep, pan-thin) with equal or lower flicker and the tracer's scenes "
                           "within 0.01 dB; 32 gained pan-thin 0.3 dB but lost mirrors 0.03 and cornell-moving 0.05.")
    sigma_luminance: float = _f(2.5, 0.01, 1000.0, "sigma_l of w_l = |dl| / (sigma_l sqrt(g3x3(Var)) + eps_luminance) "
                                "at pixels whose variance is the temporal one (a history of at least "
                                "variance_min_history frames). Below Schied et al.'s 4: that variance is the spread of "
                                "the single samples, not of their accumulated mean, so 4 let 1-spp noise through the "
                                "luminance stop. On bench-quick and blender-small 2.5 gained 0.10-0.38 dB on five "
                                "scenes (fence, light-sweep most) and pan-thin lost 0.08; 2 gained up to 0.52 but "
                                "leaked a moving box's edge two pixels out (29% of the step; the edge test's bound "
                                "is 25%) and darkened heavy-tailed noise past what the energy correction's limit "
                                "takes back.")
    sigma_luminance_young: float = _f(4.0, 0.01, 1000.0, "sigma_l at pixels with a younger history (their variance is "
                                      "the boosted spatial estimate), and the spatial estimate's own luminance stop "
                                      "(|dl| / sigma_l, no variance). 2.5 there too left the strip a moving box "
                                      "uncovered this frame too bright beside the box (two pixels out, 30% of the way "
                                      "up the step; the edge test's bound is 25%).")
    eps_depth: float = _f(1e-3, 1e-9, 10.0, "Guard of the depth weight's denominator (depth units).")
    eps_luminance: float = _f(1e-10, 1e-12, 1.0, "Guard of the luminance weight's denominator.")
    energy_block: int = _f(8, 0, 64, "Block size (pixels per side) of the energy correction after à-trous "
                           "(kernels/denoise/energy.cl), 0 = off: each block's filtered illumination is scaled by "
                           "the ratio of the accumulated (unfiltered) to the filtered luminance sum over its "
                           "pixels with at least variance_min_history frames, bilinear between block centres. "
                           "The edge-stopping weights are not symmetric (each pixel's own variance scales its "
                           "luminance weight), so the filter drifts toward the dark samples of 1-spp "
                           "noise; measured 8 best (4: sharper, more flicker).")
    energy_max: float = _f(1.25, 1.0, 100.0, "The energy correction's ratio is limited to [1 / this, this].")

    # --- (de)modulation -------------------------------------------------------------------------
    albedo_epsilon: float = _f(1e-3, 1e-6, 0.5, "Albedo floor for demodulation: illum = (c - e) / max(albedo, this).")
    alpha_albedo: float = _f(0.3, 0.01, 1.0, "Blend factor of the albedo history: acc = lerp(history, albedo, "
                             "max(this, 1/(n+1))).")
    albedo_max_rel_std: float = _f(0.3, 1e-3, 10.0, "Relative standard deviation of the accumulated albedo's "
                                   "luminance up to which a pixel is demodulated by it fully; past it the albedo "
                                   "fades linearly to a grey of its mean luminance (over albedo_fade times this: a "
                                   "mirror-following or edge-jittered albedo keeps its magnitude, not its colour).")
    albedo_fade: float = _f(1.0, 0.01, 100.0, "Width of that fade, in units of albedo_max_rel_std: full "
                            "demodulation up to albedo_max_rel_std, a grey from (1 + this) albedo_max_rel_std on.")
    albedo_min_luminance: float = _f(0.02, 1e-4, 1.0, "Accumulated albedo luminance below which the albedo fades "
                                     "(linearly) to a grey of this luminance: a black albedo (a metal's diffuse "
                                     "colour) is not divided by.")

    def __post_init__(self):
        validate_fields(self)
        if self.spatial and self.atrous_iterations > 0 and self.feedback_tap >= self.atrous_iterations:
            raise InvalidArgument(f"feedback_tap: {self.feedback_tap} must be < atrous_iterations "
                             f"({self.atrous_iterations}), or -1")
        if not self.temporal and not self.spatial:
            raise InvalidArgument("temporal, spatial: at least one of the two must be on")

    # --- convenience ----------------------------------------------------------------------------
    def replace(self, **changes) -> DenoiserSettings:
        """A copy with `changes` applied (validated)."""
        unknown = set(changes) - {f.name for f in fields(self)}
        if unknown:
            raise InvalidArgument(f"{', '.join(sorted(unknown))}: no such DenoiserSettings field")
        return dataclasses.replace(self, **changes)

    @classmethod
    def temporal_only(cls, **kw) -> DenoiserSettings:
        """Baseline: temporal accumulation without the à-trous filter."""
        return cls(spatial=False, **kw)

    @classmethod
    def spatial_only(cls, **kw) -> DenoiserSettings:
        """Baseline: the à-trous filter on each frame alone (no history)."""
        return cls(temporal=False, **kw)

    @property
    def effective_iterations(self) -> int:
        return self.atrous_iterations if self.spatial else 0

    @property
    def effective_feedback_tap(self) -> int:
        """Iteration whose output feeds the history (-1: the unfiltered accumulated colour)."""
        return self.feedback_tap if self.effective_iterations > 0 else -1

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> DenoiserSettings:
        unknown = set(d) - {f.name for f in fields(cls)}
        if unknown:
            raise InvalidArgument(f"{', '.join(sorted(unknown))}: no such DenoiserSettings field")
        return cls(**d)

    @classmethod
    def describe_fields(cls) -> list[tuple[str, object, object, str]]:
        """(name, default, range or None, doc) for each field: for CLIs, docs and the server schema."""
        return [(f.name, f.default, f.metadata.get("range"), f.metadata.get("doc", "")) for f in fields(cls)]
