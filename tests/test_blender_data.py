"""Real Blender Cycles renders (tests/data/blender, see its README) read with the project's reader.

No Blender is needed: the files are committed. Each test checks something a real file must show that a
hand-made EXR could get wrong the same way as the reader: pass names per Blender version, multi-part
files (5.x), the Vector pass's sign against the Position pass, the all-zero Vector of motion blur, the
noise of a static seed, IndexOB without pass indices, two view layers, a plain (not multilayer) EXR.

The scene (datasets_gen/blender_scene.py ``--scene test``): objects get pass indices in name order, so
Floor 1, GlossyCube 2, MirrorSphere 3, MovingSphere 4, Panel 5, Wall 6; the camera moves right and up
every frame, the red sphere moves left.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import OpenEXR
import pytest

from denoiser.io import FrameFormatError, plan_frame, read_color, read_exr, read_frame, read_header

DATA = Path(__file__).parent / "data" / "blender"
PAN = {"3.4": DATA / "b34_pan", "5.0": DATA / "b50_pan"}
MULTILAYER = sorted(p for p in DATA.glob("*/*.exr") if "_plain" not in p.parent.name)
IDS = {"Floor": 1, "GlossyCube": 2, "MirrorSphere": 3, "MovingSphere": 4, "Panel": 5, "Wall": 6}
LAYER = "ViewLayer"


def frames(folder: Path) -> list[Path]:
    return sorted(folder.glob("*.exr"))


def header(path: Path) -> list[dict]:
    """Each part's header (Blender 3.x: one part; 5.x: one part per pass)."""
    f = OpenEXR.File(str(path), header_only=True)
    return [dict(p.header) for p in f.parts]


def layer_pass(ch: dict, *names: str, layer: str = LAYER) -> np.ndarray:
    """The channels of the first pass of `names` (3.x or 5.x name) that the file has, stacked (H,W,C)."""
    for name in names:
        keys = sorted(k for k in ch if k.startswith(f"{layer}.{name}."))
        if keys:
            order = "RGBAXYZWrgba"
            keys.sort(key=lambda k: order.index(k.rsplit(".", 1)[1]))
            return np.stack([ch[k] for k in keys], axis=-1)
    raise AssertionError(f"none of {names} in {sorted(ch)}")


def test_the_data_is_there_and_small():
    assert len(MULTILAYER) >= 14, MULTILAYER
    total = sum(p.stat().st_size for p in DATA.rglob("*") if p.is_file())
    assert total < 1.6e6, f"tests/data/blender holds {total} bytes"
    readme = (DATA / "README.md").read_text()
    for folder in sorted({p.parent.name for p in DATA.glob("*/*.exr")}):
        assert folder in readme, f"{folder} is not described in tests/data/blender/README.md"


@pytest.mark.parametrize("path", MULTILAYER, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_every_multilayer_file_reads_as_blender(path):
    ch = read_exr(path)
    plan = plan_frame(ch, {}, source=str(path))
    assert plan.layout.startswith("blender"), plan.describe()
    fr = read_frame(path, index=1)
    h, w = fr.color.shape[:2]
    assert (w, h) == (64, 48)
    assert np.isfinite(fr.color).all()
    # every pass the guide asks for is in the file
    for names in (("Combined",), ("Denoising Albedo",), ("Denoising Normal",), ("Normal",), ("Depth",),
                  ("Position",), ("Vector",), ("IndexOB", "Object Index"), ("DiffCol", "Diffuse Color"),
                  ("GlossCol", "Glossy Color"), ("Emit", "Emission"), ("CryptoObject00",)):
        layer_pass(ch, *names)
    # the reader took the colour from Combined (of the layer it chose), not from another pass
    combined = layer_pass(ch, "Combined", layer=plan.layer or LAYER)
    np.testing.assert_array_equal(fr.color, combined[..., :3])


@pytest.mark.parametrize("version", sorted(PAN))
def test_pass_names_and_parts_follow_the_version(version):
    first = frames(PAN[version])[0]
    ch = read_exr(first)
    parts = header(first)
    if version == "3.4":
        assert len(parts) == 1 and "Software" not in parts[0]
        assert f"{LAYER}.IndexOB.X" in ch and f"{LAYER}.DiffCol.R" in ch and f"{LAYER}.Emit.R" in ch
    else:
        # Blender 5 writes one part per pass and renames Object Index, Diffuse/Glossy Color, Emission
        assert len(parts) >= 12
        assert parts[0]["Software"].startswith("Blender 5.")
        assert f"{LAYER}.Object Index.X" in ch and f"{LAYER}.Diffuse Color.R" in ch
        assert f"{LAYER}.Emission.R" in ch and f"{LAYER}.IndexOB.X" not in ch
    # half colour, float data passes (the project's header reader: 1 half, 2 float)
    types = {c.name: c.pixel_type for p in read_header(first).parts for c in p.channels}
    assert types[f"{LAYER}.Combined.R"] == 1 and types[f"{LAYER}.Combined.A"] == 1
    assert types[f"{LAYER}.Depth.Z"] == 2 and types[f"{LAYER}.CryptoObject00.r"] == 2


@pytest.mark.parametrize("version", sorted(PAN))
def test_alpha_depth_and_misses(version):
    """Film transparent: alpha 0 where the camera sees the sky, where Depth is 1e10 and Denoising Depth 0."""
    for path in frames(PAN[version]):
        ch = read_exr(path)
        fr = read_frame(path)
        miss = fr.gbuffer.miss_mask()
        assert 0.05 < miss.mean() < 0.6, miss.mean()
        alpha = layer_pass(ch, "Combined")[..., 3]
        np.testing.assert_array_equal(alpha[miss], 0.0)
        assert (alpha[~miss] > 0.99).all()
        assert (layer_pass(ch, "Depth")[..., 0][miss] >= 1e9).all()
        assert (layer_pass(ch, "Denoising Depth")[..., 0][miss] == 0).all()  # 0, not a miss value
        assert (fr.gbuffer.depth[~miss] < 100).all()


def position_error(prev, cur, pixels, sx: float, sy: float) -> float:
    """Median distance between the world position of `pixels` of `cur` and that of the pixel of `prev`
    their motion (scaled by sx, sy) points at."""
    g, gp = cur.gbuffer, prev.gbuffer
    h, w = pixels.shape
    yy, xx = np.mgrid[0:h, 0:w]
    tx = np.rint(xx + sx * g.motion[..., 0]).astype(int)
    ty = np.rint(yy + sy * g.motion[..., 1]).astype(int)
    ok = pixels & (tx >= 0) & (tx < w) & (ty >= 0) & (ty < h)
    ok[ok] &= ~gp.miss_mask()[ty[ok], tx[ok]]
    return float(np.median(np.linalg.norm(g.position[ok] - gp.position[ty[ok], tx[ok]], axis=-1)))


@pytest.mark.parametrize("version", sorted(PAN))
def test_motion_of_the_pan_takes_each_pixel_to_its_point_in_the_previous_frame(version):
    """The Vector pass, read as motion, maps a static point to where the previous frame saw it: the
    Position pass (world space, the same for static geometry) agrees there, and not with the sign of
    either axis flipped or with no motion at all."""
    paths = frames(PAN[version])
    assert len(paths) >= 3
    for prev_path, cur_path in zip(paths, paths[1:], strict=False):
        prev, cur = read_frame(prev_path), read_frame(cur_path)
        g = cur.gbuffer
        assert g.motion is not None
        hit = ~g.miss_mask()
        mx, my = g.motion[..., 0], g.motion[..., 1]
        # the camera moves right and up: static content moves left and down, by a pixel or more
        assert np.median(mx[hit]) > 0.8 and np.median(my[hit]) < -0.5
        static = hit & (g.object_id != IDS["MovingSphere"])

        def err(sx, sy, prev=prev, cur=cur, static=static):
            return position_error(prev, cur, static, sx, sy)

        right = err(1, 1)
        assert right < 0.5 * min(err(0, 0), err(-1, 1), err(1, -1)), (right, err(0, 0), err(-1, 1), err(1, -1))
        # the moving sphere moves against the pan: its motion is larger than the background's
        sphere = g.object_id == IDS["MovingSphere"]
        assert sphere.sum() > 10 and np.median(mx[sphere]) > np.median(mx[static]) + 1.0


@pytest.mark.parametrize("path", sorted(DATA.glob("b*_motion_blur/*.exr")), ids=lambda p: p.parent.name)
def test_motion_blur_leaves_the_vector_pass_all_zero(path):
    ch = read_exr(path)
    np.testing.assert_array_equal(layer_pass(ch, "Vector"), 0.0)
    fr = read_frame(path)
    assert fr.gbuffer.motion is None or not np.any(fr.gbuffer.motion)
    # the same frame without motion blur moves
    version = "3.4" if path.parent.name.startswith("b34") else "5.0"
    still = read_frame(PAN[version] / path.name)
    assert np.abs(still.gbuffer.motion).max() > 1.0


def static_pixels_identical(folder: Path) -> float:
    """Fraction of static hit pixels (not the moving sphere) whose colour is bit-identical in frames 1, 2."""
    a, b = (read_frame(p) for p in frames(folder)[:2])
    keep = ~a.gbuffer.miss_mask() & (a.gbuffer.object_id != IDS["MovingSphere"])
    keep &= b.gbuffer.object_id == a.gbuffer.object_id
    return float((a.color == b.color).all(axis=-1)[keep].mean())


def test_static_seed_repeats_the_noise_and_animated_seed_does_not():
    assert static_pixels_identical(DATA / "b34_still_static_seed") > 0.9
    assert static_pixels_identical(DATA / "b34_still_animated_seed") < 0.2
    # the camera holds still in both: the Vector pass shows only the moving sphere
    fr = read_frame(frames(DATA / "b34_still_static_seed")[1])
    bg = ~fr.gbuffer.miss_mask() & (fr.gbuffer.object_id != IDS["MovingSphere"])
    assert np.abs(fr.gbuffer.motion[bg]).max() < 1e-3


@pytest.mark.parametrize("version", sorted(PAN))
def test_pass_indices_and_cryptomatte_agree(version):
    path = frames(PAN[version])[0]
    ch = read_exr(path)
    fr = read_frame(path)
    ids = fr.gbuffer.object_id
    assert ids is not None
    assert set(np.unique(ids[~fr.gbuffer.miss_mask()]).astype(int)) == set(IDS.values())
    # the Cryptomatte manifest (header metadata) names every object; the rank-0 hash of a pixel is the
    # manifest's hash of the object its pass index says
    h = header(path)[0]
    key = next(k for k in h if k.startswith("cryptomatte/") and k.endswith("/manifest"))
    manifest = json.loads(h[key])
    assert set(IDS) <= set(manifest)
    assert h[key.replace("/manifest", "/name")] == f"{LAYER}.CryptoObject"
    rank0 = layer_pass(ch, "CryptoObject00")[..., 0].astype(np.float32).view(np.uint32)
    for name, idx in IDS.items():
        sel = ids == idx
        assert sel.any(), name
        assert np.mean(rank0[sel] == int(manifest[name], 16)) > 0.95, name


def test_no_pass_index_gives_an_all_zero_index_pass():
    path = frames(DATA / "b50_no_pass_index")[0]
    ch = read_exr(path)
    np.testing.assert_array_equal(layer_pass(ch, "IndexOB", "Object Index"), 0.0)
    fr = read_frame(path)
    assert fr.gbuffer.object_id is None or not np.any(fr.gbuffer.object_id)


def test_mirror_albedo_follows_the_bounce_and_diffcol_does_not():
    """Denoising Albedo on the metal sphere is the albedo of whatever the 1-spp mirror ray hit (far above
    the sphere's 0.9 in places); DiffCol is 0 (a metal has no diffuse) and GlossCol carries its colour."""
    for version, folder in PAN.items():
        ch = read_exr(frames(folder)[0])
        ids = layer_pass(ch, "IndexOB", "Object Index")[..., 0]
        mirror = ids == IDS["MirrorSphere"]
        albedo = layer_pass(ch, "Denoising Albedo").mean(axis=-1)[mirror]
        assert np.percentile(albedo, 99) > 1.5 or np.percentile(albedo, 1) < 0.2, version
        np.testing.assert_allclose(layer_pass(ch, "DiffCol", "Diffuse Color")[mirror], 0.0, atol=1e-3)
        assert np.median(layer_pass(ch, "GlossCol", "Glossy Color").mean(axis=-1)[mirror]) > 0.5
        # on the diffuse wall DiffCol is its base colour; Denoising Albedo adds the specular layer's
        wall = ids == IDS["Wall"]
        diffcol = layer_pass(ch, "DiffCol", "Diffuse Color")[wall]
        np.testing.assert_allclose(diffcol, np.broadcast_to([0.6, 0.45, 0.35], diffcol.shape), rtol=0.05)
        assert (layer_pass(ch, "Denoising Albedo")[wall] > diffcol + 0.01).all()


def test_emission_is_the_panel():
    ch = read_exr(frames(PAN["5.0"])[0])
    ids = layer_pass(ch, "Object Index")[..., 0]
    emit = layer_pass(ch, "Emission").max(axis=-1)
    assert (emit[ids == IDS["Panel"]] > 1.0).all()
    assert (emit[(ids != IDS["Panel"]) & (ids > 0)] == 0).all()


def test_two_view_layers_are_both_there():
    path = frames(DATA / "b34_two_layers")[0]
    ch = read_exr(path)
    layers = {k.rsplit(".", 2)[0] for k in ch if k.count(".") >= 2}
    assert layers == {"ViewLayer", "Props"}
    main = read_frame(path, mapping={"layer": "ViewLayer"})
    props = read_frame(path, mapping={"layer": "Props"})
    # the Props layer leaves out the floor and wall: it misses where ViewLayer sees them
    assert props.gbuffer.miss_mask().mean() > main.gbuffer.miss_mask().mean() + 0.3
    assert not np.any(np.isin(props.gbuffer.object_id, [IDS["Floor"], IDS["Wall"]]))
    np.testing.assert_array_equal(main.color, read_frame(frames(PAN["3.4"])[0]).color)


@pytest.mark.parametrize("path", sorted(DATA.glob("b*_plain/*.exr")), ids=lambda p: p.parent.name)
def test_plain_exr_has_colour_only(path):
    ch = read_exr(path)
    assert sorted(ch) == ["A", "B", "G", "R"]
    with pytest.raises(FrameFormatError, match="normal"):
        read_frame(path)
    # the colour is there, and is the multilayer file's Combined of the same frame
    version = "3.4" if path.parent.name.startswith("b34") else "5.0"
    np.testing.assert_array_equal(read_color(path), read_frame(PAN[version] / path.name).color)
