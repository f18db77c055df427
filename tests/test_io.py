"""EXR frame I/O: canonical round trip, Blender Cycles multilayer names (3.x and 4.x/5.x), per-AOV sets,
mapping overrides, and the errors a user sees for bad files."""

from __future__ import annotations

import logging

import numpy as np
import OpenEXR
import pytest

from denoiser.frame import Frame, GBuffer
from denoiser.io import (
    FrameFormatError,
    read_aov_frame,
    read_canonical,
    read_color,
    read_frame,
    write_canonical,
    write_image,
)
from denoiser.io.layout import parse_mapping, split_channel

H, W = 12, 16


def _write(path, channels):
    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(hdr, {k: np.ascontiguousarray(v) for k, v in channels.items()}) as f:
        f.write(str(path))


def make_frame(seed=0, h=H, w=W, index=0):
    rng = np.random.default_rng(seed)
    n = rng.normal(size=(h, w, 3)).astype(np.float32)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    depth = rng.uniform(1, 10, (h, w)).astype(np.float32)
    depth[0, 0] = np.inf
    n[0, 0] = 0
    g = GBuffer(normal=n, depth=depth, albedo=rng.uniform(0, 1, (h, w, 3)).astype(np.float32),
                position=rng.normal(size=(h, w, 3)).astype(np.float32),
                object_id=rng.integers(0, 5, (h, w)).astype(np.uint32),
                motion=rng.normal(size=(h, w, 2)).astype(np.float32),
                emission=rng.uniform(0, 1, (h, w, 3)).astype(np.float32))
    return Frame(rng.uniform(0, 4, (h, w, 3)).astype(np.float32), g, index=index)


def blender_channels(layer="ViewLayer", new_names=False, noisy=False, ids=True, seed=1):
    """Channels exactly as Cycles names them; returns (channels, expected fields in our convention)."""
    rng = np.random.default_rng(seed)
    p = layer + "."
    color = rng.uniform(0, 3, (H, W, 3)).astype(np.float32)
    albedo = rng.uniform(0, 1.5, (H, W, 3)).astype(np.float32)  # > 1 happens at 1 spp
    normal = rng.normal(size=(H, W, 3)).astype(np.float32)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    depth = rng.uniform(1, 5, (H, W)).astype(np.float32)
    depth[:2] = 1e10  # sky
    vec = rng.normal(size=(H, W, 4)).astype(np.float32)
    pos = rng.normal(size=(H, W, 3)).astype(np.float32)
    idx = (rng.integers(1, 4, (H, W)) if ids else np.zeros((H, W))).astype(np.float32)
    ch = {}
    beauty = "Noisy Image" if noisy else "Combined"
    for i, c in enumerate("RGB"):
        ch[f"{p}{beauty}.{c}"] = color[..., i]
        ch[f"{p}Denoising Albedo.{c}"] = albedo[..., i]
    ch[f"{p}{beauty}.A"] = np.ones((H, W), np.float32)
    if noisy:  # Blender's own denoiser result: must not be taken as the noisy input
        for c in "RGBA":
            ch[f"{p}Combined.{c}"] = np.full((H, W), 0.5, np.float32)
    for i, c in enumerate("XYZ"):
        ch[f"{p}Normal.{c}"] = normal[..., i]
        ch[f"{p}Position.{c}"] = pos[..., i]
        ch[f"{p}Denoising Normal.{c}"] = -normal[..., i]
    for i, c in enumerate("XYZW"):
        ch[f"{p}Vector.{c}"] = vec[..., i]
    ch[f"{p}{'Denoising Depth' if new_names else 'Depth'}.Z"] = depth
    ch[f"{p}{'Object Index' if new_names else 'IndexOB'}.X"] = idx
    expect = dict(color=color, albedo=np.minimum(albedo, 1), normal=normal,
                  depth=np.where(depth >= 1e9, np.inf, depth), position=pos,
                  motion=np.stack([vec[..., 0], -vec[..., 1]], -1), object_id=idx.astype(np.uint32))
    return ch, expect


# --- canonical ----------------------------------------------------------------------------------------
def test_canonical_round_trip_float(tmp_path):
    fr = make_frame()
    write_canonical(tmp_path / "f.exr", fr)
    back = read_frame(tmp_path / "f.exr", index=3)
    assert back.index == 3
    np.testing.assert_array_equal(back.color, fr.color)
    for f in ("normal", "depth", "albedo", "position", "object_id", "motion", "emission"):
        np.testing.assert_array_equal(getattr(back.gbuffer, f), getattr(fr.gbuffer, f), err_msg=f)
    assert np.isinf(back.gbuffer.depth[0, 0])


def test_canonical_round_trip_half_and_bytes(tmp_path):
    fr = make_frame()
    write_canonical(tmp_path / "f.exr", fr, half=True, compression="piz")
    back = read_frame((tmp_path / "f.exr").read_bytes())
    np.testing.assert_allclose(back.color, fr.color, rtol=1e-3)
    np.testing.assert_array_equal(back.gbuffer.depth, fr.gbuffer.depth)  # depth stays float
    np.testing.assert_array_equal(back.gbuffer.motion, fr.gbuffer.motion)
    assert read_canonical(tmp_path / "f.exr").color.dtype == np.float32


def test_write_image_aovs(tmp_path):
    rgb = np.random.default_rng(0).uniform(0, 2, (H, W, 3)).astype(np.float32)
    write_image(tmp_path / "o.exr", rgb, {"variance": rgb[..., 0]}, half=False)
    np.testing.assert_array_equal(read_color(tmp_path / "o.exr"), rgb)


# --- Blender ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("new_names", [False, True], ids=["3.x", "4.x-5.x"])
def test_blender_multilayer_fields_and_motion_sign(tmp_path, new_names, caplog):
    ch, ex = blender_channels(new_names=new_names)
    _write(tmp_path / "b.exr", ch)
    with caplog.at_level(logging.INFO, logger="svgf.io"):
        fr = read_frame(tmp_path / "b.exr", index=7)
    g = fr.gbuffer
    np.testing.assert_array_equal(fr.color, ex["color"])
    np.testing.assert_array_equal(g.albedo, ex["albedo"])
    assert g.albedo.max() <= 1.0
    np.testing.assert_array_equal(g.normal, ex["normal"])  # world Normal, not Denoising Normal
    np.testing.assert_array_equal(g.depth, ex["depth"])
    assert np.isinf(g.depth[0]).all() and g.miss_mask()[:2].all()
    np.testing.assert_array_equal(g.position, ex["position"])
    np.testing.assert_array_equal(g.object_id, ex["object_id"])
    # Cycles: XY = raster(prev) - raster(cur), raster y up -> ours (X, -Y)
    np.testing.assert_array_equal(g.motion[..., 0], ch["ViewLayer.Vector.X"])
    np.testing.assert_array_equal(g.motion[..., 1], -ch["ViewLayer.Vector.Y"])
    msg = " ".join(r.getMessage() for r in caplog.records if r.name == "svgf.io")
    assert "blender" in msg and "motion <- ViewLayer.Vector.X,-ViewLayer.Vector.Y" in msg
    assert "normal <- ViewLayer.Normal.X" in msg


def test_blender_motion_sign_means_previous_position(tmp_path):
    """A surface moving 2 px right and 3 px up on screen between frames: prev is 2 px left, 3 px lower
    (y down), so motion = prev - cur = (-2, +3) in our convention; Cycles stores (-2, -3) (y up)."""
    ch, _ = blender_channels()
    ch["ViewLayer.Vector.X"] = np.full((H, W), -2.0, np.float32)
    ch["ViewLayer.Vector.Y"] = np.full((H, W), -3.0, np.float32)
    _write(tmp_path / "b.exr", ch)
    m = read_frame(tmp_path / "b.exr").gbuffer.motion
    assert (m[..., 0] == -2).all() and (m[..., 1] == 3).all()


def test_blender_no_pass_indices_means_no_id(tmp_path):
    ch, _ = blender_channels(ids=False)
    _write(tmp_path / "b.exr", ch)
    assert read_frame(tmp_path / "b.exr").gbuffer.object_id is None


def test_blender_noisy_image_preferred_and_dotted_layer(tmp_path):
    ch, ex = blender_channels(layer="Render.Layer.1", noisy=True)
    _write(tmp_path / "b.exr", ch)
    fr = read_frame(tmp_path / "b.exr")
    np.testing.assert_array_equal(fr.color, ex["color"])  # Noisy Image, not Blender's denoised Combined
    assert (read_color(tmp_path / "b.exr", final=True) == 0.5).all()  # a reference: the final image
    np.testing.assert_array_equal(read_color(tmp_path / "b.exr"), ex["color"])
    np.testing.assert_array_equal(fr.gbuffer.normal, ex["normal"])
    assert split_channel("Render.Layer.1.Denoising Albedo.R") == ("Render.Layer.1", "Denoising Albedo", "R")


def test_blender_half_channels_and_bytes(tmp_path):
    ch, ex = blender_channels()
    ch = {k: (v.astype(np.float16) if "Depth" not in k and "Vector" not in k else v) for k, v in ch.items()}
    _write(tmp_path / "b.exr", ch)
    fr = read_frame((tmp_path / "b.exr").read_bytes())
    assert fr.color.dtype == np.float32
    np.testing.assert_allclose(fr.color, ex["color"], rtol=1e-3)


def test_blender_missing_normal_lists_channels_and_hints(tmp_path):
    ch, _ = blender_channels()
    for c in "XYZ":  # no Normal, no Position, no Depth: nothing to rebuild normals from
        del ch[f"ViewLayer.Normal.{c}"], ch[f"ViewLayer.Position.{c}"]
    del ch["ViewLayer.Depth.Z"]
    _write(tmp_path / "b.exr", ch)
    with pytest.raises(FrameFormatError) as ei:
        read_frame(tmp_path / "b.exr")
    msg = str(ei.value)
    assert str(tmp_path / "b.exr") in msg and "missing normal" in msg and "; depth (Z, or" in msg
    assert "ViewLayer.Denoising Normal.X" in msg and "the file has:" in msg and "--map" in msg
    assert "In Blender, enable View Layer Properties > Passes > Data > Normal; Data > Z (or Data > Position" in msg


def test_mapping_overrides(tmp_path):
    ch, ex = blender_channels()
    for c in "XYZ":
        del ch[f"ViewLayer.Normal.{c}"]
    _write(tmp_path / "b.exr", ch)
    fr = read_frame(tmp_path / "b.exr", mapping=[
        "normal=Denoising Normal.X,Denoising Normal.Y,Denoising Normal.Z", "motion=Vector.X,Vector.Y",
        "object_id=none"])
    np.testing.assert_array_equal(fr.gbuffer.normal, -ex["normal"])
    np.testing.assert_array_equal(fr.gbuffer.motion[..., 1], ch["ViewLayer.Vector.Y"])  # as mapped
    assert fr.gbuffer.object_id is None
    assert parse_mapping("normal=N.X,N.Y,N.Z,depth=Z") == {"normal": ("N.X", "N.Y", "N.Z"), "depth": ("Z",)}
    with pytest.raises(ValueError, match="needs 3"):
        parse_mapping("normal=N.X")
    with pytest.raises(ValueError, match="not a field"):
        parse_mapping("colour=R,G,B")
    with pytest.raises(FrameFormatError, match="no channel 'nope.X'"):
        read_frame(tmp_path / "b.exr", mapping={"normal": "nope.X,nope.Y,nope.Z"})


# --- per-AOV sets ---------------------------------------------------------------------------------------
def test_aov_set_plain_and_blender_names(tmp_path):
    fr = make_frame()
    g = fr.gbuffer
    _write(tmp_path / "beauty.exr", {c: fr.color[..., i] for i, c in enumerate("RGB")})
    _write(tmp_path / "normal.exr", {c: g.normal[..., i] for i, c in enumerate("XYZ")})
    _write(tmp_path / "depth.exr", {"Y": g.depth})
    _write(tmp_path / "albedo.exr",
           {f"ViewLayer.Denoising Albedo.{c}": g.albedo[..., i] for i, c in enumerate("RGB")})
    _write(tmp_path / "vector.exr",
           {f"ViewLayer.Vector.{c}": np.full((H, W), 1.5, np.float32) for c in "XYZW"})
    out = read_aov_frame({"color": tmp_path / "beauty.exr", "normal": tmp_path / "normal.exr",
                          "depth": tmp_path / "depth.exr", "albedo": tmp_path / "albedo.exr",
                          "motion": tmp_path / "vector.exr"}, index=2)
    np.testing.assert_array_equal(out.color, fr.color)
    np.testing.assert_array_equal(out.gbuffer.normal, g.normal)
    np.testing.assert_array_equal(out.gbuffer.depth, g.depth)
    np.testing.assert_array_equal(out.gbuffer.albedo, g.albedo)
    assert (out.gbuffer.motion[..., 1] == -1.5).all()  # Blender Vector in a per-AOV file: sign applied
    assert out.index == 2


def test_aov_set_overrides_a_frame_file_and_png(tmp_path):
    from PIL import Image

    fr = make_frame()
    write_canonical(tmp_path / "f.exr", fr)
    alb = np.full((H, W, 3), 128, np.uint8)
    Image.fromarray(alb).save(tmp_path / "alb.png")
    out = read_aov_frame({"frame": tmp_path / "f.exr", "albedo": tmp_path / "alb.png"})
    np.testing.assert_allclose(out.gbuffer.albedo, ((128 / 255 + 0.055) / 1.055) ** 2.4, rtol=1e-5)
    np.testing.assert_array_equal(out.gbuffer.normal, fr.gbuffer.normal)


def test_aov_set_errors(tmp_path):
    fr = make_frame()
    _write(tmp_path / "beauty.exr", {c: fr.color[..., i] for i, c in enumerate("RGB")})
    _write(tmp_path / "small.exr", {c: fr.gbuffer.normal[:4, :4, i] for i, c in enumerate("XYZ")})
    _write(tmp_path / "depth.exr", {"Z": fr.gbuffer.depth})
    with pytest.raises(FrameFormatError, match="no file gives normal, depth"):
        read_aov_frame({"color": tmp_path / "beauty.exr"})
    # colour and depth only: a degraded frame, normals rebuilt from depth
    rebuilt = read_aov_frame({"color": tmp_path / "beauty.exr", "depth": tmp_path / "depth.exr"})
    assert rebuilt.gbuffer.normal.shape == fr.gbuffer.normal.shape
    with pytest.raises(FrameFormatError, match="differ in resolution"):
        read_aov_frame({"color": tmp_path / "beauty.exr", "normal": tmp_path / "small.exr",
                        "depth": tmp_path / "depth.exr"})
    with pytest.raises(FrameFormatError, match="no channels for normal.*the file has: Z"):
        read_aov_frame({"color": tmp_path / "beauty.exr", "normal": tmp_path / "depth.exr",
                        "depth": tmp_path / "depth.exr"})


# --- bad files -------------------------------------------------------------------------------------------
def test_truncated_file(tmp_path):
    write_canonical(tmp_path / "f.exr", make_frame(h=64, w=64))
    data = (tmp_path / "f.exr").read_bytes()
    (tmp_path / "t.exr").write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(FrameFormatError, match=r"t\.exr: truncated or corrupt EXR"):
        read_frame(tmp_path / "t.exr")
    with pytest.raises(FrameFormatError, match="truncated or corrupt"):
        read_frame(data[:100])


def test_not_exr_missing_and_empty(tmp_path):
    (tmp_path / "x.exr").write_text("hello, not an image")
    with pytest.raises(FrameFormatError, match=r"x\.exr: not an EXR file"):
        read_frame(tmp_path / "x.exr")
    (tmp_path / "e.exr").write_bytes(b"")
    with pytest.raises(FrameFormatError, match="only 0 bytes"):
        read_frame(tmp_path / "e.exr")
    with pytest.raises(FrameFormatError, match=r"nope\.exr: no such file"):
        read_frame(tmp_path / "nope.exr")


def test_missing_channel_lists_what_file_has(tmp_path):
    fr = make_frame()
    # Blender's plain (single-layer) OpenEXR: beauty only, nothing to rebuild normals from
    _write(tmp_path / "f.exr", {"R": fr.color[..., 0], "G": fr.color[..., 1], "B": fr.color[..., 2],
                                "A": fr.color[..., 0] * 0 + 1})
    with pytest.raises(FrameFormatError) as ei:
        read_frame(tmp_path / "f.exr")
    msg = str(ei.value)
    assert "f.exr" in msg and "missing normal (N.X/N.Y/N.Z" in msg and "the file has: A, B, G, R" in msg
    assert ("This is a single-layer EXR (A, B, G, R only): if it comes from Blender, set Output Properties > "
            "Output > File Format to OpenEXR MultiLayer and enable, in View Layer Properties > Passes: "
            "Data > Normal; Data > Z") in msg


def test_wrong_dtype_channel_named(tmp_path):
    fr = make_frame()
    ch = {c: fr.color[..., i] for i, c in enumerate("RGB")}
    ch.update({f"N.{c}": fr.gbuffer.normal[..., i] for i, c in enumerate("XYZ")})
    ch["Z"] = fr.gbuffer.depth
    ch["motion.X"] = fr.gbuffer.motion[..., 0]  # motion.Y missing: not silently dropped
    _write(tmp_path / "f.exr", ch)
    fr2 = read_frame(tmp_path / "f.exr")
    assert fr2.gbuffer.motion is None  # an incomplete optional field is not used ...
    # ... but a mapping that asks for it must exist
    with pytest.raises(FrameFormatError, match="no channel 'motion.Y'"):
        read_frame(tmp_path / "f.exr", mapping={"motion": "motion.X,motion.Y"})


def test_blender_several_view_layers(tmp_path):
    full, ex = blender_channels(layer="Main")
    partial = {k.replace("Main.", "Fg."): v for k, v in full.items() if ".Combined." in k}
    _write(tmp_path / "b.exr", {**full, **partial})
    fr = read_frame(tmp_path / "b.exr")  # the layer that has every required pass wins
    np.testing.assert_array_equal(fr.gbuffer.normal, ex["normal"])
    with pytest.raises(FrameFormatError, match="missing normal"):
        read_frame(tmp_path / "b.exr", mapping="layer=Fg")
    with pytest.raises(FrameFormatError, match="layer 'Nope' not found"):
        read_frame(tmp_path / "b.exr", mapping="layer=Nope")


def test_read_color_of_a_layer_mode_output_is_the_denoised_colour(tmp_path):
    """`svgf denoise --output-mode layer` keeps the source's channels and adds the denoised colour: a
    comparison of that output must see the denoised pass, not the noisy Combined it kept."""
    ch, ex = blender_channels()
    den = np.full((H, W), 0.25, np.float32)
    _write(tmp_path / "b.exr", {**ch, **{f"ViewLayer.Denoised.{c}": den * (i + 1) for i, c in enumerate("RGB")}})
    np.testing.assert_array_equal(read_color(tmp_path / "b.exr")[..., 2], den * 3)
    np.testing.assert_array_equal(read_color(tmp_path / "b.exr", final=True), ex["color"])  # a reference
    np.testing.assert_array_equal(read_color(tmp_path / "b.exr", mapping="color=Combined.R,Combined.G,Combined.B"),
                                  ex["color"])
    fr = make_frame()
    _write(tmp_path / "c.exr", {**{c: fr.color[..., i] for i, c in enumerate("RGB")},
                                **{f"denoised.{c}": den for c in "RGB"}})
    np.testing.assert_array_equal(read_color(tmp_path / "c.exr"), np.stack([den] * 3, -1))
    np.testing.assert_array_equal(read_color(tmp_path / "c.exr", final=True), fr.color)  # its R G B
