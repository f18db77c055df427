"""Every OpenCL pass against its numpy twin (denoiser/reference.py): random and structured inputs,
widths that are and are not multiples of the vector width, borders, sky pixels."""

from __future__ import annotations

import numpy as np
import pytest
from cl_helpers import F, Harness, heavy_tailed, interleaved, random_gbuffer

from denoiser import reference as ref
from denoiser.settings import LUMINANCE_WEIGHTS, DenoiserSettings

SIZES = [(37, 23), (64, 16), (5, 3), (1, 1), (130, 9)]
RTOL, ATOL = 1e-4, 1e-5


def stored_moments(m):
    """The moments as the device keeps them: the history length rounded to half."""
    m = m.copy()
    m[..., 2] = ref.to_half(m[..., 2])
    return m


def close_moments(got, want, rtol=RTOL, atol=ATOL):
    """m1, m2 to `rtol`; the half length to one half step (a last-bit difference may round it either way)."""
    want = stored_moments(want)
    close(got[..., :2], want[..., :2], rtol, atol)
    np.testing.assert_allclose(got[..., 2], want[..., 2], rtol=max(rtol, 2.0 ** -10), atol=atol)


def close(a, b, rtol=RTOL, atol=ATOL):
    np.testing.assert_allclose(a, b, rtol=rtol, atol=atol * max(1.0, float(np.abs(b).max(initial=0))))


@pytest.fixture(params=SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def case(request, cl_device):
    w, h = request.param
    rng = np.random.default_rng(w * 1000 + h)
    depth, normal, ids, motion = random_gbuffer(rng, h, w)
    return Harness(cl_device, w, h), rng, depth, ref.to_half(normal), ids, motion


def test_pack_half3_rounds_like_numpy(case):
    hx, rng, *_ = case
    a = (rng.normal(size=(hx.H, hx.W, 3)) * 3).astype(F)
    out = hx.buf(nbytes=6 * hx.W * hx.H)
    hx.passes.pack_half3(hx.buf(a), out)
    got = hx.read(out, 3, np.float16).astype(F)
    np.testing.assert_array_equal(got, ref.to_half(a))


def test_to_half_rounds_like_numpy_at_every_magnitude(case):
    """pack.cl's to_half (the output for a half image): numpy's astype(float16) bit for bit, subnormal halves,
    values that round up to the next exponent, and beyond the range (inf) included; NaN stays NaN."""
    hx, rng, *_ = case
    n = 3 * hx.W * hx.H
    a = (rng.normal(size=n) * 10.0 ** rng.uniform(-9, 6, n)).astype(F)  # halves' subnormals to beyond 65504
    special = [np.nan, np.inf, -np.inf, 65519.0, 65520.0, -0.0, 2.0 ** -25, 2.0 ** -24 * 1.5, 1e-40]
    a[: min(n, len(special))] = special[: min(n, len(special))]
    out = hx.buf(np.full(n + 40, 7.0, np.float16))  # 40 values past the end must stay as they are
    hx.passes.to_half(hx.buf(a), out, n)
    got = hx.read_raw(out, (n + 40,), np.float16)
    assert (got[n:] == 7.0).all()
    got = got[:n]
    with np.errstate(over="ignore"):
        want = a.astype(np.float16)
    nan = np.isnan(want)
    np.testing.assert_array_equal(np.isnan(got), nan)
    np.testing.assert_array_equal(got[~nan].view(np.uint16), want[~nan].view(np.uint16))


def test_pack_history_matches_numpy_and_keeps_16_bits_at_any_brightness(case):
    from denoiser.passes import HISTORY_EXP_BIAS

    hx, rng, *_ = case
    h, w = hx.H, hx.W
    scale = 10.0 ** rng.uniform(-30, 28, (h, w, 1))  # every brightness the history can hold
    c = (rng.random((h, w, 3)) * scale * (rng.random((h, w, 3)) > 0.1)).astype(F)
    c.flat[0] = -0.5  # negative (a box clamp can make one): stored as 0
    out = hx.buf(nbytes=7 * w * h)
    hx.passes.pack_history(hx.planes(c), out)
    raw = hx.read_raw(out, (7 * w * h,), np.uint8)
    q = interleaved(raw[:6 * w * h].view(np.uint16).reshape(3, h, w))
    e = raw[6 * w * h:].reshape(h, w).astype(np.int32) - HISTORY_EXP_BIAS
    want_q, want_e = ref.history_encode(c)
    np.testing.assert_array_equal(q, want_q)
    np.testing.assert_array_equal(e, want_e)
    back = ref.history_decode(q, e)
    m = c.max(-1, keepdims=True)
    assert np.all(np.abs(back - np.fmax(c, 0)) <= 2.0 ** -16 * np.fmax(m, 0) * (1 + 1e-6))
    assert back.flat[0] == 0


def test_pack_ids_folds_to_16_bits(case):
    hx, rng, *_ = case
    ids = rng.integers(0, 2 ** 32, (hx.H, hx.W), dtype=np.uint64).astype(np.uint32)
    ids.flat[0], ids.flat[-1] = 65535, 7  # small ids keep their value
    out = hx.buf(nbytes=2 * hx.W * hx.H)
    hx.passes.pack_ids(hx.buf(ids), out)
    got = hx.read_raw(out, (hx.H, hx.W), np.uint16)
    np.testing.assert_array_equal(got, ref.fold_ids(ids))
    assert got.flat[-1] == 7 and (ids.size == 1 or got.flat[0] == 65535)
    hi, lo = (ids >> 16).astype(np.uint64), (ids & 0xFFFF).astype(np.uint64)
    np.testing.assert_array_equal(got, lo ^ ((hi * 0x9E37) % 65536))
    # ids packed as instance << 16 | object keep apart (a plain id ^ id >> 16 would merge 1 and 0x10000)
    packed = (np.arange(64, dtype=np.uint32)[:, None] << 16) | np.arange(64, dtype=np.uint32)[None, :]
    assert len(np.unique(ref.fold_ids(packed))) > 0.99 * packed.size


@pytest.mark.parametrize("with_albedo,with_emission", [(True, True), (True, False), (False, True), (False, False)])
def test_demodulate_and_remodulate(case, with_albedo, with_emission):
    hx, rng, depth, *_ = case
    s = DenoiserSettings()
    color = heavy_tailed(rng, (hx.H, hx.W, 3))
    albedo = ref.to_half(rng.random((hx.H, hx.W, 3)).astype(F) * (rng.random((hx.H, hx.W, 1)) > 0.1))
    emission = (rng.random((hx.H, hx.W, 3)) * 3 * (rng.random((hx.H, hx.W, 1)) < 0.1)).astype(F)
    a = hx.half_planes(albedo) if with_albedo else None
    zb = hx.buf(depth)
    illum = hx.buf(nbytes=12 * hx.W * hx.H)
    cbuf = hx.buf(color)
    if with_emission:  # in place on the interleaved colour; the emission stays as uploaded
        ebuf = hx.buf(emission)
        hx.passes.subtract_emission(cbuf, ebuf, zb, s)
        np.testing.assert_array_equal(hx.read_raw(ebuf, (hx.H, hx.W, 3)), emission)
    hx.passes.demodulate(cbuf, a, zb, illum, s)
    want = ref.demodulate(color, albedo if with_albedo else None, emission if with_emission else None, depth,
                          s.albedo_epsilon)
    got = hx.read(illum, 3)
    close(got, want)
    out = hx.buf(emission) if with_emission else hx.buf(nbytes=12 * hx.W * hx.H)  # remodulate adds what it holds
    hx.passes.remodulate(illum, a, zb, out, s, out_holds_emission=with_emission)
    back = hx.read_raw(out, (hx.H, hx.W, 3))  # interleaved
    close(back, ref.remodulate(want, albedo if with_albedo else None, emission if with_emission else None, depth,
                               s.albedo_epsilon))
    # an exact inverse pair where the colour holds at least its emission
    ok = np.all(color >= emission, axis=-1) if with_emission else np.ones(color.shape[:2], bool)
    close(back[ok], color[ok], atol=1e-4)
    if with_emission:
        assert got.min() >= 0  # colour below emission does not demodulate to negative radiance


def test_remodulate_output_is_interleaved(cl_device):
    hx = Harness(cl_device, 3, 2)
    illum = np.arange(18, dtype=F).reshape(2, 3, 3)
    depth = np.ones((2, 3), F)
    out = hx.buf(nbytes=4 * 18)
    hx.passes.remodulate(hx.planes(illum), None, hx.buf(depth), out, DenoiserSettings())
    np.testing.assert_array_equal(hx.read_raw(out, (2, 3, 3)), illum)


@pytest.mark.parametrize("radius,k", [(1, 3.0), (3, 1.5), (2, 0.0)])
def test_outlier_removal(case, radius, k):
    hx, rng, depth, *_ = case
    s = DenoiserSettings(outlier_radius=radius, outlier_k=k)
    illum = heavy_tailed(rng, (hx.H, hx.W, 3))
    out = hx.buf(nbytes=12 * hx.W * hx.H)
    hx.passes.outlier_removal(hx.planes(illum), hx.buf(depth), out, s)
    close(hx.read(out, 3), ref.outlier_removal(illum, depth, radius, k))


def test_outlier_removal_clamps_a_firefly_without_zeroing(cl_device):
    hx = Harness(cl_device, 20, 10)
    illum = np.full((10, 20, 3), 0.5, F)
    illum[5, 7] = 1000.0
    depth = np.ones((10, 20), F)
    out = hx.buf(nbytes=12 * 200)
    hx.passes.outlier_removal(hx.planes(illum), hx.buf(depth), out, DenoiserSettings())
    got = hx.read(out, 3)
    # neighbourhood sigma is 0 (up to float cancellation): clamped to about the mean, not zeroed
    assert 0.5 <= got[5, 7, 0] <= 0.51
    np.testing.assert_array_equal(np.delete(got.reshape(-1, 3), 5 * 20 + 7, 0), 0.5)


@pytest.mark.parametrize("settings", [
    DenoiserSettings(),
    DenoiserSettings(clamp_history=True, clamp_radius=2, clamp_k=1.0),
    DenoiserSettings(clamp_k=0.25, clamp_history_sigma=1.0, clamp_history_min=8),
    DenoiserSettings(alpha=0.05, alpha_moments=0.5, history_cap=4, reproj_normal_cos=0.5,
                     reproj_depth_tolerance=20.0, reproj_min_weight=0.5),
], ids=["default", "clamp", "history-sigma", "tuned"])
@pytest.mark.parametrize("with_ids", [True, False])
@pytest.mark.parametrize("motion_kind", ["random", "smooth"])
def test_temporal_accumulate(case, settings, with_ids, motion_kind):
    """Random motion takes the per-pixel path; smooth motion (a constant fractional shift, as a camera
    pan gives) the vectorised one, whose footprints are adjacent columns."""
    hx, rng, depth, normal, ids, motion = case
    h, w = hx.H, hx.W
    if motion_kind == "smooth":
        motion = np.empty((h, w, 2), F)
        motion[...] = (0.37, -0.61)
    illum = heavy_tailed(rng, (h, w, 3))
    # previous frame: the same surfaces, slightly perturbed, some changed (disocclusions)
    prev_depth = depth * (1 + 0.01 * rng.random((h, w)).astype(F))
    changed = rng.random((h, w)) < 0.2
    prev_depth[changed] *= 1.5
    prev_normal = normal.copy()
    prev_ids = ids.copy()
    prev_ids[rng.random((h, w)) < 0.1] += 1
    prev_color = ref.history_decode(*ref.history_encode(rng.random((h, w, 3)).astype(F) * 2))  # as stored
    m1 = rng.random((h, w)).astype(F)
    prev_mom = np.stack([m1, m1 * m1 + rng.random((h, w)).astype(F), rng.integers(0, 40, (h, w)).astype(F)], -1)
    out_c = hx.buf(nbytes=12 * w * h)
    out_m = hx.buf(nbytes=12 * w * h)
    hx.passes.temporal_accumulate(hx.planes(illum), hx.buf(motion), hx.buf(depth), hx.half_planes(normal),
                                  hx.ids(ids) if with_ids else None, hx.buf(prev_depth.astype(F)),
                                  hx.half_planes(prev_normal), hx.ids(prev_ids) if with_ids else None,
                                  hx.history(prev_color), hx.moments(prev_mom), out_c, out_m, True, settings)
    want_c, want_m = ref.temporal_accumulate(illum, motion, depth, normal, ids if with_ids else None,
                                             prev_depth.astype(F), prev_normal, prev_ids if with_ids else None,
                                             prev_color, prev_mom, True, settings)
    close(hx.read(out_c, 3), want_c)
    close_moments(hx.read_moments(out_m), want_m)
    if h * w > 100:  # the case exercises every branch: accepted, fallback, disoccluded, sky
        lengths = want_m[..., 2]
        assert (lengths > 1).any() and (lengths == 1).any() and (lengths == 0).any()


@pytest.mark.parametrize("has_history,motion_kind", [(True, "random"), (True, "smooth"), (False, "random")],
                         ids=["history", "history-smooth", "first-frame"])
def test_albedo_accumulate(case, has_history, motion_kind):
    """albedo.cl against its twin: the accumulated albedo (4 half planes) and, in place, the albedo to
    demodulate by. The history mixes stable pixels, noisy ones (a mirror-following 1-spp albedo) and
    black ones, so full, partial and no demodulation all occur. Random motion takes the per-pixel path,
    smooth motion (a pan's constant fractional shift) the vectorised one."""
    hx, rng, depth, normal, ids, motion = case
    h, w = hx.H, hx.W
    if motion_kind == "smooth":
        motion = np.empty((h, w, 2), F)
        motion[...] = (0.37, -0.61)
    s = DenoiserSettings()
    albedo = ref.to_half(rng.random((h, w, 3)).astype(F))
    albedo[rng.random((h, w)) < 0.1] = 0
    prev_depth = depth * (1 + 0.01 * rng.random((h, w)).astype(F))
    prev_depth[rng.random((h, w)) < 0.2] *= 1.5
    prev_ids = ids.copy()
    prev_ids[rng.random((h, w)) < 0.1] += 1
    acc = rng.random((h, w, 3)).astype(F)
    la = ref.luminance(acc)
    m2 = la * la * (1 + rng.choice([0.0, 0.01, 0.1, 1.0], (h, w)).astype(F))  # relative std 0 .. 1
    prev_albedo = ref.to_half(np.concatenate([acc, m2[..., None]], -1))
    prev_mom = np.stack([la, m2, rng.integers(0, 40, (h, w)).astype(F)], -1)
    out = hx.half_planes(np.concatenate([albedo, np.full((h, w, 1), 7.0, F)], -1))  # in place: planes 0-2 in
    hx.passes.albedo_accumulate(out, hx.buf(motion), hx.buf(depth), hx.half_planes(normal), hx.ids(ids),
                                hx.buf(prev_depth.astype(F)), hx.half_planes(normal), hx.ids(prev_ids),
                                hx.half_planes(prev_albedo), hx.moments(prev_mom), has_history, s)
    want_hist = ref.albedo_accumulate(albedo, motion, depth, normal, ids, prev_depth.astype(F), normal,
                                      prev_ids, prev_albedo, prev_mom, has_history, s)
    got_hist = hx.read(out, 4, np.float16).astype(F)
    hit = np.isfinite(depth) & (depth < 1e30)
    close(got_hist[hit], want_hist[hit], rtol=2e-3, atol=2e-3)  # half: one ulp either way
    np.testing.assert_array_equal(got_hist[~hit][:, :3], albedo[~hit])  # misses keep their albedo
    # what demodulation divides by, and remodulation multiplies by: stable_albedo of the stored history
    want_eff = ref.stable_albedo(got_hist, s)
    illum = hx.buf(nbytes=12 * w * h)
    color = (rng.random((h, w, 3)) + 0.1).astype(F)
    hx.passes.demodulate(hx.buf(color), out, hx.buf(depth), illum, s, accumulated=True)
    close(hx.read(illum, 3), ref.demodulate(color, want_eff, None, depth, s.albedo_epsilon))
    back = hx.buf(nbytes=12 * w * h)
    hx.passes.remodulate(illum, out, hx.buf(depth), back, s, accumulated=True)
    close(hx.read_raw(back, (h, w, 3)), color)  # the exact inverse pair
    if has_history and h * w > 100:  # demodulation by the albedo, by a grey of its luminance, and between
        acc = want_hist[..., :3]
        grey = np.maximum(ref.luminance(acc), s.albedo_min_luminance)[..., None]
        d_acc, d_grey = np.abs(want_eff - acc).max(-1)[hit], np.abs(want_eff - grey).max(-1)[hit]
        colourful = (np.abs(acc - grey).max(-1) > 0.05)[hit]
        assert (colourful & (d_acc < 2e-3)).any() and (colourful & (d_grey < 2e-3)).any()
        assert (colourful & (d_acc > 0.01) & (d_grey > 0.01)).any()


@pytest.mark.parametrize("block,gated,motion_kind,relight,adaptive", [
    (2, False, "random", True, False), (4, True, "smooth", True, True), (4, False, "random", False, False),
    (7, True, "smooth", True, False), (4, True, "smooth", False, False), (2, False, "random", True, True),
    (7, False, "smooth", True, True)])
def test_temporal_gradient_and_antilag(case, block, gated, motion_kind, relight, adaptive):
    """gradient.cl (lambda, the relighting ratio and the adaptive gate's statistic per block) and
    temporal.cl reading them, against their twins. Half the previous frame's history is darker than the
    current frame (a light came on there), so lambda is 0 in some blocks and large in others, and the
    fixed-strength ratio is below 1 in some and at its limit in others. A second frame then reads the
    first one's statistic (the adaptive gate opens where the change goes on)."""
    hx, rng, depth, normal, ids, motion = case
    h, w = hx.H, hx.W
    s = DenoiserSettings(antilag_block=block, clamp_gated=gated, antilag_relight=relight,
                         antilag_relight_adaptive=adaptive, antilag_relight_strength=0.5 if not adaptive else 1.0)
    if motion_kind == "smooth":  # the vectorised path (block 2 and 4 divide VW = 16); random: per pixel
        motion = np.empty((h, w, 2), F)
        motion[...] = (0.37, -0.61)
    illum = heavy_tailed(rng, (h, w, 3))
    prev_depth = depth * (1 + 0.01 * rng.random((h, w)).astype(F))
    m1 = ref.luminance(illum) * np.where(np.arange(w)[None, :] < w // 2, F(1), F(0.2))
    # the history's variance (the noise allowance) varies: m2 = m1^2 (1 + noise)
    prev_mom = np.stack([m1, m1 * m1 * (1 + rng.random((h, w)).astype(F)), rng.integers(0, 40, (h, w)).astype(F)],
                        -1).astype(F)
    prev_mom[:14, :14, 2] = 0  # a corner without history: its blocks count no pixel (lambda 0, ratio 1, no e)
    prev_normal = normal.copy()
    turned = rng.random((h, w)) < 0.15  # some taps fail the normal test
    prev_normal[turned] = ref.to_half(-normal[turned])
    use_ids = block != 4 or gated  # one case without ids
    prev_ids = ids.copy()
    prev_ids[rng.random((h, w)) < 0.1] += 1
    gw, gh = hx.passes.gradient_grid(s)
    grad = hx.buf(nbytes=12 * gw * gh)
    args = (hx.buf(motion), hx.buf(depth), hx.half_planes(normal), hx.ids(ids) if use_ids else None,
            hx.buf(prev_depth.astype(F)), hx.half_planes(prev_normal), hx.ids(prev_ids) if use_ids else None)
    il = hx.planes(illum)
    hx.passes.temporal_gradient(il, *args, hx.moments(prev_mom), grad, s)
    ids_t, prev_ids_t = (ids, prev_ids) if use_ids else (None, None)
    want = ref.temporal_gradient(illum, motion, depth, normal, ids_t, prev_depth.astype(F), prev_normal, prev_ids_t,
                                 prev_mom, s)
    got = hx.read_raw(grad, (3, gh, gw))
    close(got, want, rtol=1e-3, atol=1e-4)
    prev_color = ref.history_decode(*ref.history_encode(rng.random((h, w, 3)).astype(F)))
    out_c, out_m = hx.buf(nbytes=12 * w * h), hx.buf(nbytes=12 * w * h)
    hx.passes.temporal_accumulate(il, *args, hx.history(prev_color), hx.moments(prev_mom), out_c, out_m, True, s,
                                  antilag=grad)
    want_c, want_m = ref.temporal_accumulate(illum, motion, depth, normal, ids_t, prev_depth.astype(F), prev_normal,
                                             prev_ids_t, prev_color, prev_mom, True, s, want)
    close(hx.read(out_c, 3), want_c, rtol=1e-3, atol=1e-4)
    close_moments(hx.read_moments(out_m), want_m, rtol=1e-3, atol=1e-4)
    if h * w > 1000:
        assert (want[0] == 0).any() and (want[0] > 0.3).any()
        if not adaptive:
            assert (want[1] < 1).any() and (want[1] > 1.5).any() and (want[1] == s.antilag_relight_max).any()
    # the next frame: the light keeps rising in the left half, the rest stays; the gate reads a stored
    # e: last frame's, half of it replaced by random values and a fifth by "none" (-1)
    illum2 = (illum * np.where(np.arange(w)[None, :, None] < w // 2, F(1.5), F(1))).astype(F)
    state = np.where(rng.random((gh, gw)) < 0.5, want[2], (rng.random((gh, gw)) * 2 * want[2].max()).astype(F))
    state = np.where(rng.random((gh, gw)) < 0.2, F(-1), state).astype(F)
    grad = hx.buf(np.concatenate([got[:2].ravel(), state.ravel()]).astype(F))
    hx.passes.temporal_gradient(hx.planes(illum2), *args, hx.moments(prev_mom), grad, s, has_state=True)
    want2 = ref.temporal_gradient(illum2, motion, depth, normal, ids_t, prev_depth.astype(F), prev_normal, prev_ids_t,
                                  prev_mom, s, prev_state=state)
    close(hx.read_raw(grad, (3, gh, gw)), want2, rtol=1e-3, atol=1e-4)
    if not adaptive:
        assert (want2[2] == -1).all()  # no e is kept
    elif h >= 14 and w >= 14:
        assert want2[2][0, 0] == -1 and (want2[2] >= 0).any()  # none where no pixel counted, else kept
        if h * w > 1000:  # the gate is closed without a state, open (partly) with one
            assert (want[1] == 1).all() and (want2[1] > 1.05).any()


def test_temporal_without_history_starts_every_pixel_at_one(case):
    hx, rng, depth, normal, ids, motion = case
    s = DenoiserSettings()
    illum = heavy_tailed(rng, (hx.H, hx.W, 3))
    out_c, out_m = hx.buf(nbytes=12 * hx.W * hx.H), hx.buf(nbytes=12 * hx.W * hx.H)
    zb = hx.buf(depth)
    nb = hx.half_planes(normal)
    hx.passes.temporal_accumulate(hx.planes(illum), None, zb, nb, None, zb, nb, None, hx.history(illum),
                                  hx.moments(np.zeros((hx.H, hx.W, 3), F)), out_c, out_m, False, s)
    close(hx.read(out_c, 3), illum)
    m = hx.read_moments(out_m)
    np.testing.assert_array_equal(m[..., 2], np.isfinite(depth).astype(F))


@pytest.mark.parametrize("settings", [DenoiserSettings(), DenoiserSettings(variance_radius=1, sigma_normal=16,
                                                                          sigma_depth=4.0, variance_min_history=8)],
                         ids=["default", "tuned"])
def test_estimate_variance(case, settings):
    hx, rng, depth, normal, *_ = case
    hx = Harness(hx.dev, hx.W, hx.H, settings)  # sigma_normal is a build constant
    h, w = hx.H, hx.W
    color = rng.random((h, w, 3)).astype(F) * 3
    m1 = rng.random((h, w)).astype(F)
    mom = np.stack([m1, m1 * m1 + rng.random((h, w)).astype(F), rng.integers(0, 8, (h, w)).astype(F)], -1)
    oc, ov = hx.buf(nbytes=12 * w * h), hx.buf(nbytes=4 * w * h)
    hx.passes.estimate_variance(hx.planes(color), hx.moments(mom), hx.buf(depth), hx.half_planes(normal), oc, ov,
                                settings)
    want_c, want_v = ref.estimate_variance(color, mom, depth, normal, settings)
    close(hx.read(oc, 3), want_c)
    close(hx.read(ov, 1), want_v)


@pytest.mark.parametrize("step", [1, 2, 4, 16])
def test_atrous(case, step):
    hx, rng, depth, normal, *_ = case
    h, w = hx.H, hx.W
    s = DenoiserSettings()
    color = heavy_tailed(rng, (h, w, 3), 0.3)
    var = (rng.random((h, w)) * 2).astype(F)
    length = rng.integers(0, 8, (h, w)).astype(F)  # both sigma_l: young (< variance_min_history) and temporal
    oc, ov = hx.buf(nbytes=12 * w * h), hx.buf(nbytes=4 * w * h)
    hx.passes.atrous(hx.planes(color), hx.buf(var), hx.lengths(length), hx.buf(depth), hx.half_planes(normal), oc, ov,
                     step, s)
    want_c, want_v = ref.atrous(color, var, length, depth, normal, step, s)
    close(hx.read(oc, 3), want_c)
    close(hx.read(ov, 1), want_v)


@pytest.mark.parametrize("min_history", [2, 5])
def test_atrous_takes_the_young_sigma_below_min_history(case, min_history):
    """sigma_luminance where a pixel's history holds variance_min_history frames (its variance is the temporal
    one), sigma_luminance_young where it is shorter (the boosted spatial estimate): on both implementations, a
    mixed frame equals, pixel by pixel, the uniform runs with either sigma, and the two sigmas differ."""
    hx, rng, depth, normal, *_ = case
    h, w = hx.H, hx.W
    s = DenoiserSettings(variance_min_history=min_history, sigma_luminance=1.5, sigma_luminance_young=6.0)
    color = heavy_tailed(rng, (h, w, 3), 0.3)
    var = (rng.random((h, w)) * 2).astype(F)
    length = rng.integers(0, 2 * min_history, (h, w)).astype(F)
    young = length < min_history

    def both(lengths, settings):
        oc, ov = hx.buf(nbytes=12 * w * h), hx.buf(nbytes=4 * w * h)
        hx.passes.atrous(hx.planes(color), hx.buf(var), hx.lengths(lengths), hx.buf(depth), hx.half_planes(normal),
                         oc, ov, 2, settings)
        return hx.read(oc, 3), ref.atrous(color, var, lengths, depth, normal, 2, settings)[0]

    mixed = both(length, s)
    old = both(np.full((h, w), F(min_history)), s)
    new = both(np.zeros((h, w), F), s)
    same_young = both(np.full((h, w), F(min_history)), s.replace(sigma_luminance=s.sigma_luminance_young))
    for got, want_old, want_new, want_young in zip(mixed, old, new, same_young, strict=True):
        np.testing.assert_array_equal(got[~young], want_old[~young])
        np.testing.assert_array_equal(got[young], want_new[young])
        np.testing.assert_array_equal(want_new, want_young)  # young: exactly sigma_luminance_young
    if h * w >= 64:  # the two sigmas give different pictures (a pixel with neighbours to weigh)
        assert np.abs(old[1] - new[1])[np.isfinite(depth)].max() > 1e-3


@pytest.mark.parametrize("block,max_ratio,min_history", [(8, 1.25, 4), (3, 4.0, 4), (1, 1.5, 1), (64, 1.25, 2)])
def test_energy_correction(case, block, max_ratio, min_history):
    """energy_blocks' sums and ratios, and remodulate multiplying by them (bilinear), against the twin."""
    hx, rng, depth, *_ = case
    h, w = hx.H, hx.W
    s = DenoiserSettings(energy_block=block, energy_max=max_ratio, variance_min_history=min_history)
    acc = heavy_tailed(rng, (h, w, 3), 0.3) + F(0.05)
    filt = (acc * rng.uniform(0.4, 1.8, (h, w, 1))).astype(F)  # some blocks past the limit, some within it
    filt[: h // 2, : w // 3] = 0  # blocks with nothing filtered: ratio 1
    mom = np.stack([acc[..., 0], acc[..., 0] ** 2, rng.integers(0, 8, (h, w)).astype(F)], -1)
    length = ref.to_half(mom[..., 2])
    mb, zb = hx.moments(mom), hx.buf(depth)
    gw, gh = hx.passes.energy_grid(s)
    blocks = hx.buf(nbytes=4 * gw * gh)
    hx.passes.energy_blocks(hx.planes(acc), zb, mb, blocks, s, finish=False)
    sums = ref.energy_sums(acc, depth, length, block, min_history)
    assert sums.shape == (gh, gw)
    close(hx.read_raw(blocks, (gh, gw)), sums)
    hx.passes.energy_blocks(hx.planes(filt), zb, mb, blocks, s, finish=True)
    ratio = hx.read_raw(blocks, (gh, gw))
    want = ref.energy_ratio(sums, filt, depth, length, block, min_history, max_ratio)
    close(ratio, want)
    assert ratio.min() >= 1 / max_ratio - 1e-6 and ratio.max() <= max_ratio + 1e-6
    counted = (ref.energy_sums(filt, depth, length, block, min_history) > 0) & (sums > 0)
    np.testing.assert_array_equal(ratio[~counted], 1.0)  # nothing to compare: left alone
    out = hx.buf(nbytes=12 * w * h)
    hx.passes.remodulate(hx.planes(filt), None, zb, out, s, energy=blocks)
    gain = ref.antilag_at(want, h, w, block)
    hit = ref.hit_mask(depth)
    close(hx.read_raw(out, (h, w, 3)), np.where(hit[..., None], filt * gain[..., None], filt))


@pytest.mark.parametrize("vw", [1, 8])
def test_energy_gain_at_other_vector_widths(cl_device, vw):
    """remodulate's energy gain at VW = 1 (the GPU code path: one pixel per work-item) and 8, on widths
    within one work-item's row, wrapping once and narrower than VW, against the twin."""
    from denoiser import Device

    dev = Device.select(cl_device.info.spec, vector_width=vw)
    for w, h, block in ((37, 11, 8), (64, 5, 3), (5, 7, 2), (1, 9, 4)):
        rng = np.random.default_rng(w + 100 * h)
        depth, *_ = random_gbuffer(rng, h, w)
        hx = Harness(dev, w, h)
        s = DenoiserSettings(energy_block=block)
        gw, gh = hx.passes.energy_grid(s)
        ratio = rng.uniform(0.8, 1.25, (gh, gw)).astype(F)
        illum = rng.random((h, w, 3)).astype(F)
        out = hx.buf(nbytes=12 * w * h)
        hx.passes.remodulate(hx.planes(illum), None, hx.buf(depth), out, s, energy=hx.buf(ratio))
        gain = ref.antilag_at(ratio, h, w, block)
        want = np.where(ref.hit_mask(depth)[..., None], illum * gain[..., None], illum)
        close(hx.read_raw(out, (h, w, 3)), want)


def test_energy_ratio_restores_block_sums():
    """With one block, what the ratio is for: the corrected image has the accumulated one's luminance
    sum over the counted pixels (independently of how the twin computes it)."""
    rng = np.random.default_rng(3)
    h, w = 8, 8
    depth = np.ones((h, w), F)
    depth[0, :3] = np.inf
    length = np.full((h, w), 10, F)
    length[7, :] = 1  # too young: not counted
    acc = rng.random((h, w, 3)).astype(F)
    filt = (acc * 0.9).astype(F)
    filt[7] *= 5  # a bright young row does not move the ratio
    ratio = ref.energy_ratio(ref.energy_sums(acc, depth, length, 8, 4), filt, depth, length, 8, 4, 1.25)
    counted = np.isfinite(depth) & (length >= 4)
    weights = np.array(LUMINANCE_WEIGHTS, np.float64)
    np.testing.assert_allclose(float(ratio[0, 0]) * (filt[counted] @ weights).sum(), (acc[counted] @ weights).sum(),
                               rtol=1e-5)
    np.testing.assert_allclose(ratio[0, 0], 1 / 0.9, rtol=1e-5)


@pytest.mark.parametrize("sigma_normal", [0, 1, 7, 100, 1023, 1024])
def test_atrous_every_normal_exponent(cl_device, sigma_normal):
    """The normal weight's exponent is a build constant and pow_int's squaring loop runs its bit length
    (SIGMA_NORMAL_BITS): exponents with one bit, several, all ten low bits, the largest allowed and 0
    (no normal weight) each give the twin's weights. The normals vary a little within each region, so
    nd^sigma_n spans (0, 1] and every bit of the exponent changes the result."""
    w, h = 37, 23
    rng = np.random.default_rng(sigma_normal + 1)
    depth, normal, *_ = random_gbuffer(rng, h, w)
    s = DenoiserSettings(sigma_normal=sigma_normal)
    hx = Harness(cl_device, w, h, s)
    color = heavy_tailed(rng, (h, w, 3), 0.3)
    var = (rng.random((h, w)) * 2).astype(F)
    normal = ref.to_half(normal)
    length = rng.integers(0, 8, (h, w)).astype(F)
    oc, ov = hx.buf(nbytes=12 * w * h), hx.buf(nbytes=4 * w * h)
    hx.passes.atrous(hx.planes(color), hx.buf(var), hx.lengths(length), hx.buf(depth), hx.half_planes(normal), oc, ov,
                     1, s)
    want_c, want_v = ref.atrous(color, var, length, depth, normal, 1, s)
    close(hx.read(oc, 3), want_c)
    close(hx.read(ov, 1), want_v)


def test_atrous_structured_edge_and_sky(cl_device):
    """Two planes meeting at a depth edge plus a sky band: nothing leaks across, sky passes through."""
    w, h = 48, 20
    hx = Harness(cl_device, w, h)
    depth = np.full((h, w), 3.0, F)
    depth[:, w // 2:] = 9.0
    depth[:3] = np.inf
    normal = np.zeros((h, w, 3), F)
    normal[3:, :, 2] = 1
    color = np.zeros((h, w, 3), F)
    color[:, : w // 2] = 1.0
    color[:, w // 2:] = 5.0
    color[:3] = (0.2, 0.3, 0.9)
    var = np.full((h, w), 4.0, F)
    s = DenoiserSettings()
    oc, ov = hx.buf(nbytes=12 * w * h), hx.buf(nbytes=4 * w * h)
    length = np.full((h, w), 8.0, F)
    hx.passes.atrous(hx.planes(color), hx.buf(var), hx.lengths(length), hx.buf(depth),
                     hx.half_planes(ref.to_half(normal)), oc, ov, 2, s)
    got = hx.read(oc, 3)
    close(got, ref.atrous(color, var, length, depth, ref.to_half(normal), 2, s)[0])
    np.testing.assert_allclose(got[3:, : w // 2], 1.0, rtol=1e-5)
    np.testing.assert_allclose(got[3:, w // 2:], 5.0, rtol=1e-5)
    np.testing.assert_array_equal(got[:3], color[:3])


def test_sigma_normal_is_a_build_constant(cl_device):
    hx = Harness(cl_device, 8, 4)
    built = DenoiserSettings().sigma_normal
    with pytest.raises(ValueError, match=f"sigma_normal: these kernels were built for {built}"):
        hx.passes.atrous(None, None, None, None, None, None, None, 1, DenoiserSettings(sigma_normal=2 * built))


def test_reference_pow_int_and_exp2_cut():
    b = np.array([0.0, 0.5, 0.999, 1.0], F)
    np.testing.assert_allclose(ref.pow_int(b, 128), b.astype(np.float64) ** 128, rtol=1e-5)
    np.testing.assert_array_equal(ref.pow_int(b, 0), 1.0)
    np.testing.assert_array_equal(ref.exp2_cut(np.array([-60.0, -1.0], F)), [2.0 ** -50, 0.5])


def test_kernel_specs_match_the_kernel_signatures():
    """Each KernelSpec's buffer names, in order, then one struct of its type: as the source declares."""
    import re

    import kernels
    from denoiser import params

    for spec in params.ALL_KERNELS:
        src = kernels.source(spec.file)
        m = re.search(r"__kernel\s+void\s+" + spec.name + r"\s*\(([^)]*)\)", src)
        assert m, f"{spec.file}: no kernel {spec.name}"
        args = m.group(1)
        macro = re.fullmatch(r"\s*(\w+_ARGS)\s*", args)
        if macro:  # the macro holds the list
            args = re.search(r"#define " + macro.group(1) + r"((?:.*\\\n)*.*)", src).group(1).replace("\\\n", " ")
        names = [re.findall(r"\w+", a)[-1] for a in args.split(",")]
        assert names[:-1] == list(spec.buffers), spec.name
        assert re.search(r"const\s+" + spec.params.name + r"\s+p\s*$", args.split(",")[-1].strip()), spec.name


def test_param_structs_have_the_device_layout(cl_device):
    from pyopencl.tools import match_dtype_to_c_struct

    from denoiser import params

    for struct in dict.fromkeys(k.params for k in params.ALL_KERNELS):
        dtype, decl = match_dtype_to_c_struct(cl_device.device, struct.name, struct.dtype)
        assert dtype == struct.dtype and dtype.itemsize == 4 * len(struct.dtype.names), struct.name


def test_param_struct_pack_names_every_field():
    from denoiser import params

    rec = params.OUTLIER_PARAMS.pack(W=3, H=2, radius=1, k=2.5)
    assert rec["W"] == 3 and rec["k"] == np.float32(2.5)
    with pytest.raises(TypeError, match="missing \\['k'\\], unknown \\['kk'\\]"):
        params.OUTLIER_PARAMS.pack(W=3, H=2, radius=1, kk=2.5)
    assert "float k;" in params.OUTLIER_PARAMS.c_typedef() and "} OutlierParams;" in params.OUTLIER_PARAMS.c_typedef()
