/* Step 7, remodulation: out = illum * max(albedo, albedo_eps) + emission, interleaved (H,W,3)
 * out for the host. The same albedo floor as demodulation makes the pair an exact inverse.
 * With has_emission, `out` holds the emission on entry (uploaded there in the host's interleaved
 * layout: it has no buffer of its own); each work-item reads its pixels' emission before it writes
 * their result. Misses (sky) pass through: out = illum (which demodulation left equal to the input
 * colour). */
#include "common.h"

__kernel void remodulate(const __global float *illum, const __global half *albedo, const __global float *depth,
                         __global float *out, const ModulateParams p)
{
    const int n = p.n;
    ELEMENTS(i0, count, n);
    intV inside;
    const intV hit = load_row(depth, i0, 0, n, &inside) < MISS_DEPTH;
    floatV c[3], e[3], a[3];
    if (p.has_albedo == 2) /* the same albedo as demodulate's */
        stable_albedo(albedo, i0, n, p.max_rel_std, p.fade, p.min_luma, a);
    if (p.has_emission)
        load_rgb(out + 3 * i0, count, &e[0], &e[1], &e[2]);
    for (int k = 0; k < 3; ++k) {
        floatV v = load_row(illum + k * n, i0, 0, n, &inside);
        if (p.has_albedo)
            v = select(v, v * fmax(p.has_albedo == 2 ? a[k] : load_row_half(albedo + k * n, i0, 0, n), p.albedo_eps),
                       hit);
        if (p.has_emission)
            v = select(v, v + e[k], hit);
        c[k] = v;
    }
    store_rgb(out + 3 * i0, count, c[0], c[1], c[2]);
}
