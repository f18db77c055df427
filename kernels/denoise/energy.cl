/* Step 6b, the energy correction: the à-trous filter keeps each block's luminance.
 *
 * À-trous is a normalised weighted mean, but its weights are not symmetric: the luminance weight of a
 * tap is scaled by the centre pixel's own variance, so a dark pixel of 1-spp noise (low variance)
 * shuts out its bright neighbours while a bright one (high variance) takes in its dark ones, and the
 * filtered image drifts darker than the accumulated one it came from (by up to 10% on a scene lit
 * through thin geometry). Where the history is long, the accumulated illumination's block means are
 * clean, so they are the reference the filtered image is held to, per block of block x block pixels
 * (the grid below says which work-item), over the block's hits whose history length (LEN_PLANE of
 * `moments`, this frame's) is at least min_history:
 *   finish 0 (on the accumulated illumination, before à-trous overwrites it):
 *       blocks[j] = S_acc, the sum of the counted pixels' luminance;
 *   finish 1 (on the filtered illumination, after the last iteration):
 *       blocks[j] = clamp(S_acc / S_filt, 1 / max_ratio, max_ratio), 1 where either sum is not positive
 *       (no counted pixel: a first frame, a disocclusion, spatial-only).
 * remodulate.cl multiplies each hit's filtered illumination by the ratio, bilinear between block
 * centres (block_lerp): a low-frequency gain, so the filter's edges and detail are kept.
 * Buffers: illum 3 float planes (n = W*H); moments m1, m2 float planes then the length as a half plane;
 * blocks one float per block, row-major over ceil(W / block) x ceil(H / block). Grid: that many, or,
 * where block divides VW, ceil(W / VW) x ceil(H / block): a work-item then sums VW / block blocks at once,
 * a row of VW pixels at a time. */
#include "common.h"

/* Block j's sum: stored (finish 0) or turned into the ratio (finish 1). */
INLINE void finish_block(__global float *blocks, int j, float sum, const EnergyParams p)
{
    if (!p.finish) {
        blocks[j] = sum;
        return;
    }
    const float before = blocks[j];
    blocks[j] = before > 0.0f && sum > 0.0f ? clamp(before / sum, 1.0f / p.max_ratio, p.max_ratio) : 1.0f;
}

__kernel void energy_blocks(const __global float *illum, const __global float *depth, const __global float *moments,
                            __global float *blocks, const EnergyParams p)
{
    const int B = p.block, GW = (p.W + B - 1) / B, GH = (p.H + B - 1) / B, n = p.W * p.H;
    const __global half *len = LEN_PLANE(moments, n);
#if VW > 1
    if (VW % B == 0) {
        const int x0 = get_global_id(0) * VW, by = get_global_id(1);
        if (x0 >= p.W || by >= GH)
            return;
        floatV acc = 0.0f;
        for (int y = by * B; y < min(by * B + B, p.H); ++y) {
            intV in_c;
            floatV r, g, b;
            load_row3(illum, n, x0, y, p.W, &r, &g, &b, &in_c);
            const floatV z = load_row(depth, x0, y, p.W, &in_c);
            const intV counted = in_c & (z < MISS_DEPTH) & (load_row_half(len, x0, y, p.W) >= p.min_history);
            acc += select((floatV)(0.0f), luminance_v(r, g, b), counted);
        }
        float lanes[VW];
        VSTORE(acc, lanes);
        for (int k = 0; k < VW / B; ++k) {
            const int bx = x0 / B + k;
            if (bx >= GW)
                break;
            float sum = 0.0f;
            for (int i = k * B; i < (k + 1) * B; ++i)
                sum += lanes[i];
            finish_block(blocks, by * GW + bx, sum, p);
        }
        return;
    }
#endif
    const int bx = get_global_id(0), by = get_global_id(1);
    if (bx >= GW || by >= GH)
        return;
    float sum = 0.0f;
    for (int y = by * B; y < min(by * B + B, p.H); ++y)
        for (int x = bx * B; x < min(bx * B + B, p.W); ++x) {
            const int i = y * p.W + x;
            if (is_miss(depth[i]) || !(vload_half(i, len) >= p.min_history))
                continue;
            sum += luminance(illum[i], illum[n + i], illum[2 * n + i]);
        }
    finish_block(blocks, by * GW + bx, sum, p);
}
