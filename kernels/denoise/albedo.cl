/* Step 0, trustworthy demodulation: the albedo is accumulated over time like the colour, and
 * each pixel is demodulated only as far as that accumulated albedo is stable.
 *
 * A renderer's albedo pass is not always noise-free: Blender Cycles writes it from the frame's
 * one jittered sample, and its Denoising Albedo follows mirror bounces, so on a metal a 1-spp
 * albedo can be 0.04 in one pixel and 0.9 in the next. Dividing by such a sample and multiplying
 * the filtered result back by it leaves black speckles. Here:
 *   acc   = lerp(history, albedo, max(alpha, 1 / (n + 1)))   (back projected like the colour:
 *           the 2x2 footprint, else the 3x3 fallback, the same depth / normal / id tests; n is the
 *           colour history's length there), and the second moment of its luminance the same way;
 *   rel   = sqrt(max(m2 - l^2, 0)) / max(l, min_luma), l = luminance(acc): the albedo's relative
 *           standard deviation over its history;
 *   w     = clamp(1 - (rel / max_rel_std - 1) / fade, 0, 1) * clamp(l / min_luma, 0, 1): 1 = stable,
 *           demodulate by it fully; 0 = by a grey of its mean luminance only (from (1 + fade) max_rel_std), or
 *           by min_luma (a black albedo: a metal's DiffCol);
 *   eff   = g + w * (acc - g), g = max(l, min_luma) (grey): computed where it is used, by
 *           demodulate and remodulate (stable_albedo in common.h), from the stored acc and m2, so
 *           the pair divides and multiplies by the same eff and stays an exact inverse, and eff
 *           needs no buffer. The fallback keeps the albedo's magnitude: falling back to "no
 *           demodulation" (eff = 1) put neighbouring pixels in different units, which the filter
 *           then mixed (measured: 3-4 dB lost on real Blender renders).
 * Buffers (planar, n = W*H per plane): albedo half, 4 planes, in place: in, this frame's albedo in
 * planes 0-2; out, the accumulated R, G, B and the luminance's second moment (each work-item reads
 * its own pixels before it writes them); prev_albedo the same 4 planes of the last frame;
 * prev_moments: the colour's moments of the last frame. Misses pass through (acc = albedo). */
#include "common.h"

#define ALBEDO_ARGS                                                                                                \
    __global half *albedo, const __global float *motion, const __global float *depth, const __global half *normal, \
        const __global ushort *ids, const __global float *prev_depth, const __global half *prev_normal,            \
        const __global ushort *prev_ids, const __global half *prev_albedo, const __global float *prev_moments,     \
        const AlbedoParams p
#define ALBEDO_PASS albedo, motion, depth, normal, ids, prev_depth, prev_normal, prev_ids, prev_albedo, prev_moments, p

/* One pixel: where the vector path below does not apply (incoherent motion, a failed 2x2 footprint). */
INLINE void albedo_pixel(const int x, const int y, ALBEDO_ARGS)
{
    const int W = p.W, H = p.H, n = W * H, i = y * W + x;
    const float3 cur = load3h(albedo, i, n);
    const float l = luminance(cur.x, cur.y, cur.z);
    const float z = depth[i];
    float3 acc = cur;
    float m2 = l * l;
    if (p.has_history && !is_miss(z)) {
        const Reprojection r =
            reproject(x, y, W, H, depth, normal, ids, motion, p.has_ids, p.has_motion, p.depth_tol, p.depth_rel);
        float3 hc = (float3)(0.0f);
        float hm = 0.0f, hl = 0.0f, sumw = 0.0f;
        for (int pass = 0; pass < 2; ++pass) {
            if (pass && sumw >= p.min_weight)
                break;
            hc = (float3)(0.0f);
            hm = hl = sumw = 0.0f;
            for (int t = 0; t < (pass ? 9 : 4); ++t) {
                int j;
                float w;
                if (!history_tap(r, pass, t, W, H, n, prev_depth, prev_normal, prev_ids, p.has_ids, p.normal_cos, &j,
                                 &w))
                    continue;
                hc += w * load3h(prev_albedo, j, n);
                hm += w * vload_half(0, prev_albedo + 3 * n + j);
                hl += w * vload_half(j, LEN_PLANE(prev_moments, n));
                sumw += w;
            }
        }
        if (sumw > 0.0f) {
            const float inv = 1.0f / sumw;
            const float a = fmax(p.alpha, 1.0f / (hl * inv + 1.0f));
            acc = hc * inv + a * (cur - hc * inv);
            m2 = hm * inv + a * (l * l - hm * inv);
        }
    }
    vstore_half(acc.x, 0, albedo + i);
    vstore_half(acc.y, 0, albedo + n + i);
    vstore_half(acc.z, 0, albedo + 2 * n + i);
    vstore_half(m2, 0, albedo + 3 * n + i);
}

/* VW adjacent pixels per work-item. Where their 2x2 footprints are VW adjacent columns of one row
 * (motion locally constant to within a pixel: the usual case) every fetch is a vector load and the
 * maths is albedo_pixel's, lane-wise; other work-items, and lanes whose footprint fails, take
 * albedo_pixel. */
__kernel void albedo_accumulate(ALBEDO_ARGS)
{
    const int W = p.W, H = p.H;
    ROW_PIXELS(x0, y, n, W, H);
    intV in_c;
    const floatV z = load_row(depth, x0, y, W, &in_c);
    const intV hit = in_c & (z < MISS_DEPTH);
    const RowFootprint fp = row_footprint(motion, p.has_motion, x0, y, W);
    if (!p.has_history || !ANY(hit) || !fp.coherent) {
        for (int k = 0; k < VW && x0 + k < W; ++k)
            albedo_pixel(x0 + k, y, ALBEDO_PASS);
        return;
    }
    const floatV cr = load_row_half(albedo, x0, y, W), cg = load_row_half(albedo + n, x0, y, W),
                 cb = load_row_half(albedo + 2 * n, x0, y, W);
    const RowSurface sf = row_surface(depth, normal, ids, p.has_ids, x0, y, W, H, z, hit, p.depth_tol, p.depth_rel);
    floatV hr = 0.0f, hg = 0.0f, hb = 0.0f, hm = 0.0f, hl = 0.0f, sumw = 0.0f;
    for (int t = 0; t < 4; ++t) {
        const int tx = fp.ix0 + (t & 1), ty = fp.iy0 + (t >> 1);
        if (ty < 0 || ty >= H)
            continue;
        intV inside;
        const floatV w =
            row_tap_weight(sf, fp, t, tx, ty, prev_depth, prev_normal, prev_ids, p.has_ids, p.normal_cos, W, n);
        hr += w * load_row_half(prev_albedo, tx, ty, W);
        hg += w * load_row_half(prev_albedo + n, tx, ty, W);
        hb += w * load_row_half(prev_albedo + 2 * n, tx, ty, W);
        hm += w * load_row_half(prev_albedo + 3 * n, tx, ty, W);
        hl += w * load_row_half(LEN_PLANE(prev_moments, n), tx, ty, W);
        sumw += w;
    }
    const intV acc = hit & (sumw >= p.min_weight) & (sumw > 0.0f); /* min_weight may be 0 */
    const floatV inv = 1.0f / select((floatV)(1.0f), sumw, acc);
    const floatV l = luminance_v(cr, cg, cb);
    const floatV a = fmax(p.alpha, 1.0f / (hl * inv + 1.0f));
    const floatV ar = select(cr, hr * inv + a * (cr - hr * inv), acc),
                 ag = select(cg, hg * inv + a * (cg - hg * inv), acc),
                 ab = select(cb, hb * inv + a * (cb - hb * inv), acc);
    const floatV m2 = select(l * l, hm * inv + a * (l * l - hm * inv), acc);
    /* lanes whose 2x2 footprint failed store this frame's albedo unchanged (ar = cr there, exact in
     * half), which the per-pixel 3x3 fallback below reads */
    store_row_half(albedo, x0, y, W, ar);
    store_row_half(albedo + n, x0, y, W, ag);
    store_row_half(albedo + 2 * n, x0, y, W, ab);
    store_row_half(albedo + 3 * n, x0, y, W, m2);
    const intV redo = hit & (sumw < p.min_weight);
    if (ANY(redo)) {
        int rr[VW];
        VSTORE(redo, rr);
        for (int k = 0; k < VW && x0 + k < W; ++k)
            if (rr[k])
                albedo_pixel(x0 + k, y, ALBEDO_PASS);
    }
}
