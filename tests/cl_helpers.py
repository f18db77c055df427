"""Test helpers: run one pass on numpy inputs (Harness), random and structured G-buffers."""

from __future__ import annotations

import numpy as np

F = np.float32


def planar(a: np.ndarray) -> np.ndarray:
    """(H,W,C) -> contiguous (C,H,W); (H,W) stays."""
    return np.ascontiguousarray(np.moveaxis(a, -1, 0)) if a.ndim == 3 else np.ascontiguousarray(a)


def interleaved(p: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.moveaxis(p, 0, -1))


class Harness:
    """Upload numpy arrays, run a `denoiser.passes.Passes` method, read the results back."""

    def __init__(self, device, width, height, settings=None):
        from denoiser.passes import Passes
        from denoiser.settings import DenoiserSettings

        self.dev, self.W, self.H = device, width, height
        self.passes = Passes(device, width, height, settings or DenoiserSettings())
        self.cl = device.cl
        self._alive = []  # PoCL may abort if an argument buffer is freed while its kernel runs


    def buf(self, arr=None, nbytes=None):
        mf = self.cl.mem_flags
        if arr is None:
            b = self.cl.Buffer(self.dev.context, mf.READ_WRITE, size=max(int(nbytes), 4))
        else:
            a = np.ascontiguousarray(arr)
            b = self.cl.Buffer(self.dev.context, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=a)
        self._alive.append(b)
        return b

    def planes(self, a):
        return self.buf(planar(a))

    def history(self, c):
        """(H,W,3) colour -> the colour history buffer (reference.history_encode): three uint16 planes of
        fractions, then a byte plane of biased exponents."""
        from denoiser.passes import HISTORY_EXP_BIAS
        from denoiser.reference import history_encode

        q, e = history_encode(c)
        exps = (e + HISTORY_EXP_BIAS).astype(np.uint8)
        return self.buf(np.concatenate([planar(q).view(np.uint8).ravel(), exps.ravel()]))

    def ids(self, a):
        """uint32 object ids -> the device's 16-bit ids (reference.fold_ids)."""
        from denoiser.reference import fold_ids

        return self.buf(fold_ids(a))

    def half_planes(self, a):
        return self.buf(planar(a).astype(np.float16))

    def moments(self, m):
        """(H,W,3) m1, m2, history length -> the moments buffer: two float planes, then a half plane."""
        p = planar(m)
        return self.buf(np.concatenate([p[:2].astype(np.float32).view(np.uint8).ravel(),
                                        p[2].astype(np.float16).view(np.uint8).ravel()]))

    def lengths(self, length):
        """A moments buffer holding only the history lengths (H,W) (à-trous reads no more of it)."""
        return self.moments(np.stack([np.zeros_like(length), np.zeros_like(length), length], -1))

    def read_moments(self, buf):
        """The moments buffer as (H,W,3) float32 (the length widened from half)."""
        n = self.W * self.H
        raw = np.empty(10 * n, np.uint8)
        self.cl.enqueue_copy(self.dev.queue, raw, buf, is_blocking=True)
        m = raw[:8 * n].view(np.float32).reshape(2, self.H, self.W)
        length = raw[8 * n:].view(np.float16).astype(np.float32).reshape(1, self.H, self.W)
        return interleaved(np.concatenate([m, length]))

    def read_raw(self, buf, shape, dtype=np.float32):
        out = np.empty(shape, dtype)
        self.cl.enqueue_copy(self.dev.queue, out, buf, is_blocking=True)
        self.dev.queue.finish()
        return out

    def read(self, buf, channels, dtype=np.float32):
        """A planar buffer as (H,W,C) (or (H,W) for one channel)."""
        shape = (channels, self.H, self.W) if channels > 1 else (self.H, self.W)
        out = np.empty(shape, dtype)
        self.cl.enqueue_copy(self.dev.queue, out, buf, is_blocking=True)
        return interleaved(out) if channels > 1 else out


def random_gbuffer(rng, h, w, sky_fraction=0.1, n_ids=4):
    """Depth with discontinuities and sky, unit normals around a few directions, ids, motion."""
    ys, xs = np.meshgrid(np.arange(h, dtype=F), np.arange(w, dtype=F), indexing="ij")
    region = ((xs // 7 + ys // 5) % n_ids).astype(np.uint32) + 1
    depth = (2.0 + region * 1.5 + 0.05 * xs + 0.03 * ys + 0.01 * rng.random((h, w))).astype(F)
    base = np.array([[0, 0, 1], [0, 1, 0], [1, 0, 0], [0.6, 0.0, 0.8], [0, 0.8, 0.6]], F)
    normal = base[region % len(base)] + 0.05 * rng.normal(size=(h, w, 3)).astype(F)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    sky = rng.random((h, w)) < sky_fraction
    depth[sky] = np.inf
    normal[sky] = 0
    region[sky] = 0
    motion = (rng.normal(size=(h, w, 2)) * 1.5).astype(F)
    return depth, normal.astype(F), region, motion


def heavy_tailed(rng, shape, scale=1.0):
    """1-spp-like: mostly 0, sometimes large, some fireflies."""
    hit = rng.random(shape[:-1] + (1,)) < 0.3
    v = np.where(hit, rng.exponential(3.0 * scale, shape), 0.0)
    fire = rng.random(shape[:-1] + (1,)) < 0.01
    return (v + fire * 100.0 * scale).astype(F)
