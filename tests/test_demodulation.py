"""Trustworthy demodulation (kernels/denoise/albedo.cl): a renderer's 1-spp albedo is not always a
stable signal (Blender's Denoising Albedo follows mirror bounces; a jittered sample flips between the
two sides of an edge). Dividing by such a sample and multiplying back by it speckles the output; the
accumulated albedo's statistics must turn demodulation off there and leave it on where it is stable."""

from __future__ import annotations

import numpy as np
import pytest

from datasets_gen import synthetic
from denoiser import Denoiser, DenoiserSettings, Frame, GBuffer, ReferenceDenoiser

F = np.float32
W, H, N = 64, 48, 12


def mirror_sequence(seed: int = 3):
    """The synthetic scene whose box is a mirror: each frame its albedo pass is the albedo of whatever
    the one sample's mirror bounce hit (uniform in [0.04, 0.9], independent of the colour), while its
    radiance has a stable mean (the clean image)."""
    rng = np.random.default_rng(seed)
    out = []
    for t in range(N):
        f, clean = synthetic.scene(W, H, t, seed=seed, firefly_rate=0)
        g = f.gbuffer
        albedo = g.albedo.copy()
        box = g.object_id == 3
        albedo[box] = rng.uniform(0.04, 0.9, (int(box.sum()), 1)).astype(F)
        gb = GBuffer(normal=g.normal, depth=g.depth, albedo=albedo, object_id=g.object_id, motion=g.motion)
        out.append((Frame(f.color, gb, index=t), clean, box))
    return out


def run(impl, settings, seq):
    cls = Denoiser if impl is not None else ReferenceDenoiser
    den = cls(W, H, settings, device=impl) if impl is not None else cls(W, H, settings)
    return [den.denoise(f) for f, _, _ in seq]


def rmse(a, b, mask):
    return float(np.sqrt(np.mean((a[mask] - b[mask]) ** 2)))


# the history clamp of the albedo mechanism's own measurements: k = 1.5 without the history's sigma (the
# default then). The defaults' clamp (its box widened to the history's own sigma) takes this scene's ideal, the
# true albedo, from RMSE 0.161 to 0.119 on the box but the mirror's only from 0.179 to 0.162: the accumulated
# albedo it falls back to still changes from frame to frame, which no clamp takes out. The defaults are checked at
# the end: no worse on the mirror than that clamp, far from the speckled result, the mirror's brightness kept.
FORMER_CLAMP = DenoiserSettings(clamp_k=1.5, clamp_history_sigma=0.0)


def test_an_unstable_albedo_is_not_divided_by(impl):
    seq = mirror_sequence()
    on = run(impl, FORMER_CLAMP, seq)
    off = run(impl, FORMER_CLAMP.replace(albedo_accumulate=False), seq)
    # the same frames with the box's true, stable albedo: what the denoiser does at its best here
    ideal = run(impl, FORMER_CLAMP, [(synthetic.scene(W, H, t, seed=3, firefly_rate=0)[0], None, None)
                                     for t in range(N)])
    _, clean, box = seq[-1]
    rest = ~box & np.isfinite(seq[-1][0].gbuffer.depth)
    best = rmse(ideal[-1], clean, box)
    # demodulating by each frame's sample speckles the mirror; the accumulated statistics avoid that
    assert rmse(off[-1], clean, box) > 1.5 * best
    assert rmse(on[-1], clean, box) < 1.2 * best
    assert abs(on[-1][box].mean() / ideal[-1][box].mean() - 1) < 0.05
    # where the albedo is stable (floor, wall) the result is as good as before
    assert rmse(on[-1], clean, rest) <= 1.05 * rmse(off[-1], clean, rest) + 1e-4
    # with the defaults: the mirror no worse than with that clamp, and far from the speckled one
    on_d = run(impl, DenoiserSettings(), seq)
    off_d = run(impl, DenoiserSettings(albedo_accumulate=False), seq)
    assert rmse(on_d[-1], clean, box) <= rmse(on[-1], clean, box)
    assert rmse(on_d[-1], clean, box) < 0.5 * rmse(off_d[-1], clean, box)
    ideal_d = run(impl, DenoiserSettings(), [(synthetic.scene(W, H, t, seed=3, firefly_rate=0)[0], None, None)
                                             for t in range(N)])
    assert abs(on_d[-1][box].mean() / ideal_d[-1][box].mean() - 1) < 0.05


def test_a_stable_albedo_is_demodulated_as_before(impl):
    """The tracer's noise-free albedo: accumulation changes (almost) nothing."""
    seq = [(f, c, None) for f, c in synthetic.sequence(W, H, 6, speed=0.5)]
    on = run(impl, DenoiserSettings(), seq)
    off = run(impl, DenoiserSettings(albedo_accumulate=False), seq)
    for a, b in zip(on, off, strict=True):
        assert np.abs(a - b).mean() < 0.02 * np.abs(b).mean()


def test_opencl_matches_numpy_on_the_mirror_sequence(cl_device):
    seq = mirror_sequence()
    got = run(cl_device, DenoiserSettings(), seq)
    want = run(None, DenoiserSettings(), seq)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w, rtol=2e-2, atol=2e-2)
        assert np.abs(g - w).mean() < 1e-3 * max(np.abs(w).mean(), 1)


def test_a_frame_without_albedo_restarts_the_albedo_history(cl_device):
    """albedo present, absent, present: the third frame must not read the first frame's albedo history
    (the twin starts it afresh; a device reading the stale history differs from it on the mirror)."""
    seq = mirror_sequence()
    g1 = seq[1][0].gbuffer
    frames = [seq[0][0], Frame(seq[1][0].color, GBuffer(normal=g1.normal, depth=g1.depth, object_id=g1.object_id),
                               index=1), seq[2][0]]
    dev, twin = Denoiser(W, H, device=cl_device), ReferenceDenoiser(W, H)
    for f in frames:
        got, want = dev.denoise(f), twin.denoise(f)
    box = seq[2][2]
    np.testing.assert_allclose(got[box], want[box], rtol=2e-2, atol=2e-2)
    assert np.abs(got[box] - want[box]).mean() < 1e-3


@pytest.mark.parametrize("field,bad", [("albedo_max_rel_std", 0.0), ("albedo_min_luminance", 2.0),
                                       ("alpha_albedo", 0.0)])
def test_settings_ranges(field, bad):
    with pytest.raises(ValueError, match=field):
        DenoiserSettings(**{field: bad})
