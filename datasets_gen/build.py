"""Render a named dataset to canonical EXRs plus ``manifest.json`` (the logic of ``svgf datasets build``).

Layout under the root (``--root``, else ``$SVGF_DATASETS``, else ``./datasets``)::

    NAME/manifest.json
    NAME/SCENE/noisy/frame_0001.exr        1 spp colour + G-buffer + motion (canonical layout)
    NAME/SCENE/reference/frame_0001.exr    the same frame at the sequence's reference spp

Building again skips every frame whose noisy and reference files both exist (the tracer is
deterministic, so a frame rendered again would be the same); an interrupted build resumes. A sequence
whose seed or reference spp changed in the registry since its frames were written is rendered again. The
manifest is rewritten after every frame, so it always says how far a build got.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from datasets_gen.registry import Dataset, get

MANIFEST_VERSION = 1
KINDS = ("noisy", "reference")


def layout(scene: str, kind: str, frame: int | None = None) -> str:
    """Where frame `frame` of a sequence's `kind` (noisy, reference) lies under the dataset's folder
    (``SCENE/noisy/frame_0001.exr``); without `frame`, the pattern the manifest records for its readers
    (``SCENE/noisy/frame_####.exr``)."""
    return f"{scene}/{kind}/frame_{'####' if frame is None else f'{frame:04d}'}.exr"


def default_root() -> Path:
    return Path(os.environ.get("SVGF_DATASETS") or "datasets")


def dataset_dir(name: str, root=None) -> Path:
    return Path(root if root is not None else default_root()) / name


def load_manifest(name: str, root=None) -> dict | None:
    p = dataset_dir(name, root) / "manifest.json"
    if not p.exists():
        return None
    return json.loads(p.read_text())


def tracer_fingerprint() -> str:
    """sha1 of the tracer's sources (Python + kernels), recorded per sequence in the manifest: frames
    rendered by another version are statistically alike but not the same pixels."""
    import hashlib

    import kernels
    import tracer

    h = hashlib.sha1()
    trace_dir = Path(kernels.include_dir("trace.cl"))
    files = sorted(Path(tracer.__file__).parent.glob("*.py")) + sorted(trace_dir.glob("trace*"))
    for p in files:
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:12]


def mean_motion(frame) -> float:
    """Mean screen motion (pixels) over the pixels that hit geometry."""
    g = frame.gbuffer
    if g.motion is None:
        return 0.0
    hit = ~g.miss_mask()
    if not hit.any():
        return 0.0
    return float(np.mean(np.hypot(g.motion[..., 0], g.motion[..., 1])[hit]))


def _write_manifest(path: Path, manifest: dict) -> None:
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(json.dumps(manifest, indent=1) + "\n")
    os.replace(tmp, path)


def build(name: str | Dataset, root=None, device=None, scenes: list[str] | None = None,
          progress: bool | None = None, echo: Callable[[str], None] | None = None,
          render_elsewhere: Callable[[list[dict]], dict] | None = None) -> dict:
    """Render what is missing of dataset `name` (or only its `scenes`); returns the manifest dict.

    `device`: a `denoiser.device.Device`, a spec string or None (default device). `render_elsewhere`
    (``svgf datasets build --cluster``) renders the missing frames instead of this process: it is
    called once with a job per sequence (``scene``, ``seed``, ``spp``, ``reference_spp``, ``width``,
    ``height``, ``frames``, ``noisy`` and ``reference``: the paths per frame), must write those files
    as this function would and returns ``{"device": str, "sequences": {scene: {"tracer": str,
    "per_frame": {frame: {"mean_motion_px", "noisy_s", "reference_s"}}}}}``."""
    from denoiser.device import Device
    from denoiser.io import read_canonical, write_canonical
    from denoiser.io.canonical import RESHADE_BLOCK
    from tracer import reference_seed
    from tracer import scenes as scene_lib
    from tracer.pathtracer import PathTracer

    ds = get(name) if isinstance(name, str) else name
    if ds.renderer == "blender":  # Cycles renders it (Blender found via SVGF_BLENDER)
        from datasets_gen.blender_build import build as build_blender

        return build_blender(ds, root=root, scenes=scenes, progress=progress, echo=echo)
    if scenes:
        unknown = [s for s in scenes if s not in ds.scenes]
        if unknown:
            raise KeyError(f"dataset {ds.name} has no scene {', '.join(unknown)}; it has {', '.join(ds.scenes)}")
    out = dataset_dir(ds.name, root)
    out.mkdir(parents=True, exist_ok=True)
    mpath = out / "manifest.json"
    old = json.loads(mpath.read_text()) if mpath.exists() else {}
    old_seqs = {s["scene"]: s for s in old.get("sequences", [])}
    if progress is None:
        progress = sys.stderr.isatty()
    dev = None
    fp = tracer_fingerprint()
    manifest = {
        "version": MANIFEST_VERSION, "name": ds.name, "description": ds.description, "width": ds.width,
        "height": ds.height, "frames": list(ds.frames), "spp": ds.spp, "warmup": ds.warmup, "notes": ds.notes,
        "device": old.get("device"),
        "layout": {kind: layout("SCENE", kind) for kind in KINDS},
        "sequences": [],
    }
    for seq in ds.sequences:
        prev = old_seqs.get(seq.scene, {})
        if prev and (prev.get("reference_spp"), prev.get("seed")) != (seq.reference_spp, seq.seed):
            # the definition changed: frames on disk belong to the old one, render them again
            for f in ds.frames:
                for kind in KINDS:
                    _path(out, seq.scene, kind, f).unlink(missing_ok=True)
            prev = {}
        entry = {
            "scene": seq.scene, "seed": seq.seed, "reference_seed": reference_seed(seq.seed),
            "spp": ds.spp, "reference_spp": seq.reference_spp,
            **{kind: layout(seq.scene, kind) for kind in KINDS},
            "frames_done": 0, "complete": False,
            "tracer_fingerprint": prev.get("tracer_fingerprint", "unknown" if prev.get("frames_done") else fp),
            "render_seconds": dict(prev.get("render_seconds") or {"noisy": 0.0, "reference": 0.0}),
            "per_frame": {int(k): v for k, v in (prev.get("per_frame") or {}).items()},
        }
        manifest["sequences"].append(entry)
    _write_manifest(mpath, manifest)
    todos: dict[str, list[int]] = {}
    for seq, entry in zip(ds.sequences, manifest["sequences"], strict=True):
        if scenes and seq.scene not in scenes:
            continue
        todo = todos[seq.scene] = [f for f in ds.frames if not _rendered(out, seq.scene, f)]
        if todo:
            if entry["tracer_fingerprint"] != fp and len(todo) < len(ds.frames):
                if echo:
                    echo(f"warning: {ds.name}/{seq.scene}: frames on disk were rendered by another version of the "
                         f"tracer ({entry['tracer_fingerprint']}, now {fp}); the sequence mixes both (delete "
                         f"{out / seq.scene} to render it again)")
                entry["tracer_fingerprint"] = f"{entry['tracer_fingerprint']}+{fp}"
            elif not _path(out, entry["scene"], "noisy", ds.frames[0]).exists() and len(todo) == len(ds.frames):
                entry["tracer_fingerprint"] = fp
    elsewhere = None
    if render_elsewhere is not None and any(todos.values()):
        elsewhere = render_elsewhere([
            {"scene": seq.scene, "seed": seq.seed, "spp": ds.spp, "reference_spp": seq.reference_spp,
             "width": ds.width, "height": ds.height, "frames": todos[seq.scene],
             **{kind: [str(_path(out, seq.scene, kind, f)) for f in todos[seq.scene]] for kind in KINDS}}
            for seq in ds.sequences if todos.get(seq.scene)])
        manifest["device"] = elsewhere["device"]
    for seq, entry in zip(ds.sequences, manifest["sequences"], strict=True):
        if scenes and seq.scene not in scenes:
            _refresh(entry, out, ds, read_canonical)
            continue
        todo = todos[seq.scene]
        if todo and elsewhere is not None:
            done = elsewhere["sequences"][seq.scene]
            entry["tracer"] = done["tracer"]
            for f in todo:
                st = done["per_frame"][f]
                entry["render_seconds"]["noisy"] += st["noisy_s"]
                entry["render_seconds"]["reference"] += st["reference_s"]
                entry["per_frame"][f] = st
            if echo:
                echo(f"{ds.name}/{seq.scene}: rendered {len(todo)} frames elsewhere, reference {seq.reference_spp} "
                     f"spp; {entry['tracer']}")
        elif todo:
            if dev is None:
                dev = device if isinstance(device, Device) else (Device.select(device) if device
                                                                  else Device.default())
                manifest["device"] = dev.describe()
            sc = scene_lib.get(seq.scene)
            pt = PathTracer(sc, ds.width, ds.height, seed=seq.seed, device=dev)
            ref = PathTracer(sc, ds.width, ds.height, seed=reference_seed(seq.seed), device=dev)
            entry["tracer"] = pt.describe()
            if echo:
                done = len(ds.frames) - len(todo)
                echo(f"{ds.name}/{seq.scene}: rendering {len(todo)} frames ({done} already there), "
                     f"reference {seq.reference_spp} spp; {pt.describe()}")
            from tqdm import tqdm

            bar = tqdm(todo, desc=f"{ds.name}/{seq.scene}", unit="frame", disable=not progress)
            for k, f in enumerate(bar):
                t0 = time.perf_counter()
                frame = pt.render(f, spp=ds.spp, reshade_block=RESHADE_BLOCK if ds.spp == 1 else 0)
                t1 = time.perf_counter()
                rf = ref.render(f, spp=seq.reference_spp)
                t2 = time.perf_counter()
                write_canonical(_path(out, entry["scene"], "noisy", f), frame)
                write_canonical(_path(out, entry["scene"], "reference", f), rf)
                entry["render_seconds"]["noisy"] += t1 - t0
                entry["render_seconds"]["reference"] += t2 - t1
                entry["per_frame"][f] = {"mean_motion_px": mean_motion(frame), "noisy_s": round(t1 - t0, 3),
                                         "reference_s": round(t2 - t1, 3)}
                _refresh(entry, out, ds, read_canonical, measure=False)
                _write_manifest(mpath, manifest)
                if echo and not progress:
                    echo(f"  frame {f} ({k + 1}/{len(todo)}): {t2 - t0:.1f} s")
        if render_elsewhere is None and ds.spp == 1:  # (the colour check below is the guard, not the fingerprint)
            kept = set(entry.get("reshade_kept") or ())  # frames whose colour the tracer does not reproduce here
            stale = [f for f in ds.frames if f not in kept and _rendered(out, seq.scene, f)
                     and not _has_reshade(out, seq.scene, f)]
            if stale:
                if dev is None:
                    dev = device if isinstance(device, Device) else (Device.select(device) if device
                                                                      else Device.default())
                kept |= set(_add_reshade(out, ds, seq, stale, dev, write_canonical, read_canonical, echo))
                entry["reshade_kept"] = sorted(kept)
        _refresh(entry, out, ds, read_canonical)
        _write_manifest(mpath, manifest)
    manifest["complete"] = all(e["complete"] for e in manifest["sequences"])
    _write_manifest(mpath, manifest)
    return manifest


def _path(out: Path, scene: str, kind: str, frame: int) -> Path:
    return out / layout(scene, kind, frame)


def _has_reshade(out: Path, scene: str, frame: int) -> bool:
    """The noisy frame carries the tracer's re-shaded samples (denoiser.io.canonical.RESHADE_CHANNELS)."""
    from denoiser.io.canonical import RESHADE_CHANNELS
    from denoiser.io.header import read_header

    names = {c.name for part in read_header(_path(out, scene, "noisy", frame)).parts for c in part.channels}
    return all(c in names for c in RESHADE_CHANNELS)


def _add_reshade(out: Path, ds: Dataset, seq, frames: list[int], dev, write_canonical, read_canonical,
                 echo) -> list[int]:
    """Noisy 1-spp frames rendered before the tracer wrote re-shaded samples get them: each is rendered again
    with its samples and rewritten where the colour is the file's bit for bit; where it differs (another
    device's rounding), the file stays as it is. Returns those frames (recorded: not tried again). References
    stay."""
    from denoiser.io.canonical import RESHADE_BLOCK
    from tracer import scenes as scene_lib
    from tracer.pathtracer import PathTracer

    pt = PathTracer(scene_lib.get(seq.scene), ds.width, ds.height, seed=seq.seed, device=dev)
    kept = []
    for f in frames:
        p = _path(out, seq.scene, "noisy", f)
        old = read_canonical(p, index=f, reshade_block=None)
        new = pt.render(f, spp=ds.spp, reshade_block=RESHADE_BLOCK)
        if np.array_equal(old.color, new.color):
            write_canonical(p, new)
        else:
            kept.append(f)
    if echo:
        echo(f"{ds.name}/{seq.scene}: re-shaded samples added to {len(frames) - len(kept)} noisy frames"
             + (f"; frames {kept} differ from this device's render and stay without them" if kept else ""))
    return kept


def _rendered(out: Path, scene: str, frame: int) -> bool:
    """Both the noisy frame and its reference are on disk."""
    return all(_path(out, scene, kind, frame).exists() for kind in KINDS)


def _refresh(entry: dict, out: Path, ds: Dataset, read_canonical, measure: bool = True) -> None:
    """Count finished frames; fill in the mean motion of frames rendered before the manifest knew them."""
    done = [f for f in ds.frames if _rendered(out, entry["scene"], f)]
    if measure:
        for f in done:
            if f not in entry["per_frame"]:
                noisy = read_canonical(_path(out, entry["scene"], "noisy", f))
                entry["per_frame"][f] = {"mean_motion_px": mean_motion(noisy)}
    entry["frames_done"] = len(done)
    entry["complete"] = len(done) == len(ds.frames)
    motions = [entry["per_frame"][f]["mean_motion_px"] for f in done if f in entry["per_frame"]]
    entry["mean_motion_px"] = float(np.mean(motions)) if motions else None
    entry["render_seconds"] = {k: round(v, 2) for k, v in entry["render_seconds"].items()}
