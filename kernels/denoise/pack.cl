/* Half packing. pack_half3: interleaved (H,W,3) float32 from the host -> planar half (3 planes); the
 * inputs that are stored as half (albedo, normals) are quantised here, once per frame.
 * pack_ids: the host's 32-bit object ids -> 16 bits: the low half XOR the high half times ID_HASH (odd,
 * so distinct high halves stay distinct), truncated. Ids below 65536 keep their value; larger ids
 * (e.g. instance << 16 | object) collide only as a hash does, not in patterns (the depth and normal
 * tests still apply where two do).
 * pack_history: planar float RGB (3 planes) -> the colour history's format, 7 bytes a pixel: the
 * largest channel m = f 2^e (f in [0.5, 1), frexp) gives a shared exponent e, clamped to
 * [HISTORY_EXP_MIN, HISTORY_EXP_MAX] and stored biased by HISTORY_EXP_BIAS in a byte plane, and each
 * channel is stored as the 16-bit fraction q = rint(c 2^-e HISTORY_UNORM) (negative values as 0):
 * the largest channel to within 2^-16 of itself at any brightness. common.h's load_history reads it.
 * to_half: the output for an image stored as half: n float32 values (the interleaved (H,W,3) result seen
 * as one row of 3 W H values) -> the same layout in half, rounded to nearest even; values beyond half's
 * range become infinite and NaN stays NaN (the host clamps and counts those, as it does for its own
 * conversion). */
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

__kernel void to_half(const __global float *src, __global half *dst, const ElementParams p)
{
    const int n = p.n;
    const int i0 = get_global_id(0) * VW;
    if (i0 >= n)
        return;
    intV inside;
    store_row_half(dst, i0, 0, n, load_row(src, i0, 0, n, &inside));
}

__kernel void pack_history(const __global float *src, __global ushort *dst, const ElementParams p)
{
    const int n = p.n;
    ELEMENTS(i0, count, n);
    intV inside, e;
    floatV c[3];
    for (int k = 0; k < 3; ++k)
        c[k] = fmax(load_row(src + k * n, i0, 0, n, &inside), 0.0f);
    frexp(fmax(fmax(c[0], c[1]), c[2]), &e);
    e = clamp(e, HISTORY_EXP_MIN, HISTORY_EXP_MAX);
    for (int k = 0; k < 3; ++k)
        store_row_ushort(dst + k * n, i0, 0, n, clamp(rint(ldexp(c[k], -e) * HISTORY_UNORM), 0.0f, HISTORY_UNORM));
    store_row_uchar((__global uchar *)(dst + 3 * n), i0, 0, n, CONVERT_FLOATV(e + HISTORY_EXP_BIAS));
}

__kernel void pack_ids(const __global uint *src, __global ushort *dst, const ElementParams p)
{
    const int n = p.n;
    ELEMENTS(i0, count, n);
    for (int k = 0; k < count; ++k) {
        const uint v = src[i0 + k];
        dst[i0 + k] = (ushort)(v ^ ((v >> 16) * ID_HASH));
    }
}
