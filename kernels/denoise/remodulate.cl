/* Step 7, remodulation: out = illum * max(albedo, albedo_eps) + emission, interleaved (H,W,3)
 * out for the host. The same albedo floor as demodulation makes the pair an exact inverse. With
 * energy_block > 0 the illumination of hits is first multiplied by energy.cl's block ratios, bilinear
 * between block centres.
 * With has_emission, `out` holds the emission on entry (uploaded there in the host's interleaved
 * layout: it has no buffer of its own); each work-item reads its pixels' emission before it writes
 * their result. Misses (sky) pass through: out = illum (which demodulation left equal to the input
 * colour). */
#include "common.h"

/* energy.cl's ratio at the VW pixels from i0, bilinear between block centres: block_lerp's arithmetic
 * (with a multiply by 1 / B for its division: the same for power-of-two B, within a rounding otherwise),
 * the block coordinates computed for all lanes at once. Lanes within one row (the usual case) take
 * the grid values by a select per block column they span (VW / B + 2 at most); lanes that wrap onto
 * the next row read the grid per lane. */
INLINE floatV energy_gain(const __global float *g, int i0, int n, int W, int B)
{
    const int H = n / W, GW = (W + B - 1) / B, GH = (H + B - 1) / B, y0 = i0 / W, x0 = i0 - y0 * W;
    const float inv = 1.0f / (float)B;
    intV x = x0 + LANES, y = y0;
    if (x0 + VW > W && W >= VW) { /* the lanes wrap onto the next row once */
        const intV wrap = x >= W;
        x = select(x, x - W, wrap);
        y = select(y, y + 1, wrap);
    } else if (x0 + VW > W) { /* a row narrower than VW */
        x = (x0 + LANES) % W;
        y = y0 + (x0 + LANES) / W;
    }
    y = min(y, H - 1); /* lanes past the last pixel (masked by the caller) */
    const floatV u = clamp((CONVERT_FLOATV(x) + 0.5f) * inv - 0.5f, 0.0f, (float)(GW - 1));
    const floatV v = clamp((CONVERT_FLOATV(y) + 0.5f) * inv - 0.5f, 0.0f, (float)(GH - 1));
    const intV u0 = CONVERT_INTV(u), v0 = CONVERT_INTV(v);
    const intV u1 = min(u0 + 1, GW - 1), v1 = min(v0 + 1, GH - 1);
    floatV e00, e01, e10, e11;
    if (x0 + VW <= W) { /* one row: v0, v1 are the same in every lane */
        const int r0 = LANE0(v0) * GW, r1 = LANE0(v1) * GW;
        /* lane 0's column and every one the others can reach ((VW - 1) / B further, one more for rounding) */
        const int c0 = LANE0(u0), c1 = min(c0 + (VW - 1) / B + 2, GW - 1);
        e00 = e01 = e10 = e11 = 0.0f;
        for (int c = c0; c <= c1; ++c) {
            const int d = min(c + 1, GW - 1);
            const intV m = u0 == c;
            e00 = select(e00, (floatV)(g[r0 + c]), m);
            e01 = select(e01, (floatV)(g[r0 + d]), m);
            e10 = select(e10, (floatV)(g[r1 + c]), m);
            e11 = select(e11, (floatV)(g[r1 + d]), m);
        }
    } else {
        int j[4][VW];
        VSTORE(v0 * GW + u0, j[0]);
        VSTORE(v0 * GW + u1, j[1]);
        VSTORE(v1 * GW + u0, j[2]);
        VSTORE(v1 * GW + u1, j[3]);
        float e[4][VW];
        for (int c = 0; c < 4; ++c)
            for (int k = 0; k < VW; ++k)
                e[c][k] = g[j[c][k]];
        e00 = VLOAD(e[0]);
        e01 = VLOAD(e[1]);
        e10 = VLOAD(e[2]);
        e11 = VLOAD(e[3]);
    }
    const floatV fu = u - CONVERT_FLOATV(u0), fv = v - CONVERT_FLOATV(v0);
    const floatV top = e00 + fu * (e01 - e00), bottom = e10 + fu * (e11 - e10);
    return top + fv * (bottom - top);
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
