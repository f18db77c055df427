/* Steps 3-4, back projection and temporal accumulation (one pixel per work-item: the history
 * fetch is a gather).
 *
 * Back projection: the surface at pixel centre p was at q = p + motion in the previous frame.
 * A 2x2 bilinear footprint around q is fetched; each tap must be inside, not a miss, pass the
 * depth test |z_prev - z| <= depth_tol * (|dz/dx| + |dz/dy|) + depth_rel * z, the normal test
 * dot(n, n_prev) >= normal_cos and (when ids exist) have the same object id. Passing weights are
 * renormalised; if they sum below min_weight, the 3x3 pixels around q are tried with equal
 * weights; if none passes, the pixel is disoccluded (history length 0).
 *
 * Accumulation: alpha_eff = max(alpha, 1/(n+1)) on colour and (alpha_moments) on the first and
 * second luminance moments; the new history length is min(n+1, cap). Optionally the history
 * colour is first clamped to mu +- k sigma (YCoCg) of the current (2r+1)^2 neighbourhood.
 *
 * Buffers (planar, n = W*H per plane): illum 3 planes; motion interleaved (x, y) per pixel;
 * prev_color 3 planes; prev_moments / moments: m1, m2, length planes; normals planar half. */
#include "common.h"

typedef struct {
    float3 c;
    float m1, m2, len;
} History;

inline float3 load3(const __global float *p, int i, int n) { return (float3)(p[i], p[n + i], p[2 * n + i]); }

inline float3 load3h(const __global half *p, int i, int n)
{
    return (float3)(vload_half(0, p + i), vload_half(0, p + n + i), vload_half(0, p + 2 * n + i));
}

inline float3 rgb_to_ycocg(float3 c)
{
    return (float3)(0.25f * c.x + 0.5f * c.y + 0.25f * c.z, 0.5f * c.x - 0.5f * c.z,
                    -0.25f * c.x + 0.5f * c.y - 0.25f * c.z);
}

inline float3 ycocg_to_rgb(float3 c) { return (float3)(c.x + c.y - c.z, c.x + c.z, c.x - c.y - c.z); }

__kernel void temporal_accumulate(
    const __global float *illum, const __global float *motion, const __global float *depth,
    const __global half *normal, const __global uint *ids, const __global float *prev_depth,
    const __global half *prev_normal, const __global uint *prev_ids, const __global float *prev_color,
    const __global float *prev_moments, __global float *out_color, __global float *moments,
    const int W, const int H, const int has_history, const int has_motion, const int has_ids,
    const float alpha, const float alpha_moments, const float cap, const float depth_tol,
    const float depth_rel, const float normal_cos, const float min_weight, const int clamp_history,
    const int clamp_radius, const float clamp_k)
{
    const int x = get_global_id(0), y = get_global_id(1);
    if (x >= W || y >= H)
        return;
    const int n = W * H, i = y * W + x;
    const float3 cur = load3(illum, i, n);
    const float l = luminance(cur.x, cur.y, cur.z);
    const float z = depth[i];
    float3 col = cur;
    float m1 = l, m2 = l * l, len = 0.0f;

    if (!is_miss(z)) {
        History h = {(float3)(0.0f), 0.0f, 0.0f, 0.0f};
        float sumw = 0.0f;
        if (has_history) {
            const float3 nc = load3h(normal, i, n);
            const uint idc = has_ids ? ids[i] : 0u;
            const float2 g = depth_gradient(depth, x, y, W, H);
            const float ztol = depth_tol * (fabs(g.x) + fabs(g.y)) + depth_rel * z;
            const float2 mv = has_motion ? (float2)(motion[2 * i], motion[2 * i + 1]) : (float2)(0.0f);
            /* previous-frame position of the pixel centre, in pixel units with centres at +0.5 */
            const float qx = (float)x + 0.5f + mv.x, qy = (float)y + 0.5f + mv.y;
            const float bx = floor(qx - 0.5f), by = floor(qy - 0.5f);
            const float fx = qx - 0.5f - bx, fy = qy - 0.5f - by;
            const int ix = (int)bx, iy = (int)by;
            for (int t = 0; t < 4; ++t) {
                const int tx = ix + (t & 1), ty = iy + (t >> 1);
                if (tx < 0 || ty < 0 || tx >= W || ty >= H)
                    continue;
                const int j = ty * W + tx;
                const float zp = prev_depth[j];
                if (is_miss(zp) || fabs(zp - z) > ztol || dot(nc, load3h(prev_normal, j, n)) < normal_cos ||
                    (has_ids && prev_ids[j] != idc))
                    continue;
                const float w = ((t & 1) ? fx : 1.0f - fx) * ((t >> 1) ? fy : 1.0f - fy);
                h.c += w * load3(prev_color, j, n);
                h.m1 += w * prev_moments[j];
                h.m2 += w * prev_moments[n + j];
                h.len += w * prev_moments[2 * n + j];
                sumw += w;
            }
            if (sumw < min_weight) {
                /* 3x3 fallback around the pixel that contains q, equal weights */
                h.c = (float3)(0.0f);
                h.m1 = h.m2 = h.len = 0.0f;
                sumw = 0.0f;
                const int cx = (int)floor(qx), cy = (int)floor(qy);
                for (int dy = -1; dy <= 1; ++dy)
                    for (int dx = -1; dx <= 1; ++dx) {
                        const int tx = cx + dx, ty = cy + dy;
                        if (tx < 0 || ty < 0 || tx >= W || ty >= H)
                            continue;
                        const int j = ty * W + tx;
                        const float zp = prev_depth[j];
                        if (is_miss(zp) || fabs(zp - z) > ztol ||
                            dot(nc, load3h(prev_normal, j, n)) < normal_cos || (has_ids && prev_ids[j] != idc))
                            continue;
                        h.c += load3(prev_color, j, n);
                        h.m1 += prev_moments[j];
                        h.m2 += prev_moments[n + j];
                        h.len += prev_moments[2 * n + j];
                        sumw += 1.0f;
                    }
            }
        }
        if (sumw > 0.0f) {
            const float inv = 1.0f / sumw;
            float3 hc = h.c * inv;
            const float hl = h.len * inv;
            if (clamp_history) {
                float3 mu = (float3)(0.0f), mu2 = (float3)(0.0f);
                float cnt = 0.0f;
                for (int dy = -clamp_radius; dy <= clamp_radius; ++dy)
                    for (int dx = -clamp_radius; dx <= clamp_radius; ++dx) {
                        const int tx = x + dx, ty = y + dy;
                        if (tx < 0 || ty < 0 || tx >= W || ty >= H || is_miss(depth[ty * W + tx]))
                            continue;
                        const float3 s = rgb_to_ycocg(load3(illum, ty * W + tx, n));
                        mu += s;
                        mu2 += s * s;
                        cnt += 1.0f;
                    }
                mu /= cnt;
                const float3 sigma = sqrt(fmax(mu2 / cnt - mu * mu, (float3)(0.0f)));
                hc = ycocg_to_rgb(clamp(rgb_to_ycocg(hc), mu - clamp_k * sigma, mu + clamp_k * sigma));
            }
            const float a = fmax(alpha, 1.0f / (hl + 1.0f));
            const float am = fmax(alpha_moments, 1.0f / (hl + 1.0f));
            col = hc + a * (cur - hc);
            m1 = h.m1 * inv + am * (l - h.m1 * inv);
            m2 = h.m2 * inv + am * (l * l - h.m2 * inv);
            len = fmin(hl + 1.0f, cap);
        } else {
            len = 1.0f;
        }
    }
    out_color[i] = col.x;
    out_color[n + i] = col.y;
    out_color[2 * n + i] = col.z;
    moments[i] = m1;
    moments[n + i] = m2;
    moments[2 * n + i] = len;
}
