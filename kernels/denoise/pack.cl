/* Half packing. pack_half3: interleaved (H,W,3) float32 from the host -> planar half (3 planes); the
 * inputs that are stored as half (albedo, normals) are quantised here, once per frame.
 * pack_ids: the host's 32-bit object ids -> 16 bits, folded as id ^ (id >> 16), so ids below 65536
 * keep their value and two larger ids collide only when their folds agree (the depth and normal
 * tests still apply there).
 * pack_planar_half3: planar float (3 planes) -> planar half: the colour history is kept as half, its
 * values capped at +-HISTORY_MAX (the largest finite half) so that none becomes inf. */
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

__kernel void pack_planar_half3(const __global float *src, __global half *dst, const ElementParams p)
{
    const int n = p.n;
    ELEMENTS(i0, count, n);
    intV inside;
    for (int k = 0; k < 3; ++k)
        store_row_half(dst + k * n, i0, 0, n,
                       clamp(load_row(src + k * n, i0, 0, n, &inside), -HISTORY_MAX, HISTORY_MAX));
}

__kernel void pack_ids(const __global uint *src, __global ushort *dst, const ElementParams p)
{
    const int n = p.n;
    ELEMENTS(i0, count, n);
    for (int k = 0; k < count; ++k) {
        const uint v = src[i0 + k];
        dst[i0 + k] = (ushort)(v ^ (v >> 16));
    }
}
