"""Image quality metrics for denoised sequences against references.

* PSNR and SSIM on **tonemapped** images (`denoiser.io.preview.tonemap`: Reinhard then sRGB, [0,1]),
  so bright pixels do not dominate; PSNR's peak is 1. Identical images give PSNR ``inf``, SSIM 1.
* FLIP (NVIDIA's ꟻLIP, ``flip-evaluator``) in its **HDR** mode on the linear images: mean error in
  [0,1], 0 for identical images; the error map is what the contact sheet shows.
* relMSE on linear HDR: ``mean((t - r)^2 / (r^2 + eps))``, eps = 1e-2 (as in the denoising literature).
* temporal error (tonemapped): ``mean |(o_t - o_{t-1}) - (r_t - r_{t-1})|``: the flicker the output has
  that the reference does not; 0 for an output that changes exactly as the reference does.
"""

from __future__ import annotations

import math

import numpy as np

from denoiser.io.preview import tonemap
from denoiser.settings import LUMINANCE_WEIGHTS

RELMSE_EPS = 1e-2
SSIM_SIGMA = 1.5  # Wang et al. 2004: 11x11 Gaussian window, sigma 1.5, K1 = 0.01, K2 = 0.03
SSIM_RADIUS = 5
SSIM_K1, SSIM_K2 = 0.01, 0.03


def _pair(test: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(test, dtype=np.float64)
    r = np.asarray(ref, dtype=np.float64)
    if t.shape != r.shape:
        raise ValueError(f"test and reference differ in shape: {t.shape} vs {r.shape}")
    return t, r


def mse(test: np.ndarray, ref: np.ndarray) -> float:
    t, r = _pair(test, ref)
    return float(np.mean((t - r) ** 2))


def psnr(test: np.ndarray, ref: np.ndarray, peak: float = 1.0) -> float:
    """``10 log10(peak^2 / MSE)`` in dB of images already in [0, peak]; ``inf`` when identical."""
    m = mse(test, ref)
    return math.inf if m == 0.0 else float(10.0 * math.log10(peak * peak / m))


def _gauss_blur(x: np.ndarray, sigma: float, radius: int) -> np.ndarray:
    """Separable Gaussian blur of (H, W[, C]) with symmetric borders."""
    k = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    k = (k / k.sum()).astype(x.dtype)
    pad = [(radius, radius), (radius, radius)] + [(0, 0)] * (x.ndim - 2)
    p = np.pad(x, pad, mode="symmetric")
    h, w = x.shape[:2]
    rows = sum(k[i] * p[i:i + h] for i in range(2 * radius + 1))
    return sum(k[i] * rows[:, i:i + w] for i in range(2 * radius + 1))


def ssim(test: np.ndarray, ref: np.ndarray, data_range: float = 1.0) -> float:
    """Mean SSIM (Wang et al. 2004, Gaussian window) over pixels and channels of images in [0, data_range]."""
    t, r = (a.astype(np.float32) for a in _pair(test, ref))
    c1, c2 = (SSIM_K1 * data_range) ** 2, (SSIM_K2 * data_range) ** 2
    # moments of the mean-free images: float32 then loses nothing to E[x^2] - E[x]^2 cancellation
    ct, cr = np.float32(t.mean()), np.float32(r.mean())
    t, r = t - ct, r - cr
    dt, dr = _gauss_blur(t, SSIM_SIGMA, SSIM_RADIUS), _gauss_blur(r, SSIM_SIGMA, SSIM_RADIUS)
    vt = _gauss_blur(t * t, SSIM_SIGMA, SSIM_RADIUS) - dt * dt
    vr = _gauss_blur(r * r, SSIM_SIGMA, SSIM_RADIUS) - dr * dr
    cov = _gauss_blur(t * r, SSIM_SIGMA, SSIM_RADIUS) - dt * dr
    mt, mr = dt + ct, dr + cr
    s = ((2 * mt * mr + c1) * (2 * cov + c2)) / ((mt * mt + mr * mr + c1) * (vt + vr + c2))
    return float(np.mean(s, dtype=np.float64))


def relmse(test: np.ndarray, ref: np.ndarray, eps: float = RELMSE_EPS) -> float:
    """Relative MSE on linear HDR: ``mean((t - r)^2 / (r^2 + eps))``."""
    t, r = _pair(test, ref)
    return float(np.mean((t - r) ** 2 / (r * r + eps)))


def brightness(test: np.ndarray, ref: np.ndarray) -> float:
    """Mean luminance of `test` over that of `ref` (linear HDR): 1 = no overall darkening or brightening,
    what a biased history (a clamp toward a darker-than-mean 1-spp neighbourhood) gets wrong."""
    t, r = _pair(test, ref)
    w = np.asarray(LUMINANCE_WEIGHTS, np.float64)
    # weighted channel sums, not t @ w: a matrix-vector product runs OpenBLAS's threads (see checks.py)
    lt, lr = (float(np.mean(a[..., 0] * w[0] + a[..., 1] * w[1] + a[..., 2] * w[2])) for a in (t, r))
    return lt / lr if lr > 0 else float("nan")


def flip(test: np.ndarray, ref: np.ndarray, heatmap: bool = False,
         error_map: bool = False) -> tuple[float, np.ndarray | None]:
    """HDR-FLIP of linear (H,W,3) images: (mean error, magma heatmap (H,W,3) in [0,1] if `heatmap`;
    with `error_map` instead, the per-pixel error (H,W) in [0,1] itself)."""
    import flip_evaluator

    t, r = _pair(test, ref)
    t = np.ascontiguousarray(np.clip(np.nan_to_num(t, posinf=0.0), 0, None), dtype=np.float32)
    r = np.ascontiguousarray(np.clip(np.nan_to_num(r, posinf=0.0), 0, None), dtype=np.float32)
    params = {}
    lum = 0.2126 * r[..., 0] + 0.7152 * r[..., 1] + 0.0722 * r[..., 2]
    if not (lum.max(initial=0.0) > 0.0):
        # an all-black reference: FLIP cannot derive its exposure range (and exits the process); give it one
        if not t.any():
            zeros = np.zeros(r.shape[:2] + (() if error_map else (3,)), np.float32)
            return 0.0, (zeros if heatmap or error_map else None)
        params = {"startExposure": 0.0, "stopExposure": 1.0, "numExposures": 2}
    emap, mean, _ = flip_evaluator.evaluate(r, t, "HDR", applyMagma=heatmap and not error_map,
                                            computeMeanError=True, parameters=params)
    if error_map:
        return float(mean), np.asarray(emap, dtype=np.float32).reshape(r.shape[:2])
    return float(mean), (np.asarray(emap, dtype=np.float32) if heatmap else None)


def temporal_error(out_t: np.ndarray, out_prev: np.ndarray, ref_t: np.ndarray, ref_prev: np.ndarray) -> float:
    """``mean |(o_t - o_{t-1}) - (r_t - r_{t-1})|`` of the given (already tonemapped) images."""
    o, op = _pair(out_t, out_prev)
    r, rp = _pair(ref_t, ref_prev)
    if o.shape != r.shape:
        raise ValueError(f"test and reference differ in shape: {o.shape} vs {r.shape}")
    return float(np.mean(np.abs((o - op) - (r - rp))))


def frame_metrics(test_hdr: np.ndarray, ref_hdr: np.ndarray,
                  prev: tuple[np.ndarray, np.ndarray] | None = None,
                  exposure: float = 1.0, heatmap: bool = False, error_map: bool = False) -> dict:
    """Every metric of one frame of linear HDR images; `prev` = (test, ref) HDR of the previous frame.

    With `heatmap`, the FLIP heatmap (H,W,3) is returned too, under ``"flip_map"``; with `error_map`,
    FLIP's per-pixel error (H,W) in [0,1], under ``"flip_error"``.
    """
    tt, tr = tonemap(test_hdr, exposure), tonemap(ref_hdr, exposure)
    temporal = None
    if prev is not None:
        temporal = temporal_error(tt, tonemap(prev[0], exposure), tr, tonemap(prev[1], exposure))
    fl, fmap = flip(test_hdr, ref_hdr, heatmap=heatmap, error_map=error_map)
    out = {
        "psnr": psnr(tt, tr),
        "ssim": ssim(tt, tr),
        "flip": fl,
        "relmse": relmse(test_hdr, ref_hdr),
        "temporal": temporal,
        "brightness": brightness(test_hdr, ref_hdr),
    }
    if error_map:
        out["flip_error"] = fmap
    elif heatmap:
        out["flip_map"] = fmap
    return out
