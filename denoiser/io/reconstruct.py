"""Normals rebuilt from the passes a file does have, when it lacks the Normal pass.

* **From position** (world space): the normal at a pixel is the cross product of the surface's
  screen-space derivatives, ``n = normalize(dP/dy x dP/dx)`` (x right, y down: it faces the camera in a
  right-handed world such as Blender's). Each derivative is a one-sided difference; of the two sides
  the one with the smaller change in position is taken, so a pixel on a silhouette uses the neighbour on
  its own surface, not the one across the edge. These are geometric (flat-shaded) normals: smooth
  shading and bump maps are lost, which the denoiser's normal test barely notices.
* **From depth alone** (view space, an approximation): each pixel is lifted to a camera-space point
  with a pinhole camera of :data:`ASSUMED_FOV_DEG` horizontal field of view (Blender's default 50 mm
  lens on a 36 mm sensor; the true lens is not in the file), then treated as above. The normals are
  in *camera* space, not world space: when the camera rotates, a surface's normal changes from frame to
  frame, so the normal test rejects history there (more disocclusion, more noise in pans); with a
  locked or translating camera they behave like world normals.

Misses (depth inf) get the zero normal, as in the data contract; a hit pixel with no valid neighbour
on one axis (a one-pixel-wide sliver) gets the zero normal too.
"""

from __future__ import annotations

import numpy as np

ASSUMED_FOV_DEG = 39.6
"""Horizontal field of view used to lift depth to camera-space points (Blender's default 50 mm lens on
its 36 mm sensor); only the shape of slanted surfaces depends on it."""

LOST = {
    "position": "world space but flat-shaded: smooth shading and bump detail are lost",
    "depth": "in camera space, not world space, so the normal test fails under camera rotation "
             "(history is dropped in pans); flat-shaded",
}
"""What a rebuilt normal loses, per source (the warning names it)."""


def _one_sided(p: np.ndarray, valid: np.ndarray, axis: int) -> np.ndarray:
    """Per pixel, the forward or backward difference of `p` along `axis` (1: x, 0: y), whichever has the
    smaller magnitude among those whose neighbour is valid; NaN where neither is."""
    h, w = valid.shape
    fwd = np.full(p.shape, np.nan, np.float32)
    bwd = np.full(p.shape, np.nan, np.float32)
    if axis == 1 and w > 1:
        d = p[:, 1:] - p[:, :-1]
        ok = valid[:, 1:] & valid[:, :-1]
        fwd[:, :-1] = np.where(ok[..., None], d, np.nan)
        bwd[:, 1:] = np.where(ok[..., None], d, np.nan)
    elif axis == 0 and h > 1:
        d = p[1:] - p[:-1]
        ok = valid[1:] & valid[:-1]
        fwd[:-1] = np.where(ok[..., None], d, np.nan)
        bwd[1:] = np.where(ok[..., None], d, np.nan)
    nf = np.einsum("...i,...i->...", fwd, fwd)
    nb = np.einsum("...i,...i->...", bwd, bwd)
    use_b = np.isnan(nf) | (nb < nf)
    return np.where(use_b[..., None], bwd, fwd)


def normal_from_position(position: np.ndarray, miss: np.ndarray) -> np.ndarray:
    """(H,W,3) unit normals facing the camera from (H,W,3) world positions; `miss` (H,W) bool marks
    pixels with no surface (zero normal)."""
    p = np.asarray(position, np.float32)
    valid = ~np.asarray(miss, bool) & np.isfinite(p).all(axis=-1)
    dx = _one_sided(p, valid, 1)
    dy = _one_sided(p, valid, 0)
    n = np.cross(dy, dx)
    length = np.linalg.norm(n, axis=-1, keepdims=True)
    good = valid & np.isfinite(length[..., 0]) & (length[..., 0] > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(good[..., None], n / np.where(length > 0, length, 1.0), 0.0)
    return out.astype(np.float32)


def camera_points(depth: np.ndarray, fov_deg: float = ASSUMED_FOV_DEG) -> np.ndarray:
    """(H,W,3) camera-space points (x right, y down, z forward) of a pinhole camera with horizontal
    field of view `fov_deg` from (H,W) view depth (distance along the camera axis)."""
    h, w = depth.shape
    focal = 0.5 * w / np.tan(np.radians(fov_deg) / 2.0)
    ys, xs = np.meshgrid(np.arange(h, dtype=np.float32) + 0.5 - h / 2.0,
                         np.arange(w, dtype=np.float32) + 0.5 - w / 2.0, indexing="ij")
    z = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
    return np.stack([xs * z / np.float32(focal), ys * z / np.float32(focal), z], -1).astype(np.float32)


def normal_from_depth(depth: np.ndarray, fov_deg: float = ASSUMED_FOV_DEG) -> np.ndarray:
    """(H,W,3) camera-space unit normals facing the camera (z < 0 towards it) from (H,W) view depth;
    misses (inf, 0 or >= 1e9) get the zero normal. See the module doc for what is lost."""
    d = np.asarray(depth, np.float32)
    miss = ~(np.isfinite(d) & (d > 0) & (d < 1e9))
    return normal_from_position(camera_points(np.where(miss, np.inf, d), fov_deg), miss)


def rebuild_normal(arrays: dict, source: str) -> np.ndarray:
    """The normal for field arrays (``"position"``, ``"depth"``) rebuilt from `source`."""
    depth = arrays.get("depth")
    if source == "position":
        pos = arrays["position"]
        miss = (~(np.isfinite(depth) & (depth > 0) & (depth < 1e9)) if depth is not None
                else ~np.isfinite(pos).all(axis=-1))
        return normal_from_position(pos, miss)
    if source == "depth":
        return normal_from_depth(depth)
    raise ValueError(f"normal: cannot be rebuilt from {source!r} (expected position or depth)")


__all__ = ["ASSUMED_FOV_DEG", "LOST", "normal_from_position", "normal_from_depth", "camera_points",
           "rebuild_normal"]
