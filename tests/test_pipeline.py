"""Scenario tests of the whole pipeline, each on both implementations (OpenCL `Denoiser` and numpy
`ReferenceDenoiser`), and the two compared frame by frame."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from datasets_gen import synthetic
from denoiser import Denoiser, DenoiserSettings, Frame, GBuffer, ReferenceDenoiser, denoise_sequence

F = np.float32


@pytest.fixture
def make(impl):
    return lambda w, h, s=None: Denoiser(w, h, s, device=impl) if impl else ReferenceDenoiser(w, h, s)


def mse(a, b, mask):
    return float(np.mean((a - b)[mask] ** 2))


def flat_frame(w, h, value, index=0):
    n = np.zeros((h, w, 3), F)
    n[..., 2] = 1
    return Frame(np.full((h, w, 3), value, F), GBuffer(normal=n, depth=np.full((h, w), 4.0, F),
                                                       albedo=np.full((h, w, 3), 0.5, F)), index=index)


@pytest.mark.parametrize("value", [0.7, 3e-7, 2e5])
def test_constant_image_stays_constant(make, value):
    """At any brightness: a dim render in absolute units, a light seen in a mirror (demodulated by the
    0.5 albedo: 4e5, far past half's 65504)."""
    den = make(40, 24)
    for t in range(8):
        out = den.denoise(flat_frame(40, 24, value, t))
        # the history keeps 16 bits of the pixel's largest channel (rounding <= 2^-16 of it)
        np.testing.assert_allclose(out, value, rtol=2.0 ** -16)


def test_static_noisy_sequence_converges_and_beats_both_baselines(make):
    """The issue's acceptance: after 8 frames, output MSE >= 10x below the input's and below both
    temporal-only and spatial-only."""
    w, h = 96, 64
    seq = synthetic.sequence(w, h, 8, seed=3)
    results = {}
    for name, s in (("svgf", DenoiserSettings()), ("temporal", DenoiserSettings.temporal_only()),
                    ("spatial", DenoiserSettings.spatial_only())):
        den = make(w, h, s)
        errs = []
        for f, clean in seq:
            out = den.denoise(f)
            errs.append(mse(out, clean, ~f.gbuffer.miss_mask()))
        results[name] = errs
    f, clean = seq[-1]
    hit = ~f.gbuffer.miss_mask()
    noisy = mse(f.color, clean, hit)
    assert results["svgf"][-1] * 10 <= noisy
    assert results["svgf"][-1] < results["temporal"][-1]
    assert results["svgf"][-1] < results["spatial"][-1]
    assert results["svgf"][-1] < results["svgf"][0]  # it converges over time


def test_moving_object_keeps_edges_and_resets_disoccluded_history(make):
    """History clamping is off here: on this synthetic noise (75% of samples are 0) clamping to the
    raw 3x3 neighbourhood darkens the image to ~0.72x (measured), a brightness effect this test of
    edges and disocclusions is not about. On the tracer's renders clamping costs ~1% brightness."""
    w, h, speed = 96, 64, 3.0
    seq = synthetic.sequence(w, h, 6, speed=speed, seed=5)
    den = make(w, h, DenoiserSettings(clamp_history=False))
    for f, _ in seq:
        out = den.denoise(f)
    f, clean = seq[-1]
    hist = den.history_length()
    ids = f.gbuffer.object_id
    # the strip the box uncovered this frame (box id 3 in the previous frame, not now)
    prev_ids = seq[-2][0].gbuffer.object_id
    uncovered = (prev_ids == 3) & (ids != 3)
    # its interior (whole 3x3 uncovered: even the 3x3 fallback finds only the box there) restarts
    interior = uncovered.copy()
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            interior &= np.roll(np.roll(uncovered, dy, 0), dx, 1)
    assert interior.sum() > 0
    assert np.all(hist[interior] <= 1.0)
    # the box itself and the static background far from it keep their history
    box_inside = (ids == 3) & np.roll(ids == 3, 4, axis=1) & np.roll(ids == 3, -4, axis=1)
    assert np.median(hist[box_inside]) >= len(seq) - 1
    # no ghost trail: the uncovered strip is not tinted by the box's red
    red = out[..., 0] / np.maximum(out[..., 1], 1e-3)
    red_clean = clean[..., 0] / np.maximum(clean[..., 1], 1e-3)
    assert np.mean(np.abs(red - red_clean)[uncovered]) < 0.5
    # edges stay sharp: averaged over the box's rows, at both edges the step from background to box
    # is at least 75% done one pixel inside the box and at most 25% two pixels outside it, against
    # the output's own levels on either side
    rows = np.nonzero((ids == 3).any(axis=1))[0][2:-2]
    cols = np.nonzero(ids[rows[0]] == 3)[0]
    lum = out[rows].sum(-1).mean(0)
    clean_lum = clean[rows].sum(-1).mean(0)
    for edge, inward in ((cols[0], 1), (cols[-1], -1)):
        outside = lum[edge - inward * np.arange(4, 8)].mean()
        inside = lum[edge + inward * np.arange(2, 6)].mean()
        step = inside - outside
        # across 3 pixels the output steps at least 60% as much as the clean image (a filter that
        # blurs across the edge gets 0-10% here)
        assert abs(lum[edge + inward] - lum[edge - 2 * inward]) > 0.6 * abs(
            clean_lum[edge + inward] - clean_lum[edge - 2 * inward])
        assert (lum[edge + inward] - outside) / step > 0.75
        assert (lum[edge - 2 * inward] - outside) / step < 0.25


def test_nan_and_inf_never_reach_output_or_history(make):
    w, h = 48, 32
    seq = synthetic.sequence(w, h, 4, seed=1)
    den = make(w, h)
    for i, (f, _) in enumerate(seq):
        c = f.color.copy()
        if i == 1:
            c[3:9, 4:20] = np.nan
            c[10, 10] = np.inf
            c[11, 11] = -5.0
        bad = Frame(c, f.gbuffer, index=f.index)
        if i == 1:
            assert bad.stats["color"] == 6 * 16 * 3 + 3 + 3
        out = den.denoise(bad)
        assert np.isfinite(out).all()
        assert np.isfinite(den.history_length()).all() and np.isfinite(den.variance()).all()


@pytest.mark.parametrize("field, value", [("color", 1e36), ("color", 3e38), ("emission", 3e38), ("normal", 1e30),
                                          ("albedo", 1e30), ("motion", 1e30), ("depth", 1e-30)])
def test_one_frame_of_huge_finite_values_poisons_nothing(make, field, value):
    """Finite but huge inputs in one frame (not NaN, so not replaced as such; 1e36 colour used to turn
    thousands of outputs NaN for every later frame): every output, variance and history value of that
    frame and of the frames after it stays finite. Depth 1e-30 is a valid (tiny) depth, not an error."""
    w, h = 48, 32
    den = make(w, h)
    for i, (f, _) in enumerate(synthetic.sequence(w, h, 6, seed=2)):
        g = f.gbuffer
        kw = {k: getattr(g, k) for k in ("normal", "depth", "albedo", "object_id", "motion")}
        kw["emission"] = np.zeros((h, w, 3), F)
        c = f.color
        if i == 2:
            a = (c if field == "color" else kw[field]).copy()
            a[5:12, 6:30] = value
            if field == "color":
                c = a
            else:
                kw[field] = a
        frame = Frame(c, GBuffer(**kw), index=f.index)
        if i == 2 and field not in ("depth", "albedo"):  # albedo above 1 is clamped to 1, depth 1e-30 is valid
            assert frame.stats[field] > 0  # clamped values are counted like NaN
        out = den.denoise(frame)
        assert np.isfinite(out).all(), f"frame {i}: {np.count_nonzero(~np.isfinite(out))} non-finite outputs"
        assert np.isfinite(den.variance()).all() and np.isfinite(den.history_length()).all()


def test_sky_pixels_pass_through(make):
    f, _ = synthetic.scene(48, 32, 0)
    den = make(48, 32)
    out = den.denoise(f)
    miss = f.gbuffer.miss_mask()
    assert miss.any()
    np.testing.assert_array_equal(out[miss], f.color[miss])


def test_reset_drops_history(make):
    seq = synthetic.sequence(32, 24, 3)
    den = make(32, 24)
    assert not den.history_length().any() and not den.variance().any()  # before any frame
    for f, _ in seq:
        den.denoise(f)
    assert den.history_length().max() >= 3
    den.reset()
    den.denoise(seq[0][0])
    assert den.history_length().max() <= 1


def test_opencl_equals_numpy_over_a_moving_sequence(cl_device):
    w, h = 70, 45  # not a multiple of the vector width
    seq = synthetic.sequence(w, h, 5, speed=2.5, seed=9)
    for s in (DenoiserSettings(), DenoiserSettings(clamp_history=True, feedback_tap=1, atrous_iterations=3),
              DenoiserSettings(feedback_tap=-1, demodulate=False, outlier_removal=False),
              DenoiserSettings.temporal_only(), DenoiserSettings.spatial_only(),
              DenoiserSettings(reproj_min_weight=0.0)):  # no 3x3 fallback: an empty footprint is a disocclusion
        a, b = Denoiser(w, h, s, device=cl_device), ReferenceDenoiser(w, h, s)
        for f, _ in seq:
            x, y = a.denoise(f), b.denoise(f)
            np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-5 * float(np.abs(y).max()))
            # the length is stored as half: a last-bit difference may round it one half step apart
            np.testing.assert_allclose(a.history_length(), b.history_length(), rtol=2.0 ** -10)
            # variance = m2 - m1^2 cancels where the two are close: ulp-level differences in the moments
            # grow there, so the end-to-end AOV gets an absolute tolerance on the variance's scale
            np.testing.assert_allclose(a.variance(), b.variance(), rtol=1e-3, atol=1e-3 * float(b.variance().max()))
    # with an emission (uploaded twice, never stored): subtracted before demodulation, added back after
    a, b = Denoiser(w, h, device=cl_device), ReferenceDenoiser(w, h)
    emission = np.zeros((h, w, 3), F)
    emission[5:14, 30:52] = (6.0, 5.0, 3.5)
    for f, _ in seq:
        g = dataclasses.replace(f.gbuffer, emission=emission)
        f = Frame((f.color + emission).astype(F), g, index=f.index)
        x, y = a.denoise(f), b.denoise(f)
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-5 * float(np.abs(y).max()))
    assert x[8, 40, 0] > 5.0  # the emitter keeps its emission


def test_half_output_is_the_float_output_rounded(cl_device):
    """denoise(frame, half=True), converted on the device, is denoise(frame) rounded to half bit for bit, on
    both implementations, with the history unchanged by it (the frames after it equal too)."""
    w, h = 53, 29
    seq = synthetic.sequence(w, h, 4, speed=2.0, seed=3)
    for s in (DenoiserSettings(), DenoiserSettings(atrous_iterations=0)):  # (0: the output is accumulation's)
        for make_den in (lambda s=s: Denoiser(w, h, s, device=cl_device), lambda s=s: ReferenceDenoiser(w, h, s)):
            a, b = make_den(), make_den()
            for k, (f, _) in enumerate(seq):
                x = a.denoise(f)
                y = b.denoise(f, half=(k % 2 == 0))
                if k % 2:
                    np.testing.assert_array_equal(x, y)
                else:
                    assert y.dtype == np.float16 and y.shape == (h, w, 3)
                    np.testing.assert_array_equal(y.view(np.uint16), x.astype(np.float16).view(np.uint16))
                # the debug outputs of a half frame are those of a float one (the conversion overwrites none)
                np.testing.assert_array_equal(a.variance(), b.variance())
                np.testing.assert_array_equal(a.history_length(), b.history_length())


def test_large_object_ids_keep_objects_apart(make):
    """Ids past 16 bits (instance << 16 | object) are folded on the device: 1 and 0x10000, which a plain
    id ^ (id >> 16) merges, must stay two objects: where the id under a still pixel changes, its history
    restarts (length 1); elsewhere it goes on."""
    w, h = 48, 16
    den = make(w, h)
    ids = np.full((h, w), 1, np.uint32)
    for t in range(3):
        f = flat_frame(w, h, 0.7, t)
        if t == 2:
            ids = ids.copy()
            ids[:, 20:] = 0x10000
        den.denoise(Frame(f.color, dataclasses.replace(f.gbuffer, object_id=ids), index=t))
    length = den.history_length()
    assert np.all(length[:, 20:] == 1) and np.all(length[:, :20] == 3)


def test_bad_input_raises_naming_the_field(make):
    den = make(32, 24)
    good, _ = synthetic.scene(32, 24, 0)
    other, _ = synthetic.scene(16, 24, 0)
    with pytest.raises(ValueError, match="depth: expected resolution 32x24"):
        den.denoise(other)
    with pytest.raises(ValueError, match="frame"):
        den.denoise(good.color)
    with pytest.raises(ValueError, match="color: expected dtype float32"):
        Frame(good.color.astype(np.float64), good.gbuffer)
    with pytest.raises(ValueError, match=r"normal: expected shape \(24, 32, 3\)"):
        GBuffer(normal=np.zeros((24, 32), F), depth=good.gbuffer.depth)


def test_memory_and_sequence_helpers(cl_device):
    """memory_bytes() is exactly the inventory the pipeline's docstring states (64x48: no alignment padding):
    79 bytes per pixel, 83 with ids, 99 with ids and an albedo, 89 with both but no albedo_accumulate; the
    emission adds nothing; 4 bytes per energy block from the first frame, 12 per gradient block with history."""
    n, blocks = 64 * 48, (64 // 4) * (48 // 4)
    energy = 4 * (64 // 8) * (48 // 8)
    assert DenoiserSettings().energy_block == 8
    den = Denoiser(64, 48, device=cl_device)
    # 2 scratch float3, history (3 x 16-bit + 8-bit exponent), 2 x (m1, m2 float + length half),
    # 2 x (depth, half3 normal), motion
    assert den.memory_bytes() == (24 + 7 + 20 + 8 + 12 + 8) * n == 79 * n
    f, _ = synthetic.scene(64, 48, 0)  # albedo and ids, no emission
    f = Frame(f.color + 0.5, dataclasses.replace(f.gbuffer, emission=np.full((48, 64, 3), 0.5, F)), index=0)
    den.denoise(f)
    # + 2 x 16-bit ids, the albedo's history (2 x 4 half planes; this frame's albedo arrives in planes 0-2 of one)
    assert den.memory_bytes() == (79 + 4 + 16) * n + energy
    den.denoise(f)  # + the gradient's lambda, relighting ratio and gate statistic: 3 floats a block, with history
    assert DenoiserSettings().antilag_block == 4 and den.memory_bytes() == 99 * n + 12 * blocks + energy
    assert den.memory_bytes() / n <= 100  # the budget, with albedo, emission and ids
    flat = Denoiser(64, 48, DenoiserSettings(albedo_accumulate=False), device=cl_device)
    flat.denoise(f)
    assert flat.memory_bytes() == 89 * n + energy  # + ids, the albedo (half3)
    no_ids = Denoiser(64, 48, device=cl_device)
    no_ids.denoise(Frame(f.color, dataclasses.replace(f.gbuffer, object_id=None), index=0))
    assert no_ids.memory_bytes() == 95 * n + energy  # + the albedo's history only
    off = Denoiser(64, 48, DenoiserSettings(energy_block=0), device=cl_device)
    off.denoise(f)
    assert off.memory_bytes() == 99 * n  # no energy buffer when the correction is off
    seq = synthetic.sequence(20, 10, 2)
    outs = list(denoise_sequence([f for f, _ in seq], device=cl_device))
    assert len(outs) == 2 and outs[0].shape == (10, 20, 3)
    bad = [seq[0][0], synthetic.scene(22, 10, 1)[0]]
    with pytest.raises(ValueError, match="frame 1: resolution 22x10"):
        list(denoise_sequence(bad, device=cl_device))


@pytest.mark.parametrize("vw", [1, 8])
def test_other_vector_widths_match_numpy(cl_device, vw):
    """VW = 1 is the GPU code path (one pixel per work-item): compiled and checked here on the CPU."""
    from denoiser import Device

    dev = Device.select(cl_device.info.spec, vector_width=vw)
    assert dev.vector_width == vw
    w, h = 37, 21
    seq = synthetic.sequence(w, h, 4, speed=1.5, seed=4)
    # (clamp_history_min 2: the clamp box's floor at the history's sigma within these 4 frames)
    for s in (DenoiserSettings(clamp_history=True), DenoiserSettings(feedback_tap=0, outlier_radius=1),
              DenoiserSettings(clamp_history_min=2, clamp_history_sigma=1.0)):
        a, b = Denoiser(w, h, s, device=dev), ReferenceDenoiser(w, h, s)
        for f, _ in seq:
            x, y = a.denoise(f), b.denoise(f)
            np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-5 * float(np.abs(y).max()))
            # lengths are fractional where the temporal gradient shortened them: equal to float rounding
            np.testing.assert_allclose(a.history_length(), b.history_length(), rtol=2.0 ** -10, atol=1e-5)


def test_energy_correction_takes_back_the_filters_darkening(make):
    """A still, uniform surface under heavy-tailed 1-spp-like noise (one lucky sample in ten): à-trous
    alone leaves the image clearly darker than the accumulated one it filters (its luminance weights
    favour the many dark samples); the energy correction takes most of that back, all of it where its
    limit allows, and never overshoots."""
    w, h = 64, 48
    normal = np.zeros((h, w, 3), F)
    normal[..., 2] = 1
    g = GBuffer(normal=normal, depth=np.full((h, w), 4.0, F))

    def final_mean(s):
        rng = np.random.default_rng(5)
        den = make(w, h, s)
        for t in range(12):
            c = np.where(rng.random((h, w)) < 0.1, rng.exponential(7.5, (h, w)), 0.0).astype(F)
            out = den.denoise(Frame(np.repeat(c[..., None], 3, -1), g, index=t))
        return float(out.mean())

    acc = final_mean(DenoiserSettings.temporal_only())
    off = final_mean(DenoiserSettings(energy_block=0))
    on = final_mean(DenoiserSettings())
    wide = final_mean(DenoiserSettings(energy_max=4.0))
    assert off < 0.9 * acc, (off, acc)  # the premise: the filter darkens
    assert on - off > 0.5 * (acc - off) and on < acc, (off, on, acc)
    assert abs(wide - acc) < 0.02 * acc, (wide, acc)


def test_energy_correction_follows_settings_changes_on_both_implementations(cl_device):
    """A moving sequence with energy_block changed mid-stream (a new block grid: the buffer is
    reallocated), switched off, then on again with another limit: device and twin agree every frame, and
    the output is the uncorrected one exactly while the correction is off."""
    w, h = 45, 29
    seq = synthetic.sequence(w, h, 10, speed=1.0, seed=8)
    plan = [DenoiserSettings()] * 4 + [DenoiserSettings(energy_block=5)] * 2 + \
        [DenoiserSettings(energy_block=0)] * 2 + [DenoiserSettings(energy_max=1.05)] * 2
    dev, twin = Denoiser(w, h, plan[0], device=cl_device), ReferenceDenoiser(w, h, plan[0])
    plain = Denoiser(w, h, DenoiserSettings(energy_block=0), device=cl_device)
    changed = 0
    for (f, _), s in zip(seq, plan, strict=True):
        dev.settings = twin.settings = s
        x, y = dev.denoise(f), twin.denoise(f)
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-5 * float(np.abs(y).max()))
        p = plain.denoise(f)
        if s.energy_block == 0:
            np.testing.assert_array_equal(x, p)
        changed += int(np.abs(x - p).max() > 1e-4 * float(np.abs(p).max()))
    assert changed >= 4  # (frames without enough history are left alone)


def test_emitter_darker_than_its_emission_does_not_spread_negative_light(make):
    """An emitter (albedo 0) whose noisy colour is below its emission must not turn into -1e4 of
    demodulated radiance that the filter spreads over its neighbours."""
    w, h = 40, 24
    n = np.zeros((h, w, 3), F)
    n[..., 2] = 1
    albedo = np.full((h, w, 3), 0.6, F)
    emission = np.zeros((h, w, 3), F)
    emission[8:16, 15:25] = 17.0
    albedo[8:16, 15:25] = 0.0
    den = make(w, h)
    rng = np.random.default_rng(0)
    for t in range(4):
        color = (albedo * rng.exponential(1.0, (h, w, 1)) + emission).astype(F)
        color[(rng.random((h, w)) < 0.3) & (emission[..., 0] > 0)] = 0.0  # colour below the emission
        out = den.denoise(Frame(color, GBuffer(normal=n, depth=np.full((h, w), 3.0, F), albedo=albedo,
                                               emission=emission), index=t))
        assert out.min() >= 0
