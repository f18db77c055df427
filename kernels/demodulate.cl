/* Step 1, demodulation: illum = max(color - emission, 0) / max(albedo, albedo_eps), planar out.
 * The clamp matters: reflected radiance cannot be negative, but a colour below its emission (a
 * half-rounded emission, an inconsistent renderer) divided by an emitter's ~0 albedo would put
 * -1e4 into the filter and spread it over the neighbours.
 * Reads the interleaved (H,W,3) colour as uploaded; albedo and emission are planar half (either
 * may be absent: has_albedo / has_emission = 0). Misses (sky) pass through: illum = color. */
#include "common.h"

__kernel void demodulate(const __global float *color, const __global half *albedo,
                         const __global half *emission, const __global float *depth,
                         __global float *illum, const int has_albedo, const int has_emission,
                         const float albedo_eps, const int n)
{
    /* VW consecutive pixels per work-item: vectors, the last partial group pixel by pixel */
    const int i0 = get_global_id(0) * VW, i1 = min(i0 + VW, n);
    if (i1 - i0 == VW) {
        floatV c[3];
        load_rgb(color + 3 * i0, &c[0], &c[1], &c[2]);
        const intV hit = VLOAD(depth + i0) < MISS_DEPTH;
        for (int k = 0; k < 3; ++k) {
            floatV v = c[k];
            if (has_emission)
                v = select(v, fmax(v - VLOAD_HALF(emission + k * n + i0), 0.0f), hit);
            if (has_albedo)
                v = select(v, v / fmax(VLOAD_HALF(albedo + k * n + i0), albedo_eps), hit);
            VSTORE(v, illum + k * n + i0);
        }
        return;
    }
    for (int i = i0; i < i1; ++i) {
        const int miss = is_miss(depth[i]);
        for (int c = 0; c < 3; ++c) {
            float v = color[3 * i + c];
            if (!miss) {
                if (has_emission)
                    v = fmax(v - vload_half(0, emission + c * n + i), 0.0f);
                if (has_albedo)
                    v /= fmax(vload_half(0, albedo + c * n + i), albedo_eps);
            }
            illum[c * n + i] = v;
        }
    }
}
