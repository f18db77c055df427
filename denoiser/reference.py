"""The numpy twin of every OpenCL pass (kernels/*.cl), float32 throughout, same order of
operations, and `ReferenceDenoiser`, the same pipeline as `Denoiser` on the host.

Images here are (H,W,C) arrays; the kernels' planar layout is a storage detail. What the device
stores narrower is rounded the same way: albedo and normals as half (`to_half`), the colour history
(`history_encode`/`history_decode`), the history length as half, the object ids folded to 16 bits
(`fold_ids`).
Tests compare each function with its kernel (rtol ~1e-4) and run the scenario tests on both.
"""

from __future__ import annotations

import numpy as np

from denoiser.frame import MISS_DEPTH, Frame
from denoiser.passes import HISTORY_EXP_MAX, HISTORY_EXP_MIN, HISTORY_UNORM, ID_HASH, WEIGHT_EXP2_MIN
from denoiser.settings import LUMINANCE_WEIGHTS, DenoiserSettings

F = np.float32
FLT_MIN = np.finfo(np.float32).tiny
B3 = np.array([1 / 16, 1 / 4, 3 / 8, 1 / 4, 1 / 16], np.float32)
G3 = np.array([0.25, 0.5, 0.25], np.float32)
LR, LG, LB = (F(v) for v in LUMINANCE_WEIGHTS)


def to_half(a: np.ndarray) -> np.ndarray:
    """What the device sees of an input stored as half: round to float16 (nearest even), widen."""
    return a.astype(np.float16).astype(np.float32)


def history_encode(c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """pack.cl's pack_history: (H,W,3) float32 -> (the 16-bit fractions (H,W,3) uint16, the shared
    exponents (H,W) int32): e = frexp's exponent of the largest channel (clamped to the HISTORY_EXP
    range), q = rint(c 2^-e HISTORY_UNORM); negative values are stored as 0."""
    c = np.fmax(c, F(0)).astype(F)
    _, e = np.frexp(c.max(axis=-1))
    e = np.clip(e, HISTORY_EXP_MIN, HISTORY_EXP_MAX).astype(np.int32)
    q = np.clip(np.rint(np.ldexp(c, -e[..., None]) * F(HISTORY_UNORM)), F(0), F(HISTORY_UNORM))
    return q.astype(np.uint16), e


def history_decode(q: np.ndarray, e: np.ndarray) -> np.ndarray:
    """common.h's load_history: c = ldexp(q / HISTORY_UNORM, e), float32."""
    return np.ldexp(q.astype(F) * (F(1) / F(HISTORY_UNORM)), e[..., None]).astype(F)


def fold_ids(ids: np.ndarray | None) -> np.ndarray | None:
    """What the device keeps of 32-bit object ids (pack.cl's pack_ids): 16 bits, the low half XOR the high
    half times ID_HASH (mod 2^16)."""
    if ids is None:
        return None
    ids = ids.astype(np.uint32)
    return ((ids ^ ((ids >> np.uint32(16)) * np.uint32(ID_HASH))) & np.uint32(0xFFFF)).astype(np.uint16)


def luminance(c: np.ndarray) -> np.ndarray:
    return LR * c[..., 0] + LG * c[..., 1] + LB * c[..., 2]


def hit_mask(depth: np.ndarray) -> np.ndarray:
    return depth < F(MISS_DEPTH)


def shifted(a: np.ndarray, dx: int, dy: int):
    """(b, inside): b[y, x] = a[y+dy, x+dx] with clamped indices; inside marks real neighbours."""
    h, w = a.shape[:2]
    xs, ys = np.arange(w) + dx, np.arange(h) + dy
    inside = ((ys >= 0) & (ys < h))[:, None] & ((xs >= 0) & (xs < w))[None, :]
    return a[np.clip(ys, 0, h - 1)][:, np.clip(xs, 0, w - 1)], inside


def _pick_gradient(zc, zm, okm, zp, okp):
    dm, dp = zc - zm, zp - zc
    both = np.where(np.abs(dm) <= np.abs(dp), dm, dp)
    g = np.where(okp, dp, F(0))
    g = np.where(okm, dm, g)
    return np.where(okm & okp, both, g).astype(F)


def block_sums(a: np.ndarray, mask: np.ndarray, b: int) -> np.ndarray:
    """The sum of the (H,W) `a` over the `mask` pixels of each b x b block (the last row and column of
    blocks may be partial). (ceil(H / b), ceil(W / b)) float32."""
    h, w = a.shape
    gh, gw = -(-h // b), -(-w // b)
    p = np.zeros((gh * b, gw * b), F)
    p[:h, :w] = np.where(mask, a, F(0))
    return p.reshape(gh, b, gw, b).sum(axis=(1, 3), dtype=F)


def depth_gradient(depth: np.ndarray):
    """(dz/dx, dz/dy): the one-sided difference of smaller magnitude, 0 without a valid neighbour."""
    with np.errstate(invalid="ignore"):
        out = []
        for dx, dy in ((1, 0), (0, 1)):
            zm, im = shifted(depth, -dx, -dy)
            zp, ip = shifted(depth, dx, dy)
            out.append(_pick_gradient(depth, zm, im & hit_mask(zm), zp, ip & hit_mask(zp)))
    return out[0], out[1]


# -- step 1 and 7 ----------------------------------------------------------------------------------
def demodulate(color, albedo, emission, depth, albedo_eps):
    """illum = max(color - emission, 0) / max(albedo, eps); misses pass through. albedo: half; emission: float."""
    v = color.astype(F).copy()
    hit = hit_mask(depth)[..., None]
    if emission is not None:
        v = np.where(hit, np.maximum(v - emission, F(0)), v)
    if albedo is not None:
        v = np.where(hit, v / np.maximum(albedo, F(albedo_eps)), v)
    return v.astype(F)


def remodulate(illum, albedo, emission, depth, albedo_eps):
    """out = illum * max(albedo, eps) + emission; misses pass through."""
    v = illum.astype(F).copy()
    hit = hit_mask(depth)[..., None]
    if albedo is not None:
        v = np.where(hit, v * np.maximum(albedo, F(albedo_eps)), v)
    if emission is not None:
        v = np.where(hit, v + emission, v)
    return v.astype(F)


# -- step 0: the albedo to demodulate by -----------------------------------------------------------------
def albedo_accumulate(albedo, motion, depth, normal, ids, prev_depth, prev_normal, prev_ids, prev_albedo,
                      prev_moments, has_history: bool, s: DenoiserSettings):
    """albedo.cl: the albedo's history (H,W,4), half-quantised: R, G, B and its luminance's second moment,
    back projected like the colour's (n = the colour history's length there) and blended with
    max(alpha_albedo, 1/(n+1)). What to demodulate by is `stable_albedo` of it."""
    h, w = depth.shape
    lum = luminance(albedo)
    hit = hit_mask(depth)
    acc, m2 = albedo.astype(F).copy(), (lum * lum).astype(F)
    if has_history:
        pm = np.stack([prev_albedo[..., 3], prev_moments[..., 2], np.zeros((h, w), F)], -1)
        hc, hm, hl, _, sumw = back_project(motion, depth, normal, ids, prev_depth, prev_normal, prev_ids,
                                           prev_albedo[..., :3], pm, s)
        ok = hit & (sumw > 0)
        inv = F(1) / np.where(ok, sumw, F(1))
        a = np.maximum(F(s.alpha_albedo), F(1) / (hl * inv + F(1)))
        hc = hc * inv[..., None]
        acc = np.where(ok[..., None], hc + a[..., None] * (albedo - hc), acc).astype(F)
        m2 = np.where(ok, hm * inv + a * (lum * lum - hm * inv), m2).astype(F)
    return to_half(np.concatenate([acc, m2[..., None]], -1))


def stable_albedo(hist, s: DenoiserSettings):
    """common.h's stable_albedo: the (H,W,3) float32 albedo to demodulate and remodulate by, from the
    accumulated albedo `hist` (H,W,4): eff = g + w (acc - g), g = max(l(acc), min_luma) (grey), w = 1 where
    the accumulated albedo is stable, fading to 0 (a grey of the same luminance) at (1 + albedo_fade)
    albedo_max_rel_std, or a black albedo."""
    acc, m2 = hist[..., :3], hist[..., 3]
    la = luminance(acc)
    rel = np.sqrt(np.maximum(m2 - la * la, F(0))) / np.maximum(la, F(s.albedo_min_luminance))
    wt = (np.clip(F(1) - (rel / F(s.albedo_max_rel_std) - F(1)) / F(s.albedo_fade), F(0), F(1)) *
          np.clip(la / F(s.albedo_min_luminance), F(0), F(1))).astype(F)
    g = np.maximum(la, F(s.albedo_min_luminance))[..., None]
    return (g + wt[..., None] * (acc - g)).astype(F)


# -- step 2 ------------------------------------------------------------------------------------------
def outlier_removal(illum, depth, radius: int, k: float):
    """Clamp luminance to mu +- k sigma of the window (centre and misses excluded), by scaling;
    a pixel with a black neighbourhood (mu + k sigma = 0) is left alone."""
    s = s2 = cnt = np.zeros(depth.shape, F)
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            if dx == 0 and dy == 0:
                continue
            c, inside = shifted(illum, dx, dy)
            z, _ = shifted(depth, dx, dy)
            ok = inside & hit_mask(z)
            lum = np.where(ok, luminance(c), F(0))
            s = s + lum
            s2 = s2 + lum * lum
            cnt = cnt + ok.astype(F)
    inv = F(1) / np.maximum(cnt, F(1))
    mu = s * inv
    sigma = np.sqrt(np.maximum(s2 * inv - mu * mu, F(0)))
    hi, lo = mu + F(k) * sigma, np.maximum(mu - F(k) * sigma, F(0))
    lum = luminance(illum)
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(lum > hi, hi / lum, F(1))
        scale = np.where((lum < lo) & (lum > 0), lo / lum, scale)
    scale = np.where((cnt > 0) & (hi > 0) & hit_mask(depth), scale, F(1)).astype(F)
    return (illum * scale[..., None]).astype(F)


# -- steps 3-4 -----------------------------------------------------------------------------------------
def _ycocg(c):
    r, g, b = c[..., 0], c[..., 1], c[..., 2]
    return np.stack([F(0.25) * r + F(0.5) * g + F(0.25) * b, F(0.5) * r - F(0.5) * b,
                     F(-0.25) * r + F(0.5) * g - F(0.25) * b], -1)


def _rgb(c):
    y, co, cg = c[..., 0], c[..., 1], c[..., 2]
    return np.stack([y + co - cg, y + cg, y - co - cg], -1)


def back_project(motion, depth, normal, ids, prev_depth, prev_normal, prev_ids, prev_color, prev_moments,
                 s: DenoiserSettings, fallback: bool = True):
    """Step 3: the history at p + motion, from the 2x2 bilinear taps that pass the depth, normal and
    id tests (renormalised later), else (with `fallback`) equal-weight 3x3 taps around it. Returns (colour sum (H,W,3),
    m1, m2, length sums (H,W) each, weight sum (H,W)), all weighted, not yet divided."""
    h, w = depth.shape
    hit = hit_mask(depth)
    use_ids = ids is not None and prev_ids is not None
    gx, gy = depth_gradient(depth)
    ztol = F(s.reproj_depth_tolerance) * (np.abs(gx) + np.abs(gy)) + F(s.reproj_depth_relative) * depth
    mv = motion if motion is not None else np.zeros((h, w, 2), F)
    xs, ys = np.meshgrid(np.arange(w, dtype=F), np.arange(h, dtype=F))
    qx, qy = xs + F(0.5) + mv[..., 0], ys + F(0.5) + mv[..., 1]
    bx, by = np.floor(qx - F(0.5)), np.floor(qy - F(0.5))
    fx, fy = qx - F(0.5) - bx, qy - F(0.5) - by
    ix, iy = bx.astype(np.int64), by.astype(np.int64)

    def tap(tx, ty):
        inside = (tx >= 0) & (ty >= 0) & (tx < w) & (ty < h)
        cx, cy = np.clip(tx, 0, w - 1), np.clip(ty, 0, h - 1)
        zp = prev_depth[cy, cx]
        with np.errstate(invalid="ignore"):
            ok = inside & hit_mask(zp) & ~(np.abs(zp - depth) > ztol)
        nd = np.sum(normal * prev_normal[cy, cx], axis=-1, dtype=F)
        ok &= ~(nd < F(s.reproj_normal_cos))
        if use_ids:
            ok &= prev_ids[cy, cx] == ids
        return ok & hit, cy, cx

    def gather(taps):
        """Weighted sums over `taps` ((tx, ty, weight or None for 1) rows)."""
        c, m, sw = np.zeros((h, w, 3), F), np.zeros((h, w, 3), F), np.zeros((h, w), F)
        for tx, ty, wt in taps:
            ok, cy, cx = tap(tx, ty)
            wt = np.where(ok, F(1) if wt is None else wt, F(0)).astype(F)
            c = c + wt[..., None] * prev_color[cy, cx]
            m = m + wt[..., None] * prev_moments[cy, cx]
            sw = sw + wt
        return c, m, sw

    hc, hm, sumw = gather((ix + (t & 1), iy + (t >> 1), ((fx if t & 1 else F(1) - fx) *
                                                          (fy if t >> 1 else F(1) - fy)).astype(F)) for t in range(4))
    fb = hit & (sumw < F(s.reproj_min_weight))
    if fallback and fb.any():
        cx0, cy0 = np.floor(qx).astype(np.int64), np.floor(qy).astype(np.int64)
        fc, fm, fw = gather((cx0 + dx, cy0 + dy, None) for dy in (-1, 0, 1) for dx in (-1, 0, 1))
        hc, hm, sumw = np.where(fb[..., None], fc, hc), np.where(fb[..., None], fm, hm), np.where(fb, fw, sumw)
    return hc, hm[..., 0], hm[..., 1], hm[..., 2], sumw


def ycocg_box(img, depth, r: int, k: float):
    """(lo, hi, mu): mu +- k sigma of `img`'s YCoCg colour over the hits of each pixel's (2r+1)^2 window
    (common.h's clamp box)."""
    h, w = depth.shape
    mu, mu2, cnt = np.zeros((h, w, 3), F), np.zeros((h, w, 3), F), np.zeros((h, w), F)
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            c, inside = shifted(img, dx, dy)
            z, _ = shifted(depth, dx, dy)
            ok = (inside & hit_mask(z)).astype(F)[..., None]
            yc = _ycocg(c)
            mu, mu2, cnt = mu + ok * yc, mu2 + ok * yc * yc, cnt + ok[..., 0]
    cnt = np.maximum(cnt, F(1))[..., None]
    mu = mu / cnt
    d = F(k) * np.sqrt(np.maximum(mu2 / cnt - mu * mu, F(0)))
    return mu - d, mu + d, mu


def clamp_history(hcol, illum, depth, acc, s: DenoiserSettings, hist_sigma=None, hist_len=None):
    """Step 4's optional clamp: the history colour into mu +- k sigma (YCoCg) of the current
    (2r+1)^2 neighbourhood of hits, except where that window is black (it says nothing). With
    clamp_history_sigma > 0, each channel's half-width is at least that times `hist_sigma` (the
    reprojected history's luminance sigma) where `hist_len` (its interpolated length) is at least
    clamp_history_min - 0.5, about the box's centre."""
    lo, hi, mu = ycocg_box(illum, depth, s.clamp_radius, s.clamp_k)
    if s.clamp_history_sigma > 0 and hist_sigma is not None:
        c, d = F(0.5) * (lo + hi), F(0.5) * (hi - lo)
        d = np.maximum(d, (F(s.clamp_history_sigma) * hist_sigma)[..., None])
        use = (hist_len >= F(s.clamp_history_min) - F(0.5))[..., None]
        lo, hi = np.where(use, c - d, lo).astype(F), np.where(use, c + d, hi).astype(F)
    lit = acc & (mu[..., 0] > 0)
    return np.where(lit[..., None], _rgb(np.clip(_ycocg(hcol), lo, hi)), hcol)


def temporal_gradient(illum, motion, depth, normal, ids, prev_depth, prev_normal, prev_ids, prev_moments,
                      s: DenoiserSettings, prev_state=None, reshade_lam=None):
    """gradient.cl: lambda, the relighting ratio and the adaptive gate's change statistic e per block of
    antilag_block^2 pixels, (3, ceil(H/B), ceil(W/B)). Over a block's pixels
    whose 2x2 footprint passes the back-projection tests and whose history is at least variance_min_history
    frames long: C, H = means of this frame's luminance and of
    the reprojected m1, r = se^2 = mean reprojected variance m2 - m1^2 / count;
    lambda = clamp(gain * max(|C - H| - noise_k * se, 0) / max(C, H), 0, 1);
    ratio = clamp(1 + strength (C - H) / H, 1 / max, max), strength = relight_strength, with
    relight_adaptive times q / (q + r), q = max(e_prev - r, 0), e_prev = prev_state (last frame's e
    plane, or None). e_prev < 0 means none: q = 0 (the gate is shut) and e = (C - H)^2; else
    e = e_prev + (1 - memory) ((C - H)^2 - e_prev). e = -1 where the block counted no pixel and
    everywhere without relight_adaptive. reshade_lam (`reshade_lambda`, or None): lambda is raised to it,
    and the gate q / (q + r) to at least min(reshade_lam / antilag_reshade_gate, 1) where it is > 0."""
    h, w = depth.shape
    b = int(s.antilag_block)
    gh, gw = -(-h // b), -(-w // b)
    _, hm1, hm2, hn, sumw = back_project(motion, depth, normal, ids, prev_depth, prev_normal, prev_ids,
                                      np.zeros((h, w, 3), F), prev_moments, s, fallback=False)
    ok = hit_mask(depth) & (sumw > 0) & ~(sumw < F(s.reproj_min_weight))
    lum = luminance(illum)
    sw = np.where(ok, sumw, F(1))
    ok &= hn * (F(1) / sw) >= F(s.variance_min_history)  # a young history has no variance to judge the noise by
    hist = np.where(ok, hm1 / sw, F(0)).astype(F)
    hvar = np.where(ok, np.maximum(hm2 / sw - hist * hist, F(0)), F(0)).astype(F)

    def blocks(a):
        return block_sums(a, ok, b)

    cnt, sc, sv, sh = blocks(np.ones((h, w), F)), blocks(lum), blocks(hvar), blocks(hist)
    inv = F(1) / np.maximum(cnt, F(1))
    c, hh = sc * inv, sh * inv
    r = (sv * inv * inv).astype(F)
    se = np.sqrt(r)
    excess = np.maximum(np.abs(c - hh) - F(s.antilag_noise_k) * se, F(0))
    lam = np.clip(F(s.antilag_gain) * excess / np.maximum(np.maximum(c, hh), FLT_MIN), F(0), F(1))
    d = (c - hh).astype(F)
    strength = np.full((gh, gw), F(s.antilag_relight_strength), F)
    e = np.full((gh, gw), F(-1), F)
    if s.antilag_relight_adaptive:
        e_prev = np.full((gh, gw), F(-1), F) if prev_state is None else prev_state.astype(F)
        known = e_prev >= 0
        q = np.where(known, np.maximum(e_prev - r, F(0)), F(0))
        gate = q / np.maximum(q + r, FLT_MIN)
        if reshade_lam is not None and s.antilag_reshade_gate > 0:
            opened = np.minimum(reshade_lam / F(s.antilag_reshade_gate), F(1))
            gate = np.where(reshade_lam > 0, np.maximum(gate, opened), gate).astype(F)
        strength = strength * gate
        e_new = np.where(known, e_prev + F(1 - F(s.antilag_relight_memory)) * (d * d - e_prev), d * d)
        e = np.where(cnt > 0, e_new, F(-1))
    mx = F(s.antilag_relight_max)
    ratio = np.clip(F(1) + strength * d / np.where(hh > 0, hh, F(1)), F(1) / mx, mx)
    ratio = np.where((cnt > 0) & (hh > 0), ratio, F(1))
    lam = np.where(cnt > 0, lam, F(0))
    if reshade_lam is not None:
        lam = np.maximum(lam, reshade_lam)
    return np.stack([lam, ratio, e]).astype(F)


def reshade_lambda(samples, s: DenoiserSettings):
    """gradient.cl's reshade_gradient: the re-shaded samples' lambda per block, (GH, GW), from their
    luminances (`Reshade.luminances`, (2, GH, GW)). Over the blocks with a sample (lc >= 0) among the
    (2 r + 1)^2 around each (r = antilag_reshade_radius): clamp(gain |sum (lc - lo)| / sum max(lc, lo), 0, 1),
    -1 where that sum of maxima is 0. temporal_gradient's `reshade_lam`."""
    lc, lo = samples[0].astype(F), samples[1].astype(F)
    has = lc >= 0
    gh, gw = lc.shape
    r = int(s.antilag_reshade_radius)

    def box(a):
        p = np.pad(np.where(has, a, F(0)).astype(F), r)
        out = np.zeros((gh, gw), F)
        for dy in range(2 * r + 1):  # row-major over the window, as the kernel adds
            for dx in range(2 * r + 1):
                out += p[dy:dy + gh, dx:dx + gw]
        return out

    d, m = box(lc - lo), box(np.maximum(lc, lo))
    lam = np.clip(F(s.antilag_gain) * np.abs(d) / np.where(m > 0, m, F(1)), F(0), F(1))
    return np.where(m > 0, lam, F(-1)).astype(F)


def antilag_at(grad, h: int, w: int, b: int):
    """common.h's block_lerp over the image: a per-block value (lambda, a relighting ratio) at every
    pixel, bilinear between block centres. (H,W)."""
    gh, gw = grad.shape
    u = np.clip((np.arange(w, dtype=F) + F(0.5)) / F(b) - F(0.5), F(0), F(gw - 1))
    v = np.clip((np.arange(h, dtype=F) + F(0.5)) / F(b) - F(0.5), F(0), F(gh - 1))
    u0, v0 = u.astype(np.int64), v.astype(np.int64)
    u1, v1 = np.minimum(u0 + 1, gw - 1), np.minimum(v0 + 1, gh - 1)
    fu, fv = (u - u0.astype(F))[None, :], (v - v0.astype(F))[:, None]
    top = grad[v0][:, u0] + fu * (grad[v0][:, u1] - grad[v0][:, u0])
    bottom = grad[v1][:, u0] + fu * (grad[v1][:, u1] - grad[v1][:, u0])
    return (top + fv * (bottom - top)).astype(F)


def temporal_accumulate(illum, motion, depth, normal, ids, prev_depth, prev_normal, prev_ids, prev_color,
                        prev_moments, has_history: bool, s: DenoiserSettings, antilag=None):
    """Steps 3-4, back projection + accumulation. Returns (colour (H,W,3), moments (H,W,3): m1, m2,
    length). normal/prev_normal: the half-quantised normals; prev_moments: (H,W,3) m1, m2, length.
    alpha_eff = max(alpha, 1 / (n + 1)) on colour (alpha_moments on the moments), n = history length."""
    h, w = depth.shape
    lum = luminance(illum)
    hit = hit_mask(depth)
    if has_history:
        hc, hm1, hm2, hl, sumw = back_project(motion, depth, normal, ids, prev_depth, prev_normal, prev_ids,
                                              prev_color, prev_moments, s)
    else:
        hc, (hm1, hm2, hl, sumw) = np.zeros((h, w, 3), F), (np.zeros((h, w), F) for _ in range(4))
    acc = hit & (sumw > 0)
    inv = F(1) / np.where(acc, sumw, F(1))
    b = int(s.antilag_block)
    rl = antilag_at(antilag[1], h, w, b) if antilag is not None and s.antilag_relight else np.ones((h, w), F)
    hcol = hc * inv[..., None] * rl[..., None]
    hm1, hm2 = hm1 * inv * rl, hm2 * inv * rl * rl
    hlen = hl * inv
    lam = antilag_at(antilag[0], h, w, b) if antilag is not None else np.zeros((h, w), F)
    if s.clamp_history and acc.any():
        sigma = np.sqrt(np.maximum(hm2 - hm1 * hm1, F(0))).astype(F)
        clamped = clamp_history(hcol, illum, depth, acc, s, sigma, hlen)
        hcol = (hcol + lam[..., None] * (clamped - hcol)).astype(F) if s.clamp_gated else clamped
    a = np.maximum(F(s.alpha), F(1) / (hlen + F(1)))
    am = np.maximum(F(s.alpha_moments), F(1) / (hlen + F(1)))
    keep = hlen
    if antilag is not None:
        a, am, keep = a + lam * (F(1) - a), am + lam * (F(1) - am), hlen * (F(1) - lam)
    col = np.where(acc[..., None], hcol + a[..., None] * (illum - hcol), illum.astype(F))
    m1 = np.where(acc, hm1 + am * (lum - hm1), lum)
    m2 = np.where(acc, hm2 + am * (lum * lum - hm2), (lum * lum).astype(F))
    length = np.where(acc, np.minimum(keep + F(1), F(s.history_cap)), np.where(hit, F(1), F(0)))
    return col.astype(F), np.stack([m1, m2, length], -1).astype(F)


# -- edge-stopping weights shared by steps 5 and 6 ------------------------------------------------------
def pow_int(b: np.ndarray, e: int) -> np.ndarray:
    """b^e by repeated squaring: the same products as the kernels' pow_int."""
    r = np.ones_like(b, dtype=F)
    b = b.astype(F)
    while e:
        if e & 1:
            r = r * b
        b = b * b
        e >>= 1
    return r


def exp2_cut(x: np.ndarray) -> np.ndarray:
    """2^max(x, WEIGHT_EXP2_MIN) (the kernels' fast_exp2)."""
    with np.errstate(over="ignore"):
        return np.exp2(np.maximum(x, F(WEIGHT_EXP2_MIN))).astype(F)


def _edge_weight(zc, z, gx, gy, ox, oy, nc, nn, lc, lp, inv_phi_l, s: DenoiserSettings):
    nd = np.sum(nc * nn, axis=-1, dtype=F)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        wz = np.abs(zc - z) / (F(s.sigma_depth) * np.abs(gx * F(ox) + gy * F(oy)) + F(s.eps_depth))
        wl = np.abs(lc - lp) * inv_phi_l
        w = pow_int(np.maximum(nd, F(0)), s.sigma_normal) * exp2_cut(-(wz + wl) * F(np.log2(np.e)))
    return w.astype(F), nd > 0


# -- step 5 ----------------------------------------------------------------------------------------------
def estimate_variance(color, moments, depth, normal, s: DenoiserSettings):
    """(colour, variance): temporal where length >= min_history, else spatial bilateral + boost."""
    m1, m2, length = moments[..., 0], moments[..., 1], moments[..., 2]
    hit = hit_mask(depth)
    var = np.where(hit, np.maximum(m2 - m1 * m1, F(0)), F(0)).astype(F)
    spatial = hit & (length < F(s.variance_min_history))
    col = color.astype(F).copy()
    if spatial.any():
        gx, gy = depth_gradient(depth)
        lc = luminance(color)
        sw, s1, s2 = (np.zeros(depth.shape, F) for _ in range(3))
        sc = np.zeros(color.shape, F)
        r = s.variance_radius
        for dy in range(-r, r + 1):
            for dx in range(-r, r + 1):
                z, inside = shifted(depth, dx, dy)
                c, _ = shifted(color, dx, dy)
                nn, _ = shifted(normal, dx, dy)
                mm, _ = shifted(moments, dx, dy)
                w, npos = _edge_weight(depth, z, gx, gy, dx, dy, normal, nn, lc, luminance(c),
                                       F(1) / F(s.sigma_luminance_young), s)
                w = np.where(inside & hit_mask(z) & npos, w, F(0))
                sw = sw + w
                s1 = s1 + w * mm[..., 0]
                s2 = s2 + w * mm[..., 1]
                sc = sc + w[..., None] * c
        inv = F(1) / np.maximum(sw, FLT_MIN)
        mu1 = s1 * inv
        svar = np.maximum(s2 * inv - mu1 * mu1, F(0)) * (F(s.variance_min_history) / np.maximum(length, F(1)))
        use = spatial & (sw > 0)
        var = np.where(use, svar, var).astype(F)
        col = np.where(use[..., None], sc * inv[..., None], col).astype(F)
    return col, var


# -- step 6 ------------------------------------------------------------------------------------------------
def gaussian3x3_variance(var, depth):
    """g3x3(Var): separable (1/4, 1/2, 1/4), renormalised over valid pixels."""
    gv = gw = np.zeros(depth.shape, F)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            v, inside = shifted(var, dx, dy)
            z, _ = shifted(depth, dx, dy)
            k = np.where(inside & hit_mask(z), G3[dx + 1] * G3[dy + 1], F(0)).astype(F)
            gv = gv + k * v
            gw = gw + k
    return (gv / np.maximum(gw, FLT_MIN)).astype(F)


def atrous(color, var, length, depth, normal, step: int, s: DenoiserSettings):
    """One à-trous iteration; returns (colour, variance). `length`: the history lengths (H,W), as stored
    (half): sigma_luminance where >= variance_min_history, else sigma_luminance_young."""
    hit = hit_mask(depth)
    gx, gy = depth_gradient(depth)
    lc = luminance(color)
    sigma_l = np.where(length < F(s.variance_min_history), F(s.sigma_luminance_young), F(s.sigma_luminance))
    inv_phi_l = F(1) / (sigma_l * np.sqrt(np.maximum(gaussian3x3_variance(var, depth), F(0)))
                        + F(s.eps_luminance))
    sw, sv = np.zeros(depth.shape, F), np.zeros(depth.shape, F)
    sc = np.zeros(color.shape, F)
    for j in range(5):
        oy = (j - 2) * step
        for i in range(5):
            ox = (i - 2) * step
            z, inside = shifted(depth, ox, oy)
            c, _ = shifted(color, ox, oy)
            v, _ = shifted(var, ox, oy)
            nn, _ = shifted(normal, ox, oy)
            w, npos = _edge_weight(depth, z, gx, gy, ox, oy, normal, nn, lc, luminance(c), inv_phi_l, s)
            w = np.where(inside & hit_mask(z) & npos, (B3[i] * B3[j]) * w, F(0)).astype(F)
            sw = sw + w
            sv = sv + w * w * v
            sc = sc + w[..., None] * c
    inv = F(1) / np.maximum(sw, FLT_MIN)
    use = hit & (sw > 0)
    return (np.where(use[..., None], sc * inv[..., None], color).astype(F),
            np.where(use, sv * inv * inv, var).astype(F))


def energy_sums(illum, depth, length, b: int, min_history: float):
    """energy.cl with finish 0: per block of b x b pixels, the luminance sum of the hits whose history
    length (`length`, this frame's) is at least `min_history`. (ceil(H / b), ceil(W / b))."""
    return block_sums(luminance(illum), hit_mask(depth) & (length >= F(min_history)), b)


def energy_ratio(before, illum, depth, length, b: int, min_history: float, max_ratio: float):
    """energy.cl with finish 1: `before` (energy_sums of the accumulated illumination) over the same sums
    of the filtered `illum`, within [1 / max_ratio, max_ratio]; 1 where either sum is not positive."""
    after = energy_sums(illum, depth, length, b, min_history)
    ok = (before > 0) & (after > 0)
    mx = F(max_ratio)
    return np.where(ok, np.clip(before / np.where(ok, after, F(1)), F(1) / mx, mx), F(1)).astype(F)


def relight_ratio(cur, hu, acc, b: int, tolerance: float, limit: float):
    """stabilize.cl's stabilize_ratio: per block of b x b pixels, r = the sum of luminance(cur) over the
    sum of luminance(hu) on the pixels with a history (`acc`), 1 where that sum is not positive; then
    1 + (r - 1) soft-thresholded by `tolerance`, within [1 / limit, limit]. (ceil(H / b), ceil(W / b))."""
    h, w = acc.shape
    gh, gw = -(-h // b), -(-w // b)
    sc, sh = np.zeros((gh * b, gw * b), F), np.zeros((gh * b, gw * b), F)
    sc[:h, :w] = np.where(acc, luminance(cur), F(0))
    sh[:h, :w] = np.where(acc, luminance(hu), F(0))
    sc, sh = (a.reshape(gh, b, gw, b).transpose(0, 2, 1, 3).reshape(gh, gw, b * b).sum(-1, dtype=F) for a in (sc, sh))
    d = np.where(sh > 0, sc / np.where(sh > 0, sh, F(1)) - F(1), F(0)).astype(F)
    ratio = F(1) + np.copysign(np.maximum(np.abs(d) - F(tolerance), F(0)), d)
    return np.clip(ratio, F(1) / F(limit), F(limit)).astype(F)


def stabilize(cur, prev_out, prev_len, motion, depth, normal, ids, prev_depth, prev_normal, prev_ids,
              has_history: bool, st, rs: DenoiserSettings):
    """The `quality` preset's stabiliser (stabilize.cl): the current denoised frame `cur` blended with
    the relit, clamped, reprojected previous output. Returns (out (H,W,3), history length (H,W))."""
    h, w = depth.shape
    hit = hit_mask(depth)
    if has_history:
        hc, _, _, hl, sumw = back_project(motion, depth, normal, ids, prev_depth, prev_normal, prev_ids, prev_out,
                                          np.stack([prev_len] * 3, -1), rs, fallback=False)
    else:
        hc, hl, sumw = np.zeros((h, w, 3), F), np.zeros((h, w), F), np.zeros((h, w), F)
    acc = hit & (sumw >= F(rs.reproj_min_weight)) & (sumw > 0)
    inv = F(1) / np.where(acc, sumw, F(1))
    lo, hi, _ = ycocg_box(cur, depth, st.box_radius, st.box_k)
    lo, hi = np.minimum(lo, _ycocg(cur)), np.maximum(hi, _ycocg(cur))  # the box holds the pixel itself
    hu = hc * inv[..., None]
    if has_history and st.relight_block > 0:
        b = int(st.relight_block)
        hu = hu * antilag_at(relight_ratio(cur, hu, acc, b, st.relight_tolerance, st.relight_max), h, w, b)[..., None]
    hcol = _rgb(np.clip(_ycocg(hu), lo, hi))
    n_hist = hl * inv
    lh, lc = luminance(hu), luminance(cur)
    rel = np.abs(lh - lc) / np.maximum(lh + lc, F(FLT_MIN))
    gate = np.clip((rel - F(st.gate_threshold)) * F(st.gate_gain), F(0), F(1))
    a = np.maximum(np.maximum(F(st.alpha), F(1) / (n_hist + F(1))), gate)
    out = np.where(acc[..., None], hcol + a[..., None] * (cur - hcol), cur).astype(F)
    length = np.where(acc, np.minimum(n_hist + F(1), F(st.history_cap)), np.where(hit, F(1), F(0))).astype(F)
    return out, length


class ReferenceStabilizer:
    """The numpy `Stabilizer`: ``step(frame, current)``, ``reset()``, ``history_length()``."""

    def __init__(self, width: int, height: int, settings=None, reprojection: DenoiserSettings | None = None,
                 device=None):
        from denoiser.stabilize import StabilizerSettings

        self.width, self.height = int(width), int(height)
        self.settings = settings or StabilizerSettings()
        self.reprojection = reprojection or DenoiserSettings()
        self._prev: dict | None = None  # the last frame's output, length, depth, normal, ids
        self._has_history = False

    def reset(self) -> None:
        self._has_history = False

    def history_length(self) -> np.ndarray:
        return np.zeros((self.height, self.width), F) if self._prev is None else self._prev["length"].copy()

    def step(self, frame: Frame, current: np.ndarray) -> np.ndarray:
        g, p = frame.gbuffer, self._prev
        normal = to_half(g.normal)
        has_history = self._has_history and p is not None
        if has_history:
            has_ids = g.object_id is not None and p["ids"] is not None
            out, length = stabilize(np.asarray(current, F), p["out"], p["length"], g.motion, g.depth, normal,
                                    fold_ids(g.object_id) if has_ids else None, p["depth"], p["normal"],
                                    p["ids"] if has_ids else None, True, self.settings, self.reprojection)
        else:
            out, length = stabilize(np.asarray(current, F), None, None, g.motion, g.depth, normal, None, None, None,
                                    None, False, self.settings, self.reprojection)
        self._prev = {"out": out, "length": length, "depth": g.depth, "normal": normal, "ids": fold_ids(g.object_id)}
        self._has_history = True
        return out


class ReferenceDenoiser:
    """The numpy pipeline, same interface and state handling as `denoiser.Denoiser`."""

    def __init__(self, width: int, height: int, settings: DenoiserSettings | None = None, device=None):
        if width < 1 or height < 1:
            raise ValueError(f"width, height: expected positive ints, got {width!r} x {height!r}")
        self.width, self.height = int(width), int(height)
        self.settings = settings if settings is not None else DenoiserSettings()
        self.frames = 0
        self.reset()
        self._hist = self._mom = None
        self._prev = None
        self._albedo_hist = None  # (H,W,4) accumulated albedo + its luminance's second moment, or None
        self._last_var = self._last_len = None
        self._grad_state = None  # the adaptive relighting gate's per-block change statistic of the last frame

    def reset(self) -> None:
        self._has_history = False

    def history_length(self) -> np.ndarray:
        if self._last_len is None:
            return np.zeros((self.height, self.width), F)
        return self._last_len.copy()

    def variance(self) -> np.ndarray:
        if self._mom is None:
            return np.zeros((self.height, self.width), F)
        if self._last_var is None:
            return np.maximum(self._mom[..., 1] - self._mom[..., 0] ** 2, 0).astype(F)
        return self._last_var.copy()

    def memory_bytes(self) -> int:
        return 0

    def denoise(self, frame: Frame, half: bool = False) -> np.ndarray:
        """Denoiser.denoise's twin: (H,W,3) float32, or float16 with `half` (pack.cl's to_half)."""
        if not isinstance(frame, Frame):
            raise ValueError(f"frame: expected a denoiser.Frame, got {type(frame).__name__}")
        frame.validate(self.height, self.width)
        s, g = self.settings, frame.gbuffer
        if frame.reshade is not None and s.antilag and s.antilag_reshade and frame.reshade.block != s.antilag_block:
            raise ValueError(f"reshade: the frame's samples are one per {frame.reshade.block}x{frame.reshade.block} "
                             f"block, the settings' antilag_block is {s.antilag_block}")
        albedo = to_half(g.albedo) if (s.demodulate and g.albedo is not None) else None
        emission = g.emission  # float32: it is uploaded, never stored as half
        normal = to_half(g.normal)
        depth = g.depth
        ids = fold_ids(g.object_id)
        has_history = self._has_history and s.temporal
        prev = self._prev if has_history else (depth, normal, None)
        if albedo is not None and s.albedo_accumulate:
            ah = self._albedo_hist is not None and has_history
            self._albedo_hist = albedo_accumulate(
                albedo, g.motion, depth, normal, ids, prev[0], prev[1], prev[2] if ids is not None else None,
                self._albedo_hist if ah else None, self._mom if ah else None, ah, s)
            albedo = stable_albedo(self._albedo_hist, s)  # computed where it is used, from the stored history
        else:
            self._albedo_hist = None
        illum = demodulate(frame.color, albedo, emission, depth, s.albedo_epsilon)
        if s.outlier_removal:
            illum = outlier_removal(illum, depth, s.outlier_radius, s.outlier_k)
        hist = self._hist if has_history else illum
        pmom = self._mom if has_history else np.zeros(illum.shape, F)
        grad = None
        if has_history and s.antilag:
            state, b = self._grad_state, int(s.antilag_block)
            if state is not None and state.shape != (-(-self.height // b), -(-self.width // b)):
                state = None  # a new block grid (antilag_block): no state
            lr = None
            if frame.reshade is not None and s.antilag_reshade:
                lr = reshade_lambda(frame.reshade.luminances(frame.color), s)
            grad = temporal_gradient(illum, g.motion, depth, normal, ids, prev[0], prev[1],
                                     prev[2] if ids is not None else None, pmom, s, state, reshade_lam=lr)

        self._grad_state = None if grad is None else grad[2]
        integ, mom = temporal_accumulate(illum, g.motion, depth, normal, ids, prev[0], prev[1],
                                         prev[2] if ids is not None else None, hist, pmom, has_history, s, grad)
        mom[..., 2] = to_half(mom[..., 2])  # the history length is stored as half
        tap = s.effective_feedback_tap
        new_hist = integ if tap < 0 else None
        final, final_var = integ, None
        if s.effective_iterations > 0:
            eb = int(s.energy_block)
            before = energy_sums(integ, depth, mom[..., 2], eb, s.variance_min_history) if eb > 0 else None
            c, v = estimate_variance(integ, mom, depth, normal, s)
            for it in range(s.effective_iterations):
                c, v = atrous(c, v, mom[..., 2], depth, normal, 1 << it, s)
                if it == tap:
                    new_hist = c
            final, final_var = c, v
            if before is not None:
                gain = antilag_at(energy_ratio(before, c, depth, mom[..., 2], eb, s.variance_min_history,
                                               s.energy_max), self.height, self.width, eb)
                final = np.where(hit_mask(depth)[..., None], c * gain[..., None], c).astype(F)
        out = remodulate(final, albedo, emission, depth, s.albedo_epsilon)
        self._hist = None if new_hist is None else history_decode(*history_encode(new_hist))  # as stored
        self._mom, self._prev = mom, (depth, normal, ids)
        self._last_var, self._last_len = final_var, mom[..., 2].copy()
        self._has_history = True
        self.frames += 1
        if half:
            with np.errstate(over="ignore"):  # beyond half's range: inf, as on the device
                return out.astype(np.float16)
        return out
