"""The scoreboard's pixel classes (benchmarks/quality.py, analysis["psnr_by_class"]): each mask on tiny synthetic
frames picks what it should and nothing else; metal from Blender's DiffCol on real Blender files; the classes
pooled over a tiny dataset scored end to end."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import OpenEXR
import pytest

from denoiser import Frame, GBuffer
from denoiser.io import read_frame, tonemap, write_canonical

ROOT = Path(__file__).resolve().parents[1]
F = np.float32


@pytest.fixture(scope="module")
def q():
    spec = importlib.util.spec_from_file_location("quality_bench_classes", ROOT / "benchmarks" / "quality.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _flat_normal(h, w):
    n = np.zeros((h, w, 3), F)
    n[..., 2] = 1.0
    return n


def _cols(mask):
    return sorted(set(np.nonzero(mask)[1].tolist()))


# --- edges -----------------------------------------------------------------------------------------------------

def test_depth_step_gives_edges_only_along_the_step(q):
    h, w = 12, 16
    depth = np.full((h, w), 2.0, F)
    depth[:, 8:] = 3.0  # a 50% step between columns 7 and 8
    e = q.edge_mask(depth, _flat_normal(h, w))
    assert e[:, 7].all() and e[:, 8].all()
    assert _cols(e) == [7, 8]


def test_planes_and_gentle_ramps_are_not_edges(q):
    h, w = 12, 16
    ramp = (2.0 * 1.03 ** np.arange(w, dtype=F))[None, :].repeat(h, 0)  # 3% per pixel: a plane at a grazing angle
    assert not q.edge_mask(ramp, _flat_normal(h, w)).any()
    steep = (2.0 * 1.2 ** np.arange(w, dtype=F))[None, :].repeat(h, 0)  # 20% per pixel: every pixel is an edge
    assert q.edge_mask(steep, _flat_normal(h, w)).all()


def test_normal_crease_is_an_edge_a_curve_is_not(q):
    h, w = 10, 12
    depth = np.full((h, w), 2.0, F)
    n = _flat_normal(h, w)
    a = np.radians(45.0)
    n[:, 6:] = (np.sin(a), 0.0, np.cos(a))
    assert _cols(q.edge_mask(depth, n)) == [5, 6]
    # a curved surface: 8 degrees per pixel (a sphere ~10 px across), and normals averaged to half length
    curve = np.zeros((h, w, 3), F)
    ang = np.radians(8.0) * np.arange(w)
    curve[..., 0], curve[..., 2] = np.sin(ang)[None], np.cos(ang)[None]
    assert not q.edge_mask(depth, curve * F(0.5)).any()


def test_miss_boundary_is_an_edge_on_both_sides_and_misses_are_the_miss_mask(q):
    h, w = 10, 12
    depth = np.full((h, w), 3.0, F)
    depth[:4] = np.inf  # sky in rows 0-3
    n = _flat_normal(h, w)
    n[:4] = 0.0
    e = q.edge_mask(depth, n)
    rows = sorted(set(np.nonzero(e)[0].tolist()))
    assert rows == [3, 4] and e[3].all() and e[4].all()
    gb = GBuffer(normal=n, depth=depth)
    cls = q.pixel_classes(gb.miss_mask(), e, np.ones((h, w), bool), np.zeros((h, w), bool), None)
    assert cls["misses"][:4].all() and not cls["misses"][4:].any()
    assert cls["metal"] is None
    assert not (cls["static"] & cls["misses"]).any()


# --- still surfaces and changed lighting --------------------------------------------------------------------------

def test_same_surface_needs_same_id_and_depth(q):
    h, w = 6, 8
    z = np.full((h, w), 2.0, F)
    ids = np.ones((h, w), np.uint32)
    zp, idp = z.copy(), ids.copy()
    zp[0, 0] = 2.1  # 5% deeper: another surface
    idp[1, 1] = 7  # another object
    zp[2, 2] = np.inf  # was sky
    s = q.same_surface_mask(z, zp, ids, idp)
    assert not s[0, 0] and not s[1, 1] and not s[2, 2]
    assert s.sum() == h * w - 3
    zp[3, 3] = 2.0 * 1.005  # within 1%: the same surface
    assert q.same_surface_mask(z, zp, ids, idp)[3, 3]


def test_still_needs_no_motion(q):
    h, w = 6, 8
    mv = np.zeros((h, w, 2), F)
    mv[2, 3] = (0.3, 0.0)
    mv[4, 5] = (0.0, -0.02)  # sub-threshold jitter
    st = q.still_mask(mv, np.ones((h, w), bool))
    assert not st[2, 3] and st[4, 5] and st.sum() == h * w - 1
    assert q.still_mask(None, np.ones((h, w), bool)).all()


def _lit(h, w, rng, noise=0.05):
    return (0.5 * (1 + noise * rng.uniform(-1, 1, (h, w, 1)))).repeat(3, -1).astype(F)


def test_brightened_patch_on_a_still_surface_is_changed_lighting(q):
    h, w = 16, 20
    rng = np.random.default_rng(3)
    prev, cur = _lit(h, w, rng), _lit(h, w, rng)  # independent 5% noise: a reference's own noise
    cur[5:10, 6:12] *= 1.5  # the light brightened this patch
    still = np.ones((h, w), bool)
    ch = q.changed_lighting_mask(cur, prev, still)
    assert ch[5:10, 6:12].all()
    grown = np.zeros((h, w), bool)
    grown[4:11, 5:13] = True  # within the 3x3 window of the patch
    assert not (ch & ~grown).any()


def test_reference_noise_alone_is_not_changed_lighting(q):
    h, w = 16, 20
    rng = np.random.default_rng(4)
    for _ in range(5):  # +-8% a pixel (a 256-spp reference's is ~4% median, 17% at the 90th percentile)
        assert not q.changed_lighting_mask(_lit(h, w, rng, 0.08), _lit(h, w, rng, 0.08), np.ones((h, w), bool)).any()


def test_dark_pixels_use_the_floor(q):
    h, w = 8, 8
    prev = np.full((h, w, 3), 0.001, F)
    cur = prev * 3  # three times as bright, but far below LIGHT_CHANGE_FLOOR: noise in the dark
    assert not q.changed_lighting_mask(cur, prev, np.ones((h, w), bool)).any()
    assert q.changed_lighting_mask(cur * 100, prev * 100, np.ones((h, w), bool)).all()


def test_a_moving_or_new_surface_is_not_changed_lighting(q):
    h, w = 12, 12
    rng = np.random.default_rng(5)
    prev, cur = _lit(h, w, rng, 0.0), _lit(h, w, rng, 0.0)
    cur[4:8, 4:8] *= 3.0  # brighter, but an object moved in: not still there
    still = np.ones((h, w), bool)
    still[4:8, 4:8] = False
    ch = q.changed_lighting_mask(cur, prev, still)
    assert not ch.any()  # and the window mean leaves the moved pixels out of their neighbours' means


# --- metal ---------------------------------------------------------------------------------------------------------

def test_metal_from_object_ids(q):
    ids = np.array([[0, 1, 2], [3, 2, 1]], np.uint32)
    assert (q.metal_mask_from_ids(ids, {2}) == (ids == 2)).all()
    assert not q.metal_mask_from_ids(ids, set()).any()
    assert q.metal_mask_from_ids(None, {2}) is None


def test_metal_from_diffuse_colour(q):
    h, w = 4, 6
    d = np.full((h, w, 3), 0.5, F)
    d[:, :2] = 0.0  # a metal: no diffuse lobe
    d[:, 2] = 0.2  # a pixel 40% covered by a diffuse surface: not metal
    emit = np.zeros((h, w, 3), F)
    emit[0, 0] = 3.0  # an emitter with a black base colour: not metal
    hit = np.ones((h, w), bool)
    hit[3, 1] = False  # the sky has no DiffCol either
    m = q.metal_mask_from_diffuse(d, hit, emit)
    want = np.zeros((h, w), bool)
    want[:, :2] = True
    want[0, 0] = want[3, 1] = False
    assert (m == want).all()


@pytest.mark.parametrize("variant", ["b34_pan", "b50_pan"])
def test_metal_from_real_blender_files_is_the_mirror_sphere(q, variant):
    """tests/data/blender: the `test` scene's mirror sphere is object index 3 and the emissive panel 5 (README
    there); DiffCol (3.4) or Diffuse Color (5.0) marks exactly the sphere."""
    for f in ("0001.exr", "0004.exr"):
        p = ROOT / "tests" / "data" / "blender" / variant / f
        fr = read_frame(p)
        d = q.blender_diffuse_color(p, fr.color.shape[:2])
        m = q.metal_mask_from_diffuse(d, ~fr.gbuffer.miss_mask(), fr.gbuffer.emission)
        ids = fr.gbuffer.object_id
        assert (ids == 3).sum() > 50 and (m == (ids == 3)).all()


def test_blender_diffuse_colour_absent_or_wrong_size(q, tmp_path):
    assert q.blender_diffuse_color(tmp_path / "none.exr", (4, 4)) is None
    p = ROOT / "tests" / "data" / "blender" / "b34_pan" / "0001.exr"
    with pytest.raises(ValueError, match="DiffCol is 64x48, the dataset's frames are 32x16"):
        q.blender_diffuse_color(p, (16, 32))
    h, w = 4, 5
    write_canonical(tmp_path / "c.exr", Frame(np.zeros((h, w, 3), F), GBuffer(normal=_flat_normal(h, w),
                                                                               depth=np.ones((h, w), F))))
    assert q.blender_diffuse_color(tmp_path / "c.exr", (h, w)) is None


# --- the classes together ---------------------------------------------------------------------------------------

W, H = 24, 16
SKY = slice(0, 3)  # rows 0-2 miss
STEP_COL = 16  # depth 2 left of it, 4 from it on
METAL = (slice(8, 12), slice(3, 7))  # DiffCol 0, object id 2
PATCH = (slice(9, 13), slice(9, 13))  # a light brightens here, 1.5x a frame
SLOW = (slice(5, 8), slice(18, 22))  # and here by 4% a frame: changed only against several frames back


def _rings() -> np.ndarray:
    """The 1-px rings around PATCH and SLOW."""
    r = np.zeros((H, W), bool)
    for ys, xs in (PATCH, SLOW):
        r[ys.start - 1:ys.stop + 1, xs.start - 1:xs.stop + 1] = True
        r[ys, xs] = False
    return r


def _gbuffer(t: int | None = None):
    """The scene's G-buffer; with frame `t`, the rings around PATCH and SLOW change object id every frame (never
    still: neither changed_lighting nor static, and left out of their neighbours' window means)."""
    depth = np.full((H, W), 2.0, F)
    depth[:, STEP_COL:] = 4.0
    depth[SKY] = np.inf
    n = _flat_normal(H, W)
    n[SKY] = 0.0
    ids = np.ones((H, W), np.uint32)
    ids[METAL] = 2
    ids[SKY] = 0
    if t is not None:
        ids[_rings()] = 3 + t % 2
    return GBuffer(normal=n, depth=depth, object_id=ids, motion=np.zeros((H, W, 2), F))


def _reference(t):
    c = np.full((H, W, 3), 0.5, F)
    c[SKY] = 0.2
    c[PATCH] *= 1.5 ** t
    c[SLOW] *= 1.04 ** t
    return c


def _expected_edges():
    e = np.zeros((H, W), bool)
    e[2:4] = True  # the sky's boundary, both sides
    e[3:, STEP_COL - 1:STEP_COL + 1] = True
    return e


def test_frame_classes_pick_each_region(q):
    gb = _gbuffer()
    diffuse = np.full((H, W, 3), 0.5, F)
    diffuse[METAL] = 0.0
    diffuse[SKY] = 0.0
    prev_ids = gb.object_id.copy()
    prev_ids[13:, :4] = 5  # another object was here last frame (motion 0): not still, so not static
    prev = Frame(_reference(2), GBuffer(normal=gb.normal, depth=gb.depth, object_id=prev_ids, motion=gb.motion))
    cur = Frame(_reference(3), gb)
    cls = q.frame_classes(cur, cur, [(prev.color, prev.gbuffer, prev.gbuffer.motion)], None, diffuse)
    assert not cls["static"][13:, :4].any() and not cls["changed_lighting"][13:, :4].any()
    miss = np.zeros((H, W), bool)
    miss[SKY] = True
    metal = np.zeros((H, W), bool)
    metal[METAL] = True
    assert (cls["misses"] == miss).all()
    assert (cls["metal"] == metal).all()
    assert (cls["edges"] == _expected_edges()).all()
    patch = np.zeros((H, W), bool)
    patch[PATCH] = True
    grown = np.zeros((H, W), bool)
    grown[8:14, 8:14] = True
    grown[SLOW] = True  # (a single previous frame: the slow change is under the threshold)
    assert patch[cls["changed_lighting"]].sum() == patch.sum() and not (cls["changed_lighting"] & ~grown).any()
    rest = ~miss & ~metal & ~_expected_edges() & ~grown
    rest[13:, :4] = False
    assert cls["static"][rest].all()
    others = cls["metal"] | cls["edges"] | cls["misses"] | cls["changed_lighting"]
    assert not (cls["static"] & others).any()
    assert (cls["moving"] == (np.arange(H)[:, None] >= 13) & (np.arange(W)[None, :] < 4)).all()
    # the first frame has no previous one: nothing is still, so nothing is static or changed_lighting
    first = q.frame_classes(cur, cur, (), {2})
    assert not first["static"].any() and not first["changed_lighting"].any()
    assert (first["moving"] == (~miss & ~metal & ~_expected_edges())).all()
    assert (first["metal"] == metal).all()  # tracer ids: object 2 is the metal one


def test_slow_relighting_counts_over_the_history_window(q):
    """4% brighter a frame: under LIGHT_CHANGE_REL against the last frame, over it against 4 frames back; an object
    that passed 2 frames ago (motion then) leaves the pixels neither still nor static."""
    gb = _gbuffer()
    frames = {t: Frame(_reference(0) * F(1.04 ** t), gb) for t in range(5)}
    past = [(frames[t].color, gb, gb.motion) for t in (3, 2, 1, 0)]
    hit = ~gb.miss_mask()
    inner = hit & ~_expected_edges()
    one = q.frame_classes(frames[4], frames[4], past[:1])
    assert not one["changed_lighting"].any() and one["static"][inner].all()
    four = q.frame_classes(frames[4], frames[4], past)
    assert four["changed_lighting"][hit].all() and not four["static"].any()
    mv = gb.motion.copy()
    mv[13:, :4] = (1.5, 0.0)  # frame 2 moved these pixels (frame 3's motion is 0 again)
    moved = GBuffer(normal=gb.normal, depth=gb.depth, object_id=gb.object_id, motion=mv)
    past[1] = (frames[2].color, moved, mv)
    c = q.frame_classes(frames[4], frames[4], past)
    assert not c["changed_lighting"][13:, :4].any() and not c["static"][13:, :4].any()
    assert c["changed_lighting"][hit & ~c["edges"]].sum() == (hit & ~c["edges"]).sum() - 12


def test_a_light_that_passed_within_the_window_is_changed_lighting(q):
    gb = _gbuffer()
    base = _reference(0)
    flash = base.copy()
    flash[PATCH] *= 2.0  # two frames ago only
    past = [(base, gb, gb.motion), (flash, gb, gb.motion), (base, gb, gb.motion), (base, gb, gb.motion)]
    c = q.frame_classes(Frame(base, gb), Frame(base, gb), past)
    assert c["changed_lighting"][PATCH].all() and not c["static"][PATCH].any()


def _write_blender_diffcol(path: Path, diffuse: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    ch = {f"ViewLayer.DiffCol.{c}": np.ascontiguousarray(diffuse[..., i].astype(np.float16))
          for i, c in enumerate("RGB")}
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, ch) as f:
        f.write(str(path))


def _pooled_psnr(pairs):
    s, n = sum(p[0] for p in pairs), sum(p[1] for p in pairs)
    return -10 * np.log10(s / n)


def test_score_sequence_pools_psnr_by_class(q, cl_device, tmp_path):
    frames = list(range(1, 9))
    warmup = 4
    diffuse = np.full((H, W, 3), 0.5, F)
    diffuse[METAL] = 0.0
    rng = np.random.default_rng(11)
    noisy_of = {}
    for t in frames:
        gb = _gbuffer(t)
        ref = _reference(t)
        noisy = (ref * rng.uniform(0.2, 1.8, ref.shape)).astype(F)
        noisy_of[t] = noisy
        write_canonical(tmp_path / "s" / "noisy" / f"frame_{t:04d}.exr", Frame(noisy, gb, index=t))
        write_canonical(tmp_path / "s" / "reference" / f"frame_{t:04d}.exr", Frame(ref, gb, index=t))
        _write_blender_diffcol(tmp_path / "s" / "blender" / "reference" / f"frame_{t:04d}.exr", diffuse)
    manifest = {"width": W, "height": H, "frames": frames, "warmup": warmup, "renderer": "blender"}
    seq = {"scene": "classes-test", "reference_spp": 64, "noisy": "s/noisy/frame_####.exr",
           "reference": "s/reference/frame_####.exr", "blender_reference": "s/blender/reference/frame_####.exr"}
    res = q.score_sequence(tmp_path, manifest, seq, cl_device, flip_every=100, oidn=False, echo=lambda s: None)
    pc = res["analysis"]["psnr_by_class"]
    assert set(pc) == {"metal", "edges", "misses", "changed_lighting", "static", "moving"}
    miss = np.zeros((H, W), bool)
    miss[SKY] = True
    metal = np.zeros((H, W), bool)
    metal[METAL] = True
    edges = _expected_edges()
    for c, mask in (("misses", miss), ("metal", metal), ("edges", edges)):
        assert pc[c]["pixel_share"] == pytest.approx(mask.sum() / (W * H))
        errs = []
        for t in frames[warmup:]:
            e = np.mean((tonemap(noisy_of[t]) - tonemap(_reference(t))) ** 2, axis=-1)
            errs.append((float(e[mask].sum()), int(mask.sum())))
        assert pc[c]["noisy"] == pytest.approx(_pooled_psnr(errs), abs=1e-6), c
    # the patch (16 px) and the slow region (12 px: changed against 4 frames back, not against the last one)
    assert pc["changed_lighting"]["pixel_share"] == pytest.approx(28 / (W * H))
    lit = np.zeros((H, W), bool)
    lit[PATCH] = lit[SLOW] = True
    static = ~miss & ~metal & ~edges & ~lit & ~_rings()
    assert pc["static"]["pixel_share"] == pytest.approx(static.sum() / (W * H))
    assert pc["moving"]["pixel_share"] == pytest.approx(_rings().sum() / (W * H))  # a new id every frame
    assert all(pc[c]["svgf"] is not None for c in pc)
    assert "metal" in res["analysis"]["class_definitions"]
    assert "available on 4/4 scored frames" in res["analysis"]["class_definitions"]["metal"]
    # without Blender's files (and not a tracer scene) metal is unknown, not 0%
    for t in frames:
        (tmp_path / "s" / "blender" / "reference" / f"frame_{t:04d}.exr").unlink()
    bare = q.score_sequence(tmp_path, manifest, seq, cl_device, flip_every=100, oidn=False, echo=lambda s: None)
    assert bare["analysis"]["psnr_by_class"]["metal"]["pixel_share"] is None
    assert bare["analysis"]["psnr_by_class"]["metal"]["svgf"] is None
    assert bare["analysis"]["class_definitions"]["metal"].startswith("unavailable")
    assert "| metal (n/a) |" in "\n".join(q.class_table(bare))
    md = q.markdown({"dataset": "t", "width": W, "height": H, "warmup": warmup, "flip_every": 100,
                     "sequences": [res]})
    assert "| misses (" in md and "PSNR dB by pixel class" in md


def test_class_table_names_the_largest_deficit(q):
    res = {"mean": {"svgf": {}, "oidn": {}, "quality preset": {}},
           "analysis": {"psnr_by_class": {
               "metal": {"pixel_share": 0.05, "svgf": 30.0, "oidn": 31.0, "quality preset": 32.0},
               "edges": {"pixel_share": 0.10, "svgf": 25.0, "oidn": 28.5, "quality preset": 28.0},
               "misses": {"pixel_share": 0.0, "svgf": None, "oidn": None, "quality preset": None},
               "changed_lighting": {"pixel_share": 0.2, "svgf": 29.0, "oidn": 30.0, "quality preset": 31.0},
               "static": {"pixel_share": 0.5, "svgf": 40.0, "oidn": 38.0, "quality preset": 39.0}}}}
    lines = q.class_table(res)
    assert "| edges (10.0%) | 25.00 | 28.50 | 28.00 | -3.50 |" in lines
    assert "| misses (0.0%) | - | - | - | - |" in lines
    assert lines[-1] == "- SVGF's largest deficit against OIDN by class: edges (-3.50 dB)"
    assert q.class_table({"mean": {}, "analysis": {}}) == []  # an older run's JSON: no table


# --- the reference's own flicker and the issue's targets ---------------------------------------------------------

def test_the_reference_floor_is_what_a_noise_free_output_scores(q, cl_device, tmp_path, monkeypatch):
    """The floor is measured on the denoised reference (OIDN there; a stand-in that returns the noise-free truth
    here): it must equal that truth's temporal error against the noisy reference, computed here from the files."""
    frames, warmup = list(range(1, 8)), 3
    rng = np.random.default_rng(5)
    truth = {t: _reference(t) for t in frames}
    ref_of, noisy_of = {}, {}
    for t in frames:
        gb = _gbuffer(t)
        ref_of[t] = (truth[t] * rng.uniform(0.9, 1.1, truth[t].shape)).astype(F)  # a finite-sample reference
        noisy_of[t] = (truth[t] * rng.uniform(0.2, 1.8, truth[t].shape)).astype(F)
        write_canonical(tmp_path / "s" / "noisy" / f"frame_{t:04d}.exr", Frame(noisy_of[t], gb, index=t))
        write_canonical(tmp_path / "s" / "reference" / f"frame_{t:04d}.exr", Frame(ref_of[t], gb, index=t))
    seen = []

    def stand_in(frame, quality="high", aux="noisy"):
        t = frame.index
        is_ref = np.array_equal(frame.color, read_frame(tmp_path / "s" / "reference" / f"frame_{t:04d}.exr").color)
        seen.append(is_ref)
        return truth[t].copy() if is_ref else frame.color.copy()  # the "oidn" rows are then the noisy input

    monkeypatch.setattr(q, "oidn_denoise", stand_in)
    manifest = {"width": W, "height": H, "frames": frames, "warmup": warmup}
    seq = {"scene": "floor-test", "reference_spp": 16, "noisy": "s/noisy/frame_####.exr",
           "reference": "s/reference/frame_####.exr"}
    res = q.score_sequence(tmp_path, manifest, seq, cl_device, flip_every=100, oidn=True, echo=lambda s: None)
    assert any(seen) and not all(seen)
    a = res["analysis"]
    want = np.mean([np.mean(np.abs((tonemap(truth[t]) - tonemap(truth[t - 1]))
                                   - (tonemap(ref_of[t]) - tonemap(ref_of[t - 1]))))
                    for t in frames[warmup:]])
    assert a["reference_flicker"] == pytest.approx(want, rel=1e-5)
    assert a["reference_flicker"] > 0.003  # the reference's noise is really there
    for n, m in res["mean"].items():
        assert a["excess_temporal"][n] == pytest.approx(m["temporal"] - want, rel=1e-4, abs=1e-7), n
    assert a["excess_temporal_vs_oidn"]["noisy"] == pytest.approx(1.0)  # the stand-in's "oidn" is the input
    assert a["excess_temporal_vs_oidn"]["svgf"] < 1.0
    lines = q.targets(res)
    assert any(t.startswith("SVGF excess flicker <= 0.6x OIDN's: ") and "the reference's own" in t for t in lines)
    assert any(t.startswith("quality preset excess flicker <= 0.5x OIDN's: ") for t in lines)
    md = q.markdown({"dataset": "t", "width": W, "height": H, "warmup": warmup, "flip_every": 100,
                     "sequences": [res]})
    assert f"floor-test {a['reference_flicker']:.4f}" in md
    # without OIDN there is no floor, and the targets compare raw temporal errors
    assert q.reference_floor(res["mean"], []) == {}


def _result(svgf, oidn, quality=None, spatial=None):
    """A scored sequence's means from (psnr, flip, temporal, brightness) tuples."""
    rows = {"svgf": svgf, "oidn": oidn, "quality preset": quality, "spatial only": spatial}
    return {"scene": "x", "analysis": {},
            "mean": {n: dict(zip(("psnr", "flip", "temporal", "brightness"), v, strict=True))
                     for n, v in rows.items() if v}}


def _expect(lines, starts: dict[str, str]) -> None:
    """Each target line named by its text before the colon starts (after ": ") as given."""
    got = {t.split(":")[0]: t.split(": ", 1)[1] for t in lines}
    for name, start in starts.items():
        assert got[name].startswith(start), (name, got[name])


def test_targets_say_yes_and_no_at_the_issue_thresholds(q):
    spatial, brightness, behind = ("SVGF beats spatial only on PSNR and FLIP", "SVGF mean brightness within 1% of the "
                                   "reference", "SVGF within 1 dB of OIDN")
    flicker, ahead, qflip, qflicker = ("SVGF excess flicker <= 0.6x OIDN's", "quality preset >= OIDN + 0.5 dB",
                                       "quality preset FLIP <= OIDN's", "quality preset excess flicker <= 0.5x OIDN's")
    # realtime 0.9 dB behind, brightness 0.995, excess 0.002 / 0.004 = 0.5x; quality +0.6 dB, lower FLIP, 0.25x
    res = _result((30.1, 0.10, 0.006, 0.995), (31.0, 0.11, 0.008, 1.0), quality=(31.6, 0.105, 0.005, 1.0),
                  spatial=(29.0, 0.12, 0.009, 1.0))
    res["analysis"] = q.reference_floor(res["mean"], [0.004, 0.004])
    _expect(q.targets(res), {spatial: "yes", brightness: "yes", behind: "yes (-0.90 dB", flicker: "yes (0.50x",
                             ahead: "yes (+0.60 dB)", qflip: "yes", qflicker: "yes (0.25x"})
    # just past each threshold (spatial only: FLIP 0.12 vs 0.11)
    res = _result((29.9, 0.12, 0.0066, 1.011), (31.0, 0.11, 0.008, 1.0), quality=(31.4, 0.115, 0.00608, 1.0),
                  spatial=(29.0, 0.11, 0.009, 1.0))
    res["analysis"] = q.reference_floor(res["mean"], [0.004])
    _expect(q.targets(res), {spatial: "NO", brightness: "NO (1.011)", behind: "NO (-1.10 dB", flicker: "NO (0.65x",
                             ahead: "NO (+0.40 dB)", qflip: "NO", qflicker: "NO (0.52x"})
    # exactly at a threshold meets it; a method at or below the floor has no excess
    res = _result((30.0, 0.10, 0.003, 0.99), (31.0, 0.11, 0.008, 1.0), quality=(31.5, 0.11, 0.004, 1.0))
    res["analysis"] = q.reference_floor(res["mean"], [0.004])
    assert res["analysis"]["excess_temporal"]["svgf"] == 0.0
    _expect(q.targets(res), {brightness: "yes (0.990)", behind: "yes (-1.00 dB", flicker: "yes (0.00x",
                             ahead: "yes (+0.50 dB)"})
    # OIDN itself at the floor: no ratio, and no pass
    res["analysis"] = q.reference_floor(res["mean"], [0.009])
    assert res["analysis"]["excess_temporal_vs_oidn"]["svgf"] is None
    _expect(q.targets(res), {flicker: "NO (OIDN's temporal error 0.0080 is at the reference's own 0.0090"})
    # no floor known (OIDN not run on the references): the raw ratio, said so
    res = _result((29.9, 0.12, 0.0066, 1.011), (31.0, 0.11, 0.008, 1.0), quality=(31.4, 0.115, 0.00608, 1.0))
    _expect(q.targets(res), {"SVGF temporal error <= 0.6x OIDN's (no floor known)": "NO (0.82x)"})


def test_flip_at_or_below_oidns_on_half_the_scenes(q):
    seqs = [dict(_result((30, f, 0.01, 1), (31, 0.10, 0.01, 1)), scene=n) for n, f in
            (("a", 0.09), ("b", 0.10), ("c", 0.11), ("d", 0.12))]
    assert q.summary_targets(seqs) == ["SVGF FLIP <= OIDN's on at least half the scenes: yes (2/4: a, b)"]
    assert q.summary_targets(seqs[2:]).pop().startswith("SVGF FLIP <= OIDN's on at least half the scenes: NO (0/2")
    assert q.summary_targets([dict(_result((30, None, 0.01, 1), (31, 0.1, 0.01, 1)), scene="e")]) == []
