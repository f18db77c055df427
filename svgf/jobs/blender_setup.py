"""`svgf blender-setup`: write a Blender Python script that configures a scene for `svgf denoise`.

The script runs inside Blender 3.x, 4.x or 5.x (standard library and ``bpy`` only)::

    blender -b shot.blend --python svgf_setup.py -a       # configure, then render the animation
    blender shot.blend  ->  Text Editor > Open > Run Script   # configure the open scene, then save

It sets, on the current scene (``--all-scenes``: every scene) and on every view layer: Cycles, OpenEXR
MultiLayer output (half, or float), the passes svgf reads (Combined, Denoising Data, Normal, Z,
Position, Vector, Object Index, Diffuse/Glossy Color, Emission, Cryptomatte Object), Use Animated Seed,
motion blur off, Blender's own denoiser off (svgf denoises), and a pass index on every renderable object
that has none. It prints each change. With ``denoise_on_complete`` it also registers handlers that run
``svgf denoise`` on the frames an animation render wrote, once the render completes.
"""

from __future__ import annotations

import json
import os
import shlex
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

CODECS = ("ZIP", "PIZ", "ZIPS", "RLE", "NONE")
"""Lossless EXR codecs (DWAA/DWAB/B44 are lossy: they smear the G-buffer passes svgf reads)."""


@dataclass
class SetupOptions:
    half: bool = True                       # color depth 16 (half); False: 32 (float)
    codec: str = "ZIP"
    samples: int | None = None              # Cycles samples per pixel (None: leave as it is)
    cryptomatte: bool = True                # Cryptomatte Object (the comp's mattes)
    pass_index: bool = True                 # give objects without a pass index one
    render_output: str | None = None        # scene.render.filepath (None: leave it)
    all_scenes: bool = False
    denoise_on_complete: str | None = None  # svgf denoise's -o when an animation render completes
    denoise_args: list[str] = field(default_factory=list)
    svgf_command: list[str] = field(default_factory=list)  # how Blender runs svgf (default: this Python -m svgf)
    wait: bool | None = None                # wait for svgf denoise (None: in background mode only)

    def check(self) -> None:
        if self.codec.upper() not in CODECS:
            raise ValueError(f"codec: {self.codec!r} is not a lossless EXR codec; use one of {', '.join(CODECS)}")
        self.codec = self.codec.upper()
        if self.samples is not None and self.samples < 1:
            raise ValueError(f"samples: must be 1 or more, got {self.samples}")
        if self.denoise_on_complete is not None and not self.denoise_on_complete.strip():
            raise ValueError("denoise_on_complete: an empty output path")


def default_svgf_command() -> list[str]:
    """This interpreter running ``-m svgf``: Blender's own Python has no svgf, this one has."""
    return [sys.executable, "-m", "svgf"]


def make_script(opts: SetupOptions | None = None) -> str:
    """The Blender script's text for `opts` (checked: ValueError naming the option)."""
    opts = opts or SetupOptions()
    opts.check()
    cfg = asdict(opts)
    if opts.denoise_on_complete and not opts.svgf_command:
        cfg["svgf_command"] = default_svgf_command()
    what = "svgf blender-setup " + " ".join(shlex.quote(a) for a in _as_args(opts))
    what = what.strip().replace(chr(34) * 3, chr(39) * 3)  # it goes into the script's docstring
    return TEMPLATE.replace("@@COMMAND@@", what).replace("@@CONFIG@@", json.dumps(cfg, indent=4))


def _as_args(opts: SetupOptions) -> list[str]:
    out = []
    if not opts.half:
        out.append("--float")
    if opts.codec != "ZIP":
        out += ["--codec", opts.codec]
    if opts.samples is not None:
        out += ["--samples", str(opts.samples)]
    if not opts.cryptomatte:
        out.append("--no-cryptomatte")
    if not opts.pass_index:
        out.append("--no-pass-index")
    if opts.render_output:
        out += ["--render-output", opts.render_output]
    if opts.all_scenes:
        out.append("--all-scenes")
    if opts.denoise_on_complete:
        out += ["--denoise-on-complete", opts.denoise_on_complete]
    for a in opts.denoise_args:
        out += ["--denoise-arg", a]
    return out


def write_script(text: str, output: str | os.PathLike, force: bool = False) -> Path:
    """Write `text` to `output` atomically (``.part`` then rename); an existing file only with `force`."""
    path = Path(output)
    if path.exists() and not force:
        raise FileExistsError(f"{path}: exists (pass --force to overwrite it)")
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a folder (expected a .py file name)")
    tmp = path.with_name(path.name + ".part")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


TEMPLATE = r'''r"""Configure this Blender scene for svgf (written by `@@COMMAND@@`).

Blender 3.x, 4.x and 5.x. Run it in the Text Editor (Run Script) and save the .blend, or headless:
    blender -b shot.blend --python THIS_FILE -a
It prints one line per setting it changed.
"""

import json
import os
import subprocess

import bpy

CONFIG = json.loads(r"""@@CONFIG@@""")

PASSES = (  # view layer flags, the same in 3.x, 4.x and 5.x
    ("use_pass_combined", "Combined"), ("use_pass_z", "Z / Depth"), ("use_pass_normal", "Normal"),
    ("use_pass_position", "Position"), ("use_pass_vector", "Vector"), ("use_pass_object_index", "Object Index"),
    ("use_pass_diffuse_color", "Diffuse Color"), ("use_pass_glossy_color", "Glossy Color"),
    ("use_pass_emit", "Emission"),
)
RENDERABLE = {"MESH", "CURVE", "SURFACE", "META", "FONT", "VOLUME", "CURVES", "POINTCLOUD"}


def say(msg):
    print("svgf setup: " + msg, flush=True)


def put(owner, attr, value, label):
    if not hasattr(owner, attr):
        return
    if getattr(owner, attr) != value:
        setattr(owner, attr, value)
        say(f"{label} -> {value}")


def configure(scene):
    say(f"scene {scene.name!r} (Blender {bpy.app.version_string})")
    r = scene.render
    put(r, "engine", "CYCLES", "Render Engine")
    cy = scene.cycles
    put(cy, "use_animated_seed", True, "Sampling > Seed > Use Animated Seed")
    put(cy, "use_denoising", False, "Sampling > Render > Denoise (svgf denoises)")
    if CONFIG["samples"] is not None:
        put(cy, "samples", CONFIG["samples"], "Sampling > Render > Max Samples")
        if CONFIG["samples"] == 1:
            put(cy, "use_adaptive_sampling", False, "Sampling > Render > Noise Threshold")
    put(r, "use_motion_blur", False, "Motion Blur (with it on, Cycles writes an all-zero Vector pass)")
    im = r.image_settings
    if hasattr(im, "media_type"):  # 5.x: the container kind first
        put(im, "media_type", "MULTI_LAYER_IMAGE", "Output > Media Type")
    put(im, "file_format", "OPEN_EXR_MULTILAYER", "Output > File Format")
    put(im, "color_depth", "16" if CONFIG["half"] else "32", "Output > Color Depth")
    put(im, "exr_codec", CONFIG["codec"], "Output > Codec")
    put(r, "use_file_extension", True, "Output > File Extensions")
    if CONFIG["render_output"]:
        put(r, "filepath", CONFIG["render_output"], "Output > Output Path")
    for vl in scene.view_layers:
        label = f"View Layer {vl.name!r} > Passes"
        for attr, name in PASSES:
            put(vl, attr, True, f"{label} > {name}")
        put(vl.cycles, "denoising_store_passes", True, f"{label} > Denoising Data")
        put(vl.cycles, "use_denoising", False, f"{label} > Denoising")
        if CONFIG["cryptomatte"]:
            put(vl, "use_pass_cryptomatte_object", True, f"{label} > Cryptomatte > Object")
    if CONFIG["pass_index"]:
        objs = [o for o in scene.objects if o.type in RENDERABLE]
        taken = {o.pass_index for o in objs}
        nxt = max(taken | {0}) + 1
        given = 0
        for o in sorted(objs, key=lambda o: o.name):
            if o.pass_index == 0:
                o.pass_index = nxt
                nxt += 1
                given += 1
        if given:
            say(f"Object > Relations > Pass Index: {given} objects had none, now numbered up to {nxt - 1}")


def frame_pattern(scene):
    """The frames an animation render writes, as svgf reads them (# = one digit, as Blender means it)."""
    path = bpy.path.abspath(scene.render.filepath)
    head, tail = os.path.split(path)
    if "#" not in tail:
        tail += "####"
    ext = scene.render.file_extension if scene.render.use_file_extension else ""
    if ext and not tail.lower().endswith(ext.lower()):
        tail += ext
    return os.path.join(head, tail)


WRITTEN = []


@bpy.app.handlers.persistent
def _svgf_written(scene, *args):
    WRITTEN.append(scene.frame_current)


@bpy.app.handlers.persistent
def _svgf_cancel(scene, *args):
    WRITTEN.clear()


@bpy.app.handlers.persistent
def _svgf_complete(scene, *args):
    frames = sorted(set(WRITTEN))
    WRITTEN.clear()
    if not frames:  # a still render (F12) writes nothing to the output path
        return
    step = scene.frame_step
    spec = f"{frames[0]}-{frames[-1]}" + (f"x{step}" if step > 1 else "")
    out = bpy.path.abspath(CONFIG["denoise_on_complete"])
    cmd = [*CONFIG["svgf_command"], "denoise", frame_pattern(scene), "-o", out, "--frames", spec,
           *CONFIG["denoise_args"]]
    say("running " + " ".join(cmd))
    wait = CONFIG["wait"] if CONFIG["wait"] is not None else bpy.app.background
    if wait:
        code = subprocess.call(cmd)
        say(f"svgf denoise exited with {code}" + ("" if code == 0 else " (see its message above)"))
    else:  # the interface stays responsive; svgf's output goes to Blender's console
        subprocess.Popen(cmd)


def install_handlers():
    hs = bpy.app.handlers
    for lst, fn in ((hs.render_write, _svgf_written), (hs.render_cancel, _svgf_cancel),
                    (hs.render_complete, _svgf_complete)):
        for old in [h for h in lst if getattr(h, "__name__", "") == fn.__name__]:
            lst.remove(old)  # running the script twice installs one set
        lst.append(fn)
    say(f"after an animation render: svgf denoise -> {CONFIG['denoise_on_complete']}")


def main():
    scenes = list(bpy.data.scenes) if CONFIG["all_scenes"] else [bpy.context.scene]
    for sc in scenes:
        configure(sc)
    if CONFIG["denoise_on_complete"]:
        install_handlers()
    say("done; save the .blend to keep these settings" if not bpy.app.background else "done")


main()
'''
