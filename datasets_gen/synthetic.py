"""Synthetic sequences with a known clean image (no path tracer), for the tests and the benchmarks.

The scene: a floor plane receding from the camera (depth grows towards the top, object id 1), a
back wall (id 2) and a box in front (id 3) that can slide horizontally by `speed` pixels a frame
(its motion vectors are exact: previous − current = (−speed, 0)). Clean radiance is albedo times a
smooth shading term; the noisy colour imitates 1 spp: clean times a heavy-tailed unit-mean factor
(mostly dark samples, some bright ones), plus rare fireflies.
"""

from __future__ import annotations

import numpy as np

from denoiser.frame import Frame, GBuffer

F = np.float32


def scene(width: int, height: int, t: int, speed: float = 0.0, seed: int = 0, firefly_rate: float = 2e-3,
          box_x0: float | None = None, sky: bool = True):
    """Frame `t` and its clean image: ``(Frame, clean (H,W,3))``."""
    h, w = height, width
    ys, xs = np.meshgrid(np.arange(h, dtype=F) + F(0.5), np.arange(w, dtype=F) + F(0.5), indexing="ij")
    horizon = F(0.35 * h)
    top = F(0.1 * h) if sky else F(-1)
    normal = np.zeros((h, w, 3), F)
    albedo = np.zeros((h, w, 3), F)
    depth = np.full((h, w), np.inf, F)
    ids = np.zeros((h, w), np.uint32)
    shade = np.zeros((h, w), F)
    # floor: depth from a ground plane seen by a pinhole camera, checker albedo
    floor = ys >= horizon
    depth[floor] = (F(2.0) * h / (ys[floor] - horizon + F(2.0)))
    normal[floor] = (0, 1, 0)
    check = ((np.floor(xs / 8) + np.floor(np.where(floor, depth, 0) * 2)) % 2).astype(F)
    albedo[floor] = (np.array([0.7, 0.6, 0.5], F) * (0.55 + 0.45 * check[..., None]))[floor]
    shade[floor] = (F(0.6) + F(0.4) * np.cos(xs / w * 3.0))[floor]
    ids[floor] = 1
    # back wall
    wall = (ys < horizon) & (ys >= top)
    depth[wall] = F(2.0 * h / 2.0)
    normal[wall] = (0, 0, 1)
    albedo[wall] = (0.3, 0.45, 0.7)
    shade[wall] = (F(0.8) - F(0.5) * ys / h)[wall]
    ids[wall] = 2
    # box, sliding by `speed` px per frame
    bx0 = F(0.3 * w if box_x0 is None else box_x0) + F(speed * t)
    bw, by0, bh = F(0.25 * w), F(0.3 * h), F(0.45 * h)
    box = (xs >= bx0) & (xs < bx0 + bw) & (ys >= by0) & (ys < by0 + bh)
    depth[box] = F(4.0)
    normal[box] = (0, 0, 1)
    albedo[box] = (0.8, 0.25, 0.2)
    shade[box] = F(1.2)
    ids[box] = 3
    motion = np.zeros((h, w, 2), F)
    motion[box, 0] = -F(speed)
    clean = albedo * shade[..., None]
    skyc = np.array([0.4, 0.6, 1.0], F)
    miss = ~np.isfinite(depth)
    clean[miss] = skyc
    rng = np.random.default_rng([seed, t])
    # 1-spp-like: a path either finds the light (bright) or not; unit mean, heavy tail
    hit = rng.random((h, w)) < 0.25
    factor = np.where(hit, rng.exponential(4.0, (h, w)), 0.0).astype(F)
    fire = rng.random((h, w)) < firefly_rate
    factor[fire] += F(200.0)
    color = clean * factor[..., None]
    color[miss] = skyc
    gb = GBuffer(normal=normal, depth=depth, albedo=albedo, object_id=ids, motion=motion)
    return Frame(color.astype(F), gb, index=t), clean.astype(F)


def sequence(width: int, height: int, frames: int, speed: float = 0.0, seed: int = 0, **kw):
    """[(Frame, clean)] for t = 0..frames-1."""
    return [scene(width, height, t, speed=speed, seed=seed, **kw) for t in range(frames)]
