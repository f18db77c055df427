"""The `quality` preset's temporal stabiliser: the OpenCL pass against its numpy twin, its
scenarios on both, its settings, and the whole preset (OIDN + stabiliser) against OIDN alone."""

from __future__ import annotations

import numpy as np
import pytest

from datasets_gen import synthetic
from denoiser import Frame
from denoiser.reference import ReferenceStabilizer
from denoiser.stabilize import PRESETS, QualityDenoiser, Stabilizer, StabilizerSettings, make_denoiser

F = np.float32


@pytest.fixture
def make(impl):
    return lambda w, h, s=None: Stabilizer(w, h, s, device=impl) if impl else ReferenceStabilizer(w, h, s)


def _noisy_base(clean, rng, sigma=0.15):
    """A stand-in for a per-frame denoiser's output: the clean image with independent residue."""
    return (clean * (1 + sigma * rng.standard_normal(clean.shape))).clip(0).astype(F)


@pytest.mark.parametrize("size", [(37, 23), (64, 48), (17, 1), (1, 19)])
@pytest.mark.parametrize("settings", [StabilizerSettings(), StabilizerSettings(alpha=0.6, box_radius=2, box_k=0.5,
                                                                           gate_threshold=0.02, gate_gain=10.0,
                                                                           relight_block=5, relight_tolerance=0.0),
                                      StabilizerSettings(relight_block=0)])
def test_opencl_equals_numpy(cl_device, size, settings):
    w, h = size
    rng = np.random.default_rng(w * h)
    cl_s, np_s = Stabilizer(w, h, settings, device=cl_device), ReferenceStabilizer(w, h, settings)
    for f, clean in synthetic.sequence(w, h, 4, speed=1.5, seed=5):
        base = _noisy_base(clean, rng)
        a, b = cl_s.step(f, base), np_s.step(f, base)
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(cl_s.history_length(), np_s.history_length(), rtol=1e-5, atol=1e-6)


def test_first_frame_and_misses_pass_through(make):
    (f, clean), = synthetic.sequence(48, 32, 1, seed=1)
    base = _noisy_base(clean, np.random.default_rng(0))
    out = make(48, 32).step(f, base)
    np.testing.assert_array_equal(out, base)


def test_static_sequence_flickers_less_and_stays_unbiased(make):
    """Independent residue per frame on a still scene: the stabilised frames differ far less from one
    frame to the next and from the clean image, and keep its brightness."""
    w, h, rng = 48, 32, np.random.default_rng(3)
    st = make(w, h)
    seq = synthetic.sequence(w, h, 10, speed=0.0, seed=4)
    raw, stab = [], []
    for f, clean in seq:
        base = _noisy_base(clean, rng)
        raw.append(base)
        stab.append(st.step(f, base))
    hit = ~seq[-1][0].gbuffer.miss_mask()
    clean = seq[-1][1]
    flicker = [np.mean(np.abs(x[-1] - x[-2])[hit]) for x in (raw, stab)]
    err = [np.mean(((x[-1] - clean) ** 2)[hit]) for x in (raw, stab)]
    assert flicker[1] < 0.5 * flicker[0] and err[1] < 0.5 * err[0]
    assert abs(stab[-1][hit].mean() / clean[hit].mean() - 1) < 0.02


def test_a_change_of_lighting_is_followed_at_once_with_the_gate(make):
    """The gate: after a step change of brightness over texture the output is at the new level at once;
    the box alone (without the gate and the relighting ratio) lags behind on textured pixels."""
    w, h = 40, 24
    gated = StabilizerSettings(gate_threshold=0.3, gate_gain=8.0, relight_block=0)
    (f, clean), = synthetic.sequence(w, h, 1, seed=2)
    hit = ~f.gbuffer.miss_mask()
    means = []
    for s in (gated, StabilizerSettings(relight_block=0)):
        st = make(w, h, s)
        for _ in range(6):
            st.step(f, clean)
        means.append(st.step(f, clean * F(3))[hit].mean() / clean[hit].mean())
    assert means[0] > 0.97 * 3 and means[1] < means[0]


def test_a_smooth_change_of_lighting_does_not_lag(make):
    """A light brightening the whole (textured, still) image by 30% a frame. After 8 frames, the
    output's level against the current frame's: with the relighting ratio and no dead zone it keeps
    up (measured 1.000); with the default dead zone (0.1) it lags a little (0.979); without the ratio
    the history holds it back (0.937)."""
    w, h = 48, 32
    (f, clean), = synthetic.sequence(w, h, 1, speed=0.0, seed=2)
    hit = ~f.gbuffer.miss_mask()
    level = {}
    for name, s in (("exact", StabilizerSettings(relight_tolerance=0.0)), ("default", StabilizerSettings()),
                    ("off", StabilizerSettings(relight_block=0))):
        st = make(w, h, s)
        for t in range(9):
            cur = (clean * F(1.3 ** t)).astype(F)
            out = st.step(f, cur)
        level[name] = out[hit].mean() / cur[hit].mean()
    assert abs(level["exact"] - 1) < 0.005
    assert level["default"] > 0.97 and level["default"] > level["off"] + 0.02


def test_a_stabiliser_without_relighting_holds_no_ratio_plane(cl_device):
    """relight_block 0: no ratio pass, one float for the (unread) ratio argument; 88 bytes per pixel, 92
    once a frame brings object ids (two 16-bit planes)."""
    assert Stabilizer(40, 24, StabilizerSettings(relight_block=0), device=cl_device).memory_bytes() == 88 * 40 * 24 + 4
    st = Stabilizer(40, 24, device=cl_device)
    assert st.memory_bytes() == 88 * 40 * 24 + 4 * 5 * 3  # 8x8 blocks
    f, _ = synthetic.scene(40, 24, 0)  # with ids
    st.step(f, f.color)
    assert st.memory_bytes() == 92 * 40 * 24 + 4 * 5 * 3
    with pytest.raises(AttributeError):
        Stabilizer(8, 8, device=cl_device).settings = StabilizerSettings(relight_block=2)


def test_relighting_keeps_a_still_image_still(make):
    """The ratio of a still, unchanging image is 1: the output of a constant input is that input."""
    (f, clean), = synthetic.sequence(40, 24, 1, speed=0.0, seed=4)
    st = make(40, 24)
    for _ in range(4):
        out = st.step(f, clean)
    np.testing.assert_allclose(out, clean, rtol=2e-6, atol=1e-7)


def test_reset_drops_history(make):
    (f, clean), = synthetic.sequence(40, 24, 1, seed=2)
    st = make(40, 24)
    st.step(f, clean)
    st.step(f, clean)
    st.reset()
    other = (clean * F(0.5)).astype(F)
    np.testing.assert_array_equal(st.step(f, other), other)


@pytest.mark.parametrize("name, value, base", [("alpha", 0.9, {}), ("box_radius", 2, {}), ("box_k", 0.3, {}),
                                               ("history_cap", 1, {"alpha": 0.2}),
                                               ("gate_gain", 8.0, {"gate_threshold": 0.05}),
                                               ("gate_threshold", 0.0, {"gate_gain": 8.0}),
                                               ("relight_block", 0, {"relight_tolerance": 0.0}),
                                               ("relight_block", 3, {"relight_tolerance": 0.0}),
                                               ("relight_tolerance", 0.0, {}),
                                               ("relight_max", 1.05, {"relight_tolerance": 0.0})])
def test_every_setting_changes_the_output(cl_device, name, value, base):
    w, h = 48, 32
    outs = []
    for s in (StabilizerSettings(**base), StabilizerSettings(**base).replace(**{name: value})):
        st, rng = Stabilizer(w, h, s, device=cl_device), np.random.default_rng(9)
        for f, clean in synthetic.sequence(w, h, 5, speed=1.0, seed=6):
            out = st.step(f, _noisy_base(clean, rng))
        outs.append(out)
    assert np.abs(outs[0] - outs[1]).max() > 1e-4


def test_every_setting_is_in_a_test():
    from dataclasses import fields

    tested = {"alpha", "box_radius", "box_k", "history_cap", "gate_gain", "gate_threshold", "relight_block",
              "relight_tolerance", "relight_max", "oidn_quality", "oidn_aux"}
    assert {f.name for f in fields(StabilizerSettings)} == tested


def test_settings_are_validated():
    with pytest.raises(ValueError, match="alpha: 0.0 is outside"):
        StabilizerSettings(alpha=0.0)
    with pytest.raises(ValueError, match="oidn_quality: 'best' is not one of high, balanced, fast"):
        StabilizerSettings(oidn_quality="best")
    with pytest.raises(ValueError, match="oidn_aux: 'dirty' is not one of noisy, clean"):
        StabilizerSettings(oidn_aux="dirty")
    with pytest.raises(ValueError, match="relight_block: 65 is outside"):
        StabilizerSettings(relight_block=65)
    with pytest.raises(ValueError, match="preset: 'fast' is not one of realtime, quality"):
        make_denoiser(8, 8, "fast")
    assert PRESETS == ("realtime", "quality")


def test_quality_preset_flickers_less_than_oidn_alone(cl_device):
    """A still synthetic scene at 1 spp: OIDN's frames differ by their residue; the preset's differ
    by less (measured 0.84x OIDN's frame-to-frame change over frames 6-12) and are closer to the
    clean image (MSE 0.93x). The relighting ratio costs some of that steadiness here (0.78x / 0.92x
    without it) because this OIDN residue is blotchy at block scale; it wins on real shots."""
    pytest.importorskip("pyoidn")
    from denoiser.stabilize import oidn_denoise

    w, h = 64, 48
    q = QualityDenoiser(w, h, device=cl_device)
    seq = synthetic.sequence(w, h, 12, speed=0.0, seed=7)
    ours, oidn = [], []
    for f, _ in seq:
        oidn.append(oidn_denoise(f, "high"))
        ours.append(q.denoise(Frame(f.color, f.gbuffer, index=f.index)))
    hit = ~seq[-1][0].gbuffer.miss_mask()
    np.testing.assert_allclose(ours[0], oidn[0], rtol=1e-6)  # no history yet: OIDN's frame
    flick = [np.mean([np.mean(np.abs(x[i] - x[i - 1])[hit]) for i in range(6, 12)]) for x in (oidn, ours)]
    err = [np.mean([np.mean(((x[i] - seq[i][1]) ** 2)[hit]) for i in range(6, 12)]) for x in (oidn, ours)]
    assert flick[1] < 0.9 * flick[0] and err[1] < 0.96 * err[0]
    assert q.history_length().max() > 1 and q.memory_bytes() > 0


def test_cli_quality_preset_equals_the_library(tmp_path, cl_device):
    pytest.importorskip("pyoidn")
    from click.testing import CliRunner

    from denoiser.io import read_color, write_canonical
    from svgf.cli import cli

    frames = [f for f, _ in synthetic.sequence(40, 24, 3, speed=1.0, seed=8)]
    for f in frames:
        write_canonical(tmp_path / f"in_{f.index + 1:04d}.exr", f)
    r = CliRunner().invoke(cli, ["denoise", str(tmp_path / "in_####.exr"), "-o", str(tmp_path / "out_####.exr"),
                                 "--preset", "quality", "--float", "-q"], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    q = QualityDenoiser(40, 24, device=cl_device)
    for f in frames:
        want = q.denoise(f)
        got = read_color(tmp_path / f"out_{f.index + 1:04d}.exr")
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_min_weight_zero_keeps_disocclusions_fresh(make):
    """reproj_min_weight may be 0: a pixel with no passing tap still starts afresh (no 1/0)."""
    from denoiser import DenoiserSettings, GBuffer

    w, h = 40, 6
    st_make = make(w, h)
    rs = DenoiserSettings(reproj_min_weight=0.0)
    st_make.reprojection = rs
    (f, clean), = synthetic.sequence(w, h, 1, seed=3)
    st_make.step(f, clean)
    # normals turned away: every history tap fails the normal test
    far = Frame(f.color, GBuffer(normal=-f.gbuffer.normal, depth=f.gbuffer.depth), index=1)
    out = st_make.step(far, clean * F(2))
    np.testing.assert_array_equal(out, clean * F(2))
    hist = st_make.history_length()
    assert np.isfinite(out).all() and hist[~far.gbuffer.miss_mask()].max() == 1


def test_quality_preset_without_albedo(cl_device):
    pytest.importorskip("pyoidn")
    from denoiser import GBuffer

    (f, _), = synthetic.sequence(32, 16, 1, seed=1)
    bare = Frame(f.color, GBuffer(normal=f.gbuffer.normal, depth=f.gbuffer.depth))
    assert np.isfinite(QualityDenoiser(32, 16, device=cl_device).denoise(bare)).all()


def test_oidn_auxiliary_modes(cl_device):
    """OIDN's noisy-auxiliary model (the default, also the scoreboard's anchor) and cleanAux give
    different frames; the preset passes its setting through; a bad mode is refused by name."""
    pytest.importorskip("pyoidn")
    from denoiser.errors import InvalidArgument
    from denoiser.stabilize import oidn_denoise

    (f, _), = synthetic.sequence(48, 32, 1, seed=5)
    noisy, clean = oidn_denoise(f, "fast"), oidn_denoise(f, "fast", aux="clean")
    assert np.abs(noisy - clean).max() > 1e-3
    np.testing.assert_array_equal(oidn_denoise(f, "fast", aux="noisy"), noisy)
    q = QualityDenoiser(48, 32, device=cl_device, stabilizer=StabilizerSettings(oidn_quality="fast", oidn_aux="clean"))
    np.testing.assert_array_equal(q.denoise(f), clean)  # no history yet: OIDN's own frame
    with pytest.raises(InvalidArgument, match="aux: 'dirty' is not one of noisy, clean"):
        oidn_denoise(f, aux="dirty")
