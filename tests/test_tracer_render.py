"""PathTracer on the OpenCL device: analytic furnaces, G-buffer contract, exact motion, determinism,
Monte Carlo convergence. Frames are small (<= 64x64) so the file runs in seconds on 2 CPU cores."""

from __future__ import annotations

import numpy as np
import pytest

from tracer import geometry, scenes
from tracer.camera import Camera
from tracer.scene import CameraKey, Material, Object, Scene, Sky, Transform


@pytest.fixture(scope="module")
def tracer_cls(cl_device):
    from tracer.pathtracer import PathTracer

    def make(scene, w, h, **kw):
        return PathTracer(scene, w, h, device=cl_device, **kw)

    return make


# ---- light transport -----------------------------------------------------------------------------

@pytest.mark.parametrize("depth", [0, 1, 4])
def test_furnace_matches_analytic_value(tracer_cls, depth):
    """Closed white Lambertian enclosure, albedo a, emission E: L = E (1 + a + ... + a^depth)."""
    a, e = 0.5, 1.0
    pt = tracer_cls(scenes.furnace_scene(a, e), 32, 32, max_depth=depth, rr_depth=2)
    f = pt.render(1, spp=32)
    expected = e * sum(a ** k for k in range(depth + 1))
    assert f.color.mean() == pytest.approx(expected, rel=0.01)
    if depth == 0:
        np.testing.assert_allclose(f.color, expected, rtol=1e-6)
    # per-pixel noise is small and unbiased: no pixel far off
    assert np.abs(f.color.mean(axis=2) - expected).max() < 0.25 * expected


def test_furnace_brighter_albedo_needs_more_bounces(tracer_cls):
    pt = tracer_cls(scenes.furnace_scene(0.8, 1.0), 24, 24, max_depth=4, rr_depth=1)
    expected = sum(0.8 ** k for k in range(5))
    assert pt.render(1, spp=64).color.mean() == pytest.approx(expected, rel=0.015)


def _disk(center, radius, segments=128):
    from tracer.scene import Mesh

    a = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([np.cos(a) * radius, np.zeros_like(a), np.sin(a) * radius], 1) + center
    verts = np.concatenate([[center], ring])
    i = np.arange(segments)
    return Mesh(verts, np.stack([np.zeros(segments, int), 1 + i, 1 + (i + 1) % segments], 1))


@pytest.mark.parametrize("radius", [0.3, 1.5])
def test_direct_light_from_a_disk_matches_analytic_irradiance(tracer_cls, radius):
    """Lambert floor under a disk light of radiance Le at height h: L = albedo·Le·R²/(h² + R²).
    Checks next-event estimation, the BSDF-sampled hits and their MIS weights together."""
    rho, le, h = 0.6, 5.0, 1.0
    sc = Scene("disk", [
        Object("floor", geometry.quad((-50, 0, -50), (0, 0, 100), (100, 0, 0)), Material((rho,) * 3)),
        Object("light", _disk((0, h, 0), radius), Material((0, 0, 0), emission=(le,) * 3)),
    ], {1: CameraKey((2.5, 0.4, 0.0), (0, 0, 0), 0.5)})
    f = tracer_cls(sc, 16, 16, max_depth=1).render(1, spp=256)
    assert (f.gbuffer.object_id == 1).all()
    assert f.color.mean() == pytest.approx(rho * le * radius ** 2 / (h ** 2 + radius ** 2), rel=0.01)


def _ggx_brdf(f0, alpha, n, wo, wi):
    """Numpy twin of the metal BRDF: Schlick F · GGX D · separable Smith G / (4 cos_o cos_i)."""
    a2 = alpha * alpha
    h = wo + wi
    h /= np.linalg.norm(h, axis=-1, keepdims=True)
    co, ci, ch = wo @ n, wi @ n, h @ n
    d = a2 / (np.pi * (ch * ch * (a2 - 1) + 1) ** 2)

    def g1(c):
        return 2 * c / (c + np.sqrt(a2 + (1 - a2) * c * c))

    f = f0 + (1 - f0) * (1 - np.clip(np.einsum("ij,j->i", h, wo), 0, 1)) ** 5
    return f * d * g1(co) * g1(ci) / (4 * co * ci)


def test_glossy_reflection_of_a_disk_light_matches_quadrature(tracer_cls):
    """Rough metal floor reflecting a disk light: the MIS estimate equals a numpy integral over the
    light's area (checks the GGX sampling pdf against its evaluation)."""
    f0, rough, le, radius, c = 0.9, 0.5, 4.0, 0.5, np.array([-0.8, 1.0, 0.0])
    sc = Scene("glossy-disk", [
        Object("floor", geometry.quad((-50, 0, -50), (0, 0, 100), (100, 0, 0)),
               Material((f0,) * 3, "metal", roughness=rough)),
        Object("light", _disk(tuple(c), radius), Material((0, 0, 0), emission=(le,) * 3)),
    ], {1: CameraKey((1.5, 1.2, 0.0), (0, 0, 0), 0.5)})
    f = tracer_cls(sc, 16, 16, max_depth=1).render(1, spp=256)
    eye = np.array([1.5, 1.2, 0.0])
    wo = eye / np.linalg.norm(eye)
    r = (np.arange(200) + 0.5) / 200 * radius
    ph = (np.arange(400) + 0.5) / 400 * 2 * np.pi
    rr, pp = np.meshgrid(r, ph, indexing="ij")
    pts = np.stack([c[0] + rr * np.cos(pp), np.full_like(rr, c[1]), c[2] + rr * np.sin(pp)], -1).reshape(-1, 3)
    da = (rr * (radius / 200) * (2 * np.pi / 400)).reshape(-1)
    dist = np.linalg.norm(pts, axis=1)
    wi = pts / dist[:, None]
    n = np.array([0.0, 1.0, 0.0])
    fr = _ggx_brdf(f0, rough ** 2, n, wo, wi)
    want = float((fr * le * wi[:, 1] * wi[:, 1] / dist ** 2 * da).sum())  # cos_i · cos_l dA / r²
    assert want > 0.1
    assert f.color.mean() == pytest.approx(want, rel=0.02)


def _ggx_sphere_scene(roughness: float, kind: str = "metal") -> Scene:
    mat = Material((1.0, 1.0, 1.0), kind, roughness=roughness, specular=1.0)
    ball = Object("ball", geometry.icosphere((0, 0, 0), 1.0, 4), mat)
    return Scene("ggx-furnace", [ball], {1: CameraKey((0, 0, 3.2), (0, 0, 0), 45.0)}, sky=Sky((1.0,) * 3))


def _ggx_directional_albedo(alpha: float, mu: np.ndarray, n: int = 200) -> np.ndarray:
    """Numpy quadrature twin: E(mu) = integral of D G1(o) G1(i) / (4 mu_o mu_i) cos_i over the hemisphere."""
    a2 = alpha * alpha
    th = (np.arange(n) + 0.5) / n * np.pi / 2
    ph = (np.arange(2 * n) + 0.5) / (2 * n) * 2 * np.pi
    t, p = np.meshgrid(th, ph, indexing="ij")
    wi = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1)
    dw = np.sin(t) * (np.pi / 2 / n) * (np.pi / n)

    def g1(c):
        return 2 * c / (c + np.sqrt(a2 + (1 - a2) * c * c))

    out = []
    for m in np.atleast_1d(mu):
        wo = np.array([np.sqrt(1 - m * m), 0.0, m])
        h = wi + wo
        h /= np.linalg.norm(h, axis=-1, keepdims=True)
        d = a2 / (np.pi * (h[..., 2] ** 2 * (a2 - 1) + 1) ** 2)
        out.append((d * g1(m) * g1(wi[..., 2]) / (4 * m) * dw).sum())
    return np.array(out)


def test_ggx_white_furnace_keeps_energy_at_most_one(tracer_cls):
    """A white GGX sphere (F0 = 1) under a uniform white sky: every sample's weight F·G1 <= 1, so
    radiance <= 1 everywhere; per viewing angle it matches a numpy quadrature of the same BRDF."""
    means = {}
    for r in (0.1, 0.5, 1.0):
        pt = tracer_cls(_ggx_sphere_scene(r), 48, 48, max_depth=4)
        f = pt.render(1, spp=16)
        g = f.gbuffer
        hit = g.object_id == 1
        assert hit.mean() > 0.3
        assert f.color.max() <= 1.0 + 1e-4, f"roughness {r}: {f.color.max()}"
        view = pt.camera(1).eye - g.position
        mu = np.einsum("hwc,hwc->hw", g.normal, view / np.linalg.norm(view, axis=-1, keepdims=True))
        sel = hit & (mu > 0.3)
        means[r] = float(f.color[sel].mean())
        if r >= 0.5:
            bins = np.linspace(0.3, 1.0, 5)
            for lo, hi in zip(bins[:-1], bins[1:], strict=True):
                b = sel & (mu >= lo) & (mu < hi)
                want = _ggx_directional_albedo(r * r, mu[b][:: max(1, b.sum() // 40)]).mean()
                assert f.color[b].mean() == pytest.approx(want, rel=0.04), (r, lo, hi)
    assert means[0.1] > 0.97  # smooth: nearly all energy reflected
    assert means[1.0] < means[0.5] < means[0.1]  # single scattering loses energy as roughness grows


def test_glossy_coat_white_furnace_is_bounded(tracer_cls):
    mat = Material((1.0, 1.0, 1.0), "glossy", roughness=0.4)
    ball = Object("ball", geometry.icosphere((0, 0, 0), 1.0, 3), mat)
    sc = Scene("g", [ball], {1: CameraKey((0, 0, 3.2), (0, 0, 0), 45.0)}, sky=Sky((1.0, 1.0, 1.0)))
    f = tracer_cls(sc, 32, 32, max_depth=1).render(1, spp=64)
    hit = f.gbuffer.object_id == 1
    assert 0.85 < f.color[hit].mean() < 1.05


# ---- determinism and convergence ------------------------------------------------------------------

def test_same_seed_same_image_other_seed_other_noise(tracer_cls):
    sc = scenes.get("cornell")
    a = tracer_cls(sc, 32, 32, seed=7).render(3)
    b = tracer_cls(sc, 32, 32, seed=7).render(3)
    c = tracer_cls(sc, 32, 32, seed=8).render(3)
    np.testing.assert_array_equal(a.color, b.color)
    assert not np.array_equal(a.color, c.color)
    d = tracer_cls(sc, 32, 32, seed=7).render(4)  # another frame: independent noise, same G-buffer
    assert not np.array_equal(a.color, d.color)
    np.testing.assert_array_equal(a.gbuffer.depth, d.gbuffer.depth)


def test_reference_rmse_falls_like_inverse_sqrt_spp(tracer_cls):
    sc = scenes.get("cornell")
    ref = tracer_cls(sc, 24, 24, seed=99).render(1, spp=1024).color
    pt = tracer_cls(sc, 24, 24, seed=1)
    rmse = {n: float(np.sqrt(((pt.render(1, spp=n).color - ref) ** 2).mean())) for n in (4, 16, 64)}
    slope = np.polyfit(np.log([4, 16, 64]), np.log([rmse[4], rmse[16], rmse[64]]), 1)[0]
    assert -0.62 < slope < -0.38, rmse


# ---- G-buffer contract ---------------------------------------------------------------------------

def test_gbuffer_fields_follow_the_contract(tracer_cls):
    sc = scenes.get("cornell")
    pt = tracer_cls(sc, 48, 32)
    f = pt.render(1)
    g = f.gbuffer
    f.validate(32, 48)
    assert f.index == 1
    miss = g.miss_mask()
    assert miss.any() and (~miss).any()
    assert np.isposinf(g.depth[miss]).all() and (g.object_id[miss] == 0).all()
    assert (g.normal[miss] == 0).all() and (g.albedo[miss] == 0).all()
    np.testing.assert_allclose(np.linalg.norm(g.normal[~miss], axis=-1), 1.0, atol=1e-4)
    assert (g.object_id[~miss] >= 1).all()
    assert g.albedo.min() >= 0 and g.albedo.max() <= 1
    cam = pt.camera(1)
    # normals face the camera, depth is linear view depth of the position, positions lie on the rays
    view = g.position[~miss] - cam.eye
    assert (np.einsum("ij,ij->i", g.normal[~miss], view) < 1e-4).all()
    np.testing.assert_allclose(g.depth[~miss], view @ cam.forward, rtol=1e-4)
    d = cam.ray_directions()[~miss]
    np.testing.assert_allclose(view / np.linalg.norm(view, axis=1, keepdims=True), d, atol=1e-4)
    # first-hit emission: the light and only the light
    light = g.object_id == sc.object_id("light")
    assert light.any()
    le = sc.objects[sc.object_id("light") - 1].material.emission
    np.testing.assert_allclose(g.emission[light], np.broadcast_to(le, g.emission[light].shape))
    assert (g.emission[~light & ~miss] == 0).all()
    red = g.object_id == sc.object_id("left")
    np.testing.assert_allclose(g.albedo[red], np.broadcast_to((0.63, 0.065, 0.05), g.albedo[red].shape),
                               rtol=1e-6)


def test_sample_gbuffer_is_what_the_colour_sample_saw(tracer_cls):
    """gbuffer="sample": the G-buffer ray is colour sample 0's, so at depth 0 (emission seen directly,
    sky on a miss) the 1-spp colour *is* the emission pass, pixel for pixel; through the pixel centre
    it is not, at the light's and the sky's edges. The colour itself does not change."""
    sc = scenes.get("cornell")
    centre = tracer_cls(sc, 48, 32, max_depth=0).render(2)
    sample = tracer_cls(sc, 48, 32, max_depth=0, gbuffer="sample").render(2)
    np.testing.assert_array_equal(sample.color, centre.color)
    np.testing.assert_array_equal(sample.color, sample.gbuffer.emission)
    assert (centre.color != centre.gbuffer.emission).any()  # the light's edge pixels
    # with bounces, colour minus the sample's emission is the (non-negative) light the surface reflects
    bounced = tracer_cls(sc, 48, 32, gbuffer="sample").render(2)
    assert (bounced.color - bounced.gbuffer.emission).min() >= 0.0
    # positions lie on the jittered rays: inside their own pixel, not at its centre
    pt = tracer_cls(sc, 48, 32, gbuffer="sample")
    f = pt.render(3)
    hit = ~f.gbuffer.miss_mask()
    px, depth = pt.camera(3).project(f.gbuffer.position)
    ys, xs = np.nonzero(hit)
    off = px[hit] - np.stack([xs, ys], axis=-1)
    assert (off > -1e-3).all() and (off < 1 + 1e-3).all()
    assert np.abs(off - 0.5).max() > 0.4 and np.abs(off - 0.5).mean() > 0.15  # jittered, not centred
    np.testing.assert_allclose(depth[hit], f.gbuffer.depth[hit], rtol=1e-4)
    # another frame, another jitter; the same frame again, the same one
    again = pt.render(3)
    np.testing.assert_array_equal(again.gbuffer.position, f.gbuffer.position)
    assert (pt.render(4).gbuffer.position != f.gbuffer.position).any()
    # a static scene and camera still have zero motion
    np.testing.assert_allclose(pt.render(5).gbuffer.motion, 0.0, atol=1e-3)
    with pytest.raises(ValueError, match="gbuffer: expected one of centre, sample"):
        tracer_cls(sc, 8, 8, gbuffer="jittered")


def _brute_depth(scene, cam: Camera, frame=1):
    """Numpy brute force: linear depth of the closest triangle through every pixel centre."""
    tris = []
    for o in scene.objects:
        m = o.transform(frame)
        tris.append(o.mesh.triangles() @ m[:3, :3].T + m[:3, 3])
    t = np.concatenate(tris)
    d = cam.ray_directions().reshape(-1, 3)
    v0, e1, e2 = t[:, 0], t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    best = np.full(len(d), np.inf)
    for i in range(len(t)):  # loop over triangles, vectorised over rays
        p = np.cross(d, e2[i])
        det = p @ e1[i]
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1 / det
            tv = cam.eye - v0[i]
            u = (p @ tv) * inv
            q = np.cross(tv, e1[i])
            v = (d @ q) * inv
            tt = (q @ e2[i]) * inv
        ok = (det != 0) & (u >= 0) & (v >= 0) & (u + v <= 1) & (tt > 0)
        best = np.where(ok & (tt < best), tt, best)
    return (best * (d @ cam.forward)).reshape(cam.height, cam.width)


def test_gbuffer_depth_matches_brute_force_ray_casting(tracer_cls):
    sc = scenes.get("cornell-moving")
    pt = tracer_cls(sc, 40, 24)
    got = pt.render(10).gbuffer.depth
    want = _brute_depth(sc, pt.camera(10), 10).astype(np.float32)
    hit = np.isfinite(want)
    assert (np.isfinite(got) == hit).mean() > 0.995  # silhouettes may differ by rounding
    both = hit & np.isfinite(got)
    assert np.median(np.abs(got[both] - want[both]) / want[both]) < 1e-5
    assert (np.abs(got[both] - want[both]) / want[both] < 1e-3).mean() > 0.995


# ---- motion vectors ------------------------------------------------------------------------------

def _bilinear(img, q):
    """Sample (H,W,C) `img` at continuous pixel coords q (..., 2) (centres at +0.5); also the 4 taps."""
    h, w = img.shape[:2]
    x, y = q[..., 0] - 0.5, q[..., 1] - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    inside = (x0 >= 0) & (y0 >= 0) & (x0 + 1 < w) & (y0 + 1 < h)
    x0, y0 = np.clip(x0, 0, w - 2), np.clip(y0, 0, h - 2)
    taps = [(y0, x0), (y0, x0 + 1), (y0 + 1, x0), (y0 + 1, x0 + 1)]
    wts = [(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy]
    out = sum(wt[..., None] * img[ty, tx] for (ty, tx), wt in zip(taps, wts, strict=True))
    return out, inside, taps


def _object_space(scene, ids, pos, frame):
    out = np.zeros_like(pos, dtype=np.float64)
    for oid in np.unique(ids):
        if oid == 0:
            continue
        m = np.linalg.inv(scene.transform(int(oid), frame))
        sel = ids == oid
        out[sel] = pos[sel] @ m[:3, :3].T + m[:3, 3]
    return out


def _warp_check(scene, prev, cur, frame):
    """Warp frame t-1's positions by frame t's motion; per pixel: valid (all taps on the same object)
    and the object-space error in units of the pixel footprint."""
    g0, g1 = prev.gbuffer, cur.gbuffer
    h, w = g1.depth.shape
    ys, xs = np.mgrid[0:h, 0:w]
    q = np.stack([xs + 0.5, ys + 0.5], axis=-1) + g1.motion
    warped, inside, taps = _bilinear(g0.position.astype(np.float64), q)
    same = inside & (g1.object_id > 0)
    for ty, tx in taps:
        same &= g0.object_id[ty, tx] == g1.object_id
    p_prev = _object_space(scene, np.where(same, g1.object_id, 0), warped, frame - 1)
    p_cur = _object_space(scene, np.where(same, g1.object_id, 0), g1.position.astype(np.float64), frame)
    footprint = np.where(same, g1.depth, 1.0) * 2 * np.tan(np.radians(scene.camera_at(frame).fov) / 2) / h
    err = np.linalg.norm(p_prev - p_cur, axis=-1) / footprint
    return same, err


def test_motion_is_zero_for_a_static_scene_and_camera(tracer_cls):
    pt = tracer_cls(scenes.get("cornell"), 32, 24)
    np.testing.assert_allclose(pt.render(5).gbuffer.motion, 0.0, atol=1e-3)


def test_motion_warp_reproduces_positions_camera_and_object_motion(tracer_cls):
    sc = scenes.get("cornell-moving")
    pt = tracer_cls(sc, 64, 48)
    prev, cur = pt.render(11), pt.render(12)
    sphere = cur.gbuffer.object_id == sc.object_id("sphere")
    assert np.abs(cur.gbuffer.motion[sphere]).max() > 0.5  # the sphere really moves on screen
    valid, err = _warp_check(sc, prev, cur, 12)
    assert valid.mean() > 0.5 and (valid & sphere).sum() > 50
    # bilinear interpolation of positions is exact only on screen-parallel planes: perspective,
    # creases and curvature leave a few hundredths of a pixel footprint; a wrong motion leaves >= 1
    assert np.median(err[valid]) < 0.02 and np.percentile(err[valid], 95) < 0.1, np.percentile(err[valid], 95)
    assert err[valid].max() < 0.5
    # numpy twin: object space of frame t -> world of frame t-1 -> previous camera = p + motion
    g = cur.gbuffer
    hit = g.object_id > 0
    ys, xs = np.mgrid[0:48, 0:64]
    target = np.stack([xs + 0.5, ys + 0.5], -1) + g.motion
    p_obj = _object_space(sc, g.object_id, g.position.astype(np.float64), 12)
    p_prev = np.zeros_like(p_obj)
    for oid in np.unique(g.object_id[hit]):
        m = sc.transform(int(oid), 11)
        sel = g.object_id == oid
        p_prev[sel] = p_obj[sel] @ m[:3, :3].T + m[:3, 3]
    px_prev, _ = pt.camera(11).project(p_prev)
    np.testing.assert_allclose(px_prev[hit], target[hit], atol=2e-2)
    # static objects: world positions themselves reproduce (only the camera moved)
    static = valid & ~sphere
    warped, _, _ = _bilinear(prev.gbuffer.position.astype(np.float64),
                             np.stack(np.meshgrid(np.arange(64) + 0.5, np.arange(48) + 0.5), -1)
                             + cur.gbuffer.motion)
    assert np.abs(warped[static] - cur.gbuffer.position[static]).max() < 0.02


def test_disocclusions_are_exactly_the_pixels_that_do_not_warp(tracer_cls):
    """Static camera and wall, a card moving exactly 4 px per frame: uncovered pixels are known."""
    w, h = 64, 40
    key = CameraKey((0, 0, 5), (0, 0, 0), 40.0)
    cam = Camera.from_key(key, w, h)
    z = 2.0  # card depth (distance from the camera along -z is 5 - z = 3)
    dist = 5.0 - z

    def world_x(px):
        return (px / w * 2 - 1) * cam.tan_x * dist

    def world_y(py):
        return (1 - py / h * 2) * cam.tan_y * dist

    x0, x1, y0, y1 = world_x(10.25), world_x(30.25), world_y(30.25), world_y(10.25)
    step = world_x(14.25) - world_x(10.25)  # 4 pixels at the card's depth
    card = geometry.quad((x0, y0, z), (x1 - x0, 0, 0), (0, y1 - y0, 0))
    sc = Scene("disocc", [
        Object("wall", geometry.quad((-10, -10, -1), (20, 0, 0), (0, 20, 0)), Material((0.5, 0.5, 0.5))),
        Object("card", card, Material((0.8, 0.2, 0.2)),
               {1: Transform((0, 0, 0)), 9: Transform((8 * step, 0, 0))}),
    ], {1: key}, sky=Sky((1.0, 1.0, 1.0)))
    pt = tracer_cls(sc, w, h)
    prev, cur = pt.render(4), pt.render(5)
    g0, g1 = prev.gbuffer, cur.gbuffer
    wall, card_id = sc.object_id("wall"), sc.object_id("card")
    on_card = g1.object_id == card_id
    np.testing.assert_allclose(g1.motion[on_card], np.broadcast_to((-4.0, 0.0), g1.motion[on_card].shape),
                               atol=1e-3)
    np.testing.assert_allclose(g1.motion[g1.object_id == wall], 0.0, atol=1e-3)
    # nearest-tap reprojection
    ys, xs = np.mgrid[0:h, 0:w]
    qx = np.floor(xs + 0.5 + g1.motion[..., 0]).astype(int)
    qy = np.floor(ys + 0.5 + g1.motion[..., 1]).astype(int)
    fails = g0.object_id[np.clip(qy, 0, h - 1), np.clip(qx, 0, w - 1)] != g1.object_id
    truth = (g1.object_id == wall) & (g0.object_id == card_id)  # wall pixels the card covered before
    assert truth.sum() == 4 * 20  # a 4 px wide, 20 px tall strip
    np.testing.assert_array_equal(fails, truth)


def test_room_frame_is_well_formed(tracer_cls):
    f = tracer_cls(scenes.get("room"), 48, 27).render(1)
    assert not f.gbuffer.miss_mask().any()  # closed interior
    assert f.sanitized == 0 and f.color.mean() > 0.01


# ---- the specular split ---------------------------------------------------------------------------

def test_specular_split_is_nothing_on_diffuse_and_everything_on_metal(tracer_cls):
    pt = tracer_cls(scenes.get("cornell"), 32, 24, max_depth=2)
    f, spec, spec_albedo = pt.render_split(1)
    np.testing.assert_array_equal(f.color, pt.render(1).color)  # the split does not change the colour
    assert not spec.any() and not spec_albedo.any()
    pt = tracer_cls(_ggx_sphere_scene(0.5), 32, 32, max_depth=3, gbuffer="sample")  # the G-buffer of sample 0
    f, spec, spec_albedo = pt.render_split(1)
    metal = f.gbuffer.object_id == 1
    assert metal.mean() > 0.3
    np.testing.assert_allclose(spec[metal], f.color[metal], rtol=1e-5, atol=1e-7)
    assert not spec[~metal].any()
    np.testing.assert_array_equal(spec_albedo[metal], f.gbuffer.albedo[metal])


def test_specular_split_of_a_glossy_coat_is_its_microfacet_lobe(tracer_cls):
    """Under a uniform sky with one bounce, the coat's specular part is the GGX lobe of F0 = specular alone,
    which a metal of that F0 and roughness renders by itself: the split of the lobe mixture is unbiased."""
    def ball(material):
        obj = Object("ball", geometry.icosphere((0, 0, 0), 1.0, 3), material)
        return Scene("g", [obj], {1: CameraKey((0, 0, 3.2), (0, 0, 0), 45.0)}, sky=Sky((1.0, 1.0, 1.0)))

    coat = tracer_cls(ball(Material((0.5, 0.5, 0.5), "glossy", roughness=0.4, specular=0.04)), 32, 32, max_depth=1)
    f, spec, spec_albedo = coat.render_split(1, spp=256)
    metal = tracer_cls(ball(Material((0.04, 0.04, 0.04), "metal", roughness=0.4)), 32, 32, max_depth=1)
    lobe = metal.render(1, spp=256).color
    hit = f.gbuffer.object_id == 1
    inner = hit.copy()  # off the silhouette, where some of a pixel's 256 jittered samples see the sky
    inner[1:-1, 1:-1] &= hit[:-2, 1:-1] & hit[2:, 1:-1] & hit[1:-1, :-2] & hit[1:-1, 2:]
    inner[[0, -1], :] = inner[:, [0, -1]] = False
    assert inner.mean() > 0.3
    assert spec[inner].mean() == pytest.approx(lobe[inner].mean(), rel=0.02)
    assert 0 < spec[inner].mean() < 0.5 * f.color[inner].mean()
    assert (spec <= f.color + 1e-6).all()
    np.testing.assert_array_equal(spec_albedo[hit], np.float32(0.04))
