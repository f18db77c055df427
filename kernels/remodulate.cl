/* Step 7, remodulation: out = illum * max(albedo, albedo_eps) + emission, interleaved (H,W,3)
 * out for the host. The same albedo floor as demodulation makes the pair an exact inverse.
 * Misses (sky) pass through: out = illum (which demodulation left equal to the input colour). */
#include "common.h"

__kernel void remodulate(const __global float *illum, const __global half *albedo,
                         const __global half *emission, const __global float *depth,
                         __global float *out, const int has_albedo, const int has_emission,
                         const float albedo_eps, const int n)
{
    /* VW consecutive pixels per work-item: vectors, the last partial group pixel by pixel */
    const int i0 = get_global_id(0) * VW, i1 = min(i0 + VW, n);
    if (i1 - i0 == VW) {
        const intV hit = VLOAD(depth + i0) < MISS_DEPTH;
        floatV c[3];
        for (int k = 0; k < 3; ++k) {
            floatV v = VLOAD(illum + k * n + i0);
            if (has_albedo)
                v = select(v, v * fmax(VLOAD_HALF(albedo + k * n + i0), albedo_eps), hit);
            if (has_emission)
                v = select(v, v + VLOAD_HALF(emission + k * n + i0), hit);
            c[k] = v;
        }
        store_rgb(out + 3 * i0, c[0], c[1], c[2]);
        return;
    }
    for (int i = i0; i < i1; ++i) {
        const int miss = is_miss(depth[i]);
        for (int c = 0; c < 3; ++c) {
            float v = illum[c * n + i];
            if (!miss) {
                if (has_albedo)
                    v *= fmax(vload_half(0, albedo + c * n + i), albedo_eps);
                if (has_emission)
                    v += vload_half(0, emission + c * n + i);
            }
            out[3 * i + c] = v;
        }
    }
}
