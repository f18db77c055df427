/* The temporal stabiliser of the `quality` preset: a per-frame denoised image (OIDN's) blended with
 * its own reprojected history, TAA-style, so that a per-frame denoiser stops flickering.
 *
 * Per pixel p (hits only; misses pass the current colour through):
 *   box   = mu +- box_k sigma of the current frame's YCoCg colour over the hits of the
 *           (2 box_radius + 1)^2 window around p (ClampBox, as the history clamp of temporal.cl);
 *   hist  = the previous output at q = p + motion, bilinear over the 2x2 taps that pass the
 *           back-projection test (TAP_CONSISTENT, ids), renormalised; none (weight < min_weight):
 *           no history, out = cur, length 1;
 *   gate  = clamp((|l_h - l_c| / (l_h + l_c) - gate_threshold) * gate_gain, 0, 1), the relative
 *           luminance change of the (unclamped) history against the current pixel;
 *   out   = clamp(hist, box) + a (cur - clamp(hist, box)), a = max(alpha, 1 / (n + 1), gate),
 *           n = the reprojected history length, capped at `cap`.
 * The box gates the history: where the scene changes (light, disocclusion the tests missed) the
 * history is pulled into the current frame's range at once, so there is no lag to undo.
 * Colour buffers are interleaved (H,W,3) floats; normals planar half; lengths one float plane. */
#include "common.h"

inline float3 load_rgb3(const __global float *c, int j) { return (float3)(c[3 * j], c[3 * j + 1], c[3 * j + 2]); }

/* The clamp box of pixel (x, y) of the interleaved image c. */
inline ClampBox rgb_box(const __global float *c, const __global float *depth, int x, int y, int W, int H, int radius,
                        float k)
{
    float3 s = (float3)(0.0f), q = (float3)(0.0f);
    float cnt = 0.0f;
    for (int dy = -radius; dy <= radius; ++dy)
        for (int dx = -radius; dx <= radius; ++dx) {
            const int tx = x + dx, ty = y + dy;
            if (tx < 0 || ty < 0 || tx >= W || ty >= H || is_miss(depth[ty * W + tx]))
                continue;
            const float3 v = load_rgb3(c, ty * W + tx);
            const float3 a = (float3)(0.25f * v.x + 0.5f * v.y + 0.25f * v.z, 0.5f * v.x - 0.5f * v.z,
                                      -0.25f * v.x + 0.5f * v.y - 0.25f * v.z);
            s += a;
            q += a * a;
            cnt += 1.0f;
        }
    cnt = fmax(cnt, 1.0f);
    const float3 mu = s / cnt, d = k * sqrt(fmax(q / cnt - mu * mu, (float3)(0.0f)));
    ClampBox b = {mu - d, mu + d, 1};
    return b;
}

inline void stabilize_pixel(int x, int y, const __global float *cur, const __global float *prev_out,
                            const __global float *prev_len, const __global float *motion, const __global float *depth,
                            const __global half *normal, const __global uint *ids, const __global float *prev_depth,
                            const __global half *prev_normal, const __global uint *prev_ids, __global float *out,
                            __global float *out_len, const StabilizeParams p)
{
    const int W = p.W, H = p.H, n = W * H, i = y * W + x;
    const float3 c = load_rgb3(cur, i);
    const float z = depth[i];
    float3 o = c;
    float len = 0.0f;
    if (!is_miss(z)) {
        len = 1.0f;
        float3 h = (float3)(0.0f);
        float hl = 0.0f, sumw = 0.0f;
        if (p.has_history) {
            const Reprojection r =
                reproject(x, y, W, H, depth, normal, ids, motion, p.has_ids, p.has_motion, p.depth_tol, p.depth_rel);
            for (int t = 0; t < 4; ++t) {
                int j;
                float w;
                if (!history_tap(r, 0, t, W, H, n, prev_depth, prev_normal, prev_ids, p.has_ids, p.normal_cos, &j, &w))
                    continue;
                h += w * load_rgb3(prev_out, j);
                hl += w * prev_len[j];
                sumw += w;
            }
        }
        if (sumw >= p.min_weight && sumw > 0.0f) { /* min_weight may be 0 */
            const float3 hu = h / sumw;
            const float3 hc = clamp_to_box(hu, rgb_box(cur, depth, x, y, W, H, p.box_radius, p.box_k));
            const float n_hist = hl / sumw;
            /* the gate: a relative luminance change of the history against this pixel's denoised value
             * past gate_threshold raises the blend toward 1 (the box alone keeps a textured pixel's old
             * level inside its wide range) */
            const float lh = luminance(hu.x, hu.y, hu.z), lc = luminance(c.x, c.y, c.z);
            const float rel = fabs(lh - lc) / fmax(lh + lc, FLT_MIN);
            const float gate = clamp((rel - p.gate_threshold) * p.gate_gain, 0.0f, 1.0f);
            const float a = fmax(fmax(p.alpha, 1.0f / (n_hist + 1.0f)), gate);
            o = hc + a * (c - hc);
            len = fmin(n_hist + 1.0f, p.cap);
        }
    }
    out[3 * i] = o.x;
    out[3 * i + 1] = o.y;
    out[3 * i + 2] = o.z;
    out_len[i] = len;
}

/* VW adjacent pixels per work-item, each by the per-pixel step (the gathers dominate; the cost is
 * small beside the per-frame denoiser it stabilises). */
__kernel void stabilize(const __global float *cur, const __global float *prev_out, const __global float *prev_len,
                        const __global float *motion, const __global float *depth, const __global half *normal,
                        const __global uint *ids, const __global float *prev_depth, const __global half *prev_normal,
                        const __global uint *prev_ids, __global float *out, __global float *out_len,
                        const StabilizeParams p)
{
    ROW_PIXELS(x0, y, n, p.W, p.H);
    for (int k = 0; k < VW && x0 + k < p.W; ++k)
        stabilize_pixel(x0 + k, y, cur, prev_out, prev_len, motion, depth, normal, ids, prev_depth, prev_normal,
                        prev_ids, out, out_len, p);
}
