/* Shared maths of the denoiser kernels: vector-width macros, row loads with border masks,
 * luminance, miss test, screen-space depth gradient.
 *
 * Layout: every image is planar, one plane of W*H values per channel, row-major, row 0 at the top.
 * The vectorised kernels give each work-item VW horizontally adjacent pixels (x0 = gid0 * VW,
 * y = gid1); VW is chosen per device at build time (16 on CPUs, 1 on GPUs).
 * Build-time constants come from the host (denoiser/passes.py), never from literals here:
 *   VW          pixels per work-item
 *   MISS_DEPTH  depth at or above which a pixel is a miss (sky)
 *   LUM_R/G/B   luminance weights (DenoiserSettings.LUMINANCE_WEIGHTS)
 *   WEIGHT_EXP2_MIN  log2 of the floor of the edge-stopping exponential
 *   SIGMA_NORMAL  integer exponent of the normal weight (DenoiserSettings.sigma_normal)
 *   SIGMA_NORMAL_BITS  its bit length (the squaring loop's trip count)
 *   HISTORY_UNORM, HISTORY_EXP_MIN/MAX/BIAS  the colour history's format (pack.cl's pack_history)
 *   ID_HASH     the multiplier of the object ids' fold to 16 bits (pack.cl's pack_ids)
 */
#ifndef SVGF_COMMON_H
#define SVGF_COMMON_H

#ifndef VW
#error "VW (pixels per work-item) must be defined by the host"
#endif

#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)

#include "builtins.h"

/* INLINE: the helpers here and in the kernels are always inlined when VW > 1 (CPUs). PoCL's LLVM kept
 * some as calls, and a call passes its vector arguments through the stack: row_tap_weight copied its
 * 448-byte RowSurface (seven 16-wide vectors) once per footprint tap; inlined, the back-projection
 * kernels take 20-31% less time (720p, PoCL 3.0 and 3.1, skylake-avx512). atrous.cl's atrous_taps
 * stays a plain inline: it is expanded twice, and inlined both times its kernel did not get faster.
 * With VW 1 (GPUs) the compiler chooses. */
#if VW > 1
#define INLINE inline __attribute__((always_inline))
#else
#define INLINE inline
#endif

#if VW == 1
typedef float floatV;
typedef int intV;
#define VLOAD(p) (*(p))
#define VSTORE(v, p) (*(p) = (v))
#define VLOAD_HALF(p) vload_half(0, (p))
#define LANES 0
#define ANY(m) (m)
#define ALL(m) (m)
#define LANE0(v) (v)
#define AS_INTV as_int
#define AS_FLOATV as_float
#define CONVERT_INTV convert_int
#define CONVERT_FLOATV convert_float
#else
#define AS_INTV CAT(as_int, VW)
#define AS_FLOATV CAT(as_float, VW)
#define CONVERT_INTV(x) SVGF_CONVERT(x, int)
#define CONVERT_FLOATV(x) SVGF_CONVERT(x, float)
typedef CAT(float, VW) floatV;
typedef CAT(int, VW) intV;
#define VLOAD(p) SVGF_VLOAD(p)
#define VSTORE(v, p) SVGF_VSTORE(v, p)
#define VLOAD_HALF(p) SVGF_VLOAD_HALF(p)
#define ANY(m) any(m)
#define ALL(m) all(m)
#define LANE0(v) ((v).s0)
#if VW == 4
#define LANES ((intV)(0, 1, 2, 3))
#elif VW == 8
#define LANES ((intV)(0, 1, 2, 3, 4, 5, 6, 7))
#elif VW == 16
#define LANES ((intV)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15))
#else
#error "VW must be 1, 4, 8 or 16"
#endif
#endif

/* true lanes are all-ones (-1) in vectors and 1 for VW == 1: select() and & work for both */
#define TRUE_V ((intV)(-1))

INLINE float luminance(float r, float g, float b) { return LUM_R * r + LUM_G * g + LUM_B * b; }
INLINE floatV luminance_v(floatV r, floatV g, floatV b) { return LUM_R * r + LUM_G * g + LUM_B * b; }

/* 2^max(x, WEIGHT_EXP2_MIN) for x <= 127. WEIGHT_EXP2_MIN (a host define, about -50) floors the
 * edge-stopping weights: 2^-50 is nothing beside the centre's weight, and the floor keeps w and w^2
 * out of the denormal range, where x86 arithmetic is ~100x slower. Round-to-nearest range
 * reduction, then the degree-6 Taylor series of 2^f = e^(f ln 2) on [-1/2, 1/2] (relative error
 * < 2e-7). Written out because PoCL's vector exp is a library call that costs as much as the rest
 * of an à-trous tap. The coefficients are (ln 2)^k / k!, not tuning constants. */
INLINE floatV fast_exp2(floatV x)
{
    const floatV xc = fmax(x, WEIGHT_EXP2_MIN);
    /* round to nearest without a library call: adding 1.5 * 2^23 leaves the integer in the low
     * mantissa bits (exact for |x| < 2^22) */
    const floatV t = xc + 12582912.0f;
    const intV i = AS_INTV(t) - 0x4B400000;
    const floatV f = xc - (t - 12582912.0f);
    floatV p = 1.5403530393381606e-4f;
    p = mad(p, f, 1.3333558146428443e-3f);
    p = mad(p, f, 9.618129107628477e-3f);
    p = mad(p, f, 5.550410866482158e-2f);
    p = mad(p, f, 2.402265069591007e-1f);
    p = mad(p, f, 6.931471805599453e-1f);
    p = mad(p, f, 1.0f);
    return p * AS_FLOATV((i + 127) << 23);
}

/* b^e for an integer 0 <= e < 2^bits by repeated squaring (exact same products as the numpy twin).
 * With build constants for e and bits (SIGMA_NORMAL, SIGMA_NORMAL_BITS) the loop unrolls and its bit
 * tests fold away, leaving only the squarings and products e needs; a loop on e itself (while e: ...,
 * e >>= 1) stayed a branchy loop in LLVM, 7 iterations a tap for 64. */
INLINE floatV pow_int(floatV b, int e, int bits)
{
    floatV r = 1.0f;
#pragma unroll
    for (int i = 0; i < bits; i++) {
        if ((e >> i) & 1)
            r *= b;
        b *= b;
    }
    return r;
}

/* The edge-stopping weight max(0, nd)^sigma_n * exp(-wz - wl) shared by the variance estimate
 * and the à-trous filter. sigma_n is the build constant SIGMA_NORMAL (DenoiserSettings.sigma_normal),
 * so the squaring loop unrolls. */
#ifdef SIGMA_NORMAL
INLINE floatV edge_weight(floatV nd, floatV wz, floatV wl)
{
    return pow_int(fmax(nd, 0.0f), SIGMA_NORMAL, SIGMA_NORMAL_BITS) * fast_exp2(-(wz + wl) * M_LOG2E_F);
}

/* The edge-stopping weight of one filter tap at offset (dx, dy) (variance estimate, à-trous): the
 * depth term |zc - z| / (sigma_z |grad z . (dx, dy)| + eps_z), the luminance term |lc - l| * inv_phi_l
 * (inv_phi_l = 1 / (sigma_l sqrt(Var) + eps_l), or 1 / sigma_l without variance), the normal term
 * max(0, nd)^sigma_n; 0 for taps outside the image, misses and back-facing normals. */
INLINE floatV edge_tap(floatV zc, floatV z, floatV gx, floatV gy, int dx, int dy, float sigma_depth, float eps_depth,
                       floatV lc, floatV l, floatV inv_phi_l, floatV nd, intV inside)
{
    const floatV wz = fabs(zc - z) / (sigma_depth * fabs(gx * (float)dx + gy * (float)dy) + eps_depth);
    const floatV wl = fabs(lc - l) * inv_phi_l;
    return select((floatV)(0.0f), edge_weight(nd, wz, wl), inside & (z < MISS_DEPTH) & (nd > 0.0f));
}
#endif

INLINE int is_miss(float z) { return !(z < MISS_DEPTH); }

/* Lanes of x0 + LANES inside [0, W). */
INLINE intV lanes_inside(int x0, int W)
{
    intV xs = (intV)(x0) + LANES;
    return (xs >= 0) & (xs < W);
}

/* VW consecutive values of row y of plane p starting at column x (which may stick out of the
 * image): one vector load when the segment is inside, else a clamped gather. *inside gets the
 * lanes whose column is inside [0, W). */
INLINE floatV load_row(const __global float *p, int x, int y, int W, intV *inside)
{
    const __global float *row = p + (size_t)y * W;
    if (x >= 0 && x + VW <= W) {
        *inside = TRUE_V;
        return VLOAD(row + x);
    }
    *inside = lanes_inside(x, W);
    float tmp[VW];
    for (int i = 0; i < VW; ++i)
        tmp[i] = row[clamp(x + i, 0, W - 1)];
    return VLOAD(tmp);
}

/* The same row load for half planes (read as float) and int planes, without the mask. */
#define LOAD_ROW_AS(NAME, T, RET, TMP, LOADV, LOAD1)          \
    INLINE RET NAME(const __global T *p, int x, int y, int W) \
    {                                                         \
        const __global T *row = p + (size_t)y * W;            \
        if (x >= 0 && x + VW <= W)                            \
            return LOADV(row + x);                            \
        TMP tmp[VW];                                          \
        for (int i = 0; i < VW; ++i)                          \
            tmp[i] = LOAD1(row + clamp(x + i, 0, W - 1));     \
        return VLOAD(tmp);                                    \
    }
#define LOAD_HALF_AS_FLOAT(q) vload_half(0, (q))
#define LOAD_SCALAR(q) (*(q))
LOAD_ROW_AS(load_row_half, half, floatV, float, VLOAD_HALF, LOAD_HALF_AS_FLOAT)
LOAD_ROW_AS(load_row_int, int, intV, int, VLOAD, LOAD_SCALAR)
/* Row loads of 16-bit and 8-bit planes (ids, the history's fractions and exponents), widened. */
#if VW == 1
#define CONVERT_USHORTV convert_ushort
#define CONVERT_UCHARV convert_uchar
#define VLOAD_USHORT_AS_INT(q) ((int)*(q))
#define VLOAD_USHORT_AS_FLOAT(q) ((float)*(q))
#define VLOAD_UCHAR_AS_INT(q) ((int)*(q))
#else
#define CONVERT_USHORTV(x) SVGF_CONVERT(x, ushort)
#define CONVERT_UCHARV(x) SVGF_CONVERT(x, uchar)
#define VLOAD_USHORT_AS_INT(q) CONVERT_INTV(VLOAD(q))
#define VLOAD_USHORT_AS_FLOAT(q) CONVERT_FLOATV(VLOAD(q))
#define VLOAD_UCHAR_AS_INT(q) CONVERT_INTV(VLOAD(q))
#endif
#define LOAD_USHORT_AS_INT(q) ((int)*(q))
#define LOAD_USHORT_AS_FLOAT(q) ((float)*(q))
#define LOAD_UCHAR_AS_INT(q) ((int)*(q))
LOAD_ROW_AS(load_row_ushort, ushort, floatV, float, VLOAD_USHORT_AS_FLOAT, LOAD_USHORT_AS_FLOAT)
LOAD_ROW_AS(load_row_uchar, uchar, intV, int, VLOAD_UCHAR_AS_INT, LOAD_UCHAR_AS_INT)

/* The colour history (pack.cl's pack_history): per pixel three 16-bit fractions q (planes 0-2) and
 * one shared 8-bit exponent e (plane 3, bytes, biased by HISTORY_EXP_BIAS): c = ldexp(q / HISTORY_UNORM, e). */
#define HISTORY_EXP(h, n) ((const __global uchar *)((h) + 3 * (n)))
INLINE float3 load_history(const __global ushort *h, int j, int n)
{
    const int e = (int)HISTORY_EXP(h, n)[j] - HISTORY_EXP_BIAS;
    return ldexp((float3)(h[j], h[n + j], h[2 * n + j]) * (1.0f / HISTORY_UNORM), e);
}

INLINE void load_row_history(const __global ushort *h, int x, int y, int W, int n, floatV *r, floatV *g, floatV *b)
{
    const intV e = load_row_uchar(HISTORY_EXP(h, n), x, y, W) - HISTORY_EXP_BIAS;
    *r = ldexp(load_row_ushort(h, x, y, W) * (1.0f / HISTORY_UNORM), e);
    *g = ldexp(load_row_ushort(h + n, x, y, W) * (1.0f / HISTORY_UNORM), e);
    *b = ldexp(load_row_ushort(h + 2 * n, x, y, W) * (1.0f / HISTORY_UNORM), e);
}

/* Object ids are 16-bit (pack_ids folds the host's 32-bit ids). */
LOAD_ROW_AS(load_row_id, ushort, intV, int, VLOAD_USHORT_AS_INT, LOAD_USHORT_AS_INT)

/* The albedo to demodulate by (albedo.cl's rule), for the VW pixels from i0 of the accumulated albedo
 * `a` (planes 0-2: R, G, B; plane 3: the second moment m2 of its luminance l):
 *   rel = sqrt(max(m2 - l^2, 0)) / max(l, min_luma), w = clamp(1 - (rel / max_rel_std - 1) / fade, 0, 1)
 *   * clamp(l / min_luma, 0, 1), g = max(l, min_luma), eff = g + w (acc - g). */
INLINE void stable_albedo(const __global half *a, int i0, int n, float max_rel_std, float fade, float min_luma,
                          floatV *eff)
{
    const floatV r = load_row_half(a, i0, 0, n), g = load_row_half(a + n, i0, 0, n),
                 b = load_row_half(a + 2 * n, i0, 0, n), m2 = load_row_half(a + 3 * n, i0, 0, n);
    const floatV l = luminance_v(r, g, b);
    const floatV rel = sqrt(fmax(m2 - l * l, 0.0f)) / fmax(l, min_luma);
    const floatV w = clamp(1.0f - (rel / max_rel_std - 1.0f) / fade, 0.0f, 1.0f) * clamp(l / min_luma, 0.0f, 1.0f);
    const floatV grey = fmax(l, min_luma);
    eff[0] = grey + w * (r - grey);
    eff[1] = grey + w * (g - grey);
    eff[2] = grey + w * (b - grey);
}

/* The moments buffer: m1 and m2 as float planes, then the history length as a half plane (it is a
 * frame count up to the cap, fractional where the temporal gradient shortened it: half holds it to
 * within 1/64 below 64). LEN_PLANE(m, n) is that plane. */
#define LEN_PLANE(m, n) ((const __global half *)((m) + 2 * (n)))
#define LEN_PLANE_OUT(m, n) ((__global half *)((m) + 2 * (n)))

/* The three planes (n values apart) of a colour image, VW pixels of row y from column x. */
INLINE void load_row3(const __global float *p, int n, int x, int y, int W, floatV *r, floatV *g, floatV *b,
                      intV *inside)
{
    *r = load_row(p, x, y, W, inside);
    *g = load_row(p + n, x, y, W, inside);
    *b = load_row(p + 2 * n, x, y, W, inside);
}

/* Interleaved RGB (the host's (H,W,3) layout) <-> VW-wide planar vectors, for the `count` (<= VW)
 * whole pixels at p. A full group with VW = 16 is six two-source shuffles (the indices only say which
 * float goes where; clang's __builtin_shufflevector rather than shuffle2, which PoCL 3.0 left a
 * library call, see builtins.h); a partial group (the image's last) and other widths go through private
 * arrays, repeating the last pixel on load and writing only `count` pixels on store. */
INLINE void load_rgb(const __global float *p, int count, floatV *r, floatV *g, floatV *b)
{
#if VW == 1
    *r = p[0];
    *g = p[1];
    *b = p[2];
#else
#if VW == 16
    if (count == VW) {
        const floatV A = VLOAD(p), B = VLOAD(p + 16), C = VLOAD(p + 32);
        *r = __builtin_shufflevector(
            __builtin_shufflevector(A, B, 0, 3, 6, 9, 12, 15, 18, 21, 24, 27, 30, 0, 0, 0, 0, 0), C, 0, 1, 2, 3, 4, 5,
            6, 7, 8, 9, 10, 17, 20, 23, 26, 29);
        *g = __builtin_shufflevector(
            __builtin_shufflevector(A, B, 1, 4, 7, 10, 13, 16, 19, 22, 25, 28, 31, 0, 0, 0, 0, 0), C, 0, 1, 2, 3, 4, 5,
            6, 7, 8, 9, 10, 18, 21, 24, 27, 30);
        *b = __builtin_shufflevector(
            __builtin_shufflevector(A, B, 2, 5, 8, 11, 14, 17, 20, 23, 26, 29, 0, 0, 0, 0, 0, 0), C, 0, 1, 2, 3, 4, 5,
            6, 7, 8, 9, 16, 19, 22, 25, 28, 31);
        return;
    }
#endif
    float x[VW], y[VW], z[VW];
    for (int k = 0; k < VW; ++k) {
        const int c = min(k, count - 1);
        x[k] = p[3 * c];
        y[k] = p[3 * c + 1];
        z[k] = p[3 * c + 2];
    }
    *r = VLOAD(x);
    *g = VLOAD(y);
    *b = VLOAD(z);
#endif
}

INLINE void store_rgb(__global float *p, int count, floatV r, floatV g, floatV b)
{
#if VW == 1
    p[0] = r;
    p[1] = g;
    p[2] = b;
#else
#if VW == 16
    if (count == VW) {
        VSTORE(
            __builtin_shufflevector(__builtin_shufflevector(r, g, 0, 16, 0, 1, 17, 0, 2, 18, 0, 3, 19, 0, 4, 20, 0, 5),
                                    b, 0, 1, 16, 3, 4, 17, 6, 7, 18, 9, 10, 19, 12, 13, 20, 15),
            p);
        VSTORE(__builtin_shufflevector(
                   __builtin_shufflevector(r, g, 21, 0, 6, 22, 0, 7, 23, 0, 8, 24, 0, 9, 25, 0, 10, 26), b, 0, 21, 2, 3,
                   22, 5, 6, 23, 8, 9, 24, 11, 12, 25, 14, 15),
               p + 16);
        VSTORE(__builtin_shufflevector(
                   __builtin_shufflevector(r, g, 0, 11, 27, 0, 12, 28, 0, 13, 29, 0, 14, 30, 0, 15, 31, 0), b, 26, 1, 2,
                   27, 4, 5, 28, 7, 8, 29, 10, 11, 30, 13, 14, 31),
               p + 32);
        return;
    }
#endif
    float x[VW], y[VW], z[VW];
    VSTORE(r, x);
    VSTORE(g, y);
    VSTORE(b, z);
    for (int k = 0; k < count; ++k) {
        p[3 * k] = x[k];
        p[3 * k + 1] = y[k];
        p[3 * k + 2] = z[k];
    }
#endif
}

#if VW == 1
#define VSTORE_HALF(v, p) vstore_half((v), 0, (p))
#else
#define VSTORE_HALF(v, p) SVGF_VSTORE_HALF(v, p)
#endif

/* Store the lanes of v that fall inside the row (as float, as half). */
#define STORE_ROW_AS(NAME, T, STOREV, STORE1)                      \
    INLINE void NAME(__global T *p, int x, int y, int W, floatV v) \
    {                                                              \
        __global T *row = p + (size_t)y * W;                       \
        if (x + VW <= W) {                                         \
            STOREV(v, row + x);                                    \
            return;                                                \
        }                                                          \
        float tmp[VW];                                             \
        VSTORE(v, tmp);                                            \
        for (int i = 0; x + i < W; ++i)                            \
            STORE1(tmp[i], row + x + i);                           \
    }
#define STORE_SCALAR(v, q) (*(q) = (v))
#define STORE_FLOAT_AS_HALF(v, q) vstore_half((v), 0, (q))
/* whole numbers in range only (the history's fractions and exponents) */
#define VSTORE_AS_USHORT(v, q) VSTORE(CONVERT_USHORTV(v), (q))
#define STORE_AS_USHORT(v, q) (*(q) = (ushort)(v))
#define VSTORE_AS_UCHAR(v, q) VSTORE(CONVERT_UCHARV(v), (q))
#define STORE_AS_UCHAR(v, q) (*(q) = (uchar)(v))
STORE_ROW_AS(store_row, float, VSTORE, STORE_SCALAR)
STORE_ROW_AS(store_row_half, half, VSTORE_HALF, STORE_FLOAT_AS_HALF)
STORE_ROW_AS(store_row_ushort, ushort, VSTORE_AS_USHORT, STORE_AS_USHORT)
STORE_ROW_AS(store_row_uchar, uchar, VSTORE_AS_UCHAR, STORE_AS_UCHAR)

INLINE void store_row3(__global float *p, int n, int x, int y, int W, floatV r, floatV g, floatV b)
{
    store_row(p, x, y, W, r);
    store_row(p + n, x, y, W, g);
    store_row(p + 2 * n, x, y, W, b);
}

/* A per-block quantity g (row-major over ceil(W / B) x ceil(H / B) blocks) at pixel (x, y): bilinear
 * between the block centres, clamped at the borders (the temporal gradient's lambda in temporal.cl,
 * the stabiliser's relighting ratio in stabilize.cl). */
INLINE float block_lerp(const __global float *g, int x, int y, int W, int H, int B)
{
    const int GW = (W + B - 1) / B, GH = (H + B - 1) / B;
    const float u = clamp(((float)x + 0.5f) / (float)B - 0.5f, 0.0f, (float)(GW - 1));
    const float v = clamp(((float)y + 0.5f) / (float)B - 0.5f, 0.0f, (float)(GH - 1));
    const int u0 = (int)u, v0 = (int)v, u1 = min(u0 + 1, GW - 1), v1 = min(v0 + 1, GH - 1);
    const float fu = u - (float)u0, fv = v - (float)v0;
    const float top = g[v0 * GW + u0] + fu * (g[v0 * GW + u1] - g[v0 * GW + u0]);
    const float bottom = g[v1 * GW + u0] + fu * (g[v1 * GW + u1] - g[v1 * GW + u0]);
    return top + fv * (bottom - top);
}

#if VW > 1
/* block_lerp at the VW pixels from x0 of row y (lanes past the row's end take its last pixel), lane
 * for lane the same arithmetic; the grid values come by a select per block column the lanes can span
 * ((VW - 1) / B + 3 at most), not by VW scalar calls. */
INLINE floatV block_lerp_row(const __global float *g, int x0, int y, int W, int H, int B)
{
    const int GW = (W + B - 1) / B, GH = (H + B - 1) / B;
    const intV x = min(x0 + LANES, W - 1);
    const floatV u = clamp((CONVERT_FLOATV(x) + 0.5f) / (float)B - 0.5f, 0.0f, (float)(GW - 1));
    const float v = clamp(((float)y + 0.5f) / (float)B - 0.5f, 0.0f, (float)(GH - 1));
    const intV u0 = CONVERT_INTV(u);
    const int v0 = (int)v, v1 = min(v0 + 1, GH - 1);
    const float fv = v - (float)v0;
    /* lane 0's column is the smallest (u grows with x); the others are at most (VW - 1) / B + 1 further
     * (one more column is read, for safety) */
    const int c0 = LANE0(u0), c1 = min(c0 + (VW - 1) / B + 2, GW - 1);
    floatV e00 = 0.0f, e01 = 0.0f, e10 = 0.0f, e11 = 0.0f;
    for (int c = c0; c <= c1; ++c) {
        const int d = min(c + 1, GW - 1); /* block_lerp's u1 where u0 == c */
        const intV m = u0 == c;
        e00 = select(e00, (floatV)(g[v0 * GW + c]), m);
        e01 = select(e01, (floatV)(g[v0 * GW + d]), m);
        e10 = select(e10, (floatV)(g[v1 * GW + c]), m);
        e11 = select(e11, (floatV)(g[v1 * GW + d]), m);
    }
    const floatV fu = u - CONVERT_FLOATV(u0);
    const floatV top = e00 + fu * (e01 - e00), bottom = e10 + fu * (e11 - e10);
    return top + fv * (bottom - top);
}
#else
#define block_lerp_row block_lerp
#endif

/* Row kernels: work-item (g0, g1) owns the VW adjacent pixels from x0 = g0 * VW of row y = g1 (the
 * grid is rounded up to the work-group size, so some work-items own nothing); n = W * H per plane. */
#define ROW_PIXELS(x0, y, n, W, H)                              \
    const int x0 = get_global_id(0) * VW, y = get_global_id(1); \
    if (x0 >= (W) || y >= (H))                                  \
        return;                                                 \
    const int n = (W) * (H)

/* Element-wise kernels see each plane of n pixels as one row of width n: work-item g owns the VW
 * pixels from i0 = g * VW (the last group may be partial; load_row / store_row mask it). */
#define ELEMENTS(i0, count, n)            \
    const int i0 = get_global_id(0) * VW; \
    if (i0 >= (n))                        \
        return;                           \
    const int count = min(VW, (n) - i0)

/* One-sided depth difference with the smaller magnitude (robust at silhouettes); 0 when neither
 * neighbour is a valid surface. Both the scalar and the vector version use exactly this rule. */
INLINE float pick_gradient(float zc, float zm, int okm, float zp, int okp)
{
    float dm = zc - zm, dp = zp - zc;
    if (okm && okp)
        return fabs(dm) <= fabs(dp) ? dm : dp;
    if (okm)
        return dm;
    if (okp)
        return dp;
    return 0.0f;
}

INLINE floatV pick_gradient_v(floatV zc, floatV zm, intV okm, floatV zp, intV okp)
{
    floatV dm = zc - zm, dp = zp - zc;
    floatV both = select(dp, dm, fabs(dm) <= fabs(dp));
    floatV g = select((floatV)(0.0f), dp, okp);
    g = select(g, dm, okm);
    return select(g, both, okm & okp);
}

/* Screen-space depth gradient (dz/dx, dz/dy) at pixel (x, y) of depth plane z. */
INLINE float2 depth_gradient(const __global float *z, int x, int y, int W, int H)
{
    size_t i = (size_t)y * W + x;
    float zc = z[i];
    float zl = x > 0 ? z[i - 1] : MISS_DEPTH, zr = x + 1 < W ? z[i + 1] : MISS_DEPTH;
    float zu = y > 0 ? z[i - W] : MISS_DEPTH, zd = y + 1 < H ? z[i + W] : MISS_DEPTH;
    return (float2)(pick_gradient(zc, zl, !is_miss(zl), zr, !is_miss(zr)),
                    pick_gradient(zc, zu, !is_miss(zu), zd, !is_miss(zd)));
}

/* Vector version for the VW pixels at (x0.., y); zc is their depth. */
INLINE void depth_gradient_v(const __global float *z, int x0, int y, int W, int H, floatV zc, floatV *gx, floatV *gy)
{
    intV inl, inr, dummy;
    floatV zl = load_row(z, x0 - 1, y, W, &inl);
    floatV zr = load_row(z, x0 + 1, y, W, &inr);
    intV okl = inl & (zl < MISS_DEPTH), okr = inr & (zr < MISS_DEPTH);
    *gx = pick_gradient_v(zc, zl, okl, zr, okr);
    floatV zu = y > 0 ? load_row(z, x0, y - 1, W, &dummy) : (floatV)(MISS_DEPTH);
    floatV zd = y + 1 < H ? load_row(z, x0, y + 1, W, &dummy) : (floatV)(MISS_DEPTH);
    *gy = pick_gradient_v(zc, zu, zu < MISS_DEPTH, zd, zd < MISS_DEPTH);
}

/* --- back projection and history clamping (temporal.cl) ------------------------------------------ */

/* The history-tap consistency test: a previous-frame tap at depth zp whose normal has dot product nd
 * with this pixel's is the same surface if it is a hit, its depth is within ztol and the normals agree
 * (the object-id test is the caller's). Scalars give 0/1, vectors 0/-1 lanes. */
#define TAP_CONSISTENT(zp, z, ztol, nd, normal_cos) \
    (((zp) < MISS_DEPTH) & (fabs((zp) - (z)) <= (ztol)) & ((nd) >= (normal_cos)))

INLINE floatV ycocg_y(floatV r, floatV g, floatV b) { return 0.25f * r + 0.5f * g + 0.25f * b; }
INLINE floatV ycocg_co(floatV r, floatV g, floatV b) { return 0.5f * r - 0.5f * b; }
INLINE floatV ycocg_cg(floatV r, floatV g, floatV b) { return -0.25f * r + 0.5f * g - 0.25f * b; }

/* The history clamp box of VW pixels: mu +- k sigma of the YCoCg colour over the hits of each one's
 * (2r+1)^2 window; `lit` is false where that window is black (mean luma 0: it says nothing about the
 * history, which is then kept). One pixel's box is a `ClampBox`. */
typedef struct {
    floatV lo[3], hi[3];
    intV lit;
} ClampBoxV;

typedef struct {
    float3 lo, hi;
    int lit;
} ClampBox;

INLINE ClampBoxV no_clamp_box_v(void)
{
    ClampBoxV b;
    for (int c = 0; c < 3; ++c)
        b.lo[c] = b.hi[c] = 0.0f;
    b.lit = (intV)(0);
    return b;
}

INLINE ClampBoxV clamp_box_v(const __global float *illum, const __global float *depth, int x0, int y, int W, int H,
                             int radius, float k)
{
    const int n = W * H;
    floatV s0 = 0.0f, s1 = 0.0f, s2 = 0.0f, q0 = 0.0f, q1 = 0.0f, q2 = 0.0f, cnt = 0.0f;
    for (int dy = -radius; dy <= radius; ++dy) {
        const int yy = y + dy;
        if (yy < 0 || yy >= H)
            continue;
        for (int dx = -radius; dx <= radius; ++dx) {
            intV inside;
            const floatV zz = load_row(depth, x0 + dx, yy, W, &inside);
            const floatV r = load_row(illum, x0 + dx, yy, W, &inside);
            const floatV g = load_row(illum + n, x0 + dx, yy, W, &inside);
            const floatV b = load_row(illum + 2 * n, x0 + dx, yy, W, &inside);
            const floatV w = select((floatV)(0.0f), (floatV)(1.0f), inside & (zz < MISS_DEPTH));
            const floatV a0 = ycocg_y(r, g, b), a1 = ycocg_co(r, g, b), a2 = ycocg_cg(r, g, b);
            s0 += w * a0;
            s1 += w * a1;
            s2 += w * a2;
            q0 += w * (a0 * a0);
            q1 += w * (a1 * a1);
            q2 += w * (a2 * a2);
            cnt += w;
        }
    }
    cnt = fmax(cnt, 1.0f);
    s0 /= cnt;
    s1 /= cnt;
    s2 /= cnt;
    const floatV d0 = k * sqrt(fmax(q0 / cnt - s0 * s0, 0.0f)), d1 = k * sqrt(fmax(q1 / cnt - s1 * s1, 0.0f)),
                 d2 = k * sqrt(fmax(q2 / cnt - s2 * s2, 0.0f));
    ClampBoxV box;
    box.lo[0] = s0 - d0;
    box.lo[1] = s1 - d1;
    box.lo[2] = s2 - d2;
    box.hi[0] = s0 + d0;
    box.hi[1] = s1 + d1;
    box.hi[2] = s2 + d2;
    box.lit = s0 > 0.0f;
    return box;
}

/* Lane k of a box (for the per-pixel path). */
INLINE ClampBox clamp_box_lane(const ClampBoxV b, int k)
{
    ClampBox out;
#if VW == 1
    out.lo = (float3)(b.lo[0], b.lo[1], b.lo[2]);
    out.hi = (float3)(b.hi[0], b.hi[1], b.hi[2]);
    out.lit = b.lit;
#else
    float t[6][VW];
    int lit[VW];
    for (int c = 0; c < 3; ++c) {
        VSTORE(b.lo[c], t[c]);
        VSTORE(b.hi[c], t[3 + c]);
    }
    VSTORE(b.lit, lit);
    out.lo = (float3)(t[0][k], t[1][k], t[2][k]);
    out.hi = (float3)(t[3][k], t[4][k], t[5][k]);
    out.lit = lit[k];
#endif
    return out;
}

/* Each channel's half-width of the box raised to at least `s` (the history's own spread,
 * clamp_history_sigma times its luminance sigma) in the lanes of `use` (histories of at least
 * clamp_history_min frames); the box keeps its centre. One pixel's: widen_box. */
INLINE ClampBoxV widen_box_v(ClampBoxV b, floatV s, intV use)
{
    for (int k = 0; k < 3; ++k) {
        const floatV c = 0.5f * (b.lo[k] + b.hi[k]), d = fmax(0.5f * (b.hi[k] - b.lo[k]), s);
        b.lo[k] = select(b.lo[k], c - d, use);
        b.hi[k] = select(b.hi[k], c + d, use);
    }
    return b;
}

INLINE ClampBox widen_box(ClampBox b, float s, int use)
{
    if (use) {
        const float3 c = 0.5f * (b.lo + b.hi), d = fmax(0.5f * (b.hi - b.lo), (float3)(s));
        b.lo = c - d;
        b.hi = c + d;
    }
    return b;
}

/* One pixel's RGB as YCoCg (the scalar form of ycocg_y / ycocg_co / ycocg_cg). */
INLINE float3 ycocg3(float3 v)
{
    return (float3)(0.25f * v.x + 0.5f * v.y + 0.25f * v.z, 0.5f * v.x - 0.5f * v.z,
                    -0.25f * v.x + 0.5f * v.y - 0.25f * v.z);
}

/* The history colour clamped into the box, in YCoCg, where the box is lit (one pixel, VW pixels). */
INLINE float3 clamp_to_box(float3 c, const ClampBox b)
{
    if (!b.lit)
        return c;
    const float3 a = clamp(ycocg3(c), b.lo, b.hi);
    const float y = a.x, co = a.y, cg = a.z;
    return (float3)(y + co - cg, y + cg, y - co - cg);
}

INLINE void clamp_to_box_v(floatV *r, floatV *g, floatV *b, const ClampBoxV box)
{
    const floatV y = clamp(ycocg_y(*r, *g, *b), box.lo[0], box.hi[0]);
    const floatV co = clamp(ycocg_co(*r, *g, *b), box.lo[1], box.hi[1]);
    const floatV cg = clamp(ycocg_cg(*r, *g, *b), box.lo[2], box.hi[2]);
    *r = select(*r, y + co - cg, box.lit);
    *g = select(*g, y + cg, box.lit);
    *b = select(*b, y - co - cg, box.lit);
}

/* --- back projection, per pixel (temporal.cl, stabilize.cl) -------------------------------------- */

INLINE float3 load3h(const __global half *p, int i, int n)
{
    return (float3)(vload_half(0, p + i), vload_half(0, p + n + i), vload_half(0, p + 2 * n + i));
}

/* Where pixel (x, y) was in the previous frame, and what a history tap there must match. */
typedef struct {
    float3 nc;     /* this pixel's normal */
    uint idc;      /* its object id (0 without ids) */
    float z, ztol; /* its depth and the depth test's tolerance */
    float qx, qy;  /* q = p + motion, in pixels with centres at +0.5 */
    float bx, by;  /* the 2x2 footprint's top-left tap */
    float fx, fy;  /* bilinear weights of its right and bottom taps */
} Reprojection;

INLINE Reprojection reproject(int x, int y, int W, int H, const __global float *depth, const __global half *normal,
                              const __global ushort *ids, const __global float *motion, int has_ids, int has_motion,
                              float depth_tol, float depth_rel)
{
    const int n = W * H, i = y * W + x;
    Reprojection r;
    r.nc = load3h(normal, i, n);
    r.idc = has_ids ? ids[i] : 0u;
    r.z = depth[i];
    const float2 g = depth_gradient(depth, x, y, W, H);
    r.ztol = depth_tol * (fabs(g.x) + fabs(g.y)) + depth_rel * r.z;
    const float2 mv = has_motion ? (float2)(motion[2 * i], motion[2 * i + 1]) : (float2)(0.0f);
    r.qx = (float)x + 0.5f + mv.x;
    r.qy = (float)y + 0.5f + mv.y;
    r.bx = floor(r.qx - 0.5f);
    r.by = floor(r.qy - 0.5f);
    r.fx = r.qx - 0.5f - r.bx;
    r.fy = r.qy - 0.5f - r.by;
    return r;
}

/* Tap t (0..3) of the 2x2 footprint: its pixel, and its bilinear weight. */
INLINE int2 footprint_tap(const Reprojection r, int t) { return (int2)((int)r.bx + (t & 1), (int)r.by + (t >> 1)); }
INLINE float footprint_weight(const Reprojection r, int t)
{
    return ((t & 1) ? r.fx : 1.0f - r.fx) * ((t >> 1) ? r.fy : 1.0f - r.fy);
}

/* Whether previous-frame pixel j is the same surface (TAP_CONSISTENT and, with ids, the same object). */
INLINE int tap_matches(const Reprojection r, int j, int n, const __global float *prev_depth,
                       const __global half *prev_normal, const __global ushort *prev_ids, int has_ids, float normal_cos)
{
    return TAP_CONSISTENT(prev_depth[j], r.z, r.ztol, dot(r.nc, load3h(prev_normal, j, n)), normal_cos) &&
           !(has_ids && prev_ids[j] != r.idc);
}

/* Tap t of back-projection pass `pass` of one pixel (0: the 2x2 bilinear footprint, 4 taps; 1: the 3x3
 * pixels around q, 9 taps, equal weights): 1 with its index *j in the previous frame and its weight *w
 * when it lies inside the frame and passes tap_matches, else 0. */
INLINE int history_tap(const Reprojection r, int pass, int t, int W, int H, int n, const __global float *prev_depth,
                       const __global half *prev_normal, const __global ushort *prev_ids, int has_ids, float normal_cos,
                       int *j, float *w)
{
    const int2 q = pass ? (int2)((int)floor(r.qx) + t % 3 - 1, (int)floor(r.qy) + t / 3 - 1) : footprint_tap(r, t);
    if (q.x < 0 || q.y < 0 || q.x >= W || q.y >= H)
        return 0;
    *j = q.y * W + q.x;
    if (!tap_matches(r, *j, n, prev_depth, prev_normal, prev_ids, has_ids, normal_cos))
        return 0;
    *w = pass ? 1.0f : footprint_weight(r, t);
    return 1;
}

/* --- motion, per row (temporal.cl, albedo.cl) -------------------------------------------------- */

/* Motion of the VW pixels at (x0.., y): interleaved (x, y) pairs, split with even/odd swizzles. */
INLINE void load_motion(const __global float *motion, int x0, int y, int W, floatV *mx, floatV *my)
{
    const __global float *p = motion + 2 * ((size_t)y * W + x0);
#if VW == 1
    *mx = p[0];
    *my = p[1];
#else
    if (x0 + VW <= W) {
        const floatV a = VLOAD(p), b = VLOAD(p + VW);
        *mx = (floatV)(a.even, b.even);
        *my = (floatV)(a.odd, b.odd);
    } else {
        float tx[VW], ty[VW];
        for (int k = 0; k < VW; ++k) {
            const int c = min(k, W - 1 - x0);
            tx[k] = p[2 * c];
            ty[k] = p[2 * c + 1];
        }
        *mx = VLOAD(tx);
        *my = VLOAD(ty);
    }
#endif
}

/* --- back projection, per row of VW pixels (temporal.cl, albedo.cl, gradient.cl) ---------------- */

/* Where the VW pixels of row y from x0 were in the previous frame: the top-left taps of their 2x2
 * footprints are (ix0 + lane, iy0) when the footprints are VW adjacent columns of one row
 * (`coherent`: every fetch is then a vector load), with the bilinear weights fx, fy. */
typedef struct {
    floatV fx, fy;
    int ix0, iy0, coherent;
} RowFootprint;

INLINE RowFootprint row_footprint(const __global float *motion, int has_motion, int x0, int y, int W)
{
    floatV mx = 0.0f, my = 0.0f;
    if (has_motion)
        load_motion(motion, x0, y, W, &mx, &my);
    const floatV qx = CONVERT_FLOATV((intV)(x0) + LANES) + 0.5f + mx, qy = (float)y + 0.5f + my;
    const floatV bx = floor(qx - 0.5f), by = floor(qy - 0.5f);
    const intV ix = CONVERT_INTV(bx), iy = CONVERT_INTV(by);
    RowFootprint f;
    f.fx = qx - 0.5f - bx;
    f.fy = qy - 0.5f - by;
    f.ix0 = LANE0(ix);
    f.iy0 = LANE0(iy);
    f.coherent = ALL((ix == (intV)(f.ix0) + LANES) & (iy == (intV)(f.iy0)));
    return f;
}

/* This row's surface as the back-projection tests see it: hits, depth and its tolerance, normal, id. */
typedef struct {
    floatV z, ztol, nx, ny, nz;
    intV hit, id;
} RowSurface;

INLINE RowSurface row_surface(const __global float *depth, const __global half *normal, const __global ushort *ids,
                              int has_ids, int x0, int y, int W, int H, floatV z, intV hit, float depth_tol,
                              float depth_rel)
{
    const int n = W * H;
    RowSurface s;
    s.z = z;
    s.hit = hit;
    s.nx = load_row_half(normal, x0, y, W);
    s.ny = load_row_half(normal + n, x0, y, W);
    s.nz = load_row_half(normal + 2 * n, x0, y, W);
    s.id = has_ids ? load_row_id(ids, x0, y, W) : (intV)(0);
    floatV gx, gy;
    depth_gradient_v(depth, x0, y, W, H, z, &gx, &gy);
    s.ztol = depth_tol * (fabs(gx) + fabs(gy)) + depth_rel * z;
    return s;
}

/* The bilinear weight of tap t (0..3) at (tx, ty) of every lane's footprint, 0 where the tap is
 * outside or not the same surface (TAP_CONSISTENT and, with ids, the same object). */
INLINE floatV row_tap_weight(const RowSurface s, const RowFootprint f, int t, int tx, int ty,
                             const __global float *prev_depth, const __global half *prev_normal,
                             const __global ushort *prev_ids, int has_ids, float normal_cos, int W, int n)
{
    intV inside;
    const floatV zp = load_row(prev_depth, tx, ty, W, &inside);
    const floatV nd = s.nx * load_row_half(prev_normal, tx, ty, W) + s.ny * load_row_half(prev_normal + n, tx, ty, W) +
                      s.nz * load_row_half(prev_normal + 2 * n, tx, ty, W);
    intV ok = s.hit & inside & TAP_CONSISTENT(zp, s.z, s.ztol, nd, normal_cos);
    if (has_ids)
        ok &= load_row_id(prev_ids, tx, ty, W) == s.id;
    return select((floatV)(0.0f), ((t & 1) ? f.fx : 1.0f - f.fx) * ((t >> 1) ? f.fy : 1.0f - f.fy), ok);
}

#endif
