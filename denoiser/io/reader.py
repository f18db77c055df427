"""Read a `Frame` from an EXR as it is: canonical, Blender Cycles multilayer, or one file per AOV.

    frame = read_frame("render/frame_0001.exr", index=1)         # layout auto-detected, logged
    frame = read_frame(request_body)                             # bytes (HTTP) work the same
    frame = read_aov_frame({"color": "beauty_0001.exr", "normal": "normal_0001.exr",
                            "depth": "depth_0001.exr"}, index=1)
    rgb = read_color("reference/frame_0001.exr")                 # colour only (for metrics)

A file without the Normal pass is read with normals rebuilt from Position or depth
(:mod:`denoiser.io.reconstruct`); renderer settings that fail silently (motion blur on, a fixed seed,
no pass indices) are warned about once per sequence (:mod:`denoiser.io.checks`, keyed by `log_key`).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from denoiser.frame import Frame
from denoiser.io.canonical import RESHADE_BLOCK, FrameFormatError, ReshadeBlockError, reshade_of
from denoiser.io.checks import run_checks
from denoiser.io.exr import describe_source, read_exr
from denoiser.io.header import MAX_DECODED_BYTES
from denoiser.io.images import INPUT_SUFFIXES, read_aov_image
from denoiser.io.layout import (
    FIELDS,
    REQUIRED,
    ChannelRef,
    Plan,
    assemble,
    extract,
    log_plan,
    parse_mapping,
    plan_field,
    plan_frame,
    split_channel,
)
from denoiser.io.reconstruct import rebuild_normal

log = logging.getLogger("svgf.io")

IMAGE_SUFFIXES = INPUT_SUFFIXES
"""Per-AOV files in these formats are read through OpenImageIO at full precision (:mod:`denoiser.io.images`:
colours linear or decoded as the file says, normals n*0.5+0.5 from integer files; depth, position, motion
from float TIFF)."""


def read_frame(src, index: int = 0, mapping=None, *, log_key: str | None = None,
               max_decoded_bytes: int | None = MAX_DECODED_BYTES, channels: dict | None = None,
               reshade_block: int | None = RESHADE_BLOCK) -> Frame:
    """A `Frame` from an EXR path or its bytes, canonical or Blender layout (auto-detected).

    `mapping` (dict or ``"field=chan,chan"`` strings, see :mod:`denoiser.io.layout`) overrides fields.
    Logs one INFO line (logger ``svgf.io``) naming the channels used per field (with `log_key`, only
    when it differs from the last one under that key: sequences). Raises FrameFormatError naming the
    file and what was wrong; the header is checked first, and a file whose channels would take more
    than `max_decoded_bytes` decoded (default 4 GiB; None: no limit) is refused before decoding
    (DecodeBudgetError). `channels`: `read_exr(src)` already decoded (one decode for several view
    layers of the same file: each layer is a `read_frame` with its own mapping). A canonical file's
    re-shaded samples (:data:`~denoiser.io.canonical.RESHADE_CHANNELS`) become ``Frame.reshade``, one per
    `reshade_block` x `reshade_block` block (the denoiser's ``antilag_block``; None: not read).
    """
    name = describe_source(src)
    ch = read_exr(src, max_decoded_bytes) if channels is None else channels
    plan = plan_frame(ch, _mapping(mapping, name), source=name)
    log_plan(plan, name, key=log_key)
    arrays = _extract(ch, plan)
    _rebuild(arrays, plan)
    run_checks(plan, arrays, name, index, log_key, single_layer=_single_layer(ch))
    reshade = None
    if plan.layout == "canonical":
        try:
            reshade = reshade_of(ch, reshade_block, name)
        except ReshadeBlockError as exc:  # usable at another antilag_block: denoise without them, say so once
            key = log_key or name
            with _told_lock:
                first = key not in _told_reshade
                _told_reshade.add(key)
            if first:
                log.warning("%s; denoising without them", exc)
    return assemble(arrays, index, name, reshade=reshade)


_told_reshade: set[str] = set()
_told_lock = threading.Lock()


def reshade_block_for(settings=None) -> int | None:
    """The block size re-shaded samples are read for under `settings` (a DenoiserSettings; None: the
    defaults): its ``antilag_block``, or None (not read) where they go unused (antilag or antilag_reshade off)."""
    if settings is None:
        return RESHADE_BLOCK
    return int(settings.antilag_block) if settings.antilag and settings.antilag_reshade else None


def _extract(ch, plan: Plan) -> dict:
    return extract(ch, plan.fields, blender=plan.layout.startswith("blender"), added=plan.added,
                   instead=plan.instead)


def _single_layer(names) -> bool:
    """A plain EXR: no channel has a layer or pass prefix (Blender's non-multilayer OpenEXR output)."""
    return not any(split_channel(n)[1] for n in names)


def _rebuild(arrays: dict, plan: Plan) -> None:
    for f, source in plan.derived.items():
        if arrays.get(f) is None:
            arrays[f] = rebuild_normal(arrays, source)


def read_color(src, mapping=None, *, final: bool = False, log_key: str | None = None,
               max_decoded_bytes: int | None = MAX_DECODED_BYTES) -> np.ndarray:
    """Only the colour (H,W,3) float32 of an EXR (canonical ``R G B``, Blender ``Combined``...) or an image
    file (PNG, TIFF, .hdr...: linear, see :mod:`denoiser.io.images`).

    Blender files: ``Noisy Image`` (the raw render when Blender's denoiser was on) is preferred to
    ``Combined``, unless `final` (a reference: Blender's final image). A denoised output that kept its
    source's channels (``svgf denoise --output-mode layer``: ``<layer>.Denoised.R/G/B``, or
    ``denoised.R/G/B`` beside a canonical source's ``R G B``) is read for its denoised colour, unless
    `final` or a mapping names the colour.
    """
    name = describe_source(src)
    if not isinstance(src, (bytes, bytearray, memoryview)) and Path(src).suffix.lower() in IMAGE_SUFFIXES:
        return _read_image(src, "color")
    ch = read_exr(src, max_decoded_bytes)
    maps = _mapping(mapping, name)
    plan = plan_frame(ch, maps, source=name, required=("color",), final=final)
    if not final and "color" not in maps:
        denoised = _denoised_color(ch, plan.layer)
        if denoised:
            plan = Plan(plan.layout, {"color": denoised}, plan.layer)
    log_plan(plan, name, key=log_key)
    c = extract(ch, {"color": plan.fields["color"]})["color"]
    return np.where(np.isfinite(c), c, 0.0).astype(np.float32)


DENOISED_PASS = "Denoised"
"""The pass (Blender layout; ``denoised`` in the canonical one) that `--output-mode layer` adds."""


def _denoised_color(names, layer: str | None) -> tuple[ChannelRef, ...] | None:
    for prefix in ((f"{layer}.{DENOISED_PASS}.",) if layer else (f"{DENOISED_PASS}.", f"{DENOISED_PASS.lower()}.")):
        chans = tuple(prefix + c for c in "RGB")
        if all(c in names for c in chans):
            return tuple(ChannelRef(c) for c in chans)
    return None


def read_aov_frame(sources: Mapping[str, object], index: int = 0, mapping=None, *,
                   log_key: str | None = None, max_decoded_bytes: int | None = MAX_DECODED_BYTES) -> Frame:
    """A `Frame` from one file per field (``{"color": path, "normal": path, ...}``).

    A source may also be the key ``"frame"``: a full frame file (canonical or Blender) that the other
    files add to or override. EXR files may use canonical, Blender or plain (``R G B``, ``X Y Z``, one
    channel) names; PNG/JPEG/TIFF/BMP/.hdr files (OpenImageIO, full precision) work for colour, albedo,
    emission (linear or decoded as the file says) and normal (n * 0.5 + 0.5 in integer files), float TIFF
    also for depth, position and motion.
    `max_decoded_bytes` limits each EXR, as in :func:`read_frame`.
    """
    unknown = set(sources) - set(FIELDS) - {"frame"}
    if unknown:
        raise ValueError(f"{', '.join(sorted(unknown))}: not a frame field (fields: {', '.join(FIELDS)})")
    maps = _mapping(mapping, "mapping")
    arrays: dict[str, np.ndarray | None] = {}
    used: dict[str, tuple[ChannelRef, ...]] = {}
    names = []
    base_layout = "aov"
    base = sources.get("frame")
    if base is not None:
        bname = describe_source(base)
        ch = read_exr(base, max_decoded_bytes)
        want = tuple(f for f in REQUIRED if f not in sources)
        plan = plan_frame(ch, {k: v for k, v in maps.items() if k not in sources}, bname, required=want,
                          rebuild=False)
        base_layout = plan.layout
        arrays.update(_extract(ch, plan))
        used.update({f: tuple(ChannelRef(f"{bname}:{r.name}", r.sign) for r in refs)
                     for f, refs in plan.fields.items()})
        names.append(bname)
    for f, src in sources.items():
        if f == "frame":
            continue
        name = describe_source(src)
        names.append(name)
        if not isinstance(src, (bytes, bytearray, memoryview)) and Path(src).suffix.lower() in IMAGE_SUFFIXES:
            arrays[f] = _read_image(src, f)
            used[f] = (ChannelRef(f"{name}:image"),)
            continue
        ch = read_exr(src, max_decoded_bytes)
        refs = plan_field(ch, f, maps.get(f), source=name)
        arrays.update(extract(ch, {f: refs}, blender=True))  # an all-zero id file: no id test
        used[f] = tuple(ChannelRef(f"{name}:{r.name}", r.sign) for r in refs)
    for f, chans in maps.items():
        if chans is None:
            arrays.pop(f, None)
    derived = {}
    if arrays.get("normal") is None and maps.get("normal", ()) is not None:
        src = next((f for f in ("position", "depth") if arrays.get(f) is not None), None)
        if src is not None:
            derived["normal"] = src
    missing = [f for f in REQUIRED if arrays.get(f) is None and f not in derived]
    if missing:
        raise FrameFormatError(f"{', '.join(names)}: no file gives {', '.join(missing)} "
                               f"(pass --{' --'.join(missing)} or a frame file that has them)")
    shapes = {f"{f} {a.shape[1]}x{a.shape[0]}" for f, a in arrays.items() if a is not None}
    if len({a.shape[:2] for a in arrays.values() if a is not None}) > 1:
        raise FrameFormatError(f"{', '.join(names)}: the AOV files differ in resolution: "
                               f"{', '.join(sorted(shapes))}")
    plan = Plan("aov", {f: r for f, r in used.items() if arrays.get(f) is not None}, derived=derived)
    log_plan(plan, names[0], key=log_key)
    _rebuild(arrays, plan)
    checked = Plan(base_layout, {f: r for f, r in used.items()}, derived=derived)
    run_checks(checked, arrays, names[0], index, log_key)
    return assemble(arrays, index, ", ".join(names))


def _mapping(mapping, name: str) -> dict:
    try:
        return parse_mapping(mapping)
    except ValueError as exc:
        raise FrameFormatError(f"{name}: {exc}") from exc


def _read_image(path, f: str) -> np.ndarray:
    """A PNG/JPEG/TIFF/BMP/.hdr AOV as float32, at the file's precision (:func:`denoiser.io.images.read_aov_image`)."""
    return read_aov_image(path, f)
