/* Step 6, one à-trous wavelet iteration (step = 1, 2, 4, ...): 5x5 B3-spline taps spaced by step,
 * each weighted by
 *     w = h(dx) h(dy) * exp(-|dz| / (sigma_z |grad z . dp| + eps_z)
 *                           -|dl| / (sigma_l sqrt(g3x3(Var)) + eps_l)) * max(0, n . n')^sigma_n
 * (sigma_n is the integer build constant SIGMA_NORMAL: repeated squaring, see edge_weight; sigma_l is
 * sigma_luminance, or sigma_luminance_young where the history, read from the moments' length plane, is
 * shorter than min_history). Colour is the weighted
 * mean; variance is filtered with squared weights. g3x3(Var) is the 3x3 Gaussian
 * (1/4, 1/2, 1/4 separable) of the variance around the centre, renormalised over valid pixels.
 * Misses pass through and are never used as taps. Vectorised: VW adjacent pixels per work-item. */
#include "common.h"

__constant float B3[5] = {1.0f / 16.0f, 1.0f / 4.0f, 3.0f / 8.0f, 1.0f / 4.0f, 1.0f / 16.0f};
__constant float G3[3] = {0.25f, 0.5f, 0.25f};

/* The 25 taps; `interior` is a literal at both call sites, so each gets its own specialised copy. */
inline void atrous_taps(const __global float *color, const __global float *variance, const __global float *depth,
                        const __global half *normal, const int W, const int H, const int x0, const int y,
                        const int step, const floatV zc, const floatV lc, const floatV gx, const floatV gy,
                        const floatV ncx, const floatV ncy, const floatV ncz, const floatV inv_phi_l,
                        const float sigma_depth, const float eps_depth, const int interior, floatV *sw_, floatV *sv_,
                        floatV *sr_, floatV *sg_, floatV *sb_)
{
    const int n = W * H;
    floatV sw = 0.0f, sv = 0.0f, sr = 0.0f, sg = 0.0f, sb = 0.0f;
    for (int j = 0; j < 5; ++j) {
        const int oy = (j - 2) * step, yy = y + oy;
        if (yy < 0 || yy >= H)
            continue;
        for (int i = 0; i < 5; ++i) {
            const int ox = (i - 2) * step, xx = x0 + ox;
            intV inside = TRUE_V;
            floatV z, pr, pg, pb, pv, qx, qy, qz;
            if (interior) {
                const size_t o = (size_t)yy * W + xx;
                z = VLOAD(depth + o);
                pr = VLOAD(color + o);
                pg = VLOAD(color + n + o);
                pb = VLOAD(color + 2 * n + o);
                pv = VLOAD(variance + o);
                qx = VLOAD_HALF(normal + o);
                qy = VLOAD_HALF(normal + n + o);
                qz = VLOAD_HALF(normal + 2 * n + o);
            } else {
                z = load_row(depth, xx, yy, W, &inside);
                pr = load_row(color, xx, yy, W, &inside);
                pg = load_row(color + n, xx, yy, W, &inside);
                pb = load_row(color + 2 * n, xx, yy, W, &inside);
                pv = load_row(variance, xx, yy, W, &inside);
                qx = load_row_half(normal, xx, yy, W);
                qy = load_row_half(normal + n, xx, yy, W);
                qz = load_row_half(normal + 2 * n, xx, yy, W);
            }
            const floatV nd = ncx * qx + ncy * qy + ncz * qz;
            const floatV w = B3[i] * B3[j] *
                             edge_tap(zc, z, gx, gy, ox, oy, sigma_depth, eps_depth, lc, luminance_v(pr, pg, pb),
                                      inv_phi_l, nd, inside);
            sw += w;
            sv += w * w * pv;
            sr += w * pr;
            sg += w * pg;
            sb += w * pb;
        }
    }
    *sw_ = sw;
    *sv_ = sv;
    *sr_ = sr;
    *sg_ = sg;
    *sb_ = sb;
}

__kernel void atrous(const __global float *color, const __global float *variance, const __global float *moments,
                     const __global float *depth, const __global half *normal, __global float *out_color,
                     __global float *out_var, const AtrousParams p)
{
    const int W = p.W, H = p.H, step = p.step;
    const float sigma_depth = p.sigma_depth, eps_depth = p.eps_depth;
    ROW_PIXELS(x0, y, n, W, H);
    intV in_c;
    floatV cr, cg, cb;
    load_row3(color, n, x0, y, W, &cr, &cg, &cb, &in_c);
    const floatV cv = load_row(variance, x0, y, W, &in_c);
    const floatV zc = load_row(depth, x0, y, W, &in_c);
    const intV hit = zc < MISS_DEPTH;
    if (!ANY(hit & in_c)) {
        store_row3(out_color, n, x0, y, W, cr, cg, cb);
        store_row(out_var, x0, y, W, cv);
        return;
    }
    const floatV ncx = load_row_half(normal, x0, y, W);
    const floatV ncy = load_row_half(normal + n, x0, y, W);
    const floatV ncz = load_row_half(normal + 2 * n, x0, y, W);
    const floatV lc = luminance_v(cr, cg, cb);
    floatV gx, gy;
    depth_gradient_v(depth, x0, y, W, H, zc, &gx, &gy);

    /* g3x3(Var) */
    floatV gv = 0.0f, gw = 0.0f;
    for (int dy = -1; dy <= 1; ++dy) {
        const int yy = y + dy;
        if (yy < 0 || yy >= H)
            continue;
        for (int dx = -1; dx <= 1; ++dx) {
            intV inside;
            const floatV z = load_row(depth, x0 + dx, yy, W, &inside);
            const floatV v = load_row(variance, x0 + dx, yy, W, &inside);
            const floatV k = select((floatV)(0.0f), (floatV)(G3[dx + 1] * G3[dy + 1]), inside & (z < MISS_DEPTH));
            gv += k * v;
            gw += k;
        }
    }
    /* sigma_l: sigma_luminance where the variance is the temporal one, sigma_luminance_young where it is
     * the spatial estimate (a history shorter than min_history) */
    const floatV len = load_row_half(LEN_PLANE(moments, n), x0, y, W);
    const floatV sigma_l = select((floatV)(p.sigma_luminance), (floatV)(p.sigma_luminance_young), len < p.min_history);
    const floatV inv_phi_l = 1.0f / (sigma_l * sqrt(fmax(gv / fmax(gw, FLT_MIN), 0.0f)) + p.eps_luminance);

    floatV sw = 0.0f, sv = 0.0f, sr = 0.0f, sg = 0.0f, sb = 0.0f;
    /* work-items whose whole 5x5 footprint lies inside the row need no per-load bounds checks */
    if (x0 - 2 * step >= 0 && x0 + 2 * step + VW <= W)
        atrous_taps(color, variance, depth, normal, W, H, x0, y, step, zc, lc, gx, gy, ncx, ncy, ncz, inv_phi_l,
                    sigma_depth, eps_depth, 1, &sw, &sv, &sr, &sg, &sb);
    else
        atrous_taps(color, variance, depth, normal, W, H, x0, y, step, zc, lc, gx, gy, ncx, ncy, ncz, inv_phi_l,
                    sigma_depth, eps_depth, 0, &sw, &sv, &sr, &sg, &sb);
    const floatV inv = 1.0f / fmax(sw, FLT_MIN);
    const intV use = hit & (sw > 0.0f);
    store_row3(out_color, n, x0, y, W, select(cr, sr * inv, use), select(cg, sg * inv, use), select(cb, sb * inv, use));
    store_row(out_var, x0, y, W, select(cv, sv * inv * inv, use));
}
