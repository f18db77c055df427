/* Step 7, remodulation: out = illum * max(albedo, albedo_eps) + emission, interleaved (H,W,3)
 * out for the host. The same albedo floor as demodulation makes the pair an exact inverse. With
 * energy_block > 0 the illumination of hits is first multiplied by energy.cl's block ratios, bilinear
 * between block centres.
 * With has_emission, `out` holds the emission on entry (uploaded there in the host's interleaved
 * layout: it has no buffer of its own); each work-item reads its pixels' emission before it writes
 * their result. Misses (sky) pass through: out = illum (which demodulation left equal to the input
 * colour). */
#include "common.h"

/* energy.cl's ratio at the VW pixels from i0, bilinear between block centres (block_lerp): lanes
 * within one row (the usual case) by block_lerp_row; a group that wraps onto the next row, or runs
 * past the last pixel (lanes the caller masks), per lane. */
INLINE floatV energy_gain(const __global float *g, int i0, int n, int W, int B)
{
    const int H = n / W, y0 = i0 / W, x0 = i0 - y0 * W;
    if (x0 + VW <= W)
        return block_lerp_row(g, x0, y0, W, H, B);
    float e[VW];
    for (int k = 0; k < VW; ++k) {
        const int i = min(i0 + k, n - 1);
        e[k] = block_lerp(g, i % W, i / W, W, H, B);
    }
    return VLOAD(e);
}

__kernel void remodulate(const __global float *illum, const __global half *albedo, const __global float *depth,
                         const __global float *energy, __global float *out, const ModulateParams p)
{
    const int n = p.n;
    ELEMENTS(i0, count, n);
    intV inside;
    const intV hit = load_row(depth, i0, 0, n, &inside) < MISS_DEPTH;
    floatV c[3], e[3], a[3], gain = 1.0f;
    if (p.energy_block > 0)
        gain = energy_gain(energy, i0, n, p.W, p.energy_block);
    if (p.has_albedo == 2) /* the same albedo as demodulate's */
        stable_albedo(albedo, i0, n, p.max_rel_std, p.fade, p.min_luma, a);
    if (p.has_emission)
        load_rgb(out + 3 * i0, count, &e[0], &e[1], &e[2]);
    for (int k = 0; k < 3; ++k) {
        floatV v = load_row(illum + k * n, i0, 0, n, &inside);
        if (p.energy_block > 0)
            v = select(v, v * gain, hit);
        if (p.has_albedo)
            v = select(v, v * fmax(p.has_albedo == 2 ? a[k] : load_row_half(albedo + k * n, i0, 0, n), p.albedo_eps),
                       hit);
        if (p.has_emission)
            v = select(v, v + e[k], hit);
        c[k] = v;
    }
    store_rgb(out + 3 * i0, count, c[0], c[1], c[2]);
}
