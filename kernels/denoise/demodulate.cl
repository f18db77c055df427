/* Step 1, demodulation: illum = max(color - emission, 0) / max(albedo, albedo_eps), planar out.
 * The clamp matters: reflected radiance cannot be negative, but a colour below its emission (an
 * inconsistent renderer) divided by an emitter's ~0 albedo would put -1e4 into the filter and spread
 * it over the neighbours.
 * The emission has no buffer of its own: subtract_emission takes it from wherever it was uploaded
 * (the host's interleaved float layout) and subtracts it from the interleaved colour in place; then
 * demodulate reads that colour and the planar half albedo: as given (has_albedo = 1), or the
 * accumulated one of albedo.cl, by its stable_albedo (has_albedo = 2), or none (0). Misses (sky)
 * pass through: illum = color. */
#include "common.h"

__kernel void subtract_emission(__global float *color, const __global float *emission, const __global float *depth,
                                const ModulateParams p)
{
    const int n = p.n;
    ELEMENTS(i0, count, n);
    intV inside;
    floatV c[3], e[3];
    load_rgb(color + 3 * i0, count, &c[0], &c[1], &c[2]);
    load_rgb(emission + 3 * i0, count, &e[0], &e[1], &e[2]);
    const intV hit = load_row(depth, i0, 0, n, &inside) < MISS_DEPTH;
    for (int k = 0; k < 3; ++k)
        c[k] = select(c[k], fmax(c[k] - e[k], 0.0f), hit);
    store_rgb(color + 3 * i0, count, c[0], c[1], c[2]);
}

__kernel void demodulate(const __global float *color, const __global half *albedo, const __global float *depth,
                         __global float *illum, const ModulateParams p)
{
    const int n = p.n;
    ELEMENTS(i0, count, n);
    intV inside;
    floatV c[3];
    load_rgb(color + 3 * i0, count, &c[0], &c[1], &c[2]);
    const intV hit = load_row(depth, i0, 0, n, &inside) < MISS_DEPTH;
    floatV a[3];
    if (p.has_albedo == 2)
        stable_albedo(albedo, i0, n, p.max_rel_std, p.fade, p.min_luma, a);
    for (int k = 0; k < 3; ++k) {
        floatV v = c[k];
        if (p.has_albedo)
            v = select(v, v / fmax(p.has_albedo == 2 ? a[k] : load_row_half(albedo + k * n, i0, 0, n), p.albedo_eps),
                       hit);
        store_row(illum + k * n, i0, 0, n, v);
    }
}
