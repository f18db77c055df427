"""Mesh constructors for scenes-as-code, and `load_mesh` for OBJ/PLY/glTF files (trimesh)."""

from __future__ import annotations

import numpy as np

from tracer.scene import Mesh


def quad(corner, u, v) -> Mesh:
    """The parallelogram ``corner + s·u + t·v`` for s, t in [0,1] (two triangles)."""
    c, u, v = (np.asarray(a, dtype=np.float64) for a in (corner, u, v))
    verts = np.array([c, c + u, c + u + v, c + v])
    return Mesh(verts, np.array([[0, 1, 2], [0, 2, 3]]))


def box(center, size) -> Mesh:
    """An axis-aligned box (12 triangles, flat normals) of full extents `size` around `center`."""
    c = np.asarray(center, dtype=np.float64)
    h = np.asarray(size, dtype=np.float64) / 2.0
    lo = c - h
    sx, sy, sz = 2 * h
    ex, ey, ez = np.array([sx, 0, 0]), np.array([0, sy, 0]), np.array([0, 0, sz])
    faces = [quad(lo, ey, ex), quad(lo + ez, ex, ey),  # -z, +z
             quad(lo, ez, ey), quad(lo + ex, ey, ez),  # -x, +x
             quad(lo, ex, ez), quad(lo + ey, ez, ex)]  # -y, +y
    return Mesh.concatenate(faces)


def room_shell(lo, hi) -> Mesh:
    """Five or six walls of an axis-aligned room from corner `lo` to `hi` (alias of `box`)."""
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    return box((lo + hi) / 2, hi - lo)


def icosphere(center=(0.0, 0.0, 0.0), radius: float = 1.0, subdivisions: int = 3) -> Mesh:
    """A geodesic sphere with smooth vertex normals (20·4^subdivisions triangles)."""
    t = (1.0 + 5 ** 0.5) / 2.0
    v = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t), (0, -1, -t), (0, 1, -t),
         (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]
    f = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2),
         (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5),
         (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    verts = [np.array(p, dtype=np.float64) / np.linalg.norm(p) for p in v]
    faces = f
    for _ in range(subdivisions):
        cache: dict[tuple[int, int], int] = {}

        def mid(a, b, cache=cache):
            key = (min(a, b), max(a, b))
            if key not in cache:
                m = verts[a] + verts[b]
                verts.append(m / np.linalg.norm(m))
                cache[key] = len(verts) - 1
            return cache[key]

        new = []
        for a, b, c in faces:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            new += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = new
    n = np.array(verts)
    return Mesh(n * radius + np.asarray(center, dtype=np.float64), np.array(faces), n)


def cylinder(center, radius: float, height: float, segments: int = 24) -> Mesh:
    """A capped vertical (y-axis) cylinder; the side has smooth normals, the caps flat ones."""
    c = np.asarray(center, dtype=np.float64)
    a = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([np.cos(a), np.zeros_like(a), np.sin(a)], axis=1)
    lo, hi = c + ring * radius - [0, height / 2, 0], c + ring * radius + [0, height / 2, 0]
    verts = np.concatenate([lo, hi])
    normals = np.concatenate([ring, ring])
    i = np.arange(segments)
    j = (i + 1) % segments
    side = np.concatenate([np.stack([i, i + segments, j], 1), np.stack([j, i + segments, j + segments], 1)])
    meshes = [Mesh(verts, side, normals)]
    for y, sign in ((-height / 2, -1), (height / 2, 1)):
        cap_v = np.concatenate([[c + [0, y, 0]], c + ring * radius + [0, y, 0]])
        cap_f = np.stack([np.zeros(segments, int), 1 + (j if sign > 0 else i), 1 + (i if sign > 0 else j)], 1)
        cap_n = np.tile([0.0, float(sign), 0.0], (segments + 1, 1))
        meshes.append(Mesh(cap_v, cap_f, cap_n))
    return Mesh.concatenate(meshes)


def load_mesh(path, smooth: bool = True) -> Mesh:
    """Load OBJ/PLY/glTF/... with trimesh (scenes are flattened into one mesh, in their own units)."""
    import trimesh

    m = trimesh.load(str(path), force="mesh")
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
        raise ValueError(f"{path}: no triangles found")
    normals = np.asarray(m.vertex_normals, dtype=np.float32) if smooth else None
    return Mesh(np.asarray(m.vertices), np.asarray(m.faces), normals)
