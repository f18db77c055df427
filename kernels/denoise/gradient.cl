/* Step 3a, the temporal gradient (anti-lag without the renderer's help).
 *
 * History lags wherever the signal changed: a light moved, a shadow swept, an object's shading
 * changed. One 1-spp pixel cannot tell such a change from noise, a block of pixels can: per block
 * of block x block pixels (one work-item each), over the pixels whose 2x2 history footprint passes
 * the back-projection tests,
 *   C = mean luminance of this frame's illumination, H = mean of the reprojected history's first
 *   luminance moment (m1), s = the standard error of C: sqrt(V / count), V the mean of the
 *   history's per-pixel variance (m2 - m1^2, reprojected; a 1-spp block's own spread says little:
 *   a block of 16 samples with no lucky path is all black and would read as "the light went out");
 *   excess = max(|C - H| - noise_k * s, 0): the part of the change that noise does not explain;
 *   lambda = clamp(gain * excess / max(C, H), 0, 1)   (0: history holds; 1: the signal is new).
 * temporal.cl reads lambda bilinearly per pixel and raises its blend factor toward 1 by it and
 * shortens the history length by it (A-SVGF's use of the gradient, Schied et al. 2018), so a
 * changed region converges to the new signal in a frame or two instead of 1 / alpha frames.
 * Buffers: illum 3 planes (n = W*H); prev_moments m1, m2, length planes; grad one float per block,
 * row-major over ceil(W / block) x ceil(H / block). */
#include "common.h"

__kernel void temporal_gradient(const __global float *illum, const __global float *motion, const __global float *depth,
                                const __global half *normal, const __global uint *ids, const __global float *prev_depth,
                                const __global half *prev_normal, const __global uint *prev_ids,
                                const __global float *prev_moments, __global float *grad, const GradientParams p)
{
    const int W = p.W, H = p.H, B = p.block, n = W * H;
    const int GW = (W + B - 1) / B, GH = (H + B - 1) / B;
    const int bx = get_global_id(0), by = get_global_id(1);
    if (bx >= GW || by >= GH)
        return;
    float sc = 0.0f, sv = 0.0f, sh = 0.0f, cnt = 0.0f;
    for (int dy = 0; dy < B; ++dy) {
        const int y = by * B + dy;
        for (int dx = 0; dx < B; ++dx) {
            const int x = bx * B + dx;
            if (x >= W || y >= H)
                continue;
            const int i = y * W + x;
            if (is_miss(depth[i]))
                continue;
            const Reprojection r =
                reproject(x, y, W, H, depth, normal, ids, motion, p.has_ids, p.has_motion, p.depth_tol, p.depth_rel);
            float h = 0.0f, h2 = 0.0f, sumw = 0.0f;
            for (int t = 0; t < 4; ++t) {
                const int2 q = footprint_tap(r, t);
                if (q.x < 0 || q.y < 0 || q.x >= W || q.y >= H)
                    continue;
                const int j = q.y * W + q.x;
                if (!tap_matches(r, j, n, prev_depth, prev_normal, prev_ids, p.has_ids, p.normal_cos))
                    continue;
                const float w = footprint_weight(r, t);
                h += w * prev_moments[j];
                h2 += w * prev_moments[n + j];
                sumw += w;
            }
            if (!(sumw > 0.0f) || sumw < p.min_weight)
                continue;
            const float m1 = h / sumw;
            sc += luminance(illum[i], illum[n + i], illum[2 * n + i]);
            sv += fmax(h2 / sumw - m1 * m1, 0.0f);
            sh += m1;
            cnt += 1.0f;
        }
    }
    float lambda = 0.0f;
    if (cnt > 0.0f) {
        const float c = sc / cnt, h = sh / cnt;
        const float se = sqrt(sv / cnt / cnt);
        const float excess = fmax(fabs(c - h) - p.noise_k * se, 0.0f);
        lambda = clamp(p.gain * excess / fmax(fmax(c, h), FLT_MIN), 0.0f, 1.0f);
    }
    grad[by * GW + bx] = lambda;
}
