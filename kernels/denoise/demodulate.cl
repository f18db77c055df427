/* Step 1, demodulation: illum = max(color - emission, 0) / max(albedo, albedo_eps), planar out.
 * The clamp matters: reflected radiance cannot be negative, but a colour below its emission (a
 * half-rounded emission, an inconsistent renderer) divided by an emitter's ~0 albedo would put
 * -1e4 into the filter and spread it over the neighbours.
 * Reads the interleaved (H,W,3) colour as uploaded; albedo and emission are planar half (either
 * may be absent: has_albedo / has_emission = 0). Misses (sky) pass through: illum = color. */
#include "common.h"

__kernel void demodulate(const __global float *color, const __global half *albedo, const __global half *emission,
                         const __global float *depth, __global float *illum, const ModulateParams p)
{
    const int n = p.n;
    ELEMENTS(i0, count, n);
    intV inside;
    floatV c[3];
    load_rgb(color + 3 * i0, count, &c[0], &c[1], &c[2]);
    const intV hit = load_row(depth, i0, 0, n, &inside) < MISS_DEPTH;
    for (int k = 0; k < 3; ++k) {
        floatV v = c[k];
        if (p.has_emission)
            v = select(v, fmax(v - load_row_half(emission + k * n, i0, 0, n), 0.0f), hit);
        if (p.has_albedo)
            v = select(v, v / fmax(load_row_half(albedo + k * n, i0, 0, n), p.albedo_eps), hit);
        store_row(illum + k * n, i0, 0, n, v);
    }
}
