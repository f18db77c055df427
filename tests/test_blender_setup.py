"""`svgf blender-setup`: the script it writes, run headless by Blender 3.x and by the bpy 5.x module on a
factory scene set up the wrong way (PNG, motion blur on, static seed, no pass indices), renders frames
that the project's reader takes as Blender input with every pass; and `blender-small` without Blender.

Blender is found as SVGF_BLENDER, else `blender` on PATH; the bpy module as SVGF_BPY_PYTHON, else
/work/bpyenv/bin/python. Without them those tests skip (CI has neither).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from denoiser.io import plan_frame, read_exr, read_frame, read_header

REPO = Path(__file__).resolve().parent.parent


def svgf(*args, env=None, cwd=None):
    return subprocess.run([sys.executable, "-m", "svgf", *args], capture_output=True, text=True, env=env,
                          cwd=cwd, timeout=600)


def blender_exe() -> str | None:
    exe = os.environ.get("SVGF_BLENDER") or shutil.which("blender")
    return exe if exe and shutil.which(exe) else None


def bpy_python() -> str | None:
    for py in (os.environ.get("SVGF_BPY_PYTHON"), "/work/bpyenv/bin/python"):
        if py and shutil.which(py):
            return py
    return None


needs_blender = pytest.mark.skipif(blender_exe() is None, reason="no Blender executable (SVGF_BLENDER or "
                                   "`blender` on PATH)")
needs_bpy = pytest.mark.skipif(bpy_python() is None, reason="no Python with the bpy module (SVGF_BPY_PYTHON "
                               "or /work/bpyenv/bin/python)")

# a factory scene made the way a user's first attempt is: PNG output, motion blur on, animated seed off,
# Blender's denoiser on, no pass indices; plus a floor (noise to see) and a cube that moves on frame 2
BAD_SCENE = """
import bpy
s = bpy.context.scene
s.render.engine = "CYCLES"
s.cycles.device = "CPU"
s.cycles.samples = 16
s.cycles.use_animated_seed = False
s.cycles.use_denoising = True
s.render.use_motion_blur = True
s.render.image_settings.file_format = "PNG"
s.render.resolution_x, s.render.resolution_y, s.render.resolution_percentage = 48, 32, 100
s.frame_start, s.frame_end = 1, 2
s.render.filepath = {render!r}
bpy.ops.mesh.primitive_plane_add(size=30, location=(0, 0, -1))
cube = bpy.data.objects["Cube"]
cube.location = (0, 0, 0)
cube.keyframe_insert("location", frame=1)
cube.location = (1.0, 0, 0)
cube.keyframe_insert("location", frame=2)
"""

NEEDED = {  # pass -> (Blender 3.x name, 4.x/5.x name)
    "Combined": ("Combined", "Combined"), "Depth": ("Depth", "Depth"), "Normal": ("Normal", "Normal"),
    "Position": ("Position", "Position"), "Vector": ("Vector", "Vector"),
    "Object Index": ("IndexOB", "Object Index"), "Diffuse Color": ("DiffCol", "Diffuse Color"),
    "Glossy Color": ("GlossCol", "Glossy Color"), "Emission": ("Emit", "Emission"),
    "Denoising Albedo": ("Denoising Albedo", "Denoising Albedo"),
    "Denoising Normal": ("Denoising Normal", "Denoising Normal"), "Cryptomatte": ("CryptoObject00",) * 2,
}


def write_setup(tmp_path: Path, *args) -> Path:
    script = tmp_path / "svgf_setup.py"
    r = svgf("blender-setup", "-o", str(script), *args)
    assert r.returncode == 0, r.stderr
    return script


def run_with_blender(tmp_path: Path, script: Path) -> subprocess.CompletedProcess:
    render = str(tmp_path / "render" / "frame_")
    return subprocess.run([blender_exe(), "-b", "--factory-startup", "--python-expr", BAD_SCENE.format(render=render),
                           "--python", str(script), "-a"], capture_output=True, text=True, timeout=600)


def run_with_bpy(tmp_path: Path, script: Path) -> subprocess.CompletedProcess:
    render = str(tmp_path / "render" / "frame_")
    driver = tmp_path / "driver.py"
    driver.write_text(textwrap.dedent("""
        import sys
        import bpy
        bpy.ops.wm.read_factory_settings()
        exec(compile(sys.argv[1], "scene", "exec"))
        path = sys.argv[2]
        exec(compile(open(path).read(), path, "exec"), {"__name__": "__main__"})
        bpy.ops.render.render(animation=True)
    """))
    return subprocess.run([bpy_python(), str(driver), BAD_SCENE.format(render=render), str(script)],
                          capture_output=True, text=True, timeout=600)


def check_render(tmp_path: Path, run, version_index: int) -> None:
    script = write_setup(tmp_path, "--samples", "1", "--denoise-on-complete", str(tmp_path / "denoised"),
                         "--denoise-arg=--reference")
    p = run(tmp_path, script)
    log = p.stdout + p.stderr
    assert p.returncode == 0, log[-3000:]
    for change in ("Use Animated Seed -> True", "Motion Blur", "OPEN_EXR_MULTILAYER" if version_index == 0
                   else "MULTI_LAYER_IMAGE", "Pass Index: 2 objects"):
        assert change in log, (change, log[-3000:])
    frames = sorted((tmp_path / "render").glob("frame_*.exr"))
    assert [f.name for f in frames] == ["frame_0001.exr", "frame_0002.exr"], log[-2000:]
    a, b = (read_frame(f, index=i + 1) for i, f in enumerate(frames))
    for f in frames:
        ch = read_exr(f)
        plan = plan_frame(ch, {}, source=str(f))
        assert plan.layout.startswith("blender"), plan.describe()
        passes = {k.rsplit(".", 2)[1] for k in ch if k.count(".") >= 2}
        missing = [p for p, names in NEEDED.items() if names[version_index] not in passes]
        assert not missing, (missing, sorted(passes))
        assert "Noisy Image" not in passes  # Blender's denoiser is off: Combined is the raw render
        types = {c.name: c.pixel_type for part in read_header(f).parts for c in part.channels}
        assert types["ViewLayer.Combined.R"] == 1  # half
    # one sample per pixel, pass indices given, motion vectors written, animated seed
    assert b.gbuffer.object_id is not None and set(np.unique(b.gbuffer.object_id)) >= {1.0, 2.0}
    assert b.gbuffer.motion is not None and np.abs(b.gbuffer.motion).max() > 1.0
    floor = (b.gbuffer.object_id == a.gbuffer.object_id) & (np.abs(b.gbuffer.motion).max(axis=-1) < 1e-3)
    floor &= ~b.gbuffer.miss_mask()
    assert floor.sum() > 100
    assert np.mean((a.color == b.color).all(axis=-1)[floor]) < 0.5  # new noise each frame
    # the render_complete handler ran svgf denoise on both frames
    assert "svgf denoise exited with 0" in log, log[-3000:]
    outs = sorted((tmp_path / "denoised").glob("*.exr"))
    assert [o.name for o in outs] == ["frame_0001.exr", "frame_0002.exr"], log[-3000:]
    den = read_exr(outs[1])
    # Blender input: by default a copy of the render with a Denoised layer added (R G B when written alone)
    names = [next((k for k in den if k.endswith(f"Denoised.{c}")), c) for c in "RGB"]
    rgb = np.stack([den[n] for n in names], axis=-1)
    assert rgb.shape == (32, 48, 3) and np.isfinite(rgb).all()
    # denoising smooths the floor's 1-spp noise
    lap = lambda x: np.abs(np.diff(x.mean(axis=-1), axis=1))[floor[:, 1:]].mean()  # noqa: E731
    assert lap(rgb) < 0.7 * lap(b.color)


@needs_blender
def test_setup_script_with_blender_3(tmp_path):
    check_render(tmp_path, run_with_blender, 0)


@needs_bpy
def test_setup_script_with_bpy_5(tmp_path):
    check_render(tmp_path, run_with_bpy, 1)


@needs_blender
def test_float_and_codec_options_reach_the_file(tmp_path):
    script = write_setup(tmp_path, "--float", "--codec", "piz", "--no-cryptomatte", "--samples", "1")
    p = run_with_blender(tmp_path, script)
    assert p.returncode == 0, (p.stdout + p.stderr)[-3000:]
    f = tmp_path / "render" / "frame_0001.exr"
    header = read_header(f)
    types = {c.name: c.pixel_type for part in header.parts for c in part.channels}
    assert types["ViewLayer.Combined.R"] == 2  # float
    assert {part.compression for part in header.parts} == {4}  # PIZ
    assert not any("CryptoObject" in n for n in types)


@needs_blender
def test_a_registered_text_block_runs_when_the_file_loads(tmp_path):
    """The script kept in the .blend as a registered text block: with auto-run allowed, loading the file
    configures it and installs the handlers, and an animation render is denoised."""
    script = write_setup(tmp_path, "--samples", "1", "--denoise-on-complete", "//denoised/",
                         "--denoise-arg=--reference")
    blend = tmp_path / "shot.blend"
    save = BAD_SCENE.format(render="//render/frame_") + textwrap.dedent(f"""
        t = bpy.data.texts.load({str(script)!r})
        t.use_module = True
        bpy.ops.wm.save_as_mainfile(filepath={str(blend)!r})
    """)
    p = subprocess.run([blender_exe(), "-b", "--factory-startup", "--python-expr", save], capture_output=True,
                       text=True, timeout=600)
    assert p.returncode == 0 and blend.exists(), (p.stdout + p.stderr)[-2000:]
    p = subprocess.run([blender_exe(), "-b", str(blend), "--enable-autoexec", "-a"], capture_output=True, text=True,
                       timeout=600)
    log = p.stdout + p.stderr
    assert "svgf denoise exited with 0" in log, log[-3000:]
    assert sorted(o.name for o in (tmp_path / "denoised").glob("*.exr")) == ["frame_0001.exr", "frame_0002.exr"]
    ch = read_exr(tmp_path / "render" / "frame_0002.exr")
    assert plan_frame(ch, {}, source="frame_0002").layout.startswith("blender")


# --- without Blender (CI) ------------------------------------------------------------------------------------

def test_the_script_is_python_and_carries_the_options():
    r = svgf("blender-setup", "--float", "--samples", "1", "--denoise-on-complete", "//denoised/",
             "--denoise-arg=--preset", "--denoise-arg=quality")
    assert r.returncode == 0, r.stderr
    code = compile(r.stdout, "svgf_setup.py", "exec")
    assert "bpy" in code.co_names
    start = r.stdout.index('CONFIG = json.loads(r"""') + len('CONFIG = json.loads(r"""')
    cfg = json.loads(r.stdout[start:r.stdout.index('""")', start)])
    assert cfg["half"] is False and cfg["samples"] == 1 and cfg["denoise_on_complete"] == "//denoised/"
    assert cfg["denoise_args"] == ["--preset", "quality"]
    # Blender's Python has no svgf: the script calls this interpreter's
    assert cfg["svgf_command"][0] == sys.executable and cfg["svgf_command"][1:] == ["-m", "svgf"]


def test_the_script_file_is_not_overwritten_without_force(tmp_path):
    out = tmp_path / "setup.py"
    out.write_text("# mine\n")
    r = svgf("blender-setup", "-o", str(out))
    assert r.returncode == 2 and "--force" in r.stderr
    assert out.read_text() == "# mine\n"
    r = svgf("blender-setup", "-o", str(out), "--force")
    assert r.returncode == 0 and "import bpy" in out.read_text()
    assert not list(tmp_path.glob("*.part"))


@pytest.mark.parametrize("args, flag", [(["--samples", "0"], "--samples"), (["--codec", "DWAA"], "--codec"),
                                        (["--denoise-on-complete", " "], "--denoise-on-complete")])
def test_bad_options_name_the_flag(args, flag):
    r = svgf("blender-setup", *args)
    assert r.returncode == 1 and flag in r.stderr, r.stderr


def _no_blender_env(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("SVGF_BLENDER", "SVGF_BPY_PYTHON")}
    bindir = tmp_path / "bin"
    bindir.mkdir()
    os.symlink(sys.executable, bindir / "python")
    env["PATH"] = str(bindir)  # no blender on it
    return env


def test_blender_small_without_blender_names_svgf_blender(tmp_path):
    r = svgf("datasets", "build", "blender-small", "--root", str(tmp_path / "ds"), env=_no_blender_env(tmp_path))
    assert r.returncode == 2, r.stdout + r.stderr
    assert "SVGF_BLENDER" in r.stderr
    assert not list((tmp_path / "ds").rglob("*.exr"))


def test_a_wrong_svgf_blender_is_named(tmp_path):
    env = _no_blender_env(tmp_path)
    env["SVGF_BLENDER"] = str(tmp_path / "no-such-blender")
    r = svgf("datasets", "build", "blender-small", "--root", str(tmp_path / "ds"), env=env)
    assert r.returncode == 2 and "SVGF_BLENDER" in r.stderr and "no-such-blender" in r.stderr


def test_blender_small_is_registered():
    from datasets_gen import get
    from datasets_gen.blender_build import runs

    d = get("blender-small")
    assert d.renderer == "blender" and (d.width, d.height) == (160, 96) and len(d.frames) == 16
    assert set(d.scenes) == {"mirrors", "light-sweep", "pan-thin"}
    assert runs([7, 1, 2, 3, 8, 10]) == [(1, 3), (7, 8), (10, 10)]
    r = svgf("datasets", "list")
    assert "blender-small" in r.stdout
