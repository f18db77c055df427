"""kernels/denoise/builtins.h: the inline replacements of OpenCL built-ins (VW > 1) keep the built-ins'
semantics, on every OpenCL platform present and every CPU vector width.

The values are chosen where a plausible re-implementation goes wrong: NaN in either operand of
fmax/fmin/clamp, masks that are non-zero but have no sign bit (select on vectors tests the sign bit,
on scalars any non-zero), -0 and NaN for fabs, halfway cases and overflow of the half conversion,
half subnormals, negative values for the round-toward-zero float-to-int conversion, exponents near
the ends of ldexp's range, and unaligned vector loads and stores. Expected values come from numpy;
each check also runs on the runtime's own built-ins (the same kernels without builtins.h), so they are
the built-ins' behaviour, ties of +0 and -0 included (fmax, fmin, max and min return y).
"""

from __future__ import annotations

import numpy as np
import pytest

import kernels

SRC = r"""
typedef SVGF_V(float) fv;
typedef SVGF_V(int) iv;

__kernel void ops(__global const float *a, __global const float *b, __global const int *m,
                  __global const int *e, __global float *out, __global int *iout, const float s,
                  const float lo, const float hi, const int n)
{
    const int i = get_global_id(0) * VW;
    const fv av = SVGF_VLOAD(a + i), bv = SVGF_VLOAD(b + i);
    const iv mv = SVGF_VLOAD(m + i);
    SVGF_VSTORE(fmax(av, bv), out + 0 * n + i);
    SVGF_VSTORE(fmin(av, bv), out + 1 * n + i);
    SVGF_VSTORE(fmax(av, s), out + 2 * n + i);
    SVGF_VSTORE(clamp(av, lo, hi), out + 3 * n + i);
    SVGF_VSTORE(fabs(av), out + 4 * n + i);
    SVGF_VSTORE(select(av, bv, mv), out + 5 * n + i);
    SVGF_VSTORE(sqrt(fabs(av)), out + 6 * n + i);
    SVGF_VSTORE(floor(av), out + 7 * n + i);
    SVGF_VSTORE(rint(av), out + 8 * n + i);
    SVGF_VSTORE(ldexp(bv, SVGF_VLOAD(e + i)), out + 9 * n + i);
    SVGF_VSTORE(mad(av, bv, (fv)(s)), out + 10 * n + i);
    SVGF_VSTORE(max(av, bv), out + 11 * n + i);
    SVGF_VSTORE(min(av, bv), out + 12 * n + i);
    for (int k = 0; k < VW; ++k) {
        const int j = i + k;
        out[13 * n + j] = fmax(a[j], b[j]);
        out[14 * n + j] = select(a[j], b[j], m[j]);
        out[15 * n + j] = clamp(a[j], lo, hi);
        out[16 * n + j] = floor(a[j]);
        out[17 * n + j] = sqrt(fabs(a[j]));
        out[18 * n + j] = copysign(b[j], a[j]);
        out[19 * n + j] = fmin(a[j], b[j]);
    }
    /* float3 forms (the per-pixel paths and the stabiliser), one triple per lane group of three */
    for (int k = 0; k + 3 <= VW; k += 3) {
        const int j = i + k;
        const float3 x = (float3)(a[j], a[j + 1], a[j + 2]), y = (float3)(b[j], b[j + 1], b[j + 2]);
        const float3 r = fmax(x, y), q = fmin(x, y), c = clamp(x, (float3)(lo), (float3)(hi)), t = sqrt(fabs(x));
        for (int c3 = 0; c3 < 3; ++c3) {
            out[20 * n + j + c3] = c3 == 0 ? r.x : c3 == 1 ? r.y : r.z;
            out[21 * n + j + c3] = c3 == 0 ? q.x : c3 == 1 ? q.y : q.z;
            out[22 * n + j + c3] = c3 == 0 ? c.x : c3 == 1 ? c.y : c.z;
            out[23 * n + j + c3] = c3 == 0 ? t.x : c3 == 1 ? t.y : t.z;
        }
    }
    for (int k = 0; k < VW; ++k) {
        const int j = i + k;
        out[24 * n + j] = ldexp((float3)(b[j]), e[j]).y;
        out[25 * n + j] = dot((float3)(a[j], b[j], a[j]), (float3)(b[j], a[j], s));
    }
    SVGF_VSTORE(select(SVGF_VLOAD(m + i), (iv)(7), mv), iout + 0 * n + i);
    SVGF_VSTORE(SVGF_CONVERT(av, int), iout + 1 * n + i);
    SVGF_VSTORE(max(mv, 3), iout + 2 * n + i);
    SVGF_VSTORE(clamp(mv, -5, 5), iout + 3 * n + i);
    SVGF_VSTORE(min(mv, 2), iout + 5 * n + i);
    iout[4 * n + i] = any(mv);
    iout[4 * n + i + 1] = all(mv);
}

/* unaligned: one float and one half past an aligned start */
__kernel void moves(__global const float *a, __global float *out, __global const half *h, __global float *hf,
                    __global const float *f, __global half *fh, __global float *hs, __global half *fh1,
                    __global float *out4)
{
    const int i = get_global_id(0) * VW;
    SVGF_VSTORE(SVGF_VLOAD(a + i + 1), out + i + 1);
    SVGF_VSTORE(SVGF_VLOAD_HALF(h + i + 1), hf + i + 1);
    SVGF_VSTORE_HALF(SVGF_VLOAD(f + i + 1), fh + i + 1);
    for (int k = 0; k < VW; ++k) {
        hs[i + 1 + k] = vload_half(i + 1 + k, h); /* the scalar conversions */
        vstore_half(f[i + 1 + k], i + 1 + k, fh1);
    }
    /* float4 loads and stores at an element offset (the stabiliser's history) */
    vstore4(vload4(get_global_id(0), a + 1), get_global_id(0), out4 + 1);
}
"""


def _platform_ids():
    try:
        from denoiser.device import list_devices

        return [r for r in list_devices() if r.kind == "CPU"]
    except Exception:
        return []


ROWS = _platform_ids()


def _row_id(r) -> str:
    words = r.platform_version.split()  # "OpenCL 3.0 PoCL 3.1+debian ..."
    return f"{r.spec}-{words[3] if len(words) > 3 else 'cpu'}"


@pytest.fixture(params=ROWS, ids=[_row_id(r) for r in ROWS])
def platform_row(request):
    return request.param


RUNTIME = r"""
#define SVGF_CAT_(a, b) a##b
#define SVGF_CAT(a, b) SVGF_CAT_(a, b)
#define SVGF_V(T) SVGF_CAT(T, VW)
#define SVGF_VLOAD(p) SVGF_CAT(vload, VW)(0, (p))
#define SVGF_VSTORE(v, p) SVGF_CAT(vstore, VW)((v), 0, (p))
#define SVGF_VLOAD_HALF(p) SVGF_CAT(vload_half, VW)(0, (p))
#define SVGF_VSTORE_HALF(v, p) SVGF_CAT(vstore_half, VW)((v), 0, (p))
#define SVGF_CONVERT(x, T) SVGF_CAT(convert_, SVGF_V(T))(x)
"""
"""The test kernels' macros mapped to the runtime's own built-ins instead of builtins.h."""


def _build(row, vw, runtime: bool = False):
    import pyopencl as cl

    from denoiser.device import BUILD_OPTIONS, DENOISE_BUILD_OPTIONS, Device

    dev = Device(row, vector_width=vw)
    src = (RUNTIME if runtime else kernels.source("builtins.h")) + SRC
    prog = cl.Program(dev.context, src).build(options=[f"-DVW={vw}", *BUILD_OPTIONS, *DENOISE_BUILD_OPTIONS])
    return dev, prog


def _inputs(n, rng):
    special = np.array([np.nan, -np.nan, 0.0, -0.0, np.inf, -np.inf, 1.5, -1.5, 2.5, -2.5, 0.5, -0.5, 3.0, -7.25,
                        1e-40, -1e-40], np.float32)
    a = rng.normal(0, 10, n).astype(np.float32)
    b = rng.normal(0, 10, n).astype(np.float32)
    a[: special.size] = special
    b[special.size: 2 * special.size] = special  # NaN etc. in the second operand too
    b[2 * special.size: 3 * special.size] = special[::-1]
    a[2 * special.size: 3 * special.size] = special
    k = 3 * special.size  # ties of opposite zeros: fmax/fmin give y (as PoCL's built-ins, C's and numpy's)
    a[k: k + 6] = [0.0, -0.0, -0.0, 0.0, 2.0, -3.0]
    b[k: k + 6] = [-0.0, 0.0, -0.0, 0.0, 2.0, -3.0]
    m = rng.choice(np.array([0, 1, -1, 7, -(2 ** 31), 2 ** 31 - 1, 2 ** 30], np.int64), n).astype(np.int32)
    # whole groups (of up to 16 lanes) for any/all: non-zero without a sign bit; all negative; one negative
    m[:16], m[16:32], m[32:48] = 1, -1, 2 ** 30
    m[40] = -5
    return a, b, m


@pytest.mark.parametrize("runtime", [False, True], ids=["builtins.h", "runtime"])
@pytest.mark.parametrize("vw", [4, 8, 16])
def test_builtin_replacements_match_numpy(platform_row, vw, runtime):
    """builtins.h's replacements, and (runtime) the OpenCL runtime's own built-ins on the same checks:
    the expectations are the built-ins' behaviour, not only this header's."""
    import pyopencl as cl

    dev, prog = _build(platform_row, vw, runtime)
    ctx, q = dev.context, dev.queue
    rng = np.random.default_rng(7)
    n = 4 * 64
    a, b, m = _inputs(n, rng)
    # ldexp's inputs (odd lanes of b): x = f 2^k, f in [0.5, 1), and exponents e up to +-252 with
    # x 2^e normal; the first two are the range's ends (2^126 2^-252 and 2^-126 2^252)
    b_l = np.ldexp(rng.uniform(0.5, 1.0, n), rng.integers(-60, 60, n)).astype(np.float32)
    b_l[1], b_l[3] = 2.0 ** 126, 2.0 ** -126
    _, bexp = np.frexp(b_l)
    e = np.clip(rng.integers(-252, 253, n), -125 - bexp, 128 - bexp).astype(np.int32)
    e[1], e[3] = -252, 252
    mf = cl.mem_flags
    buf = lambda x: cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=x)  # noqa: E731
    out = np.zeros(26 * n, np.float32)
    iout = np.zeros(6 * n, np.int32)
    ob, iob = cl.Buffer(ctx, mf.WRITE_ONLY, out.nbytes), cl.Buffer(ctx, mf.WRITE_ONLY, iout.nbytes)
    bl = np.where(np.arange(n) % 2 == 0, b, b_l).astype(np.float32)  # even lanes: random b, odd: ldexp inputs
    s, lo, hi = np.float32(0.25), np.float32(-2.0), np.float32(3.0)
    prog.ops(q, (n // vw,), None, buf(a), buf(bl), buf(m), buf(e), ob, iob, s, lo, hi, np.int32(n))
    cl.enqueue_copy(q, out, ob)
    cl.enqueue_copy(q, iout, iob)
    q.finish()
    o = out.reshape(26, n)
    bb = bl

    def same(got, want, what, lanes=None):
        """got == want lane by lane (NaN == NaN, -0 != +0), over `lanes` (a mask; None: all)."""
        lanes = np.ones(n, bool) if lanes is None else lanes
        got, want = got[lanes], np.asarray(want, np.float32)[lanes]
        ok = ((got == want) & (np.signbit(got) == np.signbit(want))) | (np.isnan(got) & np.isnan(want))
        bad = np.flatnonzero(lanes)[~ok]
        assert ok.all(), f"{what} (VW {vw}): lanes {bad[:6]}: a={a[bad][:3]} b={bb[bad][:3]} " \
                         f"got {got[~ok][:3]}, want {want[~ok][:3]}"

    with np.errstate(invalid="ignore", over="ignore"):
        same(o[0], np.fmax(a, bb), "fmax(v, v)")
        same(o[1], np.fmin(a, bb), "fmin(v, v)")
        same(o[2], np.fmax(a, s), "fmax(v, s)")
        same(o[3], np.fmin(np.fmax(a, lo), hi), "clamp(v, lo, hi)")
        same(o[4], np.abs(a), "fabs")
        assert not np.signbit(o[4]).any(), "fabs keeps a sign bit (NaN or -0)"
        same(o[5], np.where(m < 0, bb, a), "select(v, v, mask): the sign bit decides")
        same(o[6], np.sqrt(np.abs(a)), "sqrt")
        same(o[7], np.floor(a), "floor")
        same(o[8], np.rint(a), "rint (halfway to even)")
        odd = np.arange(n) % 2 == 1
        same(o[9], np.ldexp(bb.astype(np.float64), e).astype(np.float32), "ldexp", odd)
        # mad: fused (one rounding; builtins.h, where the target has FMA) or the product rounded first
        # (PoCL's built-in); OpenCL allows either
        fused = (a.astype(np.float64) * bb + s).astype(np.float32)
        same(o[10], np.where(o[10] == fused, fused, a * bb + s), "mad")
        fin = np.isfinite(a) & np.isfinite(bb)
        same(o[11], np.where(a > bb, a, bb), "max", fin)
        same(o[12], np.where(a < bb, a, bb), "min", fin)
        same(o[13], np.fmax(a, bb), "fmax(s, s)")
        same(o[14], np.where(m != 0, bb, a), "select(s, s, c): any non-zero c")
        same(o[15], np.fmin(np.fmax(a, lo), hi), "clamp(s, lo, hi)")
        same(o[16], np.floor(a), "floor(s)")
        same(o[17], np.sqrt(np.abs(a)), "sqrt(s)")
        same(o[18], np.copysign(bb, a), "copysign(s, s)")
        same(o[19], np.fmin(a, bb), "fmin(s, s)")
        trip = (np.arange(n) % vw) < (vw // 3) * 3  # lanes covered by whole float3 triples
        same(o[20], np.fmax(a, bb), "fmax(float3, float3)", trip)
        same(o[21], np.fmin(a, bb), "fmin(float3, float3)", trip)
        same(o[22], np.fmin(np.fmax(a, lo), hi), "clamp(float3, float3, float3)", trip)
        same(o[23], np.sqrt(np.abs(a)), "sqrt(float3)", trip)
        odd = np.arange(n) % 2 == 1
        same(o[24], np.ldexp(bb.astype(np.float64), e).astype(np.float32), "ldexp(float3, int)", odd)
        dots = a * bb + bb * a + a * s
        fin3 = np.isfinite(dots) & (np.abs(dots) > 1e-30)
        assert np.allclose(o[25][fin3], dots[fin3], rtol=1e-6), "dot(float3, float3)"
    io = iout.reshape(6, n)
    assert (io[0] == np.where(m < 0, 7, m)).all(), "select on int vectors"
    fa = np.isfinite(a) & (np.abs(a) < 2 ** 31)
    assert (io[1][fa] == np.trunc(a[fa]).astype(np.int32)).all(), "convert float -> int rounds toward zero"
    assert (io[2] == np.maximum(m, 3)).all() and (io[3] == np.clip(m, -5, 5)).all(), "int max / clamp"
    assert (io[5] == np.minimum(m, 2)).all(), "int min(vector, scalar)"
    groups = m.reshape(-1, vw) < 0
    assert (io[4].reshape(-1, vw)[:, 0] == groups.any(1)).all(), "any: the sign bits' OR"
    assert (io[4].reshape(-1, vw)[:, 1] == groups.all(1)).all(), "all: the sign bits' AND"


@pytest.mark.parametrize("runtime", [False, True], ids=["builtins.h", "runtime"])
@pytest.mark.parametrize("vw", [4, 8, 16])
def test_unaligned_loads_and_half_conversions_match_numpy(platform_row, vw, runtime):
    import pyopencl as cl

    dev, prog = _build(platform_row, vw, runtime)
    ctx, q = dev.context, dev.queue
    rng = np.random.default_rng(3)
    groups = 32
    n = groups * vw + vw + 1
    a = rng.normal(0, 5, n).astype(np.float32)
    bits = rng.integers(0, 2 ** 16, n).astype(np.uint16)
    bits[1:9] = [0x0001, 0x03FF, 0x8001, 0x7BFF, 0xFC00, 0x7C00, 0x8000, 0x3C00]  # subnormals, max, +-inf, -0, 1
    h = bits.view(np.float16).copy()
    h[np.isnan(h)] = np.float16(0.5)  # NaN payloads are not compared
    f = (rng.normal(0, 3, n) * 2.0 ** rng.integers(-30, 18, n)).astype(np.float32)
    f[1:9] = [1 + 2.0 ** -11, 1 + 3 * 2.0 ** -11, 65519.0, 65520.0, 2.0 ** -25, 3 * 2.0 ** -26, -2.0 ** -25, 1e6]
    mf = cl.mem_flags
    buf = lambda x: cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=x)  # noqa: E731
    out, hf, hs, out4 = (np.zeros(n, np.float32) for _ in range(4))
    fh, fh1 = np.zeros(n, np.float16), np.zeros(n, np.float16)
    bufs = [cl.Buffer(ctx, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=x) for x in (out, hf, fh, hs, fh1, out4)]
    ob, hfb, fhb, hsb, fh1b, o4b = bufs
    prog.moves(q, (groups,), None, buf(a), ob, buf(h), hfb, buf(f), fhb, hsb, fh1b, o4b)
    for x, b_ in zip((out, hf, fh, hs, fh1, out4), bufs, strict=True):
        cl.enqueue_copy(q, x, b_)
    q.finish()
    used = slice(1, groups * vw + 1)
    assert (out[used] == a[used]).all() and out[0] == 0 and (out[groups * vw + 1:] == 0).all(), \
        "unaligned vector load/store moved the wrong floats"
    with np.errstate(invalid="ignore"):
        want = h[used].astype(np.float32)
    assert np.array_equal(hf[used], want), f"half -> float: {np.flatnonzero(hf[used] != want)[:5]}"
    assert np.array_equal(hs[used], want), f"half -> float, one value: {np.flatnonzero(hs[used] != want)[:5]}"
    with np.errstate(over="ignore"):
        want_h = f[used].astype(np.float16)
    got1, want1 = fh1[used].view(np.uint16), want_h.view(np.uint16)
    assert (got1 == want1).all(), f"float -> half, one value: {f[used][got1 != want1][:4]}"
    u4 = slice(1, 4 * groups + 1)
    assert (out4[u4] == a[u4]).all() and out4[0] == 0 and (out4[4 * groups + 1:] == 0).all(), "vload4 / vstore4"
    got, exp = fh[used].view(np.uint16), want_h.view(np.uint16)
    assert (got == exp).all(), f"float -> half (round to nearest even): values {f[used][got != exp][:4]}, " \
                               f"got {fh[used][got != exp][:4]}, want {want_h[got != exp][:4]}"
