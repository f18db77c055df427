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
 */
#ifndef SVGF_COMMON_H
#define SVGF_COMMON_H

#ifndef VW
#error "VW (pixels per work-item) must be defined by the host"
#endif

#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)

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
#define CONVERT_INTV CAT(convert_int, VW)
#define CONVERT_FLOATV CAT(convert_float, VW)
typedef CAT(float, VW) floatV;
typedef CAT(int, VW) intV;
#define VLOAD(p) CAT(vload, VW)(0, (p))
#define VSTORE(v, p) CAT(vstore, VW)((v), 0, (p))
#define VLOAD_HALF(p) CAT(vload_half, VW)(0, (p))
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

inline float luminance(float r, float g, float b) { return LUM_R * r + LUM_G * g + LUM_B * b; }
inline floatV luminance_v(floatV r, floatV g, floatV b) { return LUM_R * r + LUM_G * g + LUM_B * b; }

/* 2^max(x, WEIGHT_EXP2_MIN) for x <= 127. WEIGHT_EXP2_MIN (a host define, about -50) floors the
 * edge-stopping weights: 2^-50 is nothing beside the centre's weight, and the floor keeps w and w^2
 * out of the denormal range, where x86 arithmetic is ~100x slower. Round-to-nearest range
 * reduction, then the degree-6 Taylor series of 2^f = e^(f ln 2) on [-1/2, 1/2] (relative error
 * < 2e-7). Written out because PoCL's vector exp is a library call that costs as much as the rest
 * of an à-trous tap. The coefficients are (ln 2)^k / k!, not tuning constants. */
inline floatV fast_exp2(floatV x)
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

/* b^e for an integer e >= 0 by repeated squaring (exact same products as the numpy twin). */
inline floatV pow_int(floatV b, int e)
{
    floatV r = 1.0f;
    for (; e; e >>= 1) {
        if (e & 1)
            r *= b;
        b *= b;
    }
    return r;
}

/* The edge-stopping weight max(0, nd)^sigma_n * exp(-wz - wl) shared by the variance estimate
 * and the à-trous filter. sigma_n is the build constant SIGMA_NORMAL (DenoiserSettings.sigma_normal),
 * so the squaring loop unrolls. */
#ifdef SIGMA_NORMAL
inline floatV edge_weight(floatV nd, floatV wz, floatV wl)
{
    return pow_int(fmax(nd, 0.0f), SIGMA_NORMAL) * fast_exp2(-(wz + wl) * M_LOG2E_F);
}
#endif

inline int is_miss(float z) { return !(z < MISS_DEPTH); }

/* Lanes of x0 + LANES inside [0, W). */
inline intV lanes_inside(int x0, int W)
{
    intV xs = (intV)(x0) + LANES;
    return (xs >= 0) & (xs < W);
}

/* VW consecutive values of row y of plane p starting at column x (which may stick out of the
 * image): one vector load when the segment is inside, else a clamped gather. *inside gets the
 * lanes whose column is inside [0, W). */
inline floatV load_row(const __global float *p, int x, int y, int W, intV *inside)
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

inline floatV load_row_half(const __global half *p, int x, int y, int W)
{
    const __global half *row = p + (size_t)y * W;
    if (x >= 0 && x + VW <= W)
        return VLOAD_HALF(row + x);
    float tmp[VW];
    for (int i = 0; i < VW; ++i)
        tmp[i] = vload_half(0, row + clamp(x + i, 0, W - 1));
    return VLOAD(tmp);
}

inline intV load_row_int(const __global int *p, int x, int y, int W)
{
    const __global int *row = p + (size_t)y * W;
    if (x >= 0 && x + VW <= W)
        return VLOAD(row + x);
    int tmp[VW];
    for (int i = 0; i < VW; ++i)
        tmp[i] = row[clamp(x + i, 0, W - 1)];
    return VLOAD(tmp);
}

/* Interleaved RGB (the host's (H,W,3) layout) <-> VW-wide planar vectors, for VW whole pixels at p.
 * With VW = 16, six two-source shuffles (the index vectors only say which float goes where); other
 * widths go through private arrays. */
inline void load_rgb(const __global float *p, floatV *r, floatV *g, floatV *b)
{
#if VW == 1
    *r = p[0];
    *g = p[1];
    *b = p[2];
#elif VW == 16
    const floatV A = VLOAD(p), B = VLOAD(p + 16), C = VLOAD(p + 32);
    *r = shuffle2(shuffle2(A, B, (uint16)(0, 3, 6, 9, 12, 15, 18, 21, 24, 27, 30, 0, 0, 0, 0, 0)), C,
                  (uint16)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 17, 20, 23, 26, 29));
    *g = shuffle2(shuffle2(A, B, (uint16)(1, 4, 7, 10, 13, 16, 19, 22, 25, 28, 31, 0, 0, 0, 0, 0)), C,
                  (uint16)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 18, 21, 24, 27, 30));
    *b = shuffle2(shuffle2(A, B, (uint16)(2, 5, 8, 11, 14, 17, 20, 23, 26, 29, 0, 0, 0, 0, 0, 0)), C,
                  (uint16)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 16, 19, 22, 25, 28, 31));
#else
    float x[VW], y[VW], z[VW];
    for (int k = 0; k < VW; ++k) {
        x[k] = p[3 * k];
        y[k] = p[3 * k + 1];
        z[k] = p[3 * k + 2];
    }
    *r = VLOAD(x);
    *g = VLOAD(y);
    *b = VLOAD(z);
#endif
}

inline void store_rgb(__global float *p, floatV r, floatV g, floatV b)
{
#if VW == 1
    p[0] = r;
    p[1] = g;
    p[2] = b;
#elif VW == 16
    VSTORE(shuffle2(shuffle2(r, g, (uint16)(0, 16, 0, 1, 17, 0, 2, 18, 0, 3, 19, 0, 4, 20, 0, 5)), b,
                    (uint16)(0, 1, 16, 3, 4, 17, 6, 7, 18, 9, 10, 19, 12, 13, 20, 15)), p);
    VSTORE(shuffle2(shuffle2(r, g, (uint16)(21, 0, 6, 22, 0, 7, 23, 0, 8, 24, 0, 9, 25, 0, 10, 26)), b,
                    (uint16)(0, 21, 2, 3, 22, 5, 6, 23, 8, 9, 24, 11, 12, 25, 14, 15)), p + 16);
    VSTORE(shuffle2(shuffle2(r, g, (uint16)(0, 11, 27, 0, 12, 28, 0, 13, 29, 0, 14, 30, 0, 15, 31, 0)), b,
                    (uint16)(26, 1, 2, 27, 4, 5, 28, 7, 8, 29, 10, 11, 30, 13, 14, 31)), p + 32);
#else
    float x[VW], y[VW], z[VW];
    VSTORE(r, x);
    VSTORE(g, y);
    VSTORE(b, z);
    for (int k = 0; k < VW; ++k) {
        p[3 * k] = x[k];
        p[3 * k + 1] = y[k];
        p[3 * k + 2] = z[k];
    }
#endif
}

#if VW == 1
#define VSTORE_HALF(v, p) vstore_half((v), 0, (p))
#else
#define VSTORE_HALF(v, p) CAT(vstore_half, VW)((v), 0, (p))
#endif

/* Store the lanes of v that fall inside the row. */
inline void store_row(__global float *p, int x, int y, int W, floatV v)
{
    __global float *row = p + (size_t)y * W;
    if (x + VW <= W) {
        VSTORE(v, row + x);
        return;
    }
    float tmp[VW];
    VSTORE(v, tmp);
    for (int i = 0; x + i < W; ++i)
        row[x + i] = tmp[i];
}

/* One-sided depth difference with the smaller magnitude (robust at silhouettes); 0 when neither
 * neighbour is a valid surface. Both the scalar and the vector version use exactly this rule. */
inline float pick_gradient(float zc, float zm, int okm, float zp, int okp)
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

inline floatV pick_gradient_v(floatV zc, floatV zm, intV okm, floatV zp, intV okp)
{
    floatV dm = zc - zm, dp = zp - zc;
    floatV both = select(dp, dm, fabs(dm) <= fabs(dp));
    floatV g = select((floatV)(0.0f), dp, okp);
    g = select(g, dm, okm);
    return select(g, both, okm & okp);
}

/* Screen-space depth gradient (dz/dx, dz/dy) at pixel (x, y) of depth plane z. */
inline float2 depth_gradient(const __global float *z, int x, int y, int W, int H)
{
    size_t i = (size_t)y * W + x;
    float zc = z[i];
    float zl = x > 0 ? z[i - 1] : MISS_DEPTH, zr = x + 1 < W ? z[i + 1] : MISS_DEPTH;
    float zu = y > 0 ? z[i - W] : MISS_DEPTH, zd = y + 1 < H ? z[i + W] : MISS_DEPTH;
    return (float2)(pick_gradient(zc, zl, !is_miss(zl), zr, !is_miss(zr)),
                    pick_gradient(zc, zu, !is_miss(zu), zd, !is_miss(zd)));
}

/* Vector version for the VW pixels at (x0.., y); zc is their depth. */
inline void depth_gradient_v(const __global float *z, int x0, int y, int W, int H, floatV zc,
                             floatV *gx, floatV *gy)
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

#endif
