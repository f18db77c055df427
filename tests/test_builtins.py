"""kernels/denoise/builtins.h: the inline replacements of OpenCL built-ins (VW > 1) keep the built-ins'
semantics, on every OpenCL platform present and every CPU vector width.

The values are chosen where a plausible re-implementation goes wrong: NaN in either operand of
fmax/fmin/clamp, masks that are non-zero but have no sign bit (select on vectors tests the sign bit,
on scalars any non-zero), -0 and NaN for fabs, halfway cases and overflow of the half conversion,
half subnormals, negative values for the round-toward-zero float-to-int conversion, exponents near
the ends of ldexp's range, and unaligned vector loads and stores. Expected values come from numpy.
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
        out[13 * n + i + k] = fmax(a[i + k], b[i + k]);
        out[14 * n + i + k] = select(a[i + k], b[i + k], m[i + k]);
        out[15 * n + i + k] = clamp(a[i + k], lo, hi);
    }
    SVGF_VSTORE(select(SVGF_VLOAD(m + i), (iv)(7), mv), iout + 0 * n + i);
    SVGF_VSTORE(SVGF_CONVERT(av, int), iout + 1 * n + i);
    SVGF_VSTORE(max(mv, 3), iout + 2 * n + i);
    SVGF_VSTORE(clamp(mv, -5, 5), iout + 3 * n + i);
    iout[4 * n + i] = any(mv);
    iout[4 * n + i + 1] = all(mv);
}

/* unaligned: one float and one half past an aligned start */
__kernel void moves(__global const float *a, __global float *out, __global const half *h, __global float *hf,
                    __global const float *f, __global half *fh, __global float *hs)
{
    const int i = get_global_id(0) * VW;
    SVGF_VSTORE(SVGF_VLOAD(a + i + 1), out + i + 1);
    SVGF_VSTORE(SVGF_VLOAD_HALF(h + i + 1), hf + i + 1);
    SVGF_VSTORE_HALF(SVGF_VLOAD(f + i + 1), fh + i + 1);
    for (int k = 0; k < VW; ++k)
        hs[i + 1 + k] = vload_half(i + 1 + k, h); /* the scalar conversion */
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


def _build(row, vw):
    import pyopencl as cl

    from denoiser.device import Device

    dev = Device(row, vector_width=vw)
    src = kernels.source("builtins.h") + SRC
    prog = cl.Program(dev.context, src).build(options=[f"-DVW={vw}", "-cl-mad-enable"])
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
    m = rng.choice(np.array([0, 1, -1, 7, -(2 ** 31), 2 ** 31 - 1, 2 ** 30], np.int64), n).astype(np.int32)
    return a, b, m


@pytest.mark.parametrize("vw", [4, 8, 16])
def test_builtin_replacements_match_numpy(platform_row, vw):
    import pyopencl as cl

    dev, prog = _build(platform_row, vw)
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
    out = np.zeros(16 * n, np.float32)
    iout = np.zeros(5 * n, np.int32)
    ob, iob = cl.Buffer(ctx, mf.WRITE_ONLY, out.nbytes), cl.Buffer(ctx, mf.WRITE_ONLY, iout.nbytes)
    bl = np.where(np.arange(n) % 2 == 0, b, b_l).astype(np.float32)  # even lanes: random b, odd: ldexp inputs
    s, lo, hi = np.float32(0.25), np.float32(-2.0), np.float32(3.0)
    prog.ops(q, (n // vw,), None, buf(a), buf(bl), buf(m), buf(e), ob, iob, s, lo, hi, np.int32(n))
    cl.enqueue_copy(q, out, ob)
    cl.enqueue_copy(q, iout, iob)
    q.finish()
    o = out.reshape(16, n)
    bb = bl

    def same(got, want, what):
        want = np.asarray(want, np.float32)
        ok = (got == want) | (np.isnan(got) & np.isnan(want))
        assert ok.all(), f"{what} (VW {vw}): lanes {np.flatnonzero(~ok)[:6]}: a={a[~ok][:3]} b={bb[~ok][:3]} " \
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
        same(o[9][odd], np.ldexp(bb.astype(np.float64), e).astype(np.float32)[odd], "ldexp")
        same(o[10], (a.astype(np.float64) * bb + s).astype(np.float32), "mad")
        fin = np.isfinite(a) & np.isfinite(bb)
        same(o[11][fin], np.where(a < bb, bb, a)[fin], "max")
        same(o[12][fin], np.where(bb < a, bb, a)[fin], "min")
        same(o[13], np.fmax(a, bb), "fmax(s, s)")
        same(o[14], np.where(m != 0, bb, a), "select(s, s, c): any non-zero c")
        same(o[15], np.fmin(np.fmax(a, lo), hi), "clamp(s, lo, hi)")
    io = iout.reshape(5, n)
    assert (io[0] == np.where(m < 0, 7, m)).all(), "select on int vectors"
    fa = np.isfinite(a) & (np.abs(a) < 2 ** 31)
    assert (io[1][fa] == np.trunc(a[fa]).astype(np.int32)).all(), "convert float -> int rounds toward zero"
    assert (io[2] == np.maximum(m, 3)).all() and (io[3] == np.clip(m, -5, 5)).all(), "int max / clamp"
    groups = m.reshape(-1, vw) < 0
    assert (io[4].reshape(-1, vw)[:, 0] == groups.any(1)).all(), "any: the sign bits' OR"
    assert (io[4].reshape(-1, vw)[:, 1] == groups.all(1)).all(), "all: the sign bits' AND"


@pytest.mark.parametrize("vw", [4, 8, 16])
def test_unaligned_loads_and_half_conversions_match_numpy(platform_row, vw):
    import pyopencl as cl

    dev, prog = _build(platform_row, vw)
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
    out, hf, hs = np.zeros(n, np.float32), np.zeros(n, np.float32), np.zeros(n, np.float32)
    fh = np.zeros(n, np.float16)
    ob, hfb, fhb, hsb = (cl.Buffer(ctx, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=x) for x in (out, hf, fh, hs))
    prog.moves(q, (groups,), None, buf(a), ob, buf(h), hfb, buf(f), fhb, hsb)
    for x, b_ in ((out, ob), (hf, hfb), (fh, fhb), (hs, hsb)):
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
    got, exp = fh[used].view(np.uint16), want_h.view(np.uint16)
    assert (got == exp).all(), f"float -> half (round to nearest even): values {f[used][got != exp][:4]}, " \
                               f"got {fh[used][got != exp][:4]}, want {want_h[got != exp][:4]}"
