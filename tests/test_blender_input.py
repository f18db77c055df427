"""Blender input: warnings that name the fix, the specular-aware albedo, depth misses, rebuilt normals.

Crafted files (Cycles' channel names, written with OpenEXR) and the real Blender 3.4 / 5.0 renders in
tests/data/blender/ (see its README.md for what each variant is).
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np
import OpenEXR
import pytest

from denoiser.io import FrameFormatError, read_aov_frame, read_frame
from denoiser.io.checks import MESSAGES, SEED_CORRELATION, issued, noise_correlation, noise_residual
from denoiser.io.exr import read_exr
from denoiser.io.layout import plan_frame
from denoiser.io.reconstruct import ASSUMED_FOV_DEG, normal_from_depth, normal_from_position

DATA = Path(__file__).parent / "data" / "blender"
H, W = 24, 32


def _write(path, channels):
    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(hdr, {k: np.ascontiguousarray(v, np.float32) for k, v in channels.items()}) as f:
        f.write(str(path))


def _key(request) -> str:
    return f"test-{request.node.nodeid}"


def _warnings(caplog):
    return [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING and r.name == "svgf.io"]


def _analytic(w=W, h=H, fov=ASSUMED_FOV_DEG, angle=0.6):
    """A sphere over a floor seen by a pinhole camera (Blender's: looking down -Z, y up), the camera turned
    by `angle` about the world's y axis: (world position, world normal, view depth, miss, view normal in
    x-right/y-down/z-forward camera axes)."""
    f = 0.5 * w / np.tan(np.radians(fov) / 2)
    ys, xs = np.meshgrid(np.arange(h) + 0.5 - h / 2, np.arange(w) + 0.5 - w / 2, indexing="ij")
    d = np.stack([xs / f, -ys / f, -np.ones_like(xs)], -1)
    t = np.full((h, w), np.inf)
    n = np.zeros((h, w, 3))
    c, r = np.array([0.3, 0.0, -5.0]), 1.2
    b = np.einsum("...i,i->...", d, -c)
    a = np.einsum("...i,...i->...", d, d)
    disc = b * b - a * (c @ c - r * r)
    ts = (-b - np.sqrt(np.maximum(disc, 0))) / a
    sphere = (disc > 0) & (ts > 0)
    t[sphere] = ts[sphere]
    with np.errstate(divide="ignore"):
        tp = -1.0 / d[..., 1]
    floor = (tp > 0) & (tp < t)
    t[floor] = tp[floor]
    p = d * np.where(np.isfinite(t), t, 0)[..., None]
    n[sphere & ~floor] = ((p - c) / r)[sphere & ~floor]
    n[floor] = (0, 1, 0)
    miss = ~np.isfinite(t)
    rot = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    depth = np.where(miss, np.inf, -p[..., 2])
    view_n = np.stack([n[..., 0], -n[..., 1], -n[..., 2]], -1)
    return ((p @ rot.T + (1, 2, 3)).astype(np.float32), (n @ rot.T).astype(np.float32),
            depth.astype(np.float32), miss, view_n)


def _blender(layer="ViewLayer", seed=0, noise_seed=None, vector=True, index=True, normal=True, position=True,
             diffcol=True, glosscol=True, depth_pass="Depth", new_names=False):
    """Cycles channels of the analytic scene with 1-spp-like noise (`noise_seed`: the render's seed)."""
    pos, nrm, depth, miss, _ = _analytic()
    rng = np.random.default_rng(seed)
    nrng = np.random.default_rng(seed if noise_seed is None else noise_seed)
    base = np.where(miss[..., None], 0.2, 0.6 + 0.3 * nrm[..., 1:2]) * np.array([0.8, 0.7, 0.6])
    color = base * nrng.exponential(1.0, (H, W, 1))
    p = layer + "."
    ch = {}
    for i, c in enumerate("RGB"):
        ch[f"{p}Combined.{c}"] = color[..., i]
        ch[f"{p}Denoising Albedo.{c}"] = rng.uniform(0, 2, (H, W))  # mirror-following, noisy
        if diffcol:
            ch[f"{p}{'Diffuse Color' if new_names else 'DiffCol'}.{c}"] = np.full((H, W), 0.5 + 0.1 * i)
        if glosscol:
            ch[f"{p}{'Glossy Color' if new_names else 'GlossCol'}.{c}"] = np.full((H, W), 0.3)
    ch[f"{p}Combined.A"] = (~miss).astype(np.float32)
    if normal:
        for i, c in enumerate("XYZ"):
            ch[f"{p}Normal.{c}"] = nrm[..., i]
    if position:
        for i, c in enumerate("XYZ"):
            ch[f"{p}Position.{c}"] = np.where(miss, 0, pos[..., i])
    if depth_pass == "Depth":
        ch[f"{p}Depth.Z"] = np.where(miss, 1e10, depth)
    elif depth_pass == "Denoising Depth":
        ch[f"{p}Denoising Depth.Z"] = np.where(miss, 0, depth)
    vec = rng.normal(size=(H, W, 4)) if vector else np.zeros((H, W, 4))
    for i, c in enumerate("XYZW"):
        ch[f"{p}Vector.{c}"] = vec[..., i]
    ids = rng.integers(1, 4, (H, W)) if index else np.zeros((H, W))
    ch[f"{p}{'Object Index' if new_names else 'IndexOB'}.X"] = np.where(miss, 0, ids)
    return ch


# --- warnings -------------------------------------------------------------------------------------------
def test_all_zero_vector_warns_once_per_sequence(tmp_path, caplog, request):
    for i in (1, 2, 3):
        _write(tmp_path / f"{i:04d}.exr", _blender(seed=i, vector=False))
    _write(tmp_path / "moving.exr", _blender(seed=1))
    with caplog.at_level(logging.WARNING, logger="svgf.io"):
        for i in (1, 2, 3):
            read_frame(tmp_path / f"{i:04d}.exr", index=i, log_key=_key(request))
    got = [m for m in _warnings(caplog) if "Vector pass is all zero" in m]
    assert len(got) == 1 and "Render Properties > Motion Blur off" in got[0]
    assert [w.code for w in issued(_key(request))] == ["motion_blur"]
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="svgf.io"):
        read_frame(tmp_path / "moving.exr", log_key=_key(request) + "-moving")
    assert not _warnings(caplog)


def test_all_zero_index_warns_with_the_pass_index_fix(tmp_path, caplog, request):
    _write(tmp_path / "a.exr", _blender(index=False, new_names=True))
    with caplog.at_level(logging.WARNING, logger="svgf.io"):
        fr = read_frame(tmp_path / "a.exr", log_key=_key(request))
    assert fr.gbuffer.object_id is None
    (msg,) = _warnings(caplog)
    assert "the Object Index pass is all zero" in msg and "Object Properties > Relations > Pass Index" in msg
    assert "object-id test is off" in msg


def _seq(tmp_path, noise_seeds):
    for i, s in enumerate(noise_seeds, 1):
        _write(tmp_path / f"{i:04d}.exr", _blender(seed=i, noise_seed=s))


@pytest.mark.parametrize("animated", [False, True])
def test_identical_noise_warns_only_without_animated_seed(tmp_path, caplog, request, animated):
    _seq(tmp_path, [1, 2, 3] if animated else [7, 7, 7])
    with caplog.at_level(logging.WARNING, logger="svgf.io"):
        for i in (1, 2, 3):
            read_frame(tmp_path / f"{i:04d}.exr", index=i, log_key=_key(request))
    seed = [m for m in _warnings(caplog) if "same noise" in m]
    if animated:
        assert seed == []
    else:
        assert len(seed) == 1 and "Sampling > Advanced > Seed: enable Use Animated Seed" in seed[0]
        assert "frames 1 and 2 have the same noise" in seed[0]


def test_identical_noise_found_when_frames_are_read_out_of_order(tmp_path, request):
    _seq(tmp_path, [7, 7, 7])
    for i in (3, 1, 2):  # parallel readers finish in any order
        read_frame(tmp_path / f"{i:04d}.exr", index=i, log_key=_key(request))
    assert [w.code for w in issued(_key(request))] == ["static_seed"]


def test_noise_correlation_ignores_edges_and_needs_noise():
    _, nrm, depth, _, _ = _analytic()
    clean = np.repeat((0.3 + 0.5 * (nrm[..., 1:2] > 0.5)).astype(np.float32), 3, -1)  # edges, no noise
    assert noise_correlation(noise_residual(clean, nrm, depth), noise_residual(clean, nrm, depth)) is None
    rng = np.random.default_rng(0)
    a = clean * rng.exponential(1.0, (H, W, 1)).astype(np.float32)
    b = clean * rng.exponential(1.0, (H, W, 1)).astype(np.float32)
    assert abs(noise_correlation(noise_residual(a, nrm, depth), noise_residual(b, nrm, depth))) < SEED_CORRELATION
    assert noise_correlation(noise_residual(a, nrm, depth), noise_residual(a, nrm, depth)) > 0.99


def test_a_nearly_converged_frames_repeating_detail_is_not_taken_for_repeated_noise():
    """A high-spp render keeps a small residual that is the image's own fine detail (wires, texture
    aliasing), the same in the next frame: below SEED_MIN_NOISE there is no verdict; real 1-spp noise of
    a dim scene (0.007) is still measured."""
    from denoiser.io.checks import SEED_MIN_NOISE

    _, nrm, depth, _, _ = _analytic()
    rng = np.random.default_rng(3)
    base = np.full((H, W, 3), 0.3, np.float32)
    detail = rng.normal(0.0, 1.0, (H, W, 1)).astype(np.float32)

    def frame(amplitude, noise_seed):
        noise = np.random.default_rng(noise_seed).normal(0.0, 1.0, (H, W, 1)).astype(np.float32)
        return np.clip(base + amplitude * (detail + 0.3 * noise), 0, None)

    def med(c):
        r, m = noise_residual(c, nrm, depth)
        return float(np.median(np.abs(r[m])))

    fine_a, fine_b = frame(0.0075, 1), frame(0.0075, 2)  # a 256-spp reference's fine detail
    assert 2e-3 < med(fine_a) < SEED_MIN_NOISE
    assert noise_correlation(noise_residual(fine_a, nrm, depth), noise_residual(fine_b, nrm, depth)) is None
    dim_a = frame(0.025, 1)  # a dim 1-spp frame (median ~0.007) repeated: measured, and the same noise
    assert med(dim_a) > SEED_MIN_NOISE
    assert noise_correlation(noise_residual(dim_a, nrm, depth), noise_residual(dim_a, nrm, depth)) > 0.99


def test_depth_zero_and_1e10_on_misses_are_misses_not_bad_values(tmp_path):
    _, _, depth, miss, _ = _analytic()
    for name, kind in (("dd.exr", "Denoising Depth"), ("d.exr", "Depth")):
        _write(tmp_path / name, _blender(depth_pass=kind))
        fr = read_frame(tmp_path / name)
        assert "depth" not in fr.stats and fr.sanitized == 0
        np.testing.assert_array_equal(fr.gbuffer.miss_mask(), miss)
        np.testing.assert_array_equal(fr.gbuffer.depth[~miss], depth[~miss])


# --- albedo ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("new_names", [False, True], ids=["3.x", "4.x-5.x"])
def test_albedo_is_diffcol_plus_glosscol(tmp_path, new_names):
    ch = _blender(new_names=new_names)
    d = "Diffuse Color" if new_names else "DiffCol"
    g = "Glossy Color" if new_names else "GlossCol"
    ch[f"ViewLayer.{g}.R"] = np.full((H, W), 0.04)  # a Fresnel-weighted dielectric reflectance (5.x)
    for c in "RGB":
        ch[f"ViewLayer.{d}.{c}"][:, :8] = 0.0  # a metal: no diffuse colour
    ch[f"ViewLayer.{g}.R"][:, :8] = 1.3  # over 1: clamped
    _write(tmp_path / "a.exr", ch)
    fr = read_frame(tmp_path / "a.exr")
    np.testing.assert_allclose(fr.gbuffer.albedo[:, 8:, 0], 0.5 + 0.04, rtol=1e-6)
    np.testing.assert_allclose(fr.gbuffer.albedo[:, 8:, 2], 0.7 + 0.3, rtol=1e-6)
    np.testing.assert_allclose(fr.gbuffer.albedo[:, :8, 0], 1.0)
    plan = plan_frame(read_exr(tmp_path / "a.exr"))
    assert plan.albedo_source == f"{d} + {g}"
    assert (f"albedo <- clamp(ViewLayer.{d}.R,ViewLayer.{d}.G,ViewLayer.{d}.B + ViewLayer.{g}.R,"
            f"ViewLayer.{g}.G,ViewLayer.{g}.B, 0, 1)") in plan.describe()


def test_albedo_is_denoising_albedo_where_glosscol_is_a_tint(tmp_path):
    """Blender 3.x writes GlossCol 1.0 on dielectrics (the specular tint): the sum would be white. There
    Denoising Albedo is read (it does not follow bounces on a dielectric), DiffCol without it; a metal
    (DiffCol 0) keeps GlossCol, its colour."""
    ch = _blender()
    for c in "RGB":
        ch[f"ViewLayer.GlossCol.{c}"] = np.full((H, W), 1.0)
        ch[f"ViewLayer.DiffCol.{c}"][:, :8] = 0.0
    _write(tmp_path / "a.exr", ch)
    fr = read_frame(tmp_path / "a.exr")
    want = np.minimum(np.stack([ch[f"ViewLayer.Denoising Albedo.{c}"] for c in "RGB"], -1), 1.0)
    np.testing.assert_allclose(fr.gbuffer.albedo[:, 8:], want[:, 8:], rtol=1e-6)
    np.testing.assert_allclose(fr.gbuffer.albedo[:, :8], 1.0)
    described = plan_frame(read_exr(tmp_path / "a.exr")).describe()
    assert "ViewLayer.Denoising Albedo.B where the sum is over 1.05" in described
    for c in "RGB":
        del ch[f"ViewLayer.Denoising Albedo.{c}"]
    _write(tmp_path / "b.exr", ch)
    fr = read_frame(tmp_path / "b.exr")
    np.testing.assert_allclose(fr.gbuffer.albedo[:, 8:], np.broadcast_to([0.5, 0.6, 0.7], (H, W - 8, 3)), rtol=1e-6)
    np.testing.assert_allclose(fr.gbuffer.albedo[:, :8], 1.0)


def test_albedo_falls_back_to_diffcol_then_denoising_albedo(tmp_path):
    _write(tmp_path / "d.exr", _blender(glosscol=False))
    fr = read_frame(tmp_path / "d.exr")
    np.testing.assert_allclose(fr.gbuffer.albedo[..., 2], 0.7, rtol=1e-6)
    assert plan_frame(read_exr(tmp_path / "d.exr")).albedo_source == "DiffCol"
    ch = _blender(diffcol=False)
    _write(tmp_path / "n.exr", ch)
    fr = read_frame(tmp_path / "n.exr")
    np.testing.assert_allclose(fr.gbuffer.albedo[..., 0], np.minimum(ch["ViewLayer.Denoising Albedo.R"], 1.0))
    assert plan_frame(read_exr(tmp_path / "n.exr")).albedo_source == "Denoising Albedo"


def test_albedo_mapping_overrides_the_specular_aware_choice(tmp_path):
    ch = _blender()
    _write(tmp_path / "a.exr", ch)
    fr = read_frame(tmp_path / "a.exr", mapping="albedo=Denoising Albedo.R,Denoising Albedo.G,Denoising Albedo.B")
    np.testing.assert_allclose(fr.gbuffer.albedo[..., 1], np.minimum(ch["ViewLayer.Denoising Albedo.G"], 1.0))
    assert read_frame(tmp_path / "a.exr", mapping="albedo=none").gbuffer.albedo is None


# --- rebuilt normals --------------------------------------------------------------------------------------
def _agreement(got, want, miss):
    dots = np.einsum("...i,...i->...", got, want)[~miss]
    return float(np.median(dots)), float(np.mean(dots > 0.98))


def test_normal_from_position_is_world_space_and_faces_the_camera():
    pos, nrm, _, miss, _ = _analytic(angle=0.6)
    rebuilt = normal_from_position(pos, miss)
    med, share = _agreement(rebuilt, nrm, miss)
    assert med > 0.995 and share > 0.9  # the rest: silhouette pixels
    assert not rebuilt[miss].any()


def test_normal_from_depth_is_view_space():
    _, nrm, depth, miss, view_n = _analytic(angle=0.6)
    rebuilt = normal_from_depth(depth)
    med, share = _agreement(rebuilt, view_n, miss)
    assert med > 0.995 and share > 0.9
    assert _agreement(rebuilt, nrm, miss)[0] < 0.95  # not the world normals: the camera is turned


def test_missing_normal_rebuilt_from_position_with_a_warning(tmp_path, caplog, request):
    _, nrm, _, miss, _ = _analytic()
    _write(tmp_path / "a.exr", _blender(normal=False))
    with caplog.at_level(logging.INFO, logger="svgf.io"):
        fr = read_frame(tmp_path / "a.exr", log_key=_key(request))
    assert _agreement(fr.gbuffer.normal, nrm, miss)[0] > 0.995
    text = "\n".join(r.getMessage() for r in caplog.records)
    assert "normal <- rebuilt from position (world space)" in text
    (w,) = _warnings(caplog)
    assert "no Normal pass: normals rebuilt from position" in w and "flat-shaded" in w
    assert "View Layer Properties > Passes > Data > Normal" in w


def test_missing_normal_and_position_rebuilt_from_depth(tmp_path, caplog, request):
    _, _, _, miss, view_n = _analytic()
    _write(tmp_path / "a.exr", _blender(normal=False, position=False))
    with caplog.at_level(logging.WARNING, logger="svgf.io"):
        fr = read_frame(tmp_path / "a.exr", log_key=_key(request))
    assert _agreement(fr.gbuffer.normal, view_n, miss)[0] > 0.995
    (w,) = _warnings(caplog)
    assert "rebuilt from depth" in w and "camera space, not world space" in w and "camera rotation" in w


def test_plain_exr_with_z_is_a_degraded_frame_naming_multilayer(tmp_path, caplog, request):
    _, _, depth, miss, _ = _analytic()
    c = np.full((H, W), 0.5, np.float32)
    _write(tmp_path / "p.exr", {"R": c, "G": c, "B": c, "A": c, "Z": depth})
    with caplog.at_level(logging.WARNING, logger="svgf.io"):
        fr = read_frame(tmp_path / "p.exr", log_key=_key(request))
    assert fr.gbuffer.normal[~miss].any()
    (w,) = _warnings(caplog)
    assert "single-layer EXR without the Normal pass" in w and "OpenEXR MultiLayer" in w


def test_nothing_to_rebuild_from_names_what_to_enable(tmp_path):
    _write(tmp_path / "a.exr", _blender(normal=False, depth_pass=None))
    with pytest.raises(FrameFormatError, match=r"missing depth .*In Blender, enable View Layer Properties > "
                                               r"Passes > Data > Z"):
        read_frame(tmp_path / "a.exr")


def test_aov_files_without_normal_rebuild_it(tmp_path, request):
    pos, nrm, depth, miss, _ = _analytic()
    c = np.full((H, W), 0.5, np.float32)
    _write(tmp_path / "c.exr", {"R": c, "G": c, "B": c})
    _write(tmp_path / "d.exr", {"Z": depth})
    _write(tmp_path / "p.exr", {f"{k}": pos[..., i] for i, k in enumerate("XYZ")})
    fr = read_aov_frame({"color": tmp_path / "c.exr", "depth": tmp_path / "d.exr", "position": tmp_path / "p.exr"},
                        log_key=_key(request))
    assert _agreement(fr.gbuffer.normal, nrm, miss)[0] > 0.995
    assert [w.code for w in issued(_key(request))] == ["normal_rebuilt"]
    _write(tmp_path / "id.exr", {"X": np.zeros((H, W), np.float32)})
    fr = read_aov_frame({"color": tmp_path / "c.exr", "depth": tmp_path / "d.exr", "position": tmp_path / "p.exr",
                         "object_id": tmp_path / "id.exr"}, log_key=_key(request) + "-id")
    assert fr.gbuffer.object_id is None
    (w,) = [w for w in issued(_key(request) + "-id") if w.code == "no_pass_index"]
    assert f"the {tmp_path / 'id.exr'}:X pass is all zero" in w.message


# --- real Blender renders ---------------------------------------------------------------------------------
def _real(variant: str) -> Path:
    folder = DATA / variant
    if not folder.is_dir():
        pytest.skip(f"{folder} not there")
    return folder


def _read_all(folder: Path, key: str, **kw):
    return [read_frame(p, index=int(p.stem), log_key=key, **kw) for p in sorted(folder.glob("*.exr"))]


@pytest.mark.parametrize("variant", ["b34_motion_blur", "b50_motion_blur"])
def test_real_motion_blur_warns(variant, request, caplog):
    with caplog.at_level(logging.WARNING, logger="svgf.io"):
        _read_all(_real(variant), _key(request))
    assert [w.code for w in issued(_key(request))] == ["motion_blur"]
    assert MESSAGES["motion_blur"] in _warnings(caplog)[0]


@pytest.mark.parametrize("variant", ["b34_pan", "b50_pan"])
def test_real_default_settings_raise_no_warning(variant, request, caplog):
    with caplog.at_level(logging.WARNING, logger="svgf.io"):
        frames = _read_all(_real(variant), _key(request))
    assert issued(_key(request)) == [] and not _warnings(caplog)
    assert len(frames) == 4 and all(f.sanitized == 0 for f in frames)


def test_real_static_seed_warns_and_animated_seed_does_not(request):
    _read_all(_real("b34_still_static_seed"), _key(request) + "-static")
    _read_all(_real("b34_still_animated_seed"), _key(request) + "-animated")
    assert [w.code for w in issued(_key(request) + "-static")] == ["static_seed"]
    assert issued(_key(request) + "-animated") == []


def test_real_no_pass_index_warns(request):
    (fr,) = _read_all(_real("b50_no_pass_index"), _key(request))
    assert fr.gbuffer.object_id is None
    (w,) = issued(_key(request))
    assert w.code == "no_pass_index" and "the Object Index pass is all zero" in w.message


@pytest.mark.parametrize("variant", ["b34_plain", "b50_plain"])
def test_real_plain_exr_names_multilayer(variant):
    (path,) = sorted(_real(variant).glob("*.exr"))
    with pytest.raises(FrameFormatError, match=r"single-layer EXR \(A, B, G, R only\): if it comes from Blender, "
                                               r"set Output Properties > Output > File Format to OpenEXR MultiLayer"):
        read_frame(path)


@pytest.mark.parametrize("variant, d, g", [("b34_pan", "DiffCol", "GlossCol"),
                                           ("b50_pan", "Diffuse Color", "Glossy Color")])
def test_real_albedo_on_the_mirror_sphere_is_its_specular_colour(variant, d, g):
    path = _real(variant) / "0001.exr"
    plan = plan_frame(read_exr(path))
    assert plan.albedo_source == f"{d} + {g}"
    fr = read_frame(path)
    sphere = fr.gbuffer.object_id == 3  # MirrorSphere (README: pass indices in object-name order)
    assert sphere.sum() > 20
    ours = fr.gbuffer.albedo[sphere].mean(-1)
    den = read_frame(path, mapping="albedo=Denoising Albedo.R,Denoising Albedo.G,Denoising Albedo.B")
    theirs = den.gbuffer.albedo[sphere].mean(-1)  # mirror-following, then clamped to 1
    assert np.std(ours) < 0.5 * np.std(theirs)  # first-hit colour: steady across the sphere
    assert np.percentile(ours, 5) > 0.5  # a metal: DiffCol 0, GlossCol carries it


def test_real_denoising_depth_misses_are_not_bad_values():
    path = _real("b34_pan") / "0001.exr"
    by_z = read_frame(path)
    by_dd = read_frame(path, mapping="depth=Denoising Depth.Z")  # 0 on misses
    assert by_dd.sanitized == 0 and "depth" not in by_dd.stats
    assert (by_dd.gbuffer.miss_mask() == by_z.gbuffer.miss_mask()).mean() > 0.99


def test_real_without_normal_rebuilds_it_close_to_blenders(tmp_path):
    src = _real("b34_pan") / "0001.exr"
    ch = read_exr(src)
    keep = {k: v for k, v in ch.items() if ".Normal." not in k}
    _write(tmp_path / "0001.exr", keep)
    fr = read_frame(tmp_path / "0001.exr")
    ref = read_frame(src)
    hit = ~ref.gbuffer.miss_mask()
    dots = np.einsum("...i,...i->...", fr.gbuffer.normal, ref.gbuffer.normal)[hit]
    assert np.median(dots) > 0.98  # flat floor and wall, spheres: geometric vs shading normals


def test_real_sequence_pattern_as_blender_names_it(tmp_path):
    from svgf.jobs.sequence import SequenceError, resolve

    folder = tmp_path / "render"
    shutil.copytree(_real("b34_pan"), folder)
    with pytest.raises(SequenceError, match=r"use ####\.exr"):
        resolve({"frame": str(folder / "#.exr")})
    items, _ = resolve({"frame": str(folder / "####.exr")})
    assert [i for i, _ in items] == [1, 2, 3, 4]


def test_real_two_view_layers_name_both_and_the_flag(request):
    path = _real("b34_two_layers") / "0001.exr"
    fr = read_frame(path, log_key=_key(request))
    (w,) = issued(_key(request))
    assert w.code == "several_layers" and "view layers 'Props', 'ViewLayer'" in w.message
    assert "--map layer=NAME" in w.message
    main = read_frame(path, mapping="layer=ViewLayer", log_key=_key(request) + "-named")
    assert issued(_key(request) + "-named") == []  # a layer was named: nothing silent
    pan = read_frame(_real("b34_pan") / "0001.exr")
    np.testing.assert_array_equal(main.color, pan.color)  # README: ViewLayer is b34_pan's first frame
    assert not np.array_equal(fr.color, main.color)


@pytest.mark.parametrize("variant", ["b34_pan", "b50_pan"])
def test_real_albedo_keeps_the_floor_texture(variant):
    """3.4's GlossCol is 1.0 on the diffuse floor (a tint): its albedo is Denoising Albedo there, not white;
    5.0's is a reflectance (about 0.05): its albedo is the sum."""
    path = _real(variant) / "0001.exr"
    ch = read_exr(path)
    fr = read_frame(path)
    floor = fr.gbuffer.object_id == 1
    d, g = ("DiffCol", "GlossCol") if variant.startswith("b34") else ("Diffuse Color", "Glossy Color")
    diff, gloss, den = (np.stack([ch[f"ViewLayer.{p}.{c}"] for c in "RGB"], -1).astype(np.float32)
                        for p in (d, g, "Denoising Albedo"))
    want = np.clip(den if variant.startswith("b34") else diff + gloss, 0, 1)
    np.testing.assert_allclose(fr.gbuffer.albedo[floor], want[floor], atol=1e-6)
    assert np.median(fr.gbuffer.albedo[floor]) < 0.9  # the checker's colours, not a white albedo
