"""tracer scene description, animation, camera, BVH build (no OpenCL needed)."""

from __future__ import annotations

import numpy as np
import pytest

from svgf.jobs.args import parse_frames, parse_size
from svgf.jobs.sequence import frame_path
from tracer import bvh, geometry, scenes
from tracer.animation import Keyed, rotation_matrix
from tracer.camera import Camera
from tracer.scene import CameraKey, Material, Mesh, Object, Transform


def test_keyed_linear_and_held():
    k = Keyed({1: np.array([0.0, 10.0]), 5: np.array([4.0, 2.0])})
    np.testing.assert_allclose(k.at(3), [2.0, 6.0])
    np.testing.assert_allclose(k.at(-7), [0.0, 10.0])
    np.testing.assert_allclose(k.at(99), [4.0, 2.0])


def test_rotation_matrix_orthonormal_and_order():
    r = rotation_matrix((30, 40, 50))
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(rotation_matrix((0, 90, 0)) @ [1, 0, 0], [0, 0, -1], atol=1e-12)


def test_object_transform_interpolates():
    o = Object("a", geometry.box((0, 0, 0), (1, 1, 1)), Material(),
               {1: Transform((0, 0, 0)), 3: Transform((2, 0, 0), scale=2.0)})
    m = o.transform(2)
    np.testing.assert_allclose(m[:3, 3], [1, 0, 0])
    np.testing.assert_allclose(np.diag(m)[:3], [1.5, 1.5, 1.5])
    assert not o.is_static
    assert Object("b", o.mesh, Material(), {1: Transform((1, 2, 3))}).is_static


def test_material_validation_and_gbuffer_albedo():
    with pytest.raises(ValueError, match="kind"):
        Material(kind="plastic")
    with pytest.raises(ValueError, match="albedo"):
        Material((1.5, 0, 0))
    assert Material((0.5, 0.5, 0.5), "metal").gbuffer_albedo() == (0.5, 0.5, 0.5)
    g = Material((0.5, 0.5, 0.5), "glossy", specular=0.04).gbuffer_albedo()
    assert g[0] == pytest.approx(0.04 + 0.96 * 0.5)


def test_mesh_validation():
    with pytest.raises(ValueError, match="faces"):
        Mesh(np.zeros((3, 3)), np.array([[0, 1, 5]]))


def test_camera_rays_project_to_pixel_centres():
    cam = Camera.from_key(CameraKey((1, 2, 3), (0, 1, -2), 50.0), 17, 9)
    d = cam.ray_directions()
    px, depth = cam.project(cam.eye + 3.7 * d)
    ys, xs = np.mgrid[0:9, 0:17]
    np.testing.assert_allclose(px[..., 0], xs + 0.5, atol=1e-9)
    np.testing.assert_allclose(px[..., 1], ys + 0.5, atol=1e-9)  # row 0 at the top
    np.testing.assert_allclose(depth, 3.7 * (d @ cam.forward))
    assert px[0, 0, 1] < px[8, 0, 1] and (cam.eye + cam.up)[1] > cam.eye[1]


def test_scene_registry():
    assert {"cornell", "cornell-moving", "room", "fence", "furnace"} <= set(scenes.names())
    for name in scenes.names():
        sc = scenes.get(name)
        assert sc.name == name and sc.description
    with pytest.raises(KeyError, match="have"):
        scenes.get("nope")
    sc = scenes.get("cornell-moving")
    assert sc.object_id("sphere") == len(sc.objects)
    assert not sc.objects[-1].is_static


def test_sequence_helpers():
    assert parse_frames("1-3,7,10-14:2") == [1, 2, 3, 7, 10, 12, 14]
    with pytest.raises(ValueError):
        parse_frames("3-1")
    assert parse_size("640x360") == (640, 360)
    with pytest.raises(ValueError):
        parse_size("640")
    assert str(frame_path("out/frame_####.exr", 7)) == "out/frame_0007.exr"
    assert str(frame_path("f_%03d.exr", 12)) == "f_012.exr"
    with pytest.raises(ValueError, match="placeholder"):
        frame_path("out/x.exr", 1)


def _brute_closest(tri, o, d):
    """Closest hit distance of one ray against all triangles (numpy Moller-Trumbore)."""
    v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    p = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, p)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        tv = o - v0
        u = np.einsum("ij,ij->i", tv, p) * inv
        q = np.cross(tv, e1)
        v = (q @ d) * inv
        t = np.einsum("ij,ij->i", e2, q) * inv
    ok = (det != 0) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    return t[ok].min() if ok.any() else np.inf


def _bvh_closest(b, tri, o, d):
    """Python traversal of the built tree (the kernel's algorithm)."""
    inv = 1.0 / np.where(d == 0, 1e-30, d)
    best, stack = np.inf, [0]
    while stack:
        n = stack.pop()
        t0, t1 = (b.lo[n] - o) * inv, (b.hi[n] - o) * inv
        tn, tf = max(np.minimum(t0, t1).max(), 0.0), min(np.maximum(t0, t1).min(), best)
        if tn > tf:
            continue
        if b.count[n] > 0:
            rows = b.order[b.first[n]:b.first[n] + b.count[n]]
            best = min(best, _brute_closest(tri[rows], o, d))
        else:
            stack += [b.first[n], b.first[n] + 1]
    return best


def test_bvh_structure_and_traversal_match_brute_force():
    mesh = Mesh.concatenate([geometry.icosphere((0, 0, 0), 1.0, 2), geometry.box((2, 0, 0), (1, 2, 1))])
    tri = mesh.triangles().astype(np.float64)
    b = bvh.build(tri)
    assert sorted(b.order.tolist()) == list(range(len(tri)))  # every triangle in exactly one leaf
    assert (b.count <= bvh.MAX_LEAF).all()
    for n in range(b.nodes):  # bounds contain what they hold
        if b.count[n] > 0:
            t = tri[b.order[b.first[n]:b.first[n] + b.count[n]]]
            assert (t.min(axis=(0, 1)) >= b.lo[n] - 1e-6).all()
            assert (t.max(axis=(0, 1)) <= b.hi[n] + 1e-6).all()
        else:
            for c in (b.first[n], b.first[n] + 1):
                assert (b.lo[c] >= b.lo[n] - 1e-6).all() and (b.hi[c] <= b.hi[n] + 1e-6).all()
    rng = np.random.default_rng(1)
    for _ in range(100):
        o = rng.uniform(-3, 4, 3)
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        assert _bvh_closest(b, tri, o, d) == pytest.approx(_brute_closest(tri, o, d))


def test_bvh_sah_beats_a_single_leaf():
    tri = geometry.icosphere(subdivisions=3).triangles()
    b = bvh.build(tri)
    assert b.sah_cost() < 0.2 * len(tri)
    assert b.depth() < 30


def test_wide_bvh_holds_every_triangle_once_and_traverses_like_brute_force():
    mesh = Mesh.concatenate([geometry.icosphere((0, 0, 0), 1.0, 2), geometry.box((2, 0, 0), (1, 2, 1))])
    tri = mesh.triangles().astype(np.float64)
    b = bvh.build(tri)
    t = tri[b.order]
    w = bvh.collapse4(b, t)
    codes = w.nodes[:, 6].view(np.int32)
    slots = []
    for c in codes[codes < 0]:
        c = -int(c) - 1
        for p in w.packets[c >> 2:(c >> 2) + (c & 3)]:
            e = p[3:9].reshape(2, 3, 4)
            real = np.abs(e).sum(axis=(0, 1)) > 0  # padding lanes are all zero
            slots += p[9].view(np.int32)[real].tolist()
    assert sorted(slots) == list(range(len(tri)))

    def closest(o, d):
        inv = 1.0 / np.where(d == 0, 1e-30, d)
        best, stack = np.inf, [0]
        while stack:
            n = stack.pop()
            if n < 0:
                c = -n - 1
                for p in w.packets[c >> 2:(c >> 2) + (c & 3)]:
                    v0, e1, e2 = p[0:3].T, p[3:6].T, p[6:9].T
                    best = min(best, _brute_closest(np.stack([v0, v0 + e1, v0 + e2], 1).astype(np.float64), o, d))
                continue
            nd = w.nodes[n].astype(np.float64)
            # near/far planes chosen by the direction's signs, as the kernel does (unused slots
            # have inverted bounds and are entered by no ray)
            lo, hi = nd[0:3].T, nd[3:6].T
            near, far = np.where(inv >= 0, lo, hi), np.where(inv >= 0, hi, lo)
            tn = np.maximum(((near - o) * inv).max(axis=1), 0)
            tf = np.minimum(((far - o) * inv).min(axis=1), best)
            stack += [int(c) for c, ok in zip(w.nodes[n, 6].view(np.int32), tn <= tf, strict=True) if ok]
        return best

    rng = np.random.default_rng(2)
    for _ in range(60):
        o = rng.uniform(-3, 4, 3)
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        assert closest(o, d) == pytest.approx(_brute_closest(tri, o, d))


def test_load_mesh_with_trimesh(tmp_path):
    import trimesh

    path = tmp_path / "cube.obj"
    trimesh.creation.box(extents=(1, 2, 3)).export(str(path))
    m = geometry.load_mesh(path)
    assert len(m) == 12 and m.normals is not None
    np.testing.assert_allclose(m.vertices.max(axis=0) - m.vertices.min(axis=0), (1, 2, 3), atol=1e-6)
    with pytest.raises(ValueError):
        geometry.load_mesh(tmp_path / "missing.obj")
