/* Upload helpers: interleaved (H,W,3) float32 from the host -> planar half (3 planes). Inputs that
 * are stored as half (albedo, emission, normals) are quantised here, once per frame. */
#include "common.h"

__kernel void pack_half3(const __global float *src, __global half *dst, const int n)
{
    /* VW consecutive pixels per work-item: vectors, the last partial group pixel by pixel */
    const int i0 = get_global_id(0) * VW, i1 = min(i0 + VW, n);
    if (i1 - i0 == VW) {
        floatV r, g, b;
        load_rgb(src + 3 * i0, &r, &g, &b);
        VSTORE_HALF(r, dst + i0);
        VSTORE_HALF(g, dst + n + i0);
        VSTORE_HALF(b, dst + 2 * n + i0);
        return;
    }
    for (int i = i0; i < i1; ++i) {
        vstore_half(src[3 * i + 0], 0, dst + i);
        vstore_half(src[3 * i + 1], 0, dst + n + i);
        vstore_half(src[3 * i + 2], 0, dst + 2 * n + i);
    }
}
