"""Render a Blender dataset (``renderer="blender"`` in the registry, e.g. ``blender-small``) with Cycles.

Each sequence is a scene of :mod:`datasets_gen.blender_scene` (run inside Blender, never imported here).
Blender writes OpenEXR MultiLayer frames, kept as they are; each is then read with the project's
reader (Blender layout) and written in the canonical layout the scoreboard reads, under the same paths
as the tracer's datasets::

    NAME/SCENE/noisy/frame_0001.exr              canonical, 1 spp (what `read_frame` made of Blender's file)
    NAME/SCENE/reference/frame_0001.exr          canonical, the sequence's reference spp
    NAME/SCENE/blender/noisy/frame_0001.exr      Blender's own multilayer file (every pass, Cryptomatte...)
    NAME/SCENE/blender/reference/frame_0001.exr

Blender is found as ``SVGF_BLENDER`` (a Blender executable), else ``SVGF_BPY_PYTHON`` (a Python that
has the ``bpy`` module), else ``blender`` on PATH. Frames render into a hidden folder and are moved into
place once Blender has finished them, so an interrupted build leaves no half-written file and resumes.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from datasets_gen.build import KINDS, _write_manifest, dataset_dir, layout, mean_motion
from datasets_gen.registry import Dataset

SCENE_SCRIPT = Path(__file__).with_name("blender_scene.py")
REFERENCE_SEED_OFFSET = 7919
"""The reference of a sequence with seed s renders with Cycles seed s + this (its noise is independent)."""
REFERENCE_RUN = 4
"""Reference frames per Blender run: Blender's start-up and scene sync (~5 s) paid once per run; an
interrupted build loses at most the run in flight."""


class BlenderNotFound(RuntimeError):
    pass


def find_blender() -> list[str]:
    """The command that runs a script in Blender, up to the script's own arguments: ``[blender, -b,
    --factory-startup, --python]`` or ``[python]`` (the bpy module). BlenderNotFound says how to name one."""
    exe = os.environ.get("SVGF_BLENDER")
    if exe:
        if not shutil.which(exe):
            raise BlenderNotFound(f"SVGF_BLENDER={exe}: no such executable (expected the path of a Blender "
                                  "3.x-5.x executable)")
        return [shutil.which(exe), "-b", "--factory-startup", "--python"]
    py = os.environ.get("SVGF_BPY_PYTHON")
    if py:
        if not shutil.which(py):
            raise BlenderNotFound(f"SVGF_BPY_PYTHON={py}: no such executable (expected a Python that has the "
                                  "bpy module, e.g. a venv with `pip install bpy`)")
        return [shutil.which(py)]
    found = shutil.which("blender")
    if found:
        return [found, "-b", "--factory-startup", "--python"]
    raise BlenderNotFound("Blender not found: set SVGF_BLENDER to a Blender 3.x-5.x executable (or SVGF_BPY_PYTHON "
                          "to a Python with the bpy module), or put `blender` on PATH; this dataset is "
                          "rendered with Cycles")


def scene_command(runner: list[str], args: list[str]) -> list[str]:
    """`runner` (from find_blender) running blender_scene.py with `args`."""
    if len(runner) == 1:  # the bpy module: python script.py args
        return [*runner, str(SCENE_SCRIPT), *args]
    return [*runner, str(SCENE_SCRIPT), "--", *args]


def blender_version(runner: list[str]) -> str:
    """``"Blender 3.4.1"``: what the runner reports."""
    code = "import bpy; print('SVGF-VERSION', bpy.app.version_string)"
    cmd = [*runner[:-1], "--python-expr", code] if len(runner) > 1 else [*runner, "-c", code]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    for line in out.stdout.splitlines():
        if line.startswith("SVGF-VERSION"):
            return "Blender " + line.split(None, 1)[1].strip()
    raise BlenderNotFound(f"{' '.join(cmd[:1])} did not run Blender's Python (exit {out.returncode}): "
                          f"{(out.stderr or out.stdout).strip()[-400:]}")


def script_fingerprint() -> str:
    return hashlib.sha1(SCENE_SCRIPT.read_bytes()).hexdigest()[:12]


def raw_layout(scene: str, kind: str, frame: int | None = None) -> str:
    return f"{scene}/blender/{kind}/frame_{'####' if frame is None else f'{frame:04d}'}.exr"


def runs(frames: list[int]) -> list[tuple[int, int]]:
    """Contiguous runs of sorted frame numbers: [1, 2, 3, 7, 8] -> [(1, 3), (7, 8)]."""
    out: list[tuple[int, int]] = []
    for f in sorted(frames):
        if out and f == out[-1][1] + 1:
            out[-1] = (out[-1][0], f)
        else:
            out.append((f, f))
    return out


def render(runner: list[str], scene: str, width: int, height: int, first: int, last: int, spp: int, seed: int,
           dest: Path) -> None:
    """Render frames first..last of `scene` into `dest` (``frame_0001.exr``...): into a hidden folder,
    each file moved into place when Blender exits cleanly. RuntimeError with Blender's last words if not."""
    tmp = dest.parent / f".render-{dest.name}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    args = ["--out", str(tmp), "--prefix", "frame_", "--scene", scene, "--width", str(width), "--height", str(height),
            "--frames", f"{first}-{last}", "--spp", str(spp), "--seed", str(seed)]
    cmd = scene_command(runner, args)
    try:
        p = subprocess.run(cmd, capture_output=True, text=True)
        made = {f: tmp / f"frame_{f:04d}.exr" for f in range(first, last + 1)}
        missing = [f for f, path in made.items() if not path.exists()]
        if p.returncode != 0 or missing:
            tail = "\n".join((p.stdout + p.stderr).strip().splitlines()[-15:])
            raise RuntimeError(f"Blender failed on {scene} frames {first}-{last} (exit {p.returncode}, "
                               f"missing {missing}): {' '.join(cmd)}\n{tail}")
        dest.mkdir(parents=True, exist_ok=True)
        for f, path in made.items():
            os.replace(path, dest / f"frame_{f:04d}.exr")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def build(ds: Dataset, root=None, scenes: list[str] | None = None, progress: bool | None = None,
          echo: Callable[[str], None] | None = None) -> dict:
    """Render what is missing of Blender dataset `ds` (or only its `scenes`); returns the manifest dict."""
    from denoiser.io import read_canonical, read_frame, write_canonical

    runner = find_blender()
    version = blender_version(runner)
    if scenes:
        unknown = [s for s in scenes if s not in ds.scenes]
        if unknown:
            raise KeyError(f"dataset {ds.name} has no scene {', '.join(unknown)}; it has {', '.join(ds.scenes)}")
    out = dataset_dir(ds.name, root)
    out.mkdir(parents=True, exist_ok=True)
    mpath = out / "manifest.json"
    old = json.loads(mpath.read_text()) if mpath.exists() else {}
    old_seqs = {s["scene"]: s for s in old.get("sequences", [])}
    fp = script_fingerprint()
    manifest = {
        "version": 1, "name": ds.name, "description": ds.description, "width": ds.width, "height": ds.height,
        "frames": list(ds.frames), "spp": ds.spp, "warmup": ds.warmup, "notes": ds.notes,
        "renderer": "blender", "device": f"{version}, Cycles CPU",
        "layout": {**{kind: layout("SCENE", kind) for kind in KINDS},
                   **{f"blender_{kind}": raw_layout("SCENE", kind) for kind in KINDS}},
        "sequences": [],
    }
    for seq in ds.sequences:
        prev = old_seqs.get(seq.scene, {})
        if prev and (prev.get("reference_spp"), prev.get("seed")) != (seq.reference_spp, seq.seed):
            for f in ds.frames:  # the definition changed: render again
                for kind in KINDS:
                    (out / layout(seq.scene, kind, f)).unlink(missing_ok=True)
                    (out / raw_layout(seq.scene, kind, f)).unlink(missing_ok=True)
            prev = {}
        manifest["sequences"].append({
            "scene": seq.scene, "seed": seq.seed, "reference_seed": seq.seed + REFERENCE_SEED_OFFSET,
            "spp": ds.spp, "reference_spp": seq.reference_spp,
            **{kind: layout(seq.scene, kind) for kind in KINDS},
            **{f"blender_{kind}": raw_layout(seq.scene, kind) for kind in KINDS},
            "frames_done": 0, "complete": False,
            "blender": prev.get("blender", version), "scene_script": prev.get("scene_script", fp),
            "render_seconds": dict(prev.get("render_seconds") or {"noisy": 0.0, "reference": 0.0}),
            "per_frame": {int(k): v for k, v in (prev.get("per_frame") or {}).items()},
        })
    _write_manifest(mpath, manifest)
    for seq, entry in zip(ds.sequences, manifest["sequences"], strict=True):
        if not scenes or seq.scene in scenes:
            _render_sequence(runner, version, fp, ds, seq, entry, out, manifest, mpath, echo, read_frame,
                             write_canonical)
        _refresh(entry, out, ds, read_canonical)
        _write_manifest(mpath, manifest)
    manifest["complete"] = all(e["complete"] for e in manifest["sequences"])
    _write_manifest(mpath, manifest)
    return manifest


def _render_sequence(runner, version, fp, ds, seq, entry, out, manifest, mpath, echo, read_frame,
                     write_canonical) -> None:
    def raw(kind, f):
        return out / raw_layout(seq.scene, kind, f)

    todo = {kind: [f for f in ds.frames if not raw(kind, f).exists()] for kind in KINDS}
    if any(todo.values()):
        done_before = any(raw(kind, f).exists() for kind in KINDS for f in ds.frames)
        if done_before and (entry["blender"], entry["scene_script"]) != (version, fp):
            if echo:
                echo(f"warning: {ds.name}/{seq.scene}: frames on disk were rendered by {entry['blender']} with scene "
                     f"script {entry['scene_script']}, now {version} / {fp}; the sequence mixes both (delete "
                     f"{out / seq.scene} to render it again)")
            entry["blender"], entry["scene_script"] = f"{entry['blender']}+{version}", f"{entry['scene_script']}+{fp}"
        elif not done_before:
            entry["blender"], entry["scene_script"] = version, fp
        if echo:
            echo(f"{ds.name}/{seq.scene}: {version}, {len(todo['noisy'])} noisy frames at {ds.spp} spp, "
                 f"{len(todo['reference'])} references at {seq.reference_spp} spp, {ds.width}x{ds.height}")
    # the noisy frames are cheap: one Blender run per contiguous range
    for first, last in runs(todo["noisy"]):
        t0 = time.perf_counter()
        render(runner, seq.scene, ds.width, ds.height, first, last, ds.spp, seq.seed,
               out / seq.scene / "blender" / "noisy")
        dt = time.perf_counter() - t0
        entry["render_seconds"]["noisy"] += dt
        for f in range(first, last + 1):
            entry["per_frame"].setdefault(f, {})["noisy_s"] = round(dt / (last - first + 1), 3)
    # references a few frames per run, so that an interrupted build keeps most finished frames
    chunks = [(a, min(a + REFERENCE_RUN - 1, b)) for a0, b in runs(todo["reference"])
              for a in range(a0, b + 1, REFERENCE_RUN)]
    for first, last in chunks:
        t0 = time.perf_counter()
        render(runner, seq.scene, ds.width, ds.height, first, last, seq.reference_spp,
               seq.seed + REFERENCE_SEED_OFFSET, out / seq.scene / "blender" / "reference")
        dt = time.perf_counter() - t0
        entry["render_seconds"]["reference"] += dt
        for f in range(first, last + 1):
            entry["per_frame"].setdefault(f, {})["reference_s"] = round(dt / (last - first + 1), 3)
            _convert(out, seq.scene, f, read_frame, write_canonical, entry)
        _write_manifest(mpath, manifest)
        if echo:
            echo(f"  {seq.scene} reference frames {first}-{last}: {dt / (last - first + 1):.1f} s per frame")
    for f in ds.frames:
        _convert(out, seq.scene, f, read_frame, write_canonical, entry)


def _convert(out: Path, scene: str, f: int, read_frame, write_canonical, entry: dict) -> None:
    """Canonical copies of frame `f` from Blender's files (where Blender's file is there and the copy not)."""
    for kind in KINDS:
        src, dst = out / raw_layout(scene, kind, f), out / layout(scene, kind, f)
        if src.exists() and not dst.exists():
            frame = read_frame(src, index=f, log_key=f"{scene}/{kind}")
            write_canonical(dst, frame)
            if kind == "noisy":
                entry["per_frame"].setdefault(f, {})["mean_motion_px"] = mean_motion(frame)


def _refresh(entry: dict, out: Path, ds: Dataset, read_canonical) -> None:
    import numpy as np

    done = [f for f in ds.frames if all((out / layout(entry["scene"], k, f)).exists() for k in KINDS)]
    for f in done:
        if "mean_motion_px" not in entry["per_frame"].get(f, {}):
            noisy = read_canonical(out / layout(entry["scene"], "noisy", f))
            entry["per_frame"].setdefault(f, {})["mean_motion_px"] = mean_motion(noisy)
    entry["frames_done"] = len(done)
    entry["complete"] = len(done) == len(ds.frames)
    motions = [entry["per_frame"][f]["mean_motion_px"] for f in done]
    entry["mean_motion_px"] = float(np.mean(motions)) if motions else None
    entry["render_seconds"] = {k: round(v, 2) for k, v in entry["render_seconds"].items()}


if __name__ == "__main__":  # python -m datasets_gen.blender_build NAME: the same as `svgf datasets build NAME`
    from datasets_gen.registry import get

    m = build(get(sys.argv[1] if len(sys.argv) > 1 else "blender-small"), echo=print)
    print(json.dumps({s["scene"]: s["frames_done"] for s in m["sequences"]}))
