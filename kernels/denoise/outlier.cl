/* Step 2, outlier removal (before history): each pixel's luminance is clamped to mu +- k sigma
 * of its (2r+1)^2 neighbourhood, centre excluded, misses excluded. Clamping scales the colour;
 * a pixel whose neighbourhood is black (mu + k sigma = 0) is left alone rather than zeroed. Vectorised: VW adjacent
 * pixels per work-item. */
#include "common.h"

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
    floatV sum = 0.0f, sum2 = 0.0f, cnt = 0.0f;
    for (int dy = -radius; dy <= radius; ++dy) {
        const int yy = y + dy;
        if (yy < 0 || yy >= H)
            continue;
        for (int dx = -radius; dx <= radius; ++dx) {
            if (dx == 0 && dy == 0)
                continue;
            intV inside;
            floatV z = load_row(depth, x0 + dx, yy, W, &inside);
            floatV l = luminance_v(load_row(src, x0 + dx, yy, W, &inside), load_row(src + n, x0 + dx, yy, W, &inside),
                                   load_row(src + 2 * n, x0 + dx, yy, W, &inside));
            intV ok = inside & (z < MISS_DEPTH);
            l = select((floatV)(0.0f), l, ok);
            sum += l;
            sum2 += l * l;
            cnt += select((floatV)(0.0f), (floatV)(1.0f), ok);
        }
    }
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
