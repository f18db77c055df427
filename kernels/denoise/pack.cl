/* Upload helpers: interleaved (H,W,3) float32 from the host -> planar half (3 planes). Inputs that
 * are stored as half (albedo, emission, normals) are quantised here, once per frame. */
#include "common.h"

__kernel void pack_half3(const __global float *src, __global half *dst, const ElementParams p)
{
    const int n = p.n;
    ELEMENTS(i0, count, n);
    floatV r, g, b;
    load_rgb(src + 3 * i0, count, &r, &g, &b);
    store_row_half(dst, i0, 0, n, r);
    store_row_half(dst + n, i0, 0, n, g);
    store_row_half(dst + 2 * n, i0, 0, n, b);
}
