"""Build a small Cycles scene and render it as OpenEXR MultiLayer with the passes svgf reads.

Runs inside Blender 3.x, 4.x and 5.x (standard library and ``bpy`` only; never imported by the project):

    blender -b --factory-startup --python datasets_gen/blender_scene.py -- --out DIR [options]
    python datasets_gen/blender_scene.py --out DIR [options]        # with the `bpy` module (PyPI)

Scenes (``--scene``):

* ``test``: everything in a few pixels, for tests/data: diffuse floor (checker) and wall, a mirror metal
  sphere, a glossy cube, an emissive panel, a sphere moving left to right, an area light, a slow camera pan.
* ``mirrors``: a mirror sphere, a glossy torus and a glossy cube on a checker floor; a slow pan and a moving
  sphere (specular surfaces whose 1-spp Denoising Albedo follows the mirror bounce).
* ``light-sweep``: static camera and geometry (columns, a sphere, boxes); a small light sweeps across.
* ``pan-thin``: a camera pan past a fence of thin posts and wires in front of boxes at several depths
  (disocclusions every frame, sub-pixel geometry).

Frames are written as ``<out>/<prefix>####.exr`` (Blender's own numbering). Animation is keyed on frames
0 and 100 with linear interpolation, so motion per frame is the same whatever frames are rendered.
"""

from __future__ import annotations

import argparse
import math
import os
import sys

import bpy

VERSION = bpy.app.version
SCENES = ("test", "mirrors", "light-sweep", "pan-thin")
KEY_END = 100
STILL_CAMERA = False  # --still-camera


def parse_args(argv):
    p = argparse.ArgumentParser(prog="blender_scene.py", description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--prefix", default="", help="file name before the frame number (default: none, 0001.exr)")
    p.add_argument("--scene", choices=SCENES, default="test")
    p.add_argument("--width", type=int, default=64)
    p.add_argument("--height", type=int, default=48)
    p.add_argument("--frames", default="1-4", help="FIRST-LAST (default 1-4)")
    p.add_argument("--spp", type=int, default=1, help="Cycles samples per pixel (default 1)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--static-seed", action="store_true", help="animated seed off (Blender's default)")
    p.add_argument("--motion-blur", action="store_true", help="render motion blur on (Vector is then all 0)")
    p.add_argument("--still-camera", action="store_true", help="the camera holds its first position (no pan)")
    p.add_argument("--no-pass-index", action="store_true", help="leave every object's pass index 0")
    p.add_argument("--two-layers", action="store_true",
                   help="a second view layer 'Props' without the floor and wall collection")
    p.add_argument("--plain-exr", action="store_true", help="OpenEXR (not MultiLayer): colour only")
    p.add_argument("--float", action="store_true", help="32-bit float (default half)")
    p.add_argument("--codec", default="ZIP", choices=("ZIP", "PIZ", "ZIPS", "DWAA", "NONE"))
    p.add_argument("--transparent", action="store_true", help="film transparent (alpha 0 where the camera misses)")
    p.add_argument("--crypto-levels", type=int, default=2, help="Cryptomatte levels (default 2: one RGBA layer)")
    p.add_argument("--no-passes", action="store_true", help="only Combined (a reference: colour only)")
    p.add_argument("--threads", type=int, default=0, help="render threads (0: Blender's choice)")
    if "--" in argv:
        argv = argv[argv.index("--") + 1:]
    else:  # the bpy module: python blender_scene.py --out ...
        argv = argv[1:]
    return p.parse_args(argv)


# --- scene building ------------------------------------------------------------------------------------------

def material(name, color, metallic=0.0, roughness=0.5, emission=None, checker=None):
    m = bpy.data.materials.new(name)
    m.use_nodes = True
    nodes = m.node_tree.nodes
    bsdf = nodes.get("Principled BSDF")
    bsdf.inputs["Base Color"].default_value = (*color, 1.0)
    bsdf.inputs["Metallic"].default_value = metallic
    bsdf.inputs["Roughness"].default_value = roughness
    if emission is not None:
        key = "Emission Color" if "Emission Color" in bsdf.inputs else "Emission"
        bsdf.inputs[key].default_value = (*emission, 1.0)
        bsdf.inputs["Emission Strength"].default_value = 1.0
    if checker is not None:
        tex = nodes.new("ShaderNodeTexChecker")
        tex.inputs["Scale"].default_value = checker
        tex.inputs["Color1"].default_value = (*color, 1.0)
        tex.inputs["Color2"].default_value = tuple(0.35 * c for c in color) + (1.0,)
        m.node_tree.links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
    return m


def collection(name):
    c = bpy.data.collections.new(name)
    bpy.context.scene.collection.children.link(c)
    return c


def put(obj, coll, mat=None):
    for c in list(obj.users_collection):
        c.objects.unlink(obj)
    coll.objects.link(obj)
    if mat is not None:
        obj.data.materials.append(mat)
    return obj


def add(kind, coll, mat=None, **kw):
    getattr(bpy.ops.mesh, f"primitive_{kind}_add")(**kw)
    obj = bpy.context.active_object
    if kind in ("uv_sphere", "torus", "cylinder"):
        bpy.ops.object.shade_smooth()
    return put(obj, coll, mat)


def fcurves(obj):
    """The F-curves animating `obj`: ``Action.fcurves`` up to 4.x, the slot's channel bag in 5.x."""
    ad = obj.animation_data
    act = ad.action if ad else None
    if act is None:
        return []
    if hasattr(act, "fcurves"):
        return list(act.fcurves)
    out = []
    for layer in act.layers:
        for strip in layer.strips:
            bag = strip.channelbag(ad.action_slot)
            if bag is not None:
                out.extend(bag.fcurves)
    return out


def key(obj, frame_values, path="location"):
    """Keyframes {frame: value} on `path`, linear (constant motion per frame)."""
    for f, v in frame_values.items():
        setattr(obj, path, v)
        obj.keyframe_insert(data_path=path, frame=f)
    for fc in fcurves(obj):
        for kp in fc.keyframe_points:
            kp.interpolation = "LINEAR"


def camera(coll, loc0, loc1, rot0, rot1, lens=30.0):
    cam_data = bpy.data.cameras.new("Camera")
    cam_data.lens = lens
    cam = bpy.data.objects.new("Camera", cam_data)
    coll.objects.link(cam)
    if STILL_CAMERA:
        loc1, rot1 = loc0, rot0
    key(cam, {0: loc0, KEY_END: loc1})
    key(cam, {0: tuple(math.radians(a) for a in rot0), KEY_END: tuple(math.radians(a) for a in rot1)},
        "rotation_euler")
    bpy.context.scene.camera = cam
    return cam


def light(coll, kind, loc, energy, size=0.5, color=(1.0, 1.0, 1.0)):
    data = bpy.data.lights.new(f"{kind.title()}Light", kind)
    data.energy = energy
    data.color = color
    if kind == "AREA":
        data.size = size
    else:
        data.shadow_soft_size = size
    obj = bpy.data.objects.new(data.name, data)
    coll.objects.link(obj)
    obj.location = loc
    return obj


def world(strength=0.3, color=(0.6, 0.7, 0.9)):
    w = bpy.data.worlds.new("World")
    w.use_nodes = True
    bg = w.node_tree.nodes.get("Background")
    bg.inputs["Color"].default_value = (*color, 1.0)
    bg.inputs["Strength"].default_value = strength
    bpy.context.scene.world = w


def room(set_coll, floor_color=(0.7, 0.7, 0.65), wall_color=(0.6, 0.45, 0.35), depth=3.0, checker=8.0,
         wall=(14.0, 14.0)):
    """A checker floor and a back wall `wall` (width, height) wide; sky where the wall ends."""
    floor = add("plane", set_coll, material("Floor", floor_color, roughness=0.8, checker=checker), size=14)
    floor.name = "Floor"
    w = add("plane", set_coll, material("Wall", wall_color, roughness=0.9), size=1.0,
            location=(0, depth, wall[1] / 2), rotation=(math.radians(90), 0, 0))
    w.scale = (wall[0], wall[1], 1.0)
    w.name = "Wall"


def scene_test(set_coll, props):
    room(set_coll, wall=(5.0, 2.6))
    s = add("uv_sphere", props, material("Mirror", (0.9, 0.9, 0.9), metallic=1.0, roughness=0.02),
            radius=0.6, location=(-0.9, 0.6, 0.6), segments=24, ring_count=12)
    s.name = "MirrorSphere"
    c = add("cube", props, material("Glossy", (0.1, 0.3, 0.8), roughness=0.15), size=0.8,
            location=(0.9, 0.9, 0.4), rotation=(0, 0, math.radians(30)))
    c.name = "GlossyCube"
    e = add("plane", props, material("Panel", (0.0, 0.0, 0.0), emission=(4.0, 3.0, 1.5)), size=0.5,
            location=(0.2, 2.95, 1.6), rotation=(math.radians(90), 0, 0))
    e.name = "Panel"
    m = add("uv_sphere", props, material("Red", (0.8, 0.1, 0.05), roughness=0.6), radius=0.3,
            segments=16, ring_count=8)
    m.name = "MovingSphere"
    key(m, {0: (2.0, -0.6, 0.3), KEY_END: (-18.0, -0.6, 0.3)})  # 0.2 units per frame, against the pan
    light(props, "AREA", (1.5, -1.5, 3.5), 300.0, size=1.5)
    world()
    camera(props, (0.0, -5.5, 1.4), (15.0, -5.5, 13.4), (80, 0, 0), (80, 0, 10))  # right and up


def scene_mirrors(set_coll, props):
    room(set_coll, checker=10.0)
    s = add("uv_sphere", props, material("Mirror", (0.95, 0.95, 0.95), metallic=1.0, roughness=0.01),
            radius=0.7, location=(-1.0, 0.8, 0.7), segments=48, ring_count=24)
    s.name = "MirrorSphere"
    t = add("torus", props, material("GoldTorus", (1.0, 0.75, 0.3), metallic=1.0, roughness=0.2),
            location=(0.8, 0.4, 0.35), major_radius=0.5, minor_radius=0.18, rotation=(math.radians(70), 0, 0))
    t.name = "GoldTorus"
    c = add("cube", props, material("Glossy", (0.1, 0.25, 0.7), roughness=0.08), size=0.7,
            location=(1.9, 1.3, 0.35), rotation=(0, 0, math.radians(25)))
    c.name = "GlossyCube"
    m = add("uv_sphere", props, material("Red", (0.8, 0.1, 0.05), roughness=0.5), radius=0.3,
            segments=24, ring_count=12)
    m.name = "MovingSphere"
    key(m, {0: (-3.0, -0.8, 0.3), KEY_END: (12.0, -0.8, 0.3)})
    light(props, "AREA", (1.0, -2.0, 4.0), 400.0, size=2.0)
    world(0.4)
    camera(props, (-0.6, -6.0, 1.6), (5.4, -6.0, 1.6), (78, 0, 5), (78, 0, -25))


def scene_light_sweep(set_coll, props):
    room(set_coll, floor_color=(0.65, 0.65, 0.6), checker=6.0)
    for i, x in enumerate((-2.0, -0.7, 0.7, 2.0)):
        col = add("cylinder", props, material(f"Column{i}", (0.75, 0.72, 0.68), roughness=0.7), radius=0.15,
                  depth=2.4, location=(x, 1.6, 1.2), vertices=24)
        col.name = f"Column{i}"
    s = add("uv_sphere", props, material("Satin", (0.3, 0.6, 0.3), roughness=0.35), radius=0.45,
            location=(-0.2, 0.3, 0.45), segments=32, ring_count=16)
    s.name = "Sphere"
    b = add("cube", props, material("Box", (0.7, 0.5, 0.2), roughness=0.8), size=0.6,
            location=(1.2, 0.0, 0.3), rotation=(0, 0, math.radians(20)))
    b.name = "Box"
    lamp = light(props, "POINT", (-4.0, -1.0, 1.8), 250.0, size=0.15, color=(1.0, 0.9, 0.75))
    key(lamp, {0: (-4.0, -1.0, 1.8), KEY_END: (26.0, -1.0, 1.8)})  # sweeps left to right, 0.3 units/frame
    world(0.05)
    camera(props, (0.0, -5.5, 1.4), (0.0, -5.5, 1.4), (82, 0, 0), (82, 0, 0))


def scene_pan_thin(set_coll, props):
    room(set_coll, wall_color=(0.5, 0.55, 0.6), depth=4.0, checker=12.0)
    post_mat = material("Posts", (0.85, 0.85, 0.8), roughness=0.6)
    for i in range(-12, 13):
        p = add("cylinder", props, post_mat, radius=0.025, depth=1.4, location=(i * 0.28, -0.5, 0.7), vertices=8)
        p.name = f"Post{i + 12:02d}"
    for j, z in enumerate((0.45, 1.0, 1.35)):
        w = add("cylinder", props, post_mat, radius=0.008, depth=8.0, location=(0, -0.5, z),
                rotation=(0, math.radians(90), 0), vertices=6)
        w.name = f"Wire{j}"
    for i, (x, y, sz, col) in enumerate(((-1.6, 1.5, 0.9, (0.7, 0.2, 0.2)), (0.2, 2.5, 1.4, (0.2, 0.5, 0.7)),
                                          (1.8, 0.9, 0.7, (0.3, 0.6, 0.3)), (3.2, 2.0, 1.1, (0.7, 0.6, 0.2)))):
        b = add("cube", props, material(f"Box{i}", col, roughness=0.5), size=sz, location=(x, y, sz / 2),
                rotation=(0, 0, math.radians(15 * i)))
        b.name = f"Box{i}"
    light(props, "AREA", (0.0, -2.5, 4.0), 450.0, size=2.5)
    world(0.5)
    camera(props, (-2.5, -5.0, 1.3), (12.5, -5.0, 1.3), (84, 0, -5), (84, 0, -5))


BUILD = {"test": scene_test, "mirrors": scene_mirrors, "light-sweep": scene_light_sweep, "pan-thin": scene_pan_thin}


# --- render settings (3.x, 4.x, 5.x) -------------------------------------------------------------------------

def enable_passes(vl, crypto_levels):
    for name in ("use_pass_combined", "use_pass_z", "use_pass_normal", "use_pass_position", "use_pass_vector",
                 "use_pass_object_index", "use_pass_diffuse_color", "use_pass_glossy_color", "use_pass_emit",
                 "use_pass_cryptomatte_object"):
        if hasattr(vl, name):
            setattr(vl, name, True)
    vl.pass_cryptomatte_depth = crypto_levels
    vl.cycles.denoising_store_passes = True  # Denoising Albedo / Normal (/ Depth in 3.x)


def configure(sc, a, first, last):
    r = sc.render
    sc.render.engine = "CYCLES"
    cy = sc.cycles
    cy.device = "CPU"
    cy.samples = a.spp
    cy.use_adaptive_sampling = False
    cy.use_denoising = False
    cy.seed = a.seed
    cy.use_animated_seed = not a.static_seed
    r.use_motion_blur = a.motion_blur
    r.resolution_x, r.resolution_y, r.resolution_percentage = a.width, a.height, 100
    r.film_transparent = a.transparent
    if a.threads:
        r.threads_mode, r.threads = "FIXED", a.threads
    sc.frame_start, sc.frame_end = first, last
    im = r.image_settings
    multilayer = not a.plain_exr
    if hasattr(im, "media_type"):  # 5.x: the container kind is chosen first
        im.media_type = "MULTI_LAYER_IMAGE" if multilayer else "IMAGE"
    im.file_format = "OPEN_EXR_MULTILAYER" if multilayer else "OPEN_EXR"
    im.color_depth = "32" if a.float else "16"
    im.color_mode = "RGBA"
    im.exr_codec = a.codec
    r.filepath = os.path.join(os.path.abspath(a.out), a.prefix)
    r.use_file_extension = True
    for vl in sc.view_layers:
        if not a.no_passes:
            enable_passes(vl, a.crypto_levels)
        vl.cycles.use_denoising = False


def build(a):
    global STILL_CAMERA
    STILL_CAMERA = a.still_camera
    bpy.ops.wm.read_factory_settings(use_empty=True)
    sc = bpy.context.scene
    set_coll, props = collection("Set"), collection("Props")
    BUILD[a.scene](set_coll, props)
    if not a.no_pass_index:
        idx = 0
        for obj in sorted(sc.objects, key=lambda o: o.name):
            if obj.type == "MESH":
                idx += 1
                obj.pass_index = idx
    if a.two_layers:
        props_layer = sc.view_layers.new("Props")
        props_layer.layer_collection.children["Set"].exclude = True
    return sc


def main(argv):
    a = parse_args(argv)
    first, last = (int(x) for x in a.frames.split("-", 1)) if "-" in a.frames else (int(a.frames),) * 2
    os.makedirs(a.out, exist_ok=True)
    sc = build(a)
    configure(sc, a, first, last)
    print(f"blender_scene: Blender {'.'.join(map(str, VERSION))}, scene {a.scene}, {a.width}x{a.height}, "
          f"frames {first}-{last}, {a.spp} spp -> {a.out}", flush=True)
    bpy.ops.render.render(animation=True, scene=sc.name)


if __name__ == "__main__":
    main(sys.argv)
