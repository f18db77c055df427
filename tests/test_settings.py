"""DenoiserSettings: validation names the field; every field changes the output."""

from __future__ import annotations

from dataclasses import fields

import numpy as np
import pytest

from datasets_gen import synthetic
from denoiser import Denoiser, DenoiserSettings, Frame, GBuffer
from denoiser.frame import Reshade

# field -> (a different value, settings it needs to matter)
CHANGES = {
    "temporal": (False, {}),
    "spatial": (False, {}),
    "demodulate": (False, {}),
    "outlier_removal": (False, {}),
    "clamp_history": (False, {}),
    "alpha": (0.6, {}),
    "alpha_moments": (0.7, {}),
    "history_cap": (2, {}),
    "reproj_depth_tolerance": (0.0, {"reproj_depth_relative": 0.0}),
    "reproj_depth_relative": (0.0, {"reproj_depth_tolerance": 0.0}),
    "reproj_normal_cos": (1.0, {}),
    "reproj_min_weight": (0.95, {}),
    "outlier_radius": (1, {}),
    "outlier_k": (1.0, {}),
    "clamp_radius": (3, {"clamp_history": True}),
    "clamp_k": (0.2, {"clamp_history": True}),
    "clamp_history_sigma": (0.0, {}),
    "clamp_history_min": (1, {}),
    "variance_min_history": (1, {}),
    "variance_radius": (1, {}),
    "atrous_iterations": (2, {}),
    "feedback_tap": (0, {}),
    "sigma_depth": (0.01, {}),
    "sigma_normal": (1, {}),
    "sigma_luminance": (0.5, {}),
    "sigma_luminance_young": (0.5, {}),
    "eps_depth": (5.0, {}),
    "eps_luminance": (0.5, {}),
    "energy_block": (0, {}),
    "energy_max": (1.01, {}),
    "albedo_epsilon": (0.2, {}),
    "albedo_accumulate": (False, {}),
    "alpha_albedo": (1.0, {"albedo_max_rel_std": 0.01}),
    "albedo_max_rel_std": (0.001, {}),
    "albedo_min_luminance": (1.0, {}),
    "albedo_fade": (100.0, {"albedo_max_rel_std": 0.001}),
    "antilag": (False, {}),
    "antilag_block": (8, {"antilag_noise_k": 0.0, "antilag_reshade": False}),
    "antilag_noise_k": (0.0, {}),
    "antilag_gain": (10.0, {"antilag_noise_k": 0.0}),
    "clamp_gated": (True, {}),
    "antilag_relight": (False, {"antilag_relight_adaptive": False}),
    "antilag_relight_strength": (0.2, {"antilag_relight_adaptive": False}),
    "antilag_relight_adaptive": (False, {}),
    "antilag_relight_memory": (0.0, {"variance_min_history": 1}),
    "antilag_relight_max": (1.01, {"antilag_relight_adaptive": False}),
    "antilag_reshade": (False, {}),
    "antilag_reshade_radius": (0, {}),
    "antilag_reshade_gate": (0.0, {}),
}


def test_every_field_is_covered():
    assert set(CHANGES) == {f.name for f in fields(DenoiserSettings)}


@pytest.fixture(scope="module")
def frames():
    w, h = 48, 32
    out = []
    for f, _ in synthetic.sequence(w, h, 5, speed=2.5, seed=2):
        g = f.gbuffer
        albedo = g.albedo.copy()
        albedo[20:24, 5:15] = 0.05  # dark surfaces: albedo_epsilon matters there
        # a curved strip of normals so the normal weight and test matter
        normal = g.normal.copy()
        normal[26:, :, 0] = np.linspace(-0.5, 0.5, w, dtype=np.float32)
        normal[26:] /= np.linalg.norm(normal[26:], axis=-1, keepdims=True)
        depth = g.depth * np.float32(1 + 0.01 * f.index)  # a slow dolly: the depth tests matter
        gb = GBuffer(normal=normal, depth=depth, albedo=albedo, object_id=g.object_id, motion=g.motion)
        # re-shaded samples (antilag_reshade) in the left half (the right half keeps the block means): one
        # pixel per 4x4 block, its "previous scene" colour darker by an amount that varies per block (so
        # the window radius matters)
        by, bx = np.indices((h // 4, w // 4))
        pixel = ((by * 4 + (bx + f.index) % 4) * w + bx * 4 + by % 4).astype(np.int32)
        pixel[bx >= 6] = -1
        scale = np.where(bx < 5, 0.5 + 0.05 * ((bx * 7 + by * 3) % 5), 1.0).astype(np.float32)
        old = f.color.reshape(-1, 3)[pixel] * scale[..., None]
        out.append(Frame(f.color, gb, index=f.index, reshade=Reshade(4, pixel, old.astype(np.float32))))
    return out


def run(frames, s, device):
    den = Denoiser(frames[0].width, frames[0].height, s, device=device)
    return [den.denoise(f) for f in frames][-1]


@pytest.mark.parametrize("name", sorted(CHANGES))
def test_field_changes_the_output(name, frames, cl_device):
    value, needs = CHANGES[name]
    base = DenoiserSettings(**needs)
    changed = base.replace(**{name: value})
    a, b = run(frames, base, cl_device), run(frames, changed, cl_device)
    assert np.abs(a - b).max() > 1e-4 * np.abs(a).max(), f"{name}={value!r} left the output unchanged"


@pytest.mark.parametrize("kw,msg", [
    ({"alpha": 0.0}, "alpha: 0.0 is outside its range"),
    ({"alpha": "x"}, "alpha: expected a number"),
    ({"history_cap": 2.5}, "history_cap: expected an int"),
    ({"history_cap": 1000}, "history_cap: 1000 is outside"),
    ({"demodulate": 1}, "demodulate: expected a bool"),
    ({"feedback_tap": 5}, "feedback_tap: 5 must be < atrous_iterations"),
    ({"temporal": False, "spatial": False}, "temporal, spatial"),
])
def test_invalid_values_name_the_field(kw, msg):
    with pytest.raises(ValueError, match=msg):
        DenoiserSettings(**kw)


def test_replace_from_dict_and_describe():
    s = DenoiserSettings().replace(alpha=0.5)
    assert s.alpha == 0.5 and DenoiserSettings.from_dict(s.to_dict()) == s
    with pytest.raises(ValueError, match="nope: no such DenoiserSettings field"):
        DenoiserSettings().replace(nope=1)
    with pytest.raises(ValueError, match="nope"):
        DenoiserSettings.from_dict({"nope": 1})
    rows = DenoiserSettings.describe_fields()
    assert len(rows) == len(fields(DenoiserSettings)) and all(doc for *_, doc in rows)
    assert all(rng is not None for name, default, rng, _ in rows if not isinstance(default, bool))
    assert DenoiserSettings.temporal_only().effective_iterations == 0
    assert not DenoiserSettings.spatial_only().temporal
