/* Steps 3-4, back projection and temporal accumulation. VW adjacent pixels per work-item: where
 * their footprints are adjacent (coherent motion) every fetch is a vector load, else each pixel
 * takes the per-pixel path (temporal_pixel), whose history fetch is a gather.
 *
 * Back projection: the surface at pixel centre p was at q = p + motion in the previous frame.
 * A 2x2 bilinear footprint around q is fetched; each tap must be inside, not a miss, pass the
 * depth test |z_prev - z| <= depth_tol * (|dz/dx| + |dz/dy|) + depth_rel * z, the normal test
 * dot(n, n_prev) >= normal_cos and (when ids exist) have the same object id. Passing weights are
 * renormalised; if they sum below min_weight, the 3x3 pixels around q are tried with equal
 * weights; if none passes, the pixel is disoccluded (history length 0).
 *
 * Accumulation: alpha_eff = max(alpha, 1/(n+1)) on colour and (alpha_moments) on the first and
 * second luminance moments; the new history length is min(n+1, cap). With the temporal gradient
 * (gradient.cl: lambda per block, read bilinearly) both blend factors are raised toward 1 by lambda,
 * a += lambda (1 - a), and the history length shrinks to n (1 - lambda) before the +1. With has_relight the
 * reprojected history (colour, m1; m2 by the square) is first scaled by the gradient's relighting ratio
 * (its second plane, read bilinearly), so it follows a change of lighting. Optionally the history
 * colour is first clamped (with clamp_gated: only as far as lambda says the signal changed, so a static
 * scene is not pulled toward its noisy 1-spp neighbourhood, which is darker than its mean) to mu +- k sigma (YCoCg) of
 * the current (2r+1)^2 neighbourhood, except where that neighbourhood is black (mean luma 0: 1-spp windows often are),
 * which says nothing. Where the history holds at least clamp_history_min frames (an interpolated length of at least
 * history_min = clamp_history_min - 0.5: a bilinear mix of integer lengths must not hang on its rounding), each of the
 * box's half-widths is at least history_sigma times the history's own sigma, sqrt(m2 - m1^2) of its (relit) luminance
 * moments: a window of mostly dark samples has a small spread of its own, and the box would pull a correct history down
 * with it.
 *
 * Buffers (planar, n = W*H per plane): illum 3 planes; motion interleaved (x, y) per pixel;
 * prev_color the colour history (pack_history's format, read by load_history); prev_moments / moments:
 * m1, m2 float planes, then the length as a half plane (LEN_PLANE); normals planar half. */
#include "common.h"

typedef struct {
    float3 c;
    float m1, m2, len;
} History;

INLINE float3 load3(const __global float *p, int i, int n) { return (float3)(p[i], p[n + i], p[2 * n + i]); }

#define TEMPORAL_ARGS                                                                                         \
    const __global float *illum, const __global float *motion, const __global float *depth,                   \
        const __global half *normal, const __global ushort *ids, const __global float *prev_depth,            \
        const __global half *prev_normal, const __global ushort *prev_ids, const __global ushort *prev_color, \
        const __global float *prev_moments, const __global float *antilag, __global float *out_color,         \
        __global float *moments, const TemporalParams p
#define TEMPORAL_PASS                                                                                        \
    illum, motion, depth, normal, ids, prev_depth, prev_normal, prev_ids, prev_color, prev_moments, antilag, \
        out_color, moments, p

/* Where the gradient's ratio plane starts in the antilag buffer (after one lambda per block). */
INLINE int relight_plane(int W, int H, int B) { return ((W + B - 1) / B) * ((H + B - 1) / B); }

/* The whole step for one pixel: used where the vector path below does not apply (incoherent
 * motion, a failed 2x2 footprint). `box` is this pixel's clamp box, computed with its neighbours'. */
INLINE void temporal_pixel(const int x, const int y, const ClampBox box, TEMPORAL_ARGS)
{
    const int W = p.W, H = p.H;
    const int n = W * H, i = y * W + x;
    const float3 cur = load3(illum, i, n);
    const float l = luminance(cur.x, cur.y, cur.z);
    const float z = depth[i];
    float3 col = cur;
    float m1 = l, m2 = l * l, len = 0.0f;
    if (!is_miss(z)) {
        History h = {(float3)(0.0f), 0.0f, 0.0f, 0.0f};
        float sumw = 0.0f;
        if (p.has_history) {
            const Reprojection r =
                reproject(x, y, W, H, depth, normal, ids, motion, p.has_ids, p.has_motion, p.depth_tol, p.depth_rel);
            /* pass 0: the 2x2 bilinear footprint; pass 1 (if that weighs too little): the 3x3 pixels
             * around q with equal weights */
            for (int pass = 0; pass < 2; ++pass) {
                if (pass && sumw >= p.min_weight)
                    break;
                h = (History){(float3)(0.0f), 0.0f, 0.0f, 0.0f};
                sumw = 0.0f;
                for (int t = 0; t < (pass ? 9 : 4); ++t) {
                    int j;
                    float w;
                    if (!history_tap(r, pass, t, W, H, n, prev_depth, prev_normal, prev_ids, p.has_ids, p.normal_cos,
                                     &j, &w))
                        continue;
                    h.c += w * load_history(prev_color, j, n);
                    h.m1 += w * prev_moments[j];
                    h.m2 += w * prev_moments[n + j];
                    h.len += w * vload_half(j, LEN_PLANE(prev_moments, n));
                    sumw += w;
                }
            }
        }
        len = 1.0f;
        if (sumw > 0.0f) {
            const float inv = 1.0f / sumw;
            const float lam = p.has_antilag ? block_lerp(antilag, x, y, W, H, p.block) : 0.0f;
            const float rl =
                p.has_relight ? block_lerp(antilag + relight_plane(W, H, p.block), x, y, W, H, p.block) : 1.0f;
            float3 hc = h.c * inv * rl;
            const float hm1 = h.m1 * inv * rl, hm2 = h.m2 * inv * rl * rl;
            if (p.clamp_history) {
                const ClampBox bx = widen_box(box, p.history_sigma * sqrt(fmax(hm2 - hm1 * hm1, 0.0f)),
                                              p.history_sigma > 0.0f && h.len * inv >= p.history_min);
                hc = p.clamp_gated ? hc + lam * (clamp_to_box(hc, bx) - hc) : clamp_to_box(hc, bx);
            }
            const float hl = h.len * inv;
            float a = fmax(p.alpha, 1.0f / (hl + 1.0f));
            float am = fmax(p.alpha_moments, 1.0f / (hl + 1.0f));
            float keep = hl;
            if (p.has_antilag) {
                a += lam * (1.0f - a);
                am += lam * (1.0f - am);
                keep = hl * (1.0f - lam);
            }
            col = hc + a * (cur - hc);
            m1 = hm1 + am * (l - hm1);
            m2 = hm2 + am * (l * l - hm2);
            len = fmin(keep + 1.0f, p.cap);
        }
    }
    out_color[i] = col.x;
    out_color[n + i] = col.y;
    out_color[2 * n + i] = col.z;
    moments[i] = m1;
    moments[n + i] = m2;
    vstore_half(len, i, LEN_PLANE_OUT(moments, n));
}

/* VW adjacent pixels per work-item. Where their 2x2 footprints are VW adjacent columns of one row
 * (the usual case: motion locally constant to within a pixel) every fetch is a vector load and the
 * maths is the per-pixel path's, lane-wise; other work-items, and lanes whose footprint fails,
 * take temporal_pixel. */
__kernel void temporal_accumulate(TEMPORAL_ARGS)
{
    const int W = p.W, H = p.H;
    ROW_PIXELS(x0, y, n, W, H);
    intV in_c;
    floatV cr, cg, cb;
    load_row3(illum, n, x0, y, W, &cr, &cg, &cb, &in_c);
    const floatV z = load_row(depth, x0, y, W, &in_c);
    const intV hit = in_c & (z < MISS_DEPTH);
    /* every lane's clamp box, once, for both paths */
    const ClampBoxV box = p.clamp_history && p.has_history && ANY(hit)
                              ? clamp_box_v(illum, depth, x0, y, W, H, p.clamp_radius, p.clamp_k)
                              : no_clamp_box_v();
    const RowFootprint fp = row_footprint(motion, p.has_motion, x0, y, W);
    if (!p.has_history || !ANY(hit) || !fp.coherent) {
        for (int k = 0; k < VW && x0 + k < W; ++k)
            temporal_pixel(x0 + k, y, clamp_box_lane(box, k), TEMPORAL_PASS);
        return;
    }
    const RowSurface sf = row_surface(depth, normal, ids, p.has_ids, x0, y, W, H, z, hit, p.depth_tol, p.depth_rel);
    floatV hr = 0.0f, hg = 0.0f, hb = 0.0f, h1 = 0.0f, h2 = 0.0f, hl = 0.0f, sumw = 0.0f;
    for (int t = 0; t < 4; ++t) {
        const int tx = fp.ix0 + (t & 1), ty = fp.iy0 + (t >> 1);
        if (ty < 0 || ty >= H)
            continue;
        intV inside;
        const floatV w =
            row_tap_weight(sf, fp, t, tx, ty, prev_depth, prev_normal, prev_ids, p.has_ids, p.normal_cos, W, n);
        floatV qr, qg, qb;
        load_row_history(prev_color, tx, ty, W, n, &qr, &qg, &qb);
        hr += w * qr;
        hg += w * qg;
        hb += w * qb;
        h1 += w * load_row(prev_moments, tx, ty, W, &inside);
        h2 += w * load_row(prev_moments + n, tx, ty, W, &inside);
        hl += w * load_row_half(LEN_PLANE(prev_moments, n), tx, ty, W);
        sumw += w;
    }
    const intV acc = hit & (sumw >= p.min_weight) & (sumw > 0.0f); /* min_weight may be 0 */
    const floatV inv = 1.0f / select((floatV)(1.0f), sumw, acc);
    floatV lv = 0.0f, rv = 1.0f;
    if (p.has_antilag)
        lv = block_lerp_row(antilag, x0, y, W, H, p.block);
    if (p.has_relight)
        rv = block_lerp_row(antilag + relight_plane(W, H, p.block), x0, y, W, H, p.block);
    floatV pr = hr * inv * rv, pg = hg * inv * rv, pb = hb * inv * rv;
    const floatV m1 = h1 * inv * rv, m2 = h2 * inv * rv * rv;
    if (p.clamp_history) {
        floatV qr = pr, qg = pg, qb = pb;
        clamp_to_box_v(&qr, &qg, &qb,
                       p.history_sigma > 0.0f ? widen_box_v(box, p.history_sigma * sqrt(fmax(m2 - m1 * m1, 0.0f)),
                                                            hl * inv >= p.history_min)
                                              : box);
        if (p.clamp_gated) {
            qr = pr + lv * (qr - pr);
            qg = pg + lv * (qg - pg);
            qb = pb + lv * (qb - pb);
        }
        pr = qr;
        pg = qg;
        pb = qb;
    }
    const floatV plen = hl * inv;
    const floatV l = luminance_v(cr, cg, cb);
    floatV a = fmax(p.alpha, 1.0f / (plen + 1.0f)), am = fmax(p.alpha_moments, 1.0f / (plen + 1.0f));
    floatV keep = plen;
    if (p.has_antilag) {
        a += lv * (1.0f - a);
        am += lv * (1.0f - am);
        keep = plen * (1.0f - lv);
    }
    store_row3(out_color, n, x0, y, W, select(cr, pr + a * (cr - pr), acc), select(cg, pg + a * (cg - pg), acc),
               select(cb, pb + a * (cb - pb), acc));
    store_row(moments, x0, y, W, select(l, m1 + am * (l - m1), acc));
    store_row(moments + n, x0, y, W, select(l * l, m2 + am * (l * l - m2), acc));
    store_row_half(LEN_PLANE_OUT(moments, n), x0, y, W,
                   select(select((floatV)(0.0f), (floatV)(1.0f), hit), fmin(keep + 1.0f, p.cap), acc));
    /* lanes whose 2x2 footprint failed: the 3x3 fallback, per pixel */
    const intV redo = hit & (sumw < p.min_weight);
    if (ANY(redo)) {
        int r[VW];
        VSTORE(redo, r);
        for (int k = 0; k < VW && x0 + k < W; ++k)
            if (r[k])
                temporal_pixel(x0 + k, y, clamp_box_lane(box, k), TEMPORAL_PASS);
    }
}
