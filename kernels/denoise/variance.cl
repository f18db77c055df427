/* Step 5, variance estimation. Where the history holds at least min_history frames the variance
 * is the temporal one, max(0, m2 - m1^2). Elsewhere it is estimated spatially: a (2r+1)^2
 * bilateral average of the neighbours' moments (and of the colour, which replaces the barely
 * accumulated one), with the à-trous edge-stopping weights (luminance weight without variance:
 * |dl| / sigma_l), then boosted by min_history / n. Misses pass through with variance 0.
 * Vectorised: VW adjacent pixels per work-item. */
#include "common.h"

__kernel void estimate_variance(const __global float *color, const __global float *moments, const __global float *depth,
                                const __global half *normal, __global float *out_color, __global float *out_var,
                                const VarianceParams p)
{
    const int W = p.W, H = p.H, radius = p.radius;
    const float min_history = p.min_history, sigma_depth = p.sigma_depth, eps_depth = p.eps_depth;
    ROW_PIXELS(x0, y, n, W, H);
    intV in_c;
    floatV r, g, b;
    load_row3(color, n, x0, y, W, &r, &g, &b, &in_c);
    const floatV m1 = load_row(moments, x0, y, W, &in_c), m2 = load_row(moments + n, x0, y, W, &in_c);
    const floatV len = load_row_half(LEN_PLANE(moments, n), x0, y, W);
    const floatV zc = load_row(depth, x0, y, W, &in_c);
    const intV hit = zc < MISS_DEPTH;
    floatV var = select((floatV)(0.0f), fmax(m2 - m1 * m1, 0.0f), hit);
    const intV spatial = hit & in_c & (len < min_history);

    if (ANY(spatial)) {
        const floatV ncx = load_row_half(normal, x0, y, W);
        const floatV ncy = load_row_half(normal + n, x0, y, W);
        const floatV ncz = load_row_half(normal + 2 * n, x0, y, W);
        const floatV lc = luminance_v(r, g, b);
        const float inv_sigma_l = 1.0f / p.sigma_luminance_young;
        floatV gx, gy;
        depth_gradient_v(depth, x0, y, W, H, zc, &gx, &gy);
        floatV sw = 0.0f, s1 = 0.0f, s2 = 0.0f, sr = 0.0f, sg = 0.0f, sb = 0.0f;
        for (int dy = -radius; dy <= radius; ++dy) {
            const int yy = y + dy;
            if (yy < 0 || yy >= H)
                continue;
            for (int dx = -radius; dx <= radius; ++dx) {
                const int xx = x0 + dx;
                intV inside;
                const floatV z = load_row(depth, xx, yy, W, &inside);
                floatV pr, pg, pb;
                load_row3(color, n, xx, yy, W, &pr, &pg, &pb, &inside);
                const floatV nd = ncx * load_row_half(normal, xx, yy, W) + ncy * load_row_half(normal + n, xx, yy, W) +
                                  ncz * load_row_half(normal + 2 * n, xx, yy, W);
                const floatV w = edge_tap(zc, z, gx, gy, dx, dy, sigma_depth, eps_depth, lc, luminance_v(pr, pg, pb),
                                          inv_sigma_l, nd, inside);
                sw += w;
                s1 += w * load_row(moments, xx, yy, W, &inside);
                s2 += w * load_row(moments + n, xx, yy, W, &inside);
                sr += w * pr;
                sg += w * pg;
                sb += w * pb;
            }
        }
        const floatV inv = 1.0f / fmax(sw, FLT_MIN);
        const floatV mu1 = s1 * inv;
        const floatV svar = fmax(s2 * inv - mu1 * mu1, 0.0f) * (min_history / fmax(len, 1.0f));
        const intV use = spatial & (sw > 0.0f);
        var = select(var, svar, use);
        r = select(r, sr * inv, use);
        g = select(g, sg * inv, use);
        b = select(b, sb * inv, use);
    }
    store_row3(out_color, n, x0, y, W, r, g, b);
    store_row(out_var, x0, y, W, var);
}
