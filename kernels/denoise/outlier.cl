/* Step 2, outlier removal (before history): each pixel's luminance is clamped to mu +- k sigma
 * of its (2r+1)^2 neighbourhood, centre excluded, misses excluded. Clamping scales the colour;
 * a pixel whose neighbourhood is black (mu + k sigma = 0) is left alone rather than zeroed. Vectorised: VW adjacent
 * pixels per work-item. */
#include "common.h"

/* The neighbourhood's luminance sums; `interior` is a literal at both call sites, so each gets its own
 * specialised copy (the interior one loads without bounds checks). */
INLINE void outlier_sums(const __global float *src, const __global float *depth, const int W, const int H, const int n,
                         const int x0, const int y, const int radius, const int interior, floatV *sum_, floatV *sum2_,
                         floatV *cnt_)
{
    floatV sum = 0.0f, sum2 = 0.0f, cnt = 0.0f;
    for (int dy = -radius; dy <= radius; ++dy) {
        const int yy = y + dy;
        if (yy < 0 || yy >= H)
            continue;
        for (int dx = -radius; dx <= radius; ++dx) {
            if (dx == 0 && dy == 0)
                continue;
            intV inside = TRUE_V;
            floatV z, l;
            if (interior) {
                const size_t o = (size_t)yy * W + x0 + dx;
                z = VLOAD(depth + o);
                l = luminance_v(VLOAD(src + o), VLOAD(src + n + o), VLOAD(src + 2 * n + o));
            } else {
                z = load_row(depth, x0 + dx, yy, W, &inside);
                l = luminance_v(load_row(src, x0 + dx, yy, W, &inside), load_row(src + n, x0 + dx, yy, W, &inside),
                                load_row(src + 2 * n, x0 + dx, yy, W, &inside));
            }
            const intV ok = inside & (z < MISS_DEPTH);
            l = select((floatV)(0.0f), l, ok);
            sum += l;
            sum2 += l * l;
            cnt += select((floatV)(0.0f), (floatV)(1.0f), ok);
        }
    }
    *sum_ = sum;
    *sum2_ = sum2;
    *cnt_ = cnt;
}

__kernel void outlier_removal(const __global float *src, const __global float *depth, __global float *dst,
                              const OutlierParams p)
{
    const int W = p.W, H = p.H, radius = p.radius;
    const float k = p.k;
    ROW_PIXELS(x0, y, n, W, H);
    intV in_c;
    floatV r, g, b;
    load_row3(src, n, x0, y, W, &r, &g, &b, &in_c);
    floatV zc = load_row(depth, x0, y, W, &in_c);
    floatV sum, sum2, cnt;
    /* work-items whose whole footprint lies inside the row need no per-load bounds checks */
    if (x0 - radius >= 0 && x0 + radius + VW <= W)
        outlier_sums(src, depth, W, H, n, x0, y, radius, 1, &sum, &sum2, &cnt);
    else
        outlier_sums(src, depth, W, H, n, x0, y, radius, 0, &sum, &sum2, &cnt);
    floatV inv = 1.0f / fmax(cnt, 1.0f);
    floatV mu = sum * inv;
    floatV sigma = sqrt(fmax(sum2 * inv - mu * mu, 0.0f));
    floatV hi = mu + k * sigma, lo = fmax(mu - k * sigma, 0.0f);
    floatV l = luminance_v(r, g, b);
    floatV scale = select((floatV)(1.0f), hi / l, l > hi);
    scale = select(scale, lo / l, (l < lo) & (l > 0.0f));
    /* nothing to compare with (no valid neighbour, or a black neighbourhood): leave it alone */
    scale = select((floatV)(1.0f), scale, (cnt > 0.0f) & (hi > 0.0f) & (zc < MISS_DEPTH));
    store_row3(dst, n, x0, y, W, r * scale, g * scale, b * scale);
}
