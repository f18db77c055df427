"""Re-shaded samples, the true temporal gradients of A-SVGF (Frame.reshade, trace.cl's trace_reshade,
gradient.cl's reshade_gradient): the tracer's samples cancel the sampling noise exactly where only the
camera moved, the kernel matches its numpy twin, the denoiser follows a change the block means miss, and
bad samples are refused before they touch the history."""

from __future__ import annotations

import numpy as np
import pytest
from cl_helpers import F, Harness
from test_antilag import SWITCH, H, W, brightness, light_switch

from denoiser import Denoiser, DenoiserSettings, Frame, InvalidArgument, ReferenceDenoiser
from denoiser import reference as ref
from denoiser.frame import Reshade


def luma(c):
    return c @ np.array([0.2126, 0.7152, 0.0722], np.float32)


@pytest.fixture(scope="module")
def tracer_frames(cl_device):
    from tracer import PathTracer, scenes

    out = {}
    for name in ("room", "fence"):  # room: only the camera moves; fence: a light sweeps over it
        pt = PathTracer(scenes.get(name), 40, 24, max_depth=2, seed=5, device=cl_device)
        out[name] = (pt, [pt.render(f, reshade_block=4) for f in range(6, 10)])
    return out


def test_the_samples_cancel_the_noise_where_only_the_camera_moved(tracer_frames):
    for name, (_, frames) in tracer_frames.items():
        changed = []
        for fr in frames:
            r = fr.reshade
            assert r.block == 4 and r.pixel.shape == (6, 10) and (r.pixel >= 0).all()
            by, bx = np.indices(r.pixel.shape)
            assert ((r.pixel % 40) // 4 == bx).all() and ((r.pixel // 40) // 4 == by).all()  # inside its block
            cur = fr.color.reshape(-1, 3)[r.pixel]
            changed.append(float(np.mean(np.any(cur != r.color, axis=-1))))
        if name == "room":  # the same random numbers and primary ray in the same lighting: bit for bit
            assert max(changed) == 0.0, changed
        else:
            assert min(changed) > 0.3, changed
        # the sample positions move from frame to frame (a fixed one would leave the same pixels unseen)
        assert (frames[0].reshade.pixel != frames[1].reshade.pixel).mean() > 0.5


def test_reshade_needs_one_sample_per_pixel(cl_device):
    from tracer import PathTracer, scenes

    pt = PathTracer(scenes.get("cornell"), 8, 8, max_depth=1, device=cl_device)
    with pytest.raises(ValueError, match="reshade_block: expected 0 .* with spp 1, got 4 with spp 2"):
        pt.render(1, spp=2, reshade_block=4)
    with pytest.raises(ValueError, match="reshade_block"):
        pt.render(1, reshade_block=17)


def random_samples(rng, gh, gw):
    """Re-shaded luminances on a block grid: changes of every size (none, half, double, to black), a fifth
    of the blocks without a sample, one black sample."""
    lc = (rng.random((gh, gw)) ** 3 * 4).astype(F)
    lo = (lc * rng.choice([1.0, 1.0, 0.5, 2.0, 0.0], (gh, gw))).astype(F)
    lc[rng.random((gh, gw)) < 0.2] = -1  # blocks without a sample
    lo[lc < 0] = -1
    lc[0, 0], lo[0, 0] = 0.0, 0.0  # a black sample: no maximum, no lambda of its own
    return np.stack([lc, lo]).astype(F)


@pytest.mark.parametrize("radius", [0, 1, 2])
@pytest.mark.parametrize("size", [(37, 23), (64, 16), (5, 3), (1, 1)], ids=lambda s: f"{s[0]}x{s[1]}")
def test_reshade_gradient_matches_numpy(cl_device, size, radius):
    w, h = size
    hx = Harness(cl_device, w, h)
    s = DenoiserSettings(antilag_reshade_radius=radius)
    gw, gh = hx.passes.gradient_grid(s)
    rng = np.random.default_rng(w * 31 + h + radius)
    samples = random_samples(rng, gh, gw)
    buf = hx.buf(np.concatenate([samples.ravel(), np.full(gw * gh, 7.0, F)]))
    hx.passes.reshade_gradient(buf, s)
    got = hx.read_raw(buf, (3, gh, gw))
    want = ref.reshade_lambda(samples, s)
    np.testing.assert_array_equal(got[:2], samples)  # the luminances are read, not written
    np.testing.assert_allclose(got[2], want, rtol=1e-5, atol=1e-6)
    if gw * gh > 20:
        assert (want > 0.3).any() and (radius > 0 or ((want == -1).any() and (want == 0).any()))
    if radius == 0:  # one block alone: its own relative change
        lc, lo = samples
        own = lc > 0
        np.testing.assert_allclose(want[own], np.abs(lc - lo)[own] / np.maximum(lc, lo)[own], rtol=1e-6)


@pytest.mark.parametrize("gate", [0.05, 0.0])
def test_temporal_gradient_with_samples_matches_numpy(cl_device, gate):
    """temporal_gradient reading the samples' lambda: lambda raised to it, the adaptive gate opened by it."""
    from cl_helpers import heavy_tailed, random_gbuffer

    w, h = 48, 32
    hx = Harness(cl_device, w, h)
    rng = np.random.default_rng(5)
    depth, normal, ids, motion = random_gbuffer(rng, h, w)
    normal = ref.to_half(normal)
    motion[...] = (0.37, -0.61)
    s = DenoiserSettings(antilag_reshade_gate=gate)
    gw, gh = hx.passes.gradient_grid(s)
    illum = heavy_tailed(rng, (h, w, 3))
    m1 = ref.luminance(illum) * F(0.8)
    prev_mom = np.stack([m1, m1 * m1 * 1.5, np.full((h, w), 10, F)], -1).astype(F)
    samples = random_samples(rng, gh, gw)
    lam_s = ref.reshade_lambda(samples, s)
    state = (rng.random((gh, gw)) * 0.01).astype(F)  # a gate mostly shut
    grad = hx.buf(np.concatenate([np.zeros(2 * gw * gh, F), state.ravel()]))
    sbuf = hx.buf(np.concatenate([samples.ravel(), np.zeros(gw * gh, F)]))
    hx.passes.reshade_gradient(sbuf, s)
    args = (hx.buf(motion), hx.buf(depth), hx.half_planes(normal), hx.ids(ids), hx.buf(depth),
            hx.half_planes(normal), hx.ids(ids), hx.moments(prev_mom), grad, s)
    hx.passes.temporal_gradient(hx.planes(illum), *args, has_state=True, reshade=sbuf)
    got = hx.read_raw(grad, (3, gh, gw))
    want = ref.temporal_gradient(illum, motion, depth, normal, ids, depth, normal, ids, prev_mom, s,
                                 prev_state=state, reshade_lam=lam_s)
    np.testing.assert_allclose(got, want, rtol=1e-3, atol=1e-4)
    plain = ref.temporal_gradient(illum, motion, depth, normal, ids, depth, normal, ids, prev_mom, s,
                                  prev_state=state)
    assert (want[0] >= plain[0]).all() and (want[0] > plain[0]).any()
    opened = (want[1] > plain[1] * 1.01).any()
    assert opened == (gate > 0)  # the gate opens only with antilag_reshade_gate > 0


def reshaded(seq, rate=None, every=1.0):
    """`seq`'s frames with perfect re-shaded samples: the previous scene's colour is the frame's own,
    divided by `rate(t)`, the light's gain from frame t - 1 to t (None: no change)."""
    rng = np.random.default_rng(7)
    out = []
    for f, clean, hit in seq:
        gh, gw = -(-H // 4), -(-W // 4)
        by, bx = np.indices((gh, gw))
        pixel = ((by * 4 + rng.integers(0, 4, (gh, gw))) * W + bx * 4 + rng.integers(0, 4, (gh, gw))).astype(np.int32)
        pixel[rng.random((gh, gw)) >= every] = -1
        old = f.color.reshape(-1, 3)[np.maximum(pixel, 0)].copy()
        if rate is not None:
            old /= F(rate(f.index))
        out.append((Frame(f.color, f.gbuffer, index=f.index, reshade=Reshade(4, pixel, old.astype(F))), clean, hit))
    return out


def run(impl, settings, seq):
    den = Denoiser(W, H, settings, device=impl) if impl is not None else ReferenceDenoiser(W, H, settings)
    return [den.denoise(f) for f, _, _ in seq]


def test_the_samples_see_a_change_the_block_means_miss(impl):
    """A light 1.5x brighter from frame SWITCH on: mostly within the block means' noise allowance (noise_k 2
    standard errors of a 16-sample 1-spp mean), so without the samples history lags; the samples see the
    step exactly (lambda = 1 - 1 / 1.5 on that frame) and history follows it faster. Temporal accumulation
    alone: à-trous with energy_block 0 darkens a young history's heavy-tailed 1-spp mean, which would
    hide what the gradient does (the energy correction is what undoes that)."""
    seq = reshaded(light_switch(gain=1.5), rate=lambda t: 1.5 if t == SWITCH else 1.0)
    base = DenoiserSettings.temporal_only(clamp_history=False, antilag_relight=False, energy_block=0)
    on, off = run(impl, base, seq), run(impl, base.replace(antilag_reshade=False), seq)
    for t in (SWITCH + 1, SWITCH + 2):
        lag_on, lag_off = abs(1 - brightness(on, seq, t)), abs(1 - brightness(off, seq, t))
        assert lag_on < 0.85 * lag_off, (t, lag_on, lag_off)
    np.testing.assert_array_equal(on[SWITCH - 1], off[SWITCH - 1])  # no change seen before it: the same


def test_samples_that_see_no_change_leave_a_static_scene_alone(impl):
    """lambda is raised, never lowered: with samples equal to the frame's own the output is the one
    without samples, bit for bit."""
    seq = reshaded(light_switch(gain=1.0), every=0.8)
    s = DenoiserSettings()
    on, off = run(impl, s, seq), run(impl, s.replace(antilag_reshade=False), seq)
    for a, b in zip(on, off, strict=True):
        np.testing.assert_array_equal(a, b)
    if impl is not None:  # the samples live in a scratch buffer while it is free: no device memory of their own
        with_samples, without = Denoiser(W, H, s, device=impl), Denoiser(W, H, s, device=impl)
        for f, _, _ in seq[:3]:
            with_samples.denoise(f)
            without.denoise(Frame(f.color, f.gbuffer, index=f.index))
        assert with_samples.memory_bytes() == without.memory_bytes()


def test_both_implementations_agree_on_tracer_frames(tracer_frames, cl_device):
    _, frames = tracer_frames["fence"]
    s = DenoiserSettings()
    cl, np_, off = Denoiser(40, 24, s, device=cl_device), ReferenceDenoiser(40, 24, s), ReferenceDenoiser(
        40, 24, s.replace(antilag_reshade=False))
    for fr in frames:
        a, b, c = cl.denoise(fr), np_.denoise(fr), off.denoise(fr)
        np.testing.assert_allclose(a, b, rtol=2e-3, atol=2e-3 * float(np.abs(b).max()))
    assert np.abs(b - c).max() > 1e-4 * float(np.abs(c).max())  # the samples did change something


def test_bad_samples_are_refused_and_lose_nothing(cl_device):
    seq = reshaded(light_switch(gain=1.0))
    f0, f1, f2 = (f for f, _, _ in seq[:3])
    r = f1.reshade
    with pytest.raises(InvalidArgument, match=r"reshade.pixel: block \(1, 0\) names pixel 0, which is not inside"):
        Frame(f1.color, f1.gbuffer, reshade=Reshade(4, np.where(np.arange(r.pixel.size).reshape(r.pixel.shape) == 1,
                                                                  0, r.pixel).astype(np.int32), r.color))
    with pytest.raises(InvalidArgument, match="reshade.color: expected shape"):
        Frame(f1.color, f1.gbuffer, reshade=Reshade(4, r.pixel, r.color[:-1]))
    minus2 = np.where(r.pixel == r.pixel[0, 2], -2, r.pixel).astype(np.int32)  # only -1 means "none"
    with pytest.raises(InvalidArgument, match=r"reshade.pixel: block \(2, 0\) names pixel -2"):
        Frame(f1.color, f1.gbuffer, reshade=Reshade(4, minus2, r.color))
    with pytest.raises(InvalidArgument, match="reshade.block: expected an int in"):
        Frame(f1.color, f1.gbuffer, reshade=Reshade(1, r.pixel, r.color))
    bad = r.color.copy()
    bad[0, 0] = np.nan
    assert Frame(f1.color, f1.gbuffer, reshade=Reshade(4, r.pixel, bad)).stats["reshade"] == 3
    # samples per 8x8 block for a denoiser of 4x4 blocks: refused before anything runs
    g8, w8 = -(-H // 8), -(-W // 8)
    by, bx = np.indices((g8, w8))
    r8 = Reshade(8, (by * 8 * W + bx * 8).astype(np.int32), np.zeros((g8, w8, 3), F))
    den, clean = Denoiser(W, H, device=cl_device), Denoiser(W, H, device=cl_device)
    want = [clean.denoise(f) for f in (f0, f1, f2)]
    den.denoise(f0)
    with pytest.raises(InvalidArgument, match="one per 8x8 block, the settings' antilag_block is 4"):
        den.denoise(Frame(f1.color, f1.gbuffer, index=1, reshade=r8))
    assert den.frames == 1
    for f, w_ in zip((f1, f2), want[1:], strict=True):
        np.testing.assert_array_equal(den.denoise(f), w_)


def test_samples_round_trip_through_the_canonical_exr(tmp_path, tracer_frames):
    """write_canonical stores the samples as reshade.R/G/B (float32, NaN without a sample, also in a half
    file); read_frame and read_canonical give them back bit for bit, grouped by the block asked for."""
    from denoiser.io import read_frame, write_canonical
    from denoiser.io.canonical import RESHADE_BLOCK, RESHADE_CHANNELS, read_canonical, read_channels

    assert RESHADE_BLOCK == DenoiserSettings().antilag_block
    _, frames = tracer_frames["fence"]
    fr = frames[1]
    fr = Frame(fr.color, fr.gbuffer, index=fr.index,
               reshade=Reshade(4, np.where(np.arange(fr.reshade.pixel.size).reshape(fr.reshade.pixel.shape) % 7 == 0,
                                            -1, fr.reshade.pixel).astype(np.int32), fr.reshade.color))
    for half in (False, True):
        p = tmp_path / f"f{half}.exr"
        write_canonical(p, fr, half=half)
        ch = read_channels(p)
        assert all(ch[c].dtype == np.float32 for c in RESHADE_CHANNELS)
        assert np.isfinite(ch["reshade.R"]).sum() == (fr.reshade.pixel >= 0).sum()
        for back in (read_frame(p, index=fr.index), read_canonical(p, index=fr.index)):
            has = fr.reshade.pixel >= 0
            np.testing.assert_array_equal(back.reshade.pixel, fr.reshade.pixel)
            np.testing.assert_array_equal(back.reshade.color[has], fr.reshade.color[has])
    two = read_frame(tmp_path / "fFalse.exr", reshade_block=2)  # finer blocks: each holds at most one
    assert two.reshade.block == 2 and (two.reshade.pixel >= 0).sum() == (fr.reshade.pixel >= 0).sum()
    assert read_frame(tmp_path / "fFalse.exr", reshade_block=None).reshade is None


def test_samples_for_a_smaller_block_are_skipped_with_a_warning_or_refused(tmp_path, tracer_frames, caplog):
    from denoiser.io import FrameFormatError, read_frame, write_canonical
    from denoiser.io.canonical import ReshadeBlockError, read_canonical

    _, frames = tracer_frames["fence"]
    p = tmp_path / "f.exr"
    write_canonical(p, frames[0])
    with caplog.at_level("WARNING", logger="svgf.io"):
        fr = read_frame(p, reshade_block=8, log_key="seq")
        read_frame(p, reshade_block=8, log_key="seq")
    assert fr.reshade is None
    said = [r.getMessage() for r in caplog.records if "reshade" in r.getMessage()]
    assert len(said) == 1 and "8x8" in said[0] and "denoising without them" in said[0]
    with pytest.raises(ReshadeBlockError, match="set antilag_block"):
        read_canonical(p, reshade_block=8)
    # a sample finite in some channels only is a broken file
    from denoiser.io.canonical import _write as write_channels
    from denoiser.io.canonical import read_channels

    ch = read_channels(p)
    y, x = np.argwhere(np.isfinite(ch["reshade.R"]))[0]
    ch["reshade.G"][y, x] = np.nan
    write_channels(tmp_path / "bad.exr", ch, "zip")
    with pytest.raises(FrameFormatError, match=r"reshade: pixel .* some of"):
        read_frame(tmp_path / "bad.exr")


def test_svgf_denoise_uses_the_samples_of_its_input(tmp_path, tracer_frames, cl_device):
    """`svgf denoise` on the tracer's EXRs (with samples) gives what the library gives for the frames with
    their samples, not without (fence: the samples change the gradient); --no-antilag-reshade reads none."""
    from click.testing import CliRunner

    from denoiser.io import read_color, write_canonical
    from svgf.cli import cli

    _, frames = tracer_frames["fence"]
    for fr in frames:
        write_canonical(tmp_path / "in" / f"frame_{fr.index:04d}.exr", fr)
    with_s, without = Denoiser(40, 24, device=cl_device), Denoiser(40, 24, device=cl_device)
    want = [with_s.denoise(fr) for fr in frames][-1]
    plain = [without.denoise(Frame(fr.color, fr.gbuffer, index=fr.index)) for fr in frames][-1]
    assert not np.array_equal(want, plain)
    for args, expect in (((), want), (("--no-antilag-reshade",), plain)):
        out = tmp_path / f"out{len(args)}"
        res = CliRunner().invoke(cli, ["denoise", str(tmp_path / "in" / "frame_####.exr"), "-o", str(out), "--float",
                                        "-q", *args, *(["--device", cl_device.info.spec] if cl_device else [])])
        assert res.exit_code == 0, res.output
        got = read_color(out / f"frame_{frames[-1].index:04d}.exr")
        np.testing.assert_array_equal(got, expect)


def test_the_service_does_not_read_samples_from_exr_bodies(tracer_frames, tmp_path):
    """Its worker processes do not carry them: an EXR body with reshade channels is denoised without."""
    from denoiser.io import write_canonical
    from server.codec import decode_frame

    _, frames = tracer_frames["fence"]
    write_canonical(tmp_path / "f.exr", frames[0])
    fr = decode_frame((tmp_path / "f.exr").read_bytes(), 0, max_size=(4096, 4096))
    assert fr.reshade is None


def test_reshade_planes_edge_blocks_inf_and_bad_block():
    """Blocks cut by the frame's edge keep their samples; an infinite sample is a sample (Frame sanitizes its
    radiance), NaN is none; a block outside 2..16 is a FrameFormatError."""
    from denoiser import GBuffer
    from denoiser.io import FrameFormatError
    from denoiser.io.canonical import reshade_from_planes

    h, w = 7, 10  # blocks of 4: 2 x 3, the last row and column cut
    planes = [np.full((h, w), np.nan, np.float32) for _ in range(3)]
    for p in planes:
        p[6, 9] = 2.0  # the corner block's only pixel row and column inside the frame
        p[1, 2] = 0.5
    planes[0][1, 2] = np.inf
    rs = reshade_from_planes(planes, 4, "x")
    assert rs.pixel[1, 2] == 6 * w + 9 and rs.pixel[0, 0] == 1 * w + 2 and (rs.pixel >= 0).sum() == 2
    n = np.zeros((h, w, 3), np.float32)
    n[..., 2] = 1
    fr = Frame(np.zeros((h, w, 3), np.float32), GBuffer(normal=n, depth=np.ones((h, w), np.float32)), reshade=rs)
    assert np.isfinite(fr.reshade.color).all() and fr.stats.get("reshade") == 1
    with pytest.raises(FrameFormatError, match="block 1"):
        reshade_from_planes(planes, 1, "x")
