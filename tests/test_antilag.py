"""The temporal gradient (kernels/denoise/gradient.cl): history must follow a change of the lighting
within a few frames, and on a static scene it must change (almost) nothing: the block test ignores what
1-spp noise alone explains. Scenario tests, on both implementations."""

from __future__ import annotations

import numpy as np

from datasets_gen import synthetic
from denoiser import Denoiser, DenoiserSettings, Frame, ReferenceDenoiser

F = np.float32
W, H, N, SWITCH = 64, 48, 20, 10


def lit_sequence(light_at, seed: int = 3):
    """The static synthetic scene with its hits scaled by light_at(t) in frame t: (frame, clean, hit)."""
    out = []
    for t in range(N):
        f, clean = synthetic.scene(W, H, t, seed=seed, firefly_rate=0)
        hit = np.isfinite(f.gbuffer.depth)
        k = F(light_at(t))
        color, clean = f.color.copy(), clean.copy()
        color[hit] *= k
        clean[hit] *= k
        out.append((Frame(color, f.gbuffer, index=t), clean, hit))
    return out


def light_switch(gain: float = 2.0, seed: int = 3):
    """The static synthetic scene; from frame SWITCH on its light is `gain` times brighter."""
    return lit_sequence(lambda t: gain if t >= SWITCH else 1, seed)


def run(impl, settings, seq):
    den = Denoiser(W, H, settings, device=impl) if impl is not None else ReferenceDenoiser(W, H, settings)
    return [den.denoise(f) for f, _, _ in seq]


def brightness(outs, seq, t):
    _, clean, hit = seq[t]
    return float(outs[t][hit].mean() / clean[hit].mean())


def test_history_follows_a_light_change(impl):
    seq = light_switch()
    base = DenoiserSettings(clamp_history=False, antilag_relight=False)
    on, off = run(impl, base, seq), run(impl, base.replace(antilag=False), seq)
    for t in (SWITCH + 1, SWITCH + 3):
        lag_on, lag_off = abs(1 - brightness(on, seq, t)), abs(1 - brightness(off, seq, t))
        assert lag_on < 0.8 * lag_off, (t, lag_on, lag_off)


def test_a_static_scene_is_left_alone(impl):
    """The gradient's lambda alone (relighting has its own static-scene test below). The energy correction
    is off too: it holds the filtered image to the accumulated one's level, which is what this compares
    (with it on, both sides follow their accumulation: here up to 6.9% and 1.3% bright)."""
    seq = light_switch(gain=1.0)
    base = DenoiserSettings(clamp_history=False, antilag_relight=False, energy_block=0)
    on, off = run(impl, base, seq), run(impl, base.replace(antilag=False), seq)
    for t in range(4, N):
        assert abs(brightness(on, seq, t) - brightness(off, seq, t)) < 0.05
    hit = seq[-1][2]
    err_on = np.sqrt(np.mean((on[-1][hit] - seq[-1][1][hit]) ** 2))
    err_off = np.sqrt(np.mean((off[-1][hit] - seq[-1][1][hit]) ** 2))
    assert err_on < 1.15 * err_off


def test_the_energy_correction_keeps_a_static_scene_at_its_accumulated_level(impl):
    """With the defaults on the static scene the correction moves the output toward the accumulated
    (temporal-only) level, never past it by more than 1%."""
    seq = light_switch(gain=1.0)
    on, off = run(impl, DenoiserSettings(), seq), run(impl, DenoiserSettings(energy_block=0), seq)
    acc = run(impl, DenoiserSettings.temporal_only(), seq)
    gaps_on, gaps_off = [], []
    for t in range(4, N):
        b_on, b_off, b_acc = brightness(on, seq, t), brightness(off, seq, t), brightness(acc, seq, t)
        assert b_on < b_acc + 0.01, (t, b_on, b_acc)
        gaps_on.append(abs(b_acc - b_on))
        gaps_off.append(abs(b_acc - b_off))
    assert np.mean(gaps_on) < 0.5 * np.mean(gaps_off), (gaps_on, gaps_off)


def test_the_gated_clamp_does_not_darken_a_static_scene(impl):
    """Unbiased history: with clamp_gated a static scene converges to its mean brightness; the always-on
    clamp toward each frame's 3x3 1-spp neighbourhood (darker than its mean at 1 spp) settles darker. The
    box alone, without the history's sigma as its floor (which takes most of that darkening back: the
    test below)."""
    seq = light_switch(gain=1.0)
    gated = run(impl, DenoiserSettings(clamp_gated=True, clamp_history_sigma=0.0), seq)
    always = run(impl, DenoiserSettings(clamp_gated=False, clamp_history_sigma=0.0), seq)
    assert abs(brightness(gated, seq, N - 1) - 1) < 0.06
    assert brightness(gated, seq, N - 1) > brightness(always, seq, N - 1) + 0.1


def test_the_gated_clamp_still_follows_a_light_change(impl):
    seq = light_switch()
    gated = run(impl, DenoiserSettings(clamp_gated=True), seq)
    none = run(impl, DenoiserSettings(clamp_history=False, antilag=False), seq)
    t = SWITCH + 2
    assert abs(1 - brightness(gated, seq, t)) < 0.8 * abs(1 - brightness(none, seq, t))


def test_the_historys_own_sigma_keeps_the_clamp_from_darkening_a_static_scene(impl):
    """clamp_history_sigma: each of the box's half-widths is at least that times the history's own sigma, so a
    window of this heavy-tailed scene's dark samples no longer pulls a converged history down. Measured on
    both implementations (last frame): the defaults 0.92, the same clamp_k without it 0.61, the former
    default (clamp_k 1.5, no history sigma) 0.70, no clamp 1.02."""
    seq = light_switch(gain=1.0)
    t = N - 1
    new = brightness(run(impl, DenoiserSettings(), seq), seq, t)
    tight = brightness(run(impl, DenoiserSettings(clamp_history_sigma=0.0), seq), seq, t)
    former = brightness(run(impl, DenoiserSettings(clamp_k=1.5, clamp_history_sigma=0.0), seq), seq, t)
    assert new > 0.85, new
    assert new > tight + 0.2 and new > former + 0.1, (new, tight, former)


def light_ramp(rate: float = 1.1, seed: int = 3):
    """The static synthetic scene; from frame SWITCH on its light grows by `rate` every frame (a light
    that keeps changing, like a light moving across the scene)."""
    return lit_sequence(lambda t: rate ** max(0, t - SWITCH + 1), seed)


def test_relighting_follows_a_light_change_at_once(impl):
    """The fixed-strength relighting (0.5, no gate) follows a step at once: one frame after the light
    doubles the output is at 0.93 of the new level (measured), against 0.72 with the gradient's blend
    alone."""
    seq = light_switch()
    base = DenoiserSettings(clamp_history=False, antilag_relight_adaptive=False, antilag_relight_strength=0.5)
    on, off = run(impl, base, seq), run(impl, base.replace(antilag_relight=False), seq)
    for t in (SWITCH + 1, SWITCH + 2):
        assert brightness(on, seq, t) > 0.9 and abs(1 - brightness(on, seq, t)) < 0.5 * abs(1 - brightness(off, seq, t))


def test_adaptive_relighting_follows_a_lasting_change(impl):
    """The adaptive gate opens where the block means keep changing more than their noise: under a light
    that brightens 10% a frame, the default relighting lags less than the gradient's blend alone (mean
    lag 0.73x measured on this very sparse synthetic noise, where the gate opens least; the fixed
    strength, 0.36x, buys it with the still-scene noise of the next test)."""
    seq = light_ramp()
    base = DenoiserSettings(clamp_history=False)
    on, off = run(impl, base, seq), run(impl, base.replace(antilag_relight=False), seq)
    lag_on, lag_off = (np.mean([abs(1 - brightness(x, seq, t)) for t in range(SWITCH + 2, N)]) for x in (on, off))
    assert lag_on < 0.85 * lag_off, (lag_on, lag_off)


DRIFT_SEEDS = (1, 2, 3, 4)


def test_relighting_does_not_drift_on_a_static_scene(impl):
    """The ratio is linear in the block's 1-spp mean (and the adaptive gate is built from earlier frames
    only), so on a still scene relighting moves the output's brightness by noise, not by a drift: over four
    noise seeds, against the gradient without relighting, the mean change is under 2.5% and its RMS over the
    frames under 3.5% (measured: adaptive +1.5%, 2.1% RMS; fixed strength 0.5 -1.4%, 2.9%; with
    sigma_luminance 4 +1.5%, 2.1% and -1.1%, 2.8%; a fixed strength of 0.75 or 1 fails, 4.1% and 4.9% RMS).
    One seed's worst frame judges badly: it ranged over 3-8% between seeds with either sigma (seed 3 alone,
    this test's earlier form, gave 3.8% and 4.9% with 4). The fixed strength's cost there is low-frequency
    noise (RMSE 1.48x the gradient's alone, 1.44x with sigma_luminance 4); the adaptive gate stays mostly
    shut on a still scene and keeps it nearer (1.22x, 1.20x with 4), clearly below the fixed strength's.
    Against the earlier form: no frame of any seed may move by 10% (the worst measured, seed 2's, 8%), and
    the adaptive RMSE bound is 1.3x instead of 1.2x, which the old defaults' four-seed mean (1.20x) sat on."""
    base = DenoiserSettings(clamp_history=False)
    variants = {"off": base.replace(antilag_relight=False), "adaptive": base,
                "fixed": base.replace(antilag_relight_adaptive=False, antilag_relight_strength=0.5)}
    shifts: dict[str, list[float]] = {"adaptive": [], "fixed": []}
    errs: dict[str, list[float]] = {k: [] for k in variants}
    for seed in DRIFT_SEEDS:
        seq = light_switch(gain=1.0, seed=seed)
        outs = {k: run(impl, s, seq) for k, s in variants.items()}
        hit, clean = seq[-1][2], seq[-1][1]
        for k, o in outs.items():
            errs[k].append(float(np.sqrt(np.mean((o[-1][hit] - clean[hit]) ** 2))))
            if k != "off":
                shifts[k] += [brightness(o, seq, t) - brightness(outs["off"], seq, t) for t in range(4, N)]
    for k, d in shifts.items():
        d = np.asarray(d)
        mean, rms = float(d.mean()), float(np.sqrt(np.mean(d * d)))
        assert abs(mean) < 0.025 and rms < 0.035 and np.abs(d).max() < 0.1, (k, mean, rms, np.abs(d).max())
    e = {k: float(np.mean(v)) for k, v in errs.items()}
    assert e["fixed"] < 1.6 * e["off"], e
    assert e["adaptive"] < 1.3 * e["off"] and e["adaptive"] < 0.85 * e["fixed"], e


def test_the_gate_state_on_both_implementations(cl_device):
    """The adaptive gate's per-block state (e) across frames, on the device and the numpy twin: a light
    that keeps brightening (the gate opens), with a reset (the state is dropped: the frames after it
    equal a fresh denoiser's exactly) and a new antilag_block mid-stream (a new block grid)."""
    seq = light_ramp(rate=1.15)
    s = DenoiserSettings(variance_min_history=1)  # blocks count from the second frame: the gate works early
    dev, twin, fresh = Denoiser(W, H, s, device=cl_device), ReferenceDenoiser(W, H, s), None
    no_relight = ReferenceDenoiser(W, H, s.replace(antilag_relight=False))
    opened = False
    for t, (f, _, _) in enumerate(seq):
        if t == 14:
            dev.reset()
            twin.reset()
            fresh = Denoiser(W, H, s, device=cl_device)
        if t == 17:
            s5 = s.replace(antilag_block=5)
            dev.settings, twin.settings, fresh.settings = s5, s5, s5
        x, y = dev.denoise(f), twin.denoise(f)
        np.testing.assert_allclose(x, y, rtol=1e-3, atol=1e-4 * float(np.abs(y).max()))
        if fresh is not None:
            np.testing.assert_array_equal(x, fresh.denoise(f))
        if t < 14:  # the gate opened: the output is not the one without relighting
            opened |= not np.allclose(y, no_relight.denoise(f), rtol=1e-3)
    assert opened
