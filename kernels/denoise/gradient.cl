/* Step 3a, the temporal gradient (anti-lag without the renderer's help).
 *
 * History lags wherever the signal changed: a light moved, a shadow swept, an object's shading
 * changed. One 1-spp pixel cannot tell such a change from noise, a block of pixels can: per block
 * of block x block pixels (one work-item each), over the pixels whose 2x2 history footprint passes
 * the back-projection tests and whose history is at least min_history frames long (the frames from
 * which the variance below is trusted, as in variance.cl: a one-frame history has none),
 *   C = mean luminance of this frame's illumination, H = mean of the reprojected history's first
 *   luminance moment (m1), s = the standard error of C: sqrt(V / count), V the mean of the
 *   history's per-pixel variance (m2 - m1^2, reprojected; a 1-spp block's own spread says little:
 *   a block of 16 samples with no lucky path is all black and would read as "the light went out");
 *   excess = max(|C - H| - noise_k * s, 0): the part of the change that noise does not explain;
 *   lambda = clamp(gain * excess / max(C, H), 0, 1)   (0: history holds; 1: the signal is new);
 *   ratio = 1 + strength (C - H) / H, limited to [1 / relight_max, max]: the factor that relights the
 *   block's history (1 without one). It is linear in C, so 1-spp noise, however skewed, moves it as
 *   often up as down: no drift on a still scene (a noise threshold here, like lambda's, would let the
 *   rare bright blocks through and not the many slightly dark ones).
 *   strength = relight_strength, with relight_adaptive times the gain q / (q + r) of a one-state
 *   Kalman filter: r = s^2, the noise variance of C; q = max(e - r, 0), the part of the past squared
 *   changes noise does not explain; e = the running mean of (C - H)^2 over the earlier frames (kept
 *   in the third plane, then updated: e += (1 - relight_memory) ((C - H)^2 - e)). The gate is built
 *   from earlier frames only, so it is independent of this frame's noise and the ratio stays linear
 *   in C: where the lighting keeps changing the block follows at once, on a still scene the gate
 *   stays near 0 and the history keeps its low noise. e is per screen block, not reprojected: under
 *   camera motion it describes the neighbourhood the block showed a frame ago. e = -1 means none:
 *   the first counted frame of a block (after a start, a reset, a frame in which it counted no pixel)
 *   keeps the gate shut and starts e at (C - H)^2.
 * temporal.cl reads lambda bilinearly per pixel and raises its blend factor toward 1 by it and
 * shortens the history length by it (A-SVGF's use of the gradient, Schied et al. 2018), so a
 * changed region converges to the new signal in a frame or two instead of 1 / alpha frames.
 * temporal.cl also scales the reprojected history by the ratio (with has_relight), so a moving light
 * is followed without discarding the history's low noise.
 * Buffers: illum 3 planes (n = W*H); prev_moments m1, m2 float planes, then the length as a half plane
 * (LEN_PLANE); grad three planes of one float per block (lambda, ratio, then e, read and written),
 * row-major over ceil(W / block) x ceil(H / block).
 * Launch: where block divides VW (> 1) a work-item owns VW / block blocks side by side (VW adjacent
 * pixels of each of the block's rows: vector loads where their footprints are adjacent), grid
 * ceil(W / VW) x ceil(H / block); else one block per work-item, grid ceil(W / block) x ceil(H / block). */
#include "common.h"

#define GRADIENT_ARGS                                                                                          \
    const __global float *illum, const __global float *motion, const __global float *depth,                    \
        const __global half *normal, const __global ushort *ids, const __global float *prev_depth,             \
        const __global half *prev_normal, const __global ushort *prev_ids, const __global float *prev_moments, \
        __global float *grad, const __global float *reshade, const GradientParams p

/* Pixel (x, y): 1 if its 2x2 footprint passes (then its luminance, reprojected m1 and variance), else 0. */
INLINE int gradient_pixel(int x, int y, float *l, float *m1, float *var, GRADIENT_ARGS)
{
    const int W = p.W, H = p.H, n = W * H, i = y * W + x;
    if (is_miss(depth[i]))
        return 0;
    const Reprojection r =
        reproject(x, y, W, H, depth, normal, ids, motion, p.has_ids, p.has_motion, p.depth_tol, p.depth_rel);
    float h = 0.0f, h2 = 0.0f, hn = 0.0f, sumw = 0.0f;
    for (int t = 0; t < 4; ++t) {
        int j;
        float w;
        if (!history_tap(r, 0, t, W, H, n, prev_depth, prev_normal, prev_ids, p.has_ids, p.normal_cos, &j, &w))
            continue;
        h += w * prev_moments[j];
        h2 += w * prev_moments[n + j];
        hn += w * vload_half(j, LEN_PLANE(prev_moments, n));
        sumw += w;
    }
    if (!(sumw > 0.0f) || sumw < p.min_weight || hn * (1.0f / sumw) < p.min_history)
        return 0;
    *m1 = h / sumw;
    *var = fmax(h2 / sumw - *m1 * *m1, 0.0f);
    *l = luminance(illum[i], illum[n + i], illum[2 * n + i]);
    return 1;
}

/* lambda, the relighting ratio and the change statistic of block k (of G) from its sums (count, sum of
 * l, of m1, of the variances): grad[k] = lambda, grad[G + k] = ratio, grad[2G + k] = e. The gate's e
 * of the earlier frames is read before this frame's change updates it (the same work-item owns the
 * block in both frames). e < 0: none (no state, the block counted no pixel, or the gate is off).
 * With has_reshade, lr = the re-shaded samples' lambda of the block (reshade_gradient, below; < 0:
 * none): lambda is raised to it, and the adaptive gate opened to at least clamp(lr / reshade_gate, 0, 1)
 * (the samples saw the lighting change, noise cannot have: a change of reshade_gate or more opens it). */
INLINE void store_block(__global float *grad, int k, int G, float cnt, float sc, float sh, float sv,
                        const __global float *reshade, const GradientParams p)
{
    const float lr = p.has_reshade ? reshade[2 * G + k] : -1.0f;
    float lam = 0.0f, ratio = 1.0f, e = -1.0f;
    if (cnt > 0.0f) {
        const float c = sc / cnt, h = sh / cnt;
        const float r = sv / cnt / cnt;
        const float se = sqrt(r);
        const float excess = fmax(fabs(c - h) - p.noise_k * se, 0.0f);
        lam = clamp(p.gain * excess / fmax(fmax(c, h), FLT_MIN), 0.0f, 1.0f);
        const float d = c - h;
        float strength = p.relight_strength;
        if (p.relight_adaptive) {
            const float e_prev = p.has_state ? grad[2 * G + k] : -1.0f;
            const float q = e_prev >= 0.0f ? fmax(e_prev - r, 0.0f) : 0.0f;
            float gate = q / fmax(q + r, FLT_MIN);
            if (lr > 0.0f && p.reshade_gate > 0.0f)
                gate = fmax(gate, fmin(lr / p.reshade_gate, 1.0f));
            strength *= gate;
            e = e_prev >= 0.0f ? e_prev + (1.0f - p.relight_memory) * (d * d - e_prev) : d * d;
        }
        if (h > 0.0f)
            ratio = clamp(1.0f + strength * d / h, 1.0f / p.relight_max, p.relight_max);
    }
    grad[k] = fmax(lam, lr);
    grad[G + k] = ratio;
    grad[2 * G + k] = e;
}

__kernel void temporal_gradient(GRADIENT_ARGS)
{
    const int W = p.W, H = p.H, B = p.block, n = W * H;
    const int GW = (W + B - 1) / B, GH = (H + B - 1) / B;
    const int by = get_global_id(1);
#if VW > 1
    if (VW % B == 0) {
        const int x0 = get_global_id(0) * VW;
        if (x0 >= W || by >= GH)
            return;
        floatV sc = 0.0f, sv = 0.0f, sh = 0.0f, cnt = 0.0f;
        for (int dy = 0; dy < B; ++dy) {
            const int y = by * B + dy;
            if (y >= H)
                break;
            intV in_c;
            const floatV z = load_row(depth, x0, y, W, &in_c);
            const intV hit = in_c & (z < MISS_DEPTH);
            if (!ANY(hit))
                continue;
            const RowFootprint fp = row_footprint(motion, p.has_motion, x0, y, W);
            if (!fp.coherent) {
                float al[VW], am[VW], av[VW], ac[VW];
                for (int k = 0; k < VW; ++k) {
                    float l = 0.0f, m1 = 0.0f, var = 0.0f;
                    const int ok =
                        x0 + k < W && gradient_pixel(x0 + k, y, &l, &m1, &var, illum, motion, depth, normal, ids,
                                                     prev_depth, prev_normal, prev_ids, prev_moments, grad, reshade, p);
                    al[k] = ok ? l : 0.0f;
                    am[k] = ok ? m1 : 0.0f;
                    av[k] = ok ? var : 0.0f;
                    ac[k] = ok ? 1.0f : 0.0f;
                }
                sc += VLOAD(al);
                sh += VLOAD(am);
                sv += VLOAD(av);
                cnt += VLOAD(ac);
                continue;
            }
            const RowSurface sf =
                row_surface(depth, normal, ids, p.has_ids, x0, y, W, H, z, hit, p.depth_tol, p.depth_rel);
            floatV h1 = 0.0f, h2 = 0.0f, hn = 0.0f, sumw = 0.0f;
            for (int t = 0; t < 4; ++t) {
                const int tx = fp.ix0 + (t & 1), ty = fp.iy0 + (t >> 1);
                if (ty < 0 || ty >= H)
                    continue;
                intV inside;
                const floatV w =
                    row_tap_weight(sf, fp, t, tx, ty, prev_depth, prev_normal, prev_ids, p.has_ids, p.normal_cos, W, n);
                h1 += w * load_row(prev_moments, tx, ty, W, &inside);
                h2 += w * load_row(prev_moments + n, tx, ty, W, &inside);
                hn += w * load_row_half(LEN_PLANE(prev_moments, n), tx, ty, W);
                sumw += w;
            }
            intV valid = hit & (sumw >= p.min_weight) & (sumw > 0.0f);
            const floatV inv = 1.0f / select((floatV)(1.0f), sumw, valid);
            valid &= hn * inv >= p.min_history;
            const floatV m1 = h1 * inv, var = fmax(h2 * inv - m1 * m1, 0.0f);
            floatV cr, cg, cb;
            intV in_i;
            load_row3(illum, n, x0, y, W, &cr, &cg, &cb, &in_i);
            sc += select((floatV)(0.0f), luminance_v(cr, cg, cb), valid);
            sh += select((floatV)(0.0f), m1, valid);
            sv += select((floatV)(0.0f), var, valid);
            cnt += select((floatV)(0.0f), (floatV)(1.0f), valid);
        }
        float a_c[VW], a_l[VW], a_h[VW], a_v[VW];
        VSTORE(cnt, a_c);
        VSTORE(sc, a_l);
        VSTORE(sh, a_h);
        VSTORE(sv, a_v);
        for (int b = 0; b < VW / B; ++b) {
            const int bx = x0 / B + b;
            if (bx >= GW)
                break;
            float c = 0.0f, l = 0.0f, h = 0.0f, v = 0.0f;
            for (int k = b * B; k < (b + 1) * B; ++k) {
                c += a_c[k];
                l += a_l[k];
                h += a_h[k];
                v += a_v[k];
            }
            store_block(grad, by * GW + bx, GW * GH, c, l, h, v, reshade, p);
        }
        return;
    }
#endif
    const int bx = get_global_id(0);
    if (bx >= GW || by >= GH)
        return;
    float sc = 0.0f, sv = 0.0f, sh = 0.0f, cnt = 0.0f;
    for (int dy = 0; dy < B; ++dy) {
        for (int dx = 0; dx < B; ++dx) {
            const int x = bx * B + dx, y = by * B + dy;
            float l, m1, var;
            if (x < W && y < H &&
                gradient_pixel(x, y, &l, &m1, &var, illum, motion, depth, normal, ids, prev_depth, prev_normal,
                               prev_ids, prev_moments, grad, reshade, p)) {
                sc += l;
                sh += m1;
                sv += var;
                cnt += 1.0f;
            }
        }
    }
    store_block(grad, by * GW + bx, GW * GH, cnt, sc, sh, sv, reshade, p);
}

/* Step 3a with the renderer's help, run before temporal_gradient: lambda from re-shaded samples (A-SVGF,
 * Schied et al. 2018). The renderer traced one sample per block twice with the same random numbers and
 * primary ray: in this frame's scene (the frame's colour at that pixel) and in the previous frame's
 * (Frame.reshade). Their luminances lc and lo (samples planes 0 and 1 on the block grid, the host's
 * gather; lc < 0: the block has no sample) differ only where the scene changed, not by the sampling
 * noise, so a change too small for the block means' noise test is still seen. Per block, over the
 * blocks with a sample among the (2 radius + 1)^2 around it (A-SVGF filters its sparse gradients the
 * same way), into plane 2:
 *   lr = clamp(gain * |sum (lc - lo)| / sum max(lc, lo), 0, 1), or -1 where that sum of maxima is 0.
 * temporal_gradient raises its lambda to lr and opens its relighting gate by it. The ratio itself stays
 * the block means' C / H: the samples measure one frame's change, the ratio must undo the history's
 * whole lag (from the samples it cost cornell-moving 0.8 dB and fence 0.25).
 * One work-item per block, grid GW x GH. */
__kernel void reshade_gradient(__global float *samples, const ReshadeParams p)
{
    const int GW = p.GW, GH = p.GH, G = GW * GH, R = p.radius;
    const int bx = get_global_id(0), by = get_global_id(1);
    if (bx >= GW || by >= GH)
        return;
    float d = 0.0f, m = 0.0f;
    for (int j = max(by - R, 0); j <= min(by + R, GH - 1); ++j) {
        for (int i = max(bx - R, 0); i <= min(bx + R, GW - 1); ++i) {
            const float lc = samples[j * GW + i], lo = samples[G + j * GW + i];
            if (!(lc >= 0.0f))
                continue;
            d += lc - lo;
            m += fmax(lc, lo);
        }
    }
    samples[2 * G + by * GW + bx] = m > 0.0f ? clamp(p.gain * fabs(d) / m, 0.0f, 1.0f) : -1.0f;
}
