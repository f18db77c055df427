/* The temporal stabiliser of the `quality` preset: a per-frame denoised image (OIDN's) blended with
 * its own reprojected history, TAA-style, so that a per-frame denoiser stops flickering.
 *
 * Three launches per frame (the first two only with a history, the ratio only with relight_block > 0):
 *   stabilize_reproject, per pixel p (hits): hist = the previous output at q = p + motion, bilinear
 *       over the 2x2 taps that pass the back-projection test (TAP_CONSISTENT, ids), renormalised,
 *       and its history length n; none (weight < min_weight, a miss): hist.w = 0.
 *   stabilize_ratio, per block of relight_block^2 pixels (skipped when relight_block is 0):
 *       r = sum of luminance(cur) / sum of luminance(hist) over the block's pixels with a history
 *       (1 where there are none or the history is black); ratio = 1 + (r - 1) shrunk toward 0 by
 *       relight_tolerance (soft threshold), limited to [1 / relight_max, relight_max] (a block whose
 *       history is nearly black). Both images are denoised, so
 *       the block means are clean: the ratio is the low-frequency change of lighting since the
 *       last frame (a light moving over still geometry), which the history then follows at once
 *       instead of over 1 / alpha frames.
 *   stabilize, per pixel p (hits only; misses and pixels without history pass cur through):
 *       h     = hist * ratio (bilinear between block centres, block_lerp), the relit history;
 *       box   = mu +- box_k sigma of the current frame's YCoCg colour over the hits of the
 *               (2 box_radius + 1)^2 window around p (ClampBox, as the history clamp of temporal.cl),
 *               widened to hold p's own colour;
 *       gate  = clamp((|l_h - l_c| / (l_h + l_c) - gate_threshold) * gate_gain, 0, 1), the relative
 *               luminance change of the (unclamped) relit history against the current pixel;
 *       out   = clamp(h, box) + a (cur - clamp(h, box)), a = max(alpha, 1 / (n + 1), gate), length
 *               min(n + 1, cap).
 * The ratio removes the lag of smooth lighting changes; the box removes what is left where the
 * change is sharper than a block (a shadow edge, a disocclusion the tests missed).
 * Colour buffers are interleaved (H,W,3) floats; hist (H,W,4) floats; normals planar half; lengths
 * one float plane; ratio one float per block, row-major over ceil(W / B) x ceil(H / B). */
#include "common.h"

INLINE float3 load_rgb3(const __global float *c, int j) { return (float3)(c[3 * j], c[3 * j + 1], c[3 * j + 2]); }

/* The clamp box of pixel (x, y) of the interleaved image c (a hit). */
INLINE ClampBox rgb_box(const __global float *c, const __global float *depth, int x, int y, int W, int H, int radius,
                        float k)
{
    float3 s = (float3)(0.0f), q = (float3)(0.0f);
    float cnt = 0.0f;
    for (int dy = -radius; dy <= radius; ++dy)
        for (int dx = -radius; dx <= radius; ++dx) {
            const int tx = x + dx, ty = y + dy;
            if (tx < 0 || ty < 0 || tx >= W || ty >= H || is_miss(depth[ty * W + tx]))
                continue;
            const float3 a = ycocg3(load_rgb3(c, ty * W + tx));
            s += a;
            q += a * a;
            cnt += 1.0f;
        }
    cnt = fmax(cnt, 1.0f);
    const float3 mu = s / cnt, d = k * sqrt(fmax(q / cnt - mu * mu, (float3)(0.0f)));
    /* widened to hold pixel (x, y) itself: a history equal to the current frame is never moved, so a
     * still image stays exactly still (an outlier of its window is not pulled toward its neighbours) */
    const float3 a = ycocg3(load_rgb3(c, y * W + x));
    ClampBox b = {fmin(mu - d, a), fmax(mu + d, a), 1};
    return b;
}

INLINE void reproject_pixel(int x, int y, const __global float *prev_out, const __global float *prev_len,
                            const __global float *motion, const __global float *depth, const __global half *normal,
                            const __global ushort *ids, const __global float *prev_depth,
                            const __global half *prev_normal, const __global ushort *prev_ids, __global float *hist,
                            const StabilizeParams p)
{
    const int W = p.W, H = p.H, n = W * H, i = y * W + x;
    float4 o = (float4)(0.0f);
    if (!is_miss(depth[i])) {
        const Reprojection r =
            reproject(x, y, W, H, depth, normal, ids, motion, p.has_ids, p.has_motion, p.depth_tol, p.depth_rel);
        float3 h = (float3)(0.0f);
        float hl = 0.0f, sumw = 0.0f;
        for (int t = 0; t < 4; ++t) {
            int j;
            float w;
            if (!history_tap(r, 0, t, W, H, n, prev_depth, prev_normal, prev_ids, p.has_ids, p.normal_cos, &j, &w))
                continue;
            h += w * load_rgb3(prev_out, j);
            hl += w * prev_len[j];
            sumw += w;
        }
        if (sumw >= p.min_weight && sumw > 0.0f) /* min_weight may be 0 */
            o = (float4)(h / sumw, hl / sumw);
    }
    vstore4(o, i, hist);
}

/* VW adjacent pixels per work-item, each by the per-pixel step (the gathers dominate; the cost is
 * small beside the per-frame denoiser it stabilises). */
__kernel void stabilize_reproject(const __global float *prev_out, const __global float *prev_len,
                                  const __global float *motion, const __global float *depth,
                                  const __global half *normal, const __global ushort *ids,
                                  const __global float *prev_depth, const __global half *prev_normal,
                                  const __global ushort *prev_ids, __global float *hist, const StabilizeParams p)
{
    ROW_PIXELS(x0, y, n, p.W, p.H);
    for (int k = 0; k < VW && x0 + k < p.W; ++k)
        reproject_pixel(x0 + k, y, prev_out, prev_len, motion, depth, normal, ids, prev_depth, prev_normal, prev_ids,
                        hist, p);
}

/* One block per work-item, grid ceil(W / B) x ceil(H / B); its pixels in row-major order. */
__kernel void stabilize_ratio(const __global float *cur, const __global float *hist, __global float *ratio,
                              const StabilizeParams p)
{
    const int B = p.relight_block, GW = (p.W + B - 1) / B, GH = (p.H + B - 1) / B;
    const int bx = get_global_id(0), by = get_global_id(1);
    if (bx >= GW || by >= GH)
        return;
    float sc = 0.0f, sh = 0.0f;
    for (int y = by * B; y < min(by * B + B, p.H); ++y)
        for (int x = bx * B; x < min(bx * B + B, p.W); ++x) {
            const int i = y * p.W + x;
            const float4 h = vload4(i, hist);
            if (!(h.w > 0.0f))
                continue;
            const float3 c = load_rgb3(cur, i);
            sc += luminance(c.x, c.y, c.z);
            sh += luminance(h.x, h.y, h.z);
        }
    /* a change within relight_tolerance is taken for the per-frame denoiser's residue (left to the
     * box and the blend); past it only the excess is applied */
    const float d = sh > 0.0f ? sc / sh - 1.0f : 0.0f;
    ratio[by * GW + bx] =
        clamp(1.0f + copysign(fmax(fabs(d) - p.relight_tolerance, 0.0f), d), 1.0f / p.relight_max, p.relight_max);
}

INLINE void stabilize_pixel(int x, int y, const __global float *cur, const __global float *hist,
                            const __global float *ratio, const __global float *depth, __global float *out,
                            __global float *out_len, const StabilizeParams p)
{
    const int W = p.W, i = y * W + x;
    const float3 c = load_rgb3(cur, i);
    float3 o = c;
    float len = is_miss(depth[i]) ? 0.0f : 1.0f;
    const float4 hv = p.has_history ? vload4(i, hist) : (float4)(0.0f);
    if (hv.w > 0.0f) { /* a hit with a history */
        const float rel_light = p.relight_block > 0 ? block_lerp(ratio, x, y, W, p.H, p.relight_block) : 1.0f;
        const float3 hu = hv.xyz * rel_light;
        const float3 hc = clamp_to_box(hu, rgb_box(cur, depth, x, y, W, p.H, p.box_radius, p.box_k));
        /* the gate: a relative luminance change of the history against this pixel's denoised value
         * past gate_threshold raises the blend toward 1 (the box alone keeps a textured pixel's old
         * level inside its wide range) */
        const float lh = luminance(hu.x, hu.y, hu.z), lc = luminance(c.x, c.y, c.z);
        const float rel = fabs(lh - lc) / fmax(lh + lc, FLT_MIN);
        const float gate = clamp((rel - p.gate_threshold) * p.gate_gain, 0.0f, 1.0f);
        const float a = fmax(fmax(p.alpha, 1.0f / (hv.w + 1.0f)), gate);
        o = hc + a * (c - hc);
        len = fmin(hv.w + 1.0f, p.cap);
    }
    out[3 * i] = o.x;
    out[3 * i + 1] = o.y;
    out[3 * i + 2] = o.z;
    out_len[i] = len;
}

__kernel void stabilize(const __global float *cur, const __global float *hist, const __global float *ratio,
                        const __global float *depth, __global float *out, __global float *out_len,
                        const StabilizeParams p)
{
    ROW_PIXELS(x0, y, n, p.W, p.H);
    for (int k = 0; k < VW && x0 + k < p.W; ++k)
        stabilize_pixel(x0 + k, y, cur, hist, ratio, depth, out, out_len, p);
}
