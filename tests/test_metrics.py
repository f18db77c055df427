"""Metrics against known values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from denoiser import metrics
from denoiser.io.preview import tonemap

RNG = np.random.default_rng(0)
IMG = RNG.uniform(0, 1, (24, 32, 3)).astype(np.float32)
HDR = RNG.uniform(0, 4, (24, 32, 3)).astype(np.float32)


def test_psnr_identical_is_inf_and_known_mse():
    assert metrics.psnr(IMG, IMG) == math.inf
    off = IMG + 0.1  # MSE = 0.01 exactly -> 20 dB
    assert metrics.psnr(off, IMG) == pytest.approx(20.0, abs=1e-5)
    assert metrics.psnr(IMG * 0 + 0.5, IMG * 0 + 0.5 + 0.01) == pytest.approx(40.0, abs=1e-4)
    assert metrics.psnr(off, IMG, peak=10.0) == pytest.approx(40.0, abs=1e-5)


def test_ssim_known_values():
    assert metrics.ssim(IMG, IMG) == pytest.approx(1.0, abs=1e-6)
    # constant images: variances and covariance vanish, SSIM = (2ab + C1) / (a^2 + b^2 + C1)
    a, b, c1 = 0.3, 0.6, 0.01**2
    want = (2 * a * b + c1) / (a * a + b * b + c1)
    got = metrics.ssim(np.full((16, 16, 3), a), np.full((16, 16, 3), b))
    assert got == pytest.approx(want, rel=1e-6)
    assert metrics.ssim(IMG, 1 - IMG) < 0  # anti-correlated noise
    assert metrics.ssim(IMG, IMG + 0.05 * RNG.normal(size=IMG.shape)) < 0.99


def test_flip_identical_is_zero_and_grows_with_error():
    assert metrics.flip(HDR, HDR)[0] == 0.0
    small = metrics.flip(HDR * 1.05, HDR)[0]
    big = metrics.flip(HDR * 2.0, HDR)[0]
    assert 0 < small < big <= 1
    _, heat = metrics.flip(HDR * 2.0, HDR, heatmap=True)
    assert heat.shape == HDR.shape and heat.min() >= 0 and heat.max() <= 1


def test_flip_black_reference_does_not_exit():
    z = np.zeros_like(HDR)
    assert metrics.flip(z, z)[0] == 0.0
    assert metrics.flip(HDR, z)[0] > 0.5


def test_relmse_known_value():
    ref = np.full((8, 8, 3), 1.0, np.float32)
    assert metrics.relmse(ref, ref) == 0.0
    # (0.5)^2 / (1 + 0.01)
    assert metrics.relmse(ref * 1.5, ref) == pytest.approx(0.25 / 1.01, rel=1e-6)


def test_temporal_error_known_values():
    r0, r1 = IMG, IMG + 0.1
    assert metrics.temporal_error(r1, r0, r1, r0) == 0.0
    assert metrics.temporal_error(r1 + 0.3, r0 + 0.3, r1, r0) == pytest.approx(0, abs=1e-6)  # bias only
    assert metrics.temporal_error(r0, r0, r1, r0) == pytest.approx(0.1, abs=1e-6)  # frozen output


def test_frame_metrics_and_shape_mismatch():
    m = metrics.frame_metrics(HDR, HDR, prev=(HDR, HDR))
    assert m == {"psnr": math.inf, "ssim": pytest.approx(1.0), "flip": 0.0, "relmse": 0.0, "temporal": 0.0,
                 "brightness": pytest.approx(1.0)}
    assert metrics.frame_metrics(HDR * 1.1, HDR)["temporal"] is None
    assert metrics.frame_metrics(HDR * 1.1, HDR)["brightness"] == pytest.approx(1.1)
    assert metrics.brightness(HDR * [1.0, 1.0, 0.0], HDR * [1.0, 1.0, 1.0]) < 1
    assert metrics.frame_metrics(HDR * 1.1, HDR)["psnr"] == pytest.approx(
        metrics.psnr(tonemap(HDR * 1.1), tonemap(HDR)))
    with pytest.raises(ValueError, match="differ in shape"):
        metrics.psnr(IMG, IMG[:4])
