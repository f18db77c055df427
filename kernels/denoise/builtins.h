/* Inline replacements of the OpenCL built-ins the vectorised kernels use on every tap, for VW > 1
 * (CPUs). Included by common.h before anything else; kernels keep calling select, fmax, clamp, ...
 * by their standard names.
 *
 * Why: PoCL's CPU driver links every kernel with a built-in library compiled for a fixed CPU (the
 * variant nearest the host: "haswell" on an AMD Zen 3, "skylake-avx512" on Intel AVX-512 parts).
 * PoCL 3.1 (Debian's) compiles the kernel for that same CPU and LLVM inlines the library; PoCL 3.0
 * (pip's pocl-binary-distribution, the fresh-install default) compiles the kernel for the host's own
 * name ("znver3", "rocketlake"), and LLVM then refuses to inline any library function into it. Every
 * vload16, select, fmax, fabs, mad, clamp and convert_int16 became a call taking its 16-wide vectors
 * through the stack (441 calls in atrous.so on a Zen 3, 15 of them per tap), and every kernel took
 * 2-4x the time it takes with PoCL 3.1. Written here, they are ordinary code of the kernel and
 * compile to the same instructions with both.
 *
 * Each replacement has the built-in's semantics for the values the kernels pass (OpenCL C 1.2 §6.12):
 *   select(a, b, c)   vectors: b where c's sign bit is set, else a (the vector ?: is defined as this);
 *                     scalars: c != 0 ? b : a
 *   fmax/fmin(x, y)   x if x > y (fmax) or x < y (fmin), else y: the non-NaN operand when exactly
 *                     one is NaN, and y on ties (fmax(+0, -0) is -0), as PoCL's built-ins and C's fmax
 *   max/min(x, y)     x if x > y (max) or x < y (min), else y (floats: as PoCL's, which are its fmax
 *                     and fmin; NaN is undefined for them)
 *   clamp(x, lo, hi)  fmin(fmax(x, lo), hi) for floats, min(max(x, lo), hi) for integers
 *   fabs(x)           x with its sign bit cleared
 *   mad(a, b, c)      a * b + c, which the compiler fuses into one FMA where the target has it (the
 *                     built-in may be either; PoCL's rounds the product first)
 *   vload4 / vstore4  unaligned 4-wide loads and stores at an element offset (element alignment);
 *                     common.h's VLOAD / VSTORE (VW wide) use the same element-aligned moves
 *   copysign(x, y)    x's magnitude with y's sign bit
 *   vload_half / vstore_half and common.h's VW-wide VLOAD_HALF / VSTORE_HALF: F16C conversions
 *                     (vcvtph2ps, vcvtps2ph with round-to-nearest-even, the built-in's rounding) with
 *                     VW 8 or 16 where the target has F16C, else the built-ins
 *   common.h's CONVERT_*V  C conversions (__builtin_convertvector), as convert_*N without _sat: float
 *                     to int rounds toward zero, int to float to nearest, int to ushort/uchar truncates;
 *                     float to ushort/uchar is undefined out of range, as the built-in is (the kernels
 *                     convert values already clamped to the type's range)
 *   ldexp(x, e)       x * 2^e for |e| <= 252, as two power-of-two products: exact while x 2^(e/2)
 *                     is a normal float (the colour history: x >= 2^-16, |e| <= 128)
 *   any, all          the OR / AND of the lanes' sign bits (VW 8 and 16)
 *   dot(a, b)         the sum of the lanes' products, in lane order
 *   sqrt, floor, rint vsqrtps, vroundps (toward -infinity; to nearest even) with VW 8 or 16 where the
 *                     target has AVX (scalars: __builtin_sqrtf, __builtin_floorf, __builtin_rintf),
 *                     else the built-ins
 * The rest stay built-ins: they run once per pixel, not per tap.
 * With VW 1 (GPUs, and SVGF_VECTOR_WIDTH=1 on a CPU) nothing here is defined. */
#ifndef SVGF_BUILTINS_H
#define SVGF_BUILTINS_H

#if VW > 1
#if VW != 4 && VW != 8 && VW != 16
#error "VW must be 1, 4, 8 or 16"
#endif

/* Note: CAT-style pasting expands its arguments first, so CAT(vload_half, VW) after the #define of
 * vload_half below would paste svgf_vload_half_i16; name the built-ins of the fallbacks directly. */
#define SVGF_CAT_(a, b) a##b
#define SVGF_CAT(a, b) SVGF_CAT_(a, b)
#define SVGF_V(T) SVGF_CAT(T, VW)
#define SVGF_FN inline __attribute__((overloadable, always_inline))

/* select, fmax, fmin, max, min, clamp, fabs, mad for one float type VT (with its mask type IT) and
 * one integer type; ?: on vectors tests each lane's sign bit, as select does */
#define SVGF_FLOAT_OPS(VT, IT)                                                                        \
    SVGF_FN VT svgf_select(VT a, VT b, IT c) { return c ? b : a; }                                    \
    SVGF_FN VT svgf_fmax(VT x, VT y) { return (x > y) || (y != y) ? x : y; }                          \
    SVGF_FN VT svgf_fmin(VT x, VT y) { return (x < y) || (y != y) ? x : y; }                          \
    SVGF_FN VT svgf_max(VT x, VT y) { return x > y ? x : y; }                                         \
    SVGF_FN VT svgf_min(VT x, VT y) { return x < y ? x : y; }                                         \
    SVGF_FN VT svgf_clamp(VT x, VT lo, VT hi) { return svgf_fmin(svgf_fmax(x, lo), hi); }             \
    SVGF_FN VT svgf_fabs(VT x) { return __builtin_astype(__builtin_astype(x, IT) & 0x7fffffff, VT); } \
    SVGF_FN VT svgf_mad(VT a, VT b, VT c) { return a * b + c; }
#define SVGF_FLOAT_SCALAR_OPS(VT)                                         \
    SVGF_FN VT svgf_fmax(VT x, float y) { return svgf_fmax(x, (VT)(y)); } \
    SVGF_FN VT svgf_fmin(VT x, float y) { return svgf_fmin(x, (VT)(y)); } \
    SVGF_FN VT svgf_max(VT x, float y) { return svgf_max(x, (VT)(y)); }   \
    SVGF_FN VT svgf_min(VT x, float y) { return svgf_min(x, (VT)(y)); }   \
    SVGF_FN VT svgf_clamp(VT x, float lo, float hi) { return svgf_clamp(x, (VT)(lo), (VT)(hi)); }
#define SVGF_INT_OPS(VT)                                           \
    SVGF_FN VT svgf_select(VT a, VT b, VT c) { return c ? b : a; } \
    SVGF_FN VT svgf_max(VT x, VT y) { return x < y ? y : x; }      \
    SVGF_FN VT svgf_min(VT x, VT y) { return y < x ? y : x; }      \
    SVGF_FN VT svgf_clamp(VT x, VT lo, VT hi) { return svgf_min(svgf_max(x, lo), hi); }
#define SVGF_INT_SCALAR_OPS(VT)                                       \
    SVGF_FN VT svgf_max(VT x, int y) { return svgf_max(x, (VT)(y)); } \
    SVGF_FN VT svgf_min(VT x, int y) { return svgf_min(x, (VT)(y)); } \
    SVGF_FN VT svgf_clamp(VT x, int lo, int hi) { return svgf_clamp(x, (VT)(lo), (VT)(hi)); }

SVGF_FLOAT_OPS(float, int)
SVGF_FLOAT_OPS(float2, int2)
SVGF_FLOAT_OPS(float3, int3)
SVGF_FLOAT_OPS(float4, int4)
SVGF_FLOAT_SCALAR_OPS(float2)
SVGF_FLOAT_SCALAR_OPS(float3)
SVGF_FLOAT_SCALAR_OPS(float4)
SVGF_INT_OPS(int)
SVGF_INT_OPS(int2)
SVGF_INT_OPS(int3)
SVGF_INT_OPS(int4)
SVGF_INT_SCALAR_OPS(int2)
SVGF_INT_SCALAR_OPS(int3)
SVGF_INT_SCALAR_OPS(int4)
#if VW != 4
SVGF_FLOAT_OPS(SVGF_V(float), SVGF_V(int))
SVGF_FLOAT_SCALAR_OPS(SVGF_V(float))
SVGF_INT_OPS(SVGF_V(int))
SVGF_INT_SCALAR_OPS(SVGF_V(int))
#endif
#undef select
#define select svgf_select
#undef fmax
#define fmax svgf_fmax
#undef fmin
#define fmin svgf_fmin
#undef max
#define max svgf_max
#undef min
#define min svgf_min
#undef clamp
#define clamp svgf_clamp
#undef fabs
#define fabs svgf_fabs
#undef mad
#define mad svgf_mad

/* dot */
SVGF_FN float svgf_dot(float2 a, float2 b) { return a.x * b.x + a.y * b.y; }
SVGF_FN float svgf_dot(float3 a, float3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
SVGF_FN float svgf_dot(float4 a, float4 b) { return a.x * b.x + a.y * b.y + a.z * b.z + a.w * b.w; }
#undef dot
#define dot svgf_dot

/* ldexp(x, e) = x * 2^e as two exact power-of-two products, for |e| <= 252 (the kernels pass the
 * colour history's exponents, within +-HISTORY_EXP_MAX) */
#define SVGF_LDEXP(VT, IT)                                                                            \
    SVGF_FN VT svgf_ldexp(VT x, IT e)                                                                 \
    {                                                                                                 \
        const IT h = e >> 1;                                                                          \
        return x * __builtin_astype((h + 127) << 23, VT) * __builtin_astype((e - h + 127) << 23, VT); \
    }
SVGF_LDEXP(float, int)
SVGF_LDEXP(float3, int3)
#if VW != 4
SVGF_LDEXP(SVGF_V(float), SVGF_V(int))
#else
SVGF_LDEXP(float4, int4)
#endif
SVGF_FN float3 svgf_ldexp(float3 x, int e) { return svgf_ldexp(x, (int3)(e)); }
#undef ldexp
#define ldexp svgf_ldexp

/* any, all: OR / AND of the lanes' sign bits, halving the vector */
#if VW == 8 || VW == 16
SVGF_FN int svgf_any(int8 m)
{
    const int4 b = m.lo | m.hi;
    const int2 c = b.lo | b.hi;
    return (c.x | c.y) < 0;
}
SVGF_FN int svgf_all(int8 m)
{
    const int4 b = m.lo & m.hi;
    const int2 c = b.lo & b.hi;
    return (c.x & c.y) < 0;
}
#endif
#if VW == 16
SVGF_FN int svgf_any(int16 m) { return svgf_any(m.lo | m.hi); }
SVGF_FN int svgf_all(int16 m) { return svgf_all(m.lo & m.hi); }
#endif
#if VW == 8 || VW == 16
#undef any
#define any svgf_any
#undef all
#define all svgf_all
#endif

/* sqrt, floor, rint: VW lanes 8 at a time with AVX (vsqrtps, vroundps); scalars through clang's built-ins */
#if defined(__AVX__) && (VW == 8 || VW == 16)
SVGF_FN float svgf_floor(float x) { return __builtin_floorf(x); }
#define SVGF_ROUND_DOWN 0x9 /* vroundps immediate: toward -infinity, no inexact exception */
#if VW == 8
SVGF_FN float8 svgf_sqrt(float8 x) { return __builtin_ia32_sqrtps256(x); }
SVGF_FN float8 svgf_floor(float8 x) { return __builtin_ia32_roundps256(x, SVGF_ROUND_DOWN); }
#else
SVGF_FN float16 svgf_sqrt(float16 x)
{
    return (float16)(__builtin_ia32_sqrtps256(x.lo), __builtin_ia32_sqrtps256(x.hi));
}
SVGF_FN float16 svgf_floor(float16 x)
{
    return (float16)(__builtin_ia32_roundps256(x.lo, SVGF_ROUND_DOWN),
                     __builtin_ia32_roundps256(x.hi, SVGF_ROUND_DOWN));
}
#endif
SVGF_FN float svgf_sqrt(float x) { return __builtin_sqrtf(x); }
SVGF_FN float2 svgf_sqrt(float2 x) { return (float2)(__builtin_sqrtf(x.x), __builtin_sqrtf(x.y)); }
SVGF_FN float3 svgf_sqrt(float3 x)
{
    return (float3)(__builtin_sqrtf(x.x), __builtin_sqrtf(x.y), __builtin_sqrtf(x.z));
}
SVGF_FN float4 svgf_sqrt(float4 x) { return __builtin_ia32_sqrtps(x); }
SVGF_FN float2 svgf_floor(float2 x) { return (float2)(__builtin_floorf(x.x), __builtin_floorf(x.y)); }
SVGF_FN float3 svgf_floor(float3 x)
{
    return (float3)(__builtin_floorf(x.x), __builtin_floorf(x.y), __builtin_floorf(x.z));
}
SVGF_FN float4 svgf_floor(float4 x) { return __builtin_ia32_roundps(x, SVGF_ROUND_DOWN); }
#define SVGF_ROUND_EVEN 0x8 /* vroundps immediate: to nearest even, no inexact exception */
SVGF_FN float svgf_rint(float x) { return __builtin_rintf(x); }
SVGF_FN float4 svgf_rint(float4 x) { return __builtin_ia32_roundps(x, SVGF_ROUND_EVEN); }
#if VW == 8
SVGF_FN float8 svgf_rint(float8 x) { return __builtin_ia32_roundps256(x, SVGF_ROUND_EVEN); }
#else
SVGF_FN float16 svgf_rint(float16 x)
{
    return (float16)(__builtin_ia32_roundps256(x.lo, SVGF_ROUND_EVEN),
                     __builtin_ia32_roundps256(x.hi, SVGF_ROUND_EVEN));
}
#endif
#undef rint
#define rint svgf_rint
#undef sqrt
#define sqrt svgf_sqrt
#undef floor
#define floor svgf_floor
#endif

/* vloadN, vstoreN: element-aligned vector types, so the compiler emits unaligned vector moves */
#define SVGF_UNALIGNED(T) typedef SVGF_V(T) SVGF_CAT(svgf_u_, T) __attribute__((aligned(sizeof(T))));
SVGF_UNALIGNED(float)
SVGF_UNALIGNED(int)
SVGF_UNALIGNED(ushort)
SVGF_UNALIGNED(uchar)
#define SVGF_LOADSTORE(T, AS)                                                                   \
    SVGF_FN SVGF_V(T) svgf_vload(const AS T *p) { return *(const AS SVGF_CAT(svgf_u_, T) *)p; } \
    SVGF_FN void svgf_vstore(SVGF_V(T) v, AS T *p) { *(AS SVGF_CAT(svgf_u_, T) *)p = v; }
#define SVGF_LOADSTORE_ALL(AS) \
    SVGF_LOADSTORE(float, AS)  \
    SVGF_LOADSTORE(int, AS)    \
    SVGF_LOADSTORE(ushort, AS) \
    SVGF_LOADSTORE(uchar, AS)
SVGF_LOADSTORE_ALL(__global)
SVGF_LOADSTORE_ALL(__private)
typedef float4 svgf_u_float4 __attribute__((aligned(sizeof(float))));
SVGF_FN float4 svgf_vload4(size_t i, const __global float *p) { return *(const __global svgf_u_float4 *)(p + 4 * i); }
SVGF_FN void svgf_vstore4(float4 v, size_t i, __global float *p) { *(__global svgf_u_float4 *)(p + 4 * i) = v; }
#undef vload4
#define vload4 svgf_vload4
#undef vstore4
#define vstore4 svgf_vstore4
SVGF_FN float svgf_copysign(float x, float y)
{
    return as_float((as_int(x) & 0x7fffffff) | (as_int(y) & (int)0x80000000));
}
#undef copysign
#define copysign svgf_copysign
#define SVGF_VLOAD(p) svgf_vload(p)
#define SVGF_VSTORE(v, p) svgf_vstore((v), (p))

/* vload_halfN, vstore_halfN through F16C, 8 lanes at a time */
#if defined(__F16C__) && (VW == 8 || VW == 16)
typedef short8 svgf_u_half8 __attribute__((aligned(2)));
SVGF_FN float8 svgf_half8_load(const __global half *p)
{
    return __builtin_ia32_vcvtph2ps256(*(const __global svgf_u_half8 *)p);
}
SVGF_FN void svgf_half8_store(float8 v, __global half *p)
{
    *(__global svgf_u_half8 *)p = __builtin_ia32_vcvtps2ph256(v, 0); /* 0: round to nearest even */
}
#if VW == 8
SVGF_FN float8 svgf_vload_half(const __global half *p) { return svgf_half8_load(p); }
SVGF_FN void svgf_vstore_half(float8 v, __global half *p) { svgf_half8_store(v, p); }
#else
SVGF_FN float16 svgf_vload_half(const __global half *p)
{
    return (float16)(svgf_half8_load(p), svgf_half8_load(p + 8));
}
SVGF_FN void svgf_vstore_half(float16 v, __global half *p)
{
    svgf_half8_store(v.lo, p);
    svgf_half8_store(v.hi, p + 8);
}
#endif
SVGF_FN float svgf_load_half1(const __global half *p)
{
    const float4 f = __builtin_ia32_vcvtph2ps((short8)(*(const __global short *)p, 0, 0, 0, 0, 0, 0, 0));
    return f.s0;
}
SVGF_FN void svgf_store_half1(float v, __global half *p)
{
    const short8 h = __builtin_ia32_vcvtps2ph((float4)(v), 0); /* 0: round to nearest even */
    *(__global short *)p = h.s0;
}
SVGF_FN float svgf_vload_half_i(size_t i, const __global half *p) { return svgf_load_half1(p + i); }
SVGF_FN void svgf_vstore_half_i(float v, size_t i, __global half *p) { svgf_store_half1(v, p + i); }
#undef vload_half
#define vload_half svgf_vload_half_i
#undef vstore_half
#define vstore_half svgf_vstore_half_i
#define SVGF_VLOAD_HALF(p) svgf_vload_half(p)
#define SVGF_VSTORE_HALF(v, p) svgf_vstore_half((v), (p))
#else
#define SVGF_VLOAD_HALF(p) SVGF_CAT(vload_half, VW)(0, (p))
#define SVGF_VSTORE_HALF(v, p) SVGF_CAT(vstore_half, VW)((v), 0, (p))
#endif

/* convert_*N */
#define SVGF_CONVERT(x, T) __builtin_convertvector((x), SVGF_V(T))

#endif /* VW > 1 */
#endif /* SVGF_BUILTINS_H */
