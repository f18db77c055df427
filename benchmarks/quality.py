"""The quality scoreboard: every method and ablation on every sequence of a dataset, scored with the
`svgf compare` metrics (`denoiser.metrics.frame_metrics`) after the dataset's warm-up frames.

Methods: the noisy input; temporal accumulation only; à-trous spatial only; SVGF with the current
`DenoiserSettings` defaults; SVGF ablations (outlier removal off, history clamping flipped, no
demodulation, albedo accumulation, the temporal gradient and its relighting flipped, the re-shaded samples
flipped (the tracer's datasets carry them: `denoiser.io.canonical.RESHADE_CHANNELS`), the other
à-trous iteration count of 4/5, the other feedback taps of -1/0/1); Intel OIDN per frame (pyoidn, quality high,
albedo + normal with OIDN's default noisy-auxiliary model, and the same with ``cleanAux``), and the
quality preset (OIDN followed by the stabiliser), when pyoidn is installed.

    python benchmarks/quality.py                          # bench-small, build it first: svgf datasets build bench-small
    python benchmarks/quality.py --dataset ci-tiny --root /tmp/ds --out /tmp/q
    python benchmarks/quality.py --extra clamp_k=2.5 --extra clamp_k=4 --no-oidn   # more SVGF variants

Writes to --out (default benchmarks/results/): ``quality_<dataset>.md`` (the tables printed),
``quality_<dataset>.json`` (every number, per frame too) and ``quality_<dataset>_<scene>.png``
(noisy | temporal only | spatial only | SVGF | OIDN | reference | SVGF's FLIP map),
``quality_<dataset>_curves.png`` (PSNR, FLIP, temporal error per frame) and ``quality_<dataset>_classes.png``
(PSNR by pixel class and by object), `svgf.jobs.plots.scoreboard_plots`; ``--plots-from JSON`` redraws
them from an earlier run's JSON without scoring anything.

FLIP (HDR) costs ~1.5 CPU-seconds per 320x180 frame (ten exposures), so it is computed on every
``--flip-every``-th scored frame (and the last); PSNR, SSIM, relMSE and temporal error on all of them.
SVGF vs OIDN is also broken down per frame and by pixel class (history < 4 frames, i.e. recently
disoccluded, vs the rest) and by scene object, to say where SVGF loses and why; every method by pixel
class too (``analysis.psnr_by_class``: metal, edges, misses, changed lighting, static, moving; defined
above `edge_mask` below and in the JSON's ``analysis.class_definitions``), a table per scene in the Markdown.

Flicker is judged above the reference's own: a reference rendered with finite samples changes from frame
to frame by its noise, so even a perfect output has a temporal error against it. With OIDN, every reference
frame is also denoised by OIDN (nearly noise-free; what it keeps of the reference's noise makes the floor a
little low) and that sequence's temporal error is the floor (``analysis.reference_flicker``);
``analysis.excess_temporal`` is each method's temporal error minus it and ``analysis.excess_temporal_vs_oidn``
that excess over OIDN's. The per-scene target lines (`targets`) are the
quality issue's: realtime within 1 dB of OIDN, brightness within 1%, excess flicker <= 0.6x OIDN's, better
than temporal-only and spatial-only; the quality preset >= OIDN + 0.5 dB, FLIP <= OIDN's, excess flicker <=
0.5x; and across the scenes of a run, SVGF's FLIP <= OIDN's on at least half (`summary_targets`).
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import sys
import time
from pathlib import Path

import numpy as np

from datasets_gen import dataset_dir, get, load_manifest
from denoiser import metrics
from denoiser.device import Device
from denoiser.io import read_canonical, tonemap
from denoiser.pipeline import Denoiser
from denoiser.settings import DenoiserSettings
from denoiser.stabilize import Stabilizer
from svgf.jobs.baselines import oidn_available, oidn_denoise
from svgf.jobs.compare import METRICS, finite_mean, to_json
from svgf.jobs.sequence import frame_path
from svgf.jobs.sheet import tile, write_sheet

FRESH_HISTORY = 4  # pixels with fewer frames of history than this count as "recently disoccluded"
SHEET_METHODS = ("noisy", "temporal only", "spatial only", "svgf", "oidn")


EXTRA: list[str] = []  # --extra FIELD=VALUE[,FIELD=VALUE]: more SVGF variants, e.g. clamp_k=2.5


def parse_extra(spec: str) -> dict:
    """``"clamp_k=2.5,atrous_iterations=5"`` -> changes to the default settings (typed like the field)."""
    d = DenoiserSettings()
    out = {}
    for part in spec.split(","):
        k, _, v = part.partition("=")
        k = k.strip().replace("-", "_")
        if not hasattr(d, k):
            raise ValueError(f"--extra {spec!r}: {k!r} is not a DenoiserSettings field")
        cur = getattr(d, k)
        out[k] = v.strip().lower() in ("1", "true", "on", "yes") if isinstance(cur, bool) else type(cur)(v)
    d.replace(**out)  # validates ranges
    return out


def methods(oidn: bool = True) -> list[tuple[str, DenoiserSettings | str]]:
    """(label, settings or "noisy"/"oidn"/"oidn-clean"/"quality"). Ablation labels follow the current
    defaults."""
    d = DenoiserSettings()
    out: list[tuple[str, DenoiserSettings | str]] = [
        ("noisy", "noisy"),
        ("temporal only", DenoiserSettings.temporal_only()),
        ("spatial only", DenoiserSettings.spatial_only()),
        ("svgf", d),
        ("svgf, outlier removal off" if d.outlier_removal else "svgf, outlier removal on",
         d.replace(outlier_removal=not d.outlier_removal)),
        ("svgf, history clamping off" if d.clamp_history else "svgf, history clamping on",
         d.replace(clamp_history=not d.clamp_history)),
        ("svgf, no demodulation" if d.demodulate else "svgf, demodulation on", d.replace(demodulate=not d.demodulate)),
        ("svgf, albedo accumulation off" if d.albedo_accumulate else "svgf, albedo accumulation on",
         d.replace(albedo_accumulate=not d.albedo_accumulate)),
        ("svgf, temporal gradient off" if d.antilag else "svgf, temporal gradient on",
         d.replace(antilag=not d.antilag)),
        ("svgf, relighting off" if d.antilag_relight else "svgf, relighting on",
         d.replace(antilag=True, antilag_relight=not d.antilag_relight)),
        # (the tracer's datasets carry re-shaded samples; on others the row equals svgf)
        ("svgf, re-shaded samples off" if d.antilag_reshade else "svgf, re-shaded samples on",
         d.replace(antilag_reshade=not d.antilag_reshade)),
    ]
    out.append(("svgf, energy correction off" if d.energy_block else "svgf, energy correction on",
                d.replace(energy_block=0 if d.energy_block else 8)))
    if d.antilag_relight and d.antilag_relight_adaptive:  # the gate's own row: the fixed strength before it
        out.append(("svgf, relighting without its gate (strength 0.5)",
                    d.replace(antilag_relight_adaptive=False, antilag_relight_strength=0.5)))
    if d.sigma_luminance != d.sigma_luminance_young:  # the luminance stop's split by history age: one sigma for all
        out.append((f"svgf, sigma_luminance {d.sigma_luminance_young:g} everywhere",
                    d.replace(sigma_luminance=d.sigma_luminance_young)))
    if d.clamp_history and d.clamp_history_sigma > 0:  # the clamp box's floor at the history's own sigma: without
        out.append(("svgf, clamp without the history's sigma", d.replace(clamp_history_sigma=0.0)))
        if d.clamp_k != 1.5:  # and the box before it (clamp_k 1.5 alone)
            out.append(("svgf, the former clamp (k 1.5, no history sigma)",
                        d.replace(clamp_k=1.5, clamp_history_sigma=0.0)))
    other_iter = 4 if d.atrous_iterations != 4 else 5
    out.append((f"svgf, {other_iter} iterations", d.replace(atrous_iterations=other_iter)))
    for tap in (-1, 0, 1):
        if tap != d.feedback_tap:
            out.append((f"svgf, feedback tap {tap}", d.replace(feedback_tap=tap)))
    for spec in EXTRA:
        out.append((f"svgf, {spec}", d.replace(**parse_extra(spec))))
    if oidn:  # the quality preset stabilises OIDN's own frames (computed once, just before it)
        out += [("oidn", "oidn"), ("oidn, clean aux", "oidn-clean"), ("quality preset", "quality")]
    return out


def _tm_sqerr(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-pixel squared error of the tonemapped images (the error PSNR averages)."""
    return np.mean((tonemap(a) - tonemap(b)) ** 2, axis=-1)


def _psnr_of(mse: float) -> float | None:
    if mse is None or not np.isfinite(mse):
        return None
    return float("inf") if mse == 0 else float(-10.0 * np.log10(mse))


# --- pixel classes: where each method loses (analysis["psnr_by_class"]) -----------------------------------------
#
# Every scored frame's pixels are sorted into five classes (and a sixth, `moving`, the rest), each scored with the
# pooled tonemapped squared error of `_tm_sqerr` (as psnr_by_region / psnr_by_object are). Classes may overlap (a
# metal pixel on a silhouette is both metal and edges; a miss beside a hit is both misses and edges), except
# `static` and `moving`, which split what is left:
#
# * metal: hit pixels of a conductor (mirror, polished or rough metal). Tracer scenes: the object id (the
#   reference's G-buffer, the pixel centre's ray) names an object whose `tracer.scenes` material kind is "metal"
#   (glossy dielectrics are not metal). Blender datasets: Blender's own multilayer file of the reference (256 spp,
#   so the pass is averaged over the pixel) has a diffuse colour (DiffCol) of at most METAL_MAX_DIFFUSE in
#   luminance: a metallic Principled BSDF has no diffuse lobe. Blender 3.4 writes GlossCol 1.0 on every surface,
#   so it cannot tell metal from dielectric; the canonical albedo is "Denoising Albedo", which follows mirror
#   bounces. Emitting pixels are left out (a black emitter has no DiffCol either); so would be a black diffuse
#   surface, which blender-small does not have. Without Blender's files the class is unavailable (share None).
# * edges: pixels within 1 px (their 3x3 neighbourhood) of a depth or normal discontinuity of the reference's
#   G-buffer, or of a hit/miss boundary.
# * misses: the noisy frame's G-buffer miss mask (the sky).
# * changed_lighting: hit pixels on a surface that stayed still (see `still_mask`) over the last LIGHT_CHANGE_FRAMES
#   frames whose reference luminance, averaged over the still pixels of a (2 LIGHT_CHANGE_RADIUS + 1)^2 window,
#   changed against one of those frames' references by more than LIGHT_CHANGE_REL of the larger of the two
#   (floored at LIGHT_CHANGE_FLOOR): the light moved or changed within the span a history covers.
# * static: hit pixels on a surface still over those frames that are none of the above: a valid, unchanging
#   history.
# * moving: hit pixels that are not still (the camera or the object moved, or another surface is there) and
#   neither metal nor edges: under a camera pan most of the image, which changed_lighting and static then leave out.

EDGE_DEPTH_REL = 0.1
"""Neighbouring depths differing by more than this fraction of the nearer one are a discontinuity. A plane seen at
10 degrees' grazing angle changes ~3% per pixel at 160x96 (60 degrees' field of view), so planes do not fire."""
EDGE_NORMAL_DEG = 25.0
"""Neighbouring normals more than this many degrees apart are a crease. A sphere 10 px across turns ~6 degrees per
pixel away from its silhouette; its silhouette is a depth step as well."""
STILL_MOTION_PX = 0.05
"""A pixel whose motion vector is at most this long (pixels) did not move."""
SAME_SURFACE_DEPTH_REL = 0.01
"""...and it shows the same surface as last frame if its object id is the same and its depth changed by at most
this fraction."""
LIGHT_CHANGE_REL = 0.1
"""A still pixel's lighting changed if its local mean reference luminance changed by more than this fraction. The
references' own noise is below it: on bench-quick's cornell-moving (256 spp) 90% of still pixels change by less
than 6% between frames once averaged over 3x3; light-sweep's moving point light changes half its pixels by more."""
LIGHT_CHANGE_FLOOR = 0.02
"""Linear luminance below which a change is measured against this instead (dark pixels: noise, not light)."""
LIGHT_CHANGE_RADIUS = 1
"""The reference luminance is averaged over the still pixels of a (2r+1)^2 window first (its noise over ~3x)."""
LIGHT_CHANGE_FRAMES = 4
"""Lighting is compared with the references of this many previous frames, not only the last one: a history
blended with alpha 0.2 is mostly its last ~5 frames, so a light that changes a pixel by 4% a frame leaves it
~15% behind. Against the previous frame alone, 71-85% of fence's and 86-94% of light-sweep's "static" pixels
(bench-quick, blender-small) changed by more than LIGHT_CHANGE_REL over 4 frames."""
METAL_MAX_DIFFUSE = 0.05
"""Blender: a pixel is metal if its averaged DiffCol luminance is at most this (0 on a metal; a pixel that is 10%
a diffuse surface of albedo 0.5 reaches it)."""
CLASSES = ("metal", "edges", "misses", "changed_lighting", "static", "moving")
_LUMA = np.array([0.2126, 0.7152, 0.0722], np.float32)


def luminance(rgb: np.ndarray) -> np.ndarray:
    return np.asarray(rgb, np.float32) @ _LUMA


def _neighbours(a: np.ndarray, dy: int, dx: int) -> np.ndarray:
    """`a` shifted so that out[y, x] = a[y + dy, x + dx]; outside the image, the pixel itself (no discontinuity)."""
    h, w = a.shape[:2]
    out = a.copy()
    ys, yd = (slice(dy, h), slice(0, h - dy)) if dy >= 0 else (slice(0, h + dy), slice(-dy, h))
    xs, xd = (slice(dx, w), slice(0, w - dx)) if dx >= 0 else (slice(0, w + dx), slice(-dx, w))
    out[yd, xd] = a[ys, xs]
    return out


def edge_mask(depth: np.ndarray, normal: np.ndarray, depth_rel: float = EDGE_DEPTH_REL,
              normal_deg: float = EDGE_NORMAL_DEG, miss: np.ndarray | None = None) -> np.ndarray:
    """(H,W) bool: pixels with a neighbour in their 3x3 window across a depth step (relative to the nearer
    depth), a crease (normals more than `normal_deg` apart; normals are normalised first, so averaged reference
    normals work) or a hit/miss boundary. `miss` defaults to depth >= 1e9 or not finite."""
    depth = np.asarray(depth, np.float32)
    if depth.ndim != 2 or normal.shape != (*depth.shape, 3):
        raise ValueError(f"edge_mask: expected depth (H,W) and normal (H,W,3), got {depth.shape} and {normal.shape}")
    miss = ~(np.isfinite(depth) & (depth < 1e9)) if miss is None else miss
    z = np.where(miss, np.float32(1.0), depth)
    n = np.asarray(normal, np.float32)
    n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), np.float32(1e-12))
    cos_min = np.float32(np.cos(np.radians(normal_deg)))
    out = np.zeros(depth.shape, bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy == dx == 0:
                continue
            zq, mq, nq = _neighbours(z, dy, dx), _neighbours(miss, dy, dx), _neighbours(n, dy, dx)
            both = ~miss & ~mq
            step = np.abs(z - zq) > depth_rel * np.minimum(z, zq)
            crease = np.sum(n * nq, axis=-1) < cos_min
            out |= (miss != mq) | (both & (step | crease))
    return out


def same_surface_mask(depth: np.ndarray, prev_depth: np.ndarray, ids: np.ndarray | None = None,
                      prev_ids: np.ndarray | None = None, depth_rel: float = SAME_SURFACE_DEPTH_REL) -> np.ndarray:
    """(H,W) bool: a hit in both frames at this pixel, the same object id (when both frames have ids) and a depth
    within `depth_rel` of last frame's."""
    hit = np.isfinite(depth) & (depth < 1e9) & np.isfinite(prev_depth) & (prev_depth < 1e9)
    zc, zp = np.where(hit, depth, 1.0), np.where(hit, prev_depth, 1.0)
    out = hit & (np.abs(zc - zp) <= depth_rel * np.minimum(zc, zp))
    if ids is not None and prev_ids is not None:
        out &= ids == prev_ids
    return out


def still_mask(motion: np.ndarray | None, same_surface: np.ndarray, max_px: float = STILL_MOTION_PX) -> np.ndarray:
    """(H,W) bool: the surface did not move (motion at most `max_px` long; None is no motion) and is the one that
    was there last frame."""
    if motion is None:
        return same_surface.copy()
    return same_surface & (np.hypot(motion[..., 0], motion[..., 1]) <= max_px)


def _window_mean(a: np.ndarray, weight: np.ndarray, r: int) -> np.ndarray:
    """Mean of `a` over the pixels with `weight` in each (2r+1)^2 window (0 where the window has none)."""
    if r == 0:
        return np.where(weight, a, 0.0).astype(np.float32)
    pa, pw = np.pad(np.where(weight, a, 0.0), r), np.pad(weight.astype(np.float32), r)
    h, w = a.shape
    s, c = np.zeros((h, w), np.float64), np.zeros((h, w), np.float64)
    for dy in range(2 * r + 1):
        for dx in range(2 * r + 1):
            s += pa[dy:dy + h, dx:dx + w]
            c += pw[dy:dy + h, dx:dx + w]
    return np.where(c > 0, s / np.maximum(c, 1), 0.0).astype(np.float32)


def changed_lighting_mask(ref: np.ndarray, prev_ref: np.ndarray, still: np.ndarray, rel: float = LIGHT_CHANGE_REL,
                          floor: float = LIGHT_CHANGE_FLOOR, radius: int = LIGHT_CHANGE_RADIUS) -> np.ndarray:
    """(H,W) bool: `still` pixels whose reference luminance (averaged over the still pixels of their window, in
    both frames) changed by more than `rel` of max(current, previous, `floor`)."""
    a = _window_mean(luminance(ref), still, radius)
    b = _window_mean(luminance(prev_ref), still, radius)
    return still & (np.abs(a - b) > rel * np.maximum(np.maximum(a, b), floor))


def metal_mask_from_ids(ids: np.ndarray | None, metal_ids) -> np.ndarray | None:
    """(H,W) bool: pixels whose object id is one of `metal_ids`; None without ids."""
    if ids is None:
        return None
    return np.isin(ids, np.fromiter(metal_ids, np.uint32)) if metal_ids else np.zeros(ids.shape, bool)


def metal_mask_from_diffuse(diffuse_color: np.ndarray, hit: np.ndarray, emission: np.ndarray | None = None,
                            max_diffuse: float = METAL_MAX_DIFFUSE) -> np.ndarray:
    """(H,W) bool: hit pixels whose diffuse colour (Blender's DiffCol) has a luminance of at most `max_diffuse`
    and that do not emit."""
    out = hit & (luminance(diffuse_color) <= max_diffuse)
    if emission is not None:
        out &= ~(np.asarray(emission).max(axis=-1) > 0)
    return out


def pixel_classes(misses: np.ndarray, edges: np.ndarray, still: np.ndarray, changed: np.ndarray,
                  metal: np.ndarray | None) -> dict[str, np.ndarray | None]:
    """The class masks (`metal` None when unknown). `static`: hit, still, and none of the others; `moving`: hit,
    not still, neither metal nor edges."""
    hit = ~misses
    other = edges | (metal if metal is not None else False)
    return {"metal": None if metal is None else metal & hit, "edges": edges, "misses": misses,
            "changed_lighting": changed & hit & still, "static": hit & still & ~other & ~changed,
            "moving": hit & ~still & ~other}


def blender_diffuse_color(path: Path, shape: tuple[int, int]) -> np.ndarray | None:
    """Blender's DiffCol ("Diffuse Color" from 4.x) pass of a multilayer file as (H,W,3) float32; None if the
    file is absent or has no such pass. ValueError if its size is not `shape` (H,W)."""
    from denoiser.io.exr import read_exr

    if not path.is_file():
        return None
    ch = read_exr(path)
    for name in ("DiffCol", "Diffuse Color"):
        layers = sorted(k[:-len(f"{name}.R")] for k in ch if k.endswith(f"{name}.R"))
        if layers:
            p = layers[0] + name
            d = np.stack([ch[f"{p}.{c}"].astype(np.float32) for c in "RGB"], axis=-1)
            if d.shape[:2] != tuple(shape):
                raise ValueError(f"{path}: {p} is {d.shape[1]}x{d.shape[0]}, the dataset's frames are "
                                 f"{shape[1]}x{shape[0]} (W x H)")
            return d
    return None


CLASS_DEFINITIONS = {
    "edges": f"within 1 px (3x3) of a depth step > {EDGE_DEPTH_REL:g} relative, a crease > {EDGE_NORMAL_DEG:g} "
             "degrees or a hit/miss boundary of the reference's G-buffer",
    "misses": "the noisy frame's G-buffer miss mask",
    "changed_lighting": f"hit, still over the last {LIGHT_CHANGE_FRAMES} frames (motion <= {STILL_MOTION_PX:g} px, "
                        f"same object id, depth within {SAME_SURFACE_DEPTH_REL:g}), reference luminance "
                        f"({2 * LIGHT_CHANGE_RADIUS + 1}x{2 * LIGHT_CHANGE_RADIUS + 1} mean over still pixels) "
                        f"changed by > {LIGHT_CHANGE_REL:g} of max(now, then, {LIGHT_CHANGE_FLOOR:g}) against one "
                        "of those frames' references",
    "static": f"hit and still over the last {LIGHT_CHANGE_FRAMES} frames, none of metal, edges, changed_lighting",
    "moving": "hit, not still over those frames, neither metal nor edges (with static: the rest of the hits)",
}
"""What each class of analysis["psnr_by_class"] is, written into the JSON beside it (metal: per sequence)."""


def frame_classes(frame, ref_frame, past=(), metal_ids=None, diffuse=None) -> dict[str, np.ndarray | None]:
    """The class masks of one frame: `frame` the noisy input (its miss mask and motion), `ref_frame` the
    reference (its colour and G-buffer), `past` the previous frames newest first, each (reference colour,
    reference G-buffer, the noisy frame's motion), up to LIGHT_CHANGE_FRAMES of them (empty on the first frame:
    nothing is still). Metal from `metal_ids` (tracer objects) if given, else from `diffuse` (Blender's DiffCol),
    else None (unknown)."""
    g = ref_frame.gbuffer
    misses = frame.gbuffer.miss_mask()
    edges = edge_mask(g.depth, g.normal)
    past = list(past)[:LIGHT_CHANGE_FRAMES]
    still = np.zeros(misses.shape, bool) if not past else ~misses
    motion = frame.gbuffer.motion  # frame j+1's motion takes its pixels back to frame j
    for _, pg, pmotion in past:  # still since then: no motion in any frame between, the same surface as then
        still = still_mask(motion, still & same_surface_mask(g.depth, pg.depth, g.object_id, pg.object_id))
        motion = pmotion
    changed = np.zeros(misses.shape, bool)
    for pcolor, _, _ in past:
        changed |= changed_lighting_mask(ref_frame.color, pcolor, still)
    if metal_ids is not None:
        metal = metal_mask_from_ids(g.object_id, metal_ids)
    elif diffuse is not None:
        metal = metal_mask_from_diffuse(diffuse, ~misses, g.emission)
    else:
        metal = None
    return pixel_classes(misses, edges, still, changed, metal)


def _metal_source(manifest: dict, seq: dict, obj_names: dict) -> tuple[set[int] | None, str | None]:
    """Tracer datasets: (the object ids of metal materials, the definition); otherwise (None, None): Blender's
    DiffCol decides per frame (`_blender_diffuse`)."""
    if manifest.get("renderer", "tracer") != "tracer" or not obj_names:
        return None, None
    metal = {i: n for i, (n, kind) in obj_names.items() if kind == "metal"}
    return set(metal), ("object id (the reference's G-buffer) of a tracer material of kind 'metal': "
                        + (", ".join(metal.values()) or "none in this scene"))


def _blender_diffuse(ds_root: Path, seq: dict, f: int, shape: tuple[int, int]) -> np.ndarray | None:
    """DiffCol of frame `f` from the reference's Blender file, else the noisy one's (manifest layout keys
    ``blender_reference`` / ``blender_noisy``); None where neither is there."""
    for key in ("blender_reference", "blender_noisy"):
        if seq.get(key):
            d = blender_diffuse_color(ds_root / frame_path(seq[key], f), shape)
            if d is not None:
                return d
    return None


def score_sequence(ds_root: Path, manifest: dict, seq: dict, device, flip_every: int = 4, oidn: bool = True,
                   sheet: Path | None = None, echo=print) -> dict:
    """Run every method over one sequence of a built dataset; returns means, per-frame rows, analysis."""
    from tracer import scenes as scene_lib

    w, h = manifest["width"], manifest["height"]
    frames = [f for f in manifest["frames"]
              if (ds_root / frame_path(seq["noisy"], f)).exists()
              and (ds_root / frame_path(seq["reference"], f)).exists()]
    warmup = manifest.get("warmup", 4)
    if len(frames) <= warmup:
        raise ValueError(f"{seq['scene']}: only {len(frames)} frames rendered, need more than the {warmup} warm-up")
    scored = frames[warmup:]
    flip_frames = set(scored[::max(1, flip_every)]) | {scored[-1]}
    sheet_frames = {scored[0], scored[len(scored) // 2], scored[-1]}
    flip_frames |= sheet_frames
    ms = methods(oidn)
    dens = {name: Denoiser(w, h, s, device) for name, s in ms if isinstance(s, DenoiserSettings)}
    stabs = {name: Stabilizer(w, h, device=device) for name, s in ms if s == "quality"}
    rows: dict[str, list[dict]] = {name: [] for name, _ in ms}
    secs: dict[str, float] = {name: 0.0 for name, _ in ms}
    prev: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    sheet_rows = []
    try:
        obj_names = {i + 1: (o.name, o.material.kind) for i, o in enumerate(scene_lib.get(seq["scene"]).objects)}
    except KeyError:
        obj_names = {}
    region = {m: {"fresh": [], "history": []} for m, _ in ms}
    static_from = _static_from(seq["scene"])  # frames from here on repeat the last key: a still image
    ref_flicker = []  # mean |tm(r_t) - tm(r_t-1)| on still frames: the temporal error of a perfect output
    per_object: dict[str, dict[int, list[float]]] = {m: {} for m, _ in ms}
    fresh_share = []
    metal_ids, metal_def = _metal_source(manifest, seq, obj_names)
    by_class: dict[str, dict[str, list[tuple[float, int]]]] = {m: {c: [] for c in CLASSES} for m, _ in ms}
    class_pixels = {c: 0 for c in CLASSES}
    metal_frames = 0
    past_refs: list = []  # (reference colour, reference G-buffer, motion) of the previous frames, newest first
    floor_rows: list[float] = []  # the reference's own flicker, every scored frame (with OIDN: reference_floor)
    floor_prev = None
    t_seq = time.perf_counter()
    for k, f in enumerate(frames):
        frame = read_canonical(ds_root / frame_path(seq["noisy"], f), index=f)
        ref_frame = read_canonical(ds_root / frame_path(seq["reference"], f), index=f)
        ref = ref_frame.color
        if oidn and k >= warmup - 1:  # OIDN on the reference: about a noise-free output, for the reference's flicker
            floor_out, ref_tm = tonemap(oidn_denoise(ref_frame, quality="high")), tonemap(ref)
            if k >= warmup and floor_prev is not None:
                floor_rows.append(metrics.temporal_error(floor_out, floor_prev[0], ref_tm, floor_prev[1]))
            floor_prev = (floor_out, ref_tm)
        outs: dict[str, np.ndarray] = {}
        for name, s in ms:
            t0 = time.perf_counter()
            if s == "noisy":
                outs[name] = frame.color
            elif s == "oidn":  # OIDN's default model, for auxiliaries that may be noisy: its best here
                outs[name] = oidn_denoise(frame, quality="high")
            elif s == "oidn-clean":  # cleanAux: what this scoreboard used before (0.0-1.9 dB lower)
                outs[name] = oidn_denoise(frame, quality="high", aux="clean")
            elif s == "quality":
                outs[name] = stabs[name].step(frame, outs["oidn"])
            else:  # samples for another block than a variant's antilag_block: that variant goes without
                fits = frame.reshade is None or frame.reshade.block == s.antilag_block
                outs[name] = dens[name].denoise(frame if fits else dataclasses.replace(frame, reshade=None))
            if k >= warmup:
                secs[name] += time.perf_counter() - t0
        hist = dens["svgf"].history_length()
        if k >= warmup:
            want_flip = f in flip_frames
            flip_maps = {}
            for name, _ in ms:
                m = metrics.frame_metrics(outs[name], ref, prev.get(name), heatmap=want_flip and name == "svgf") \
                    if want_flip else _metrics_no_flip(outs[name], ref, prev.get(name))
                if "flip_map" in m:
                    flip_maps[name] = m.pop("flip_map")
                rows[name].append({"frame": f, **m})
            hit = ~frame.gbuffer.miss_mask()
            fresh = hit & (hist < FRESH_HISTORY)
            fresh_share.append(float(fresh.sum() / max(1, hit.sum())))
            ids = frame.gbuffer.object_id
            cls = frame_classes(frame, ref_frame, past_refs, metal_ids,
                                _blender_diffuse(ds_root, seq, f, (h, w)) if metal_ids is None else None)
            cls = {c: mask for c, mask in cls.items() if mask is not None}
            metal_frames += "metal" in cls
            for c, mask in cls.items():
                class_pixels[c] += int(mask.sum())
            for name in outs:
                err = _tm_sqerr(outs[name], ref)
                for c, mask in cls.items():
                    by_class[name][c].append((float(err[mask].sum()), int(mask.sum())))
                for key, mask in (("fresh", fresh), ("history", hit & ~fresh)):
                    region[name][key].append((float(err[mask].sum()), int(mask.sum())))
                if ids is not None:
                    for oid in np.unique(ids[hit]):
                        msk = ids == oid
                        per_object[name].setdefault(int(oid), []).append((float(err[msk].sum()), int(msk.sum())))
            if sheet is not None and f in sheet_frames:
                cols = [tile(outs[n]) for n in SHEET_METHODS if n in outs] + [tile(ref)]
                if "svgf" in flip_maps:
                    cols.append(tile(flip_maps["svgf"], ldr=True))
                r = rows["svgf"][-1]
                sheet_rows.append((f"{seq['scene']} frame {f}: SVGF PSNR {r['psnr']:.2f} dB, FLIP {r['flip']:.4f}",
                                   cols))
        if k >= warmup and static_from is not None and f > static_from and "noisy" in prev:
            ref_flicker.append(float(np.mean(np.abs(tonemap(ref) - tonemap(prev["noisy"][1])))))
        for name in outs:
            prev[name] = (outs[name], ref)
        past_refs = [(ref, ref_frame.gbuffer, frame.gbuffer.motion), *past_refs][:LIGHT_CHANGE_FRAMES]
        echo(f"  {seq['scene']} frame {f} ({k + 1}/{len(frames)}){' [warm-up]' if k < warmup else ''}: "
             f"{time.perf_counter() - t_seq:.0f} s")
    if sheet is not None and sheet_rows:
        write_sheet(sheet, sheet_rows, [n for n in SHEET_METHODS if n in rows] + ["reference", "SVGF FLIP"])
    n_scored = len(scored)
    mean = {name: {**{mt: finite_mean([r[mt] for r in rs]) for mt in METRICS},
                   "ms_per_frame": None if name == "noisy" else secs[name] / n_scored * 1000}
            for name, rs in rows.items()}

    def pooled(pairs):
        s, n = sum(p[0] for p in pairs), sum(p[1] for p in pairs)
        return _psnr_of(s / n) if n else None

    still = [f for f in scored if static_from is not None and f > static_from]
    analysis = {"fresh_pixel_share": float(np.mean(fresh_share)) if fresh_share else None,
                "still_frames": still,
                "reference_flicker_still": float(np.mean(ref_flicker)) if ref_flicker else None,
                "temporal_still": {n: finite_mean([r["temporal"] for r in rs if r["frame"] in still])
                                   for n, rs in rows.items()} if still else {},
                "temporal_moving": {n: finite_mean([r["temporal"] for r in rs if r["frame"] not in still])
                                    for n, rs in rows.items()},
                "psnr_by_region": {m: {k: pooled(v) for k, v in reg.items()} for m, reg in region.items()
                                   if reg["history"]},
                "psnr_by_object": {}}
    analysis.update(reference_floor(mean, floor_rows))
    if rows.get("oidn"):
        sv, oi = rows["svgf"], rows["oidn"]
        analysis["frames_oidn_better_psnr"] = [a["frame"] for a, b in zip(sv, oi, strict=True) if b["psnr"] > a["psnr"]]
        analysis["frames_oidn_better_flip"] = [a["frame"] for a, b in zip(sv, oi, strict=True)
                                               if a["flip"] is not None and b["flip"] < a["flip"]]
    if metal_def is None and not metal_frames:
        metal_def = ("unavailable: not a tracer scene, and no Blender multilayer file with DiffCol (manifest keys "
                     "blender_reference / blender_noisy)")
    analysis["class_definitions"] = {**CLASS_DEFINITIONS, "metal": metal_def or (
        f"Blender DiffCol luminance <= {METAL_MAX_DIFFUSE} (the reference's multilayer file, else the noisy one's), "
        f"not emitting; available on {metal_frames}/{n_scored} scored frames")}
    analysis["psnr_by_class"] = {
        c: {"pixel_share": None if c == "metal" and not metal_frames else class_pixels[c] / (n_scored * w * h),
            **{m: pooled(by_class[m][c]) for m in by_class}}
        for c in CLASSES}
    for oid in sorted(per_object["svgf"]):
        name, kind = obj_names.get(oid, (f"id {oid}", "?"))
        analysis["psnr_by_object"][name] = {
            "material": kind, **{m: pooled(per_object[m][oid]) for m in per_object},
            "pixel_share": sum(p[1] for p in per_object["svgf"][oid]) / (n_scored * w * h)}
    return {"scene": seq["scene"], "reference_spp": seq["reference_spp"], "frames": frames, "scored": scored,
            "flip_frames": sorted(flip_frames), "mean": mean, "per_frame": rows, "analysis": analysis,
            "mean_motion_px": seq.get("mean_motion_px"), "sheet": str(sheet) if sheet and sheet_rows else None}


def _static_from(scene: str) -> int | None:
    """The last animation key of a built-in scene (camera and objects): later frames are the same image."""
    from tracer import scenes as scene_lib

    try:
        sc = scene_lib.get(scene)
    except KeyError:
        return None
    keys = list(sc.camera) + [k for o in sc.objects for k in (o.keys or {})]
    return max(keys) if keys else None


def _metrics_no_flip(test, ref, prev) -> dict:
    tt, tr = tonemap(test), tonemap(ref)
    temporal = None
    if prev is not None:
        temporal = metrics.temporal_error(tt, tonemap(prev[0]), tr, tonemap(prev[1]))
    return {"psnr": metrics.psnr(tt, tr), "ssim": metrics.ssim(tt, tr), "flip": None,
            "relmse": metrics.relmse(test, ref), "temporal": temporal, "brightness": metrics.brightness(test, ref)}


def _f(v, nd=2):
    if v is None:
        return "-"
    return "inf" if np.isinf(v) else f"{v:.{nd}f}"


def reference_floor(mean: dict, floor_rows: list[float]) -> dict:
    """The reference's own flicker and each method's flicker above it.

    A reference rendered with finite samples has noise of its own, which changes every frame: a perfect
    output would still score ``mean |(o_t - o_t-1) - (r_t - r_t-1)| > 0`` against it. `floor_rows` is that
    floor per scored frame, estimated by denoising the reference itself (OIDN). OIDN keeps a little of the
    reference's noise, so the estimate is somewhat low and the excesses somewhat high (a conservative judge).
    ``excess_temporal`` is a method's temporal error minus it (0 when below it), and ``excess_temporal_vs_oidn``
    that excess over OIDN's (the issue's flicker targets; None where OIDN's is 0). Empty without a floor (OIDN
    not run)."""
    if not floor_rows:
        return {}
    floor = float(np.mean(floor_rows))
    excess = {n: (max(m["temporal"] - floor, 0.0) if m.get("temporal") is not None else None)
              for n, m in mean.items()}
    base = excess.get("oidn")
    return {"reference_flicker": floor, "excess_temporal": excess,
            "excess_temporal_vs_oidn": {n: (e / base if e is not None and base else None)
                                        for n, e in excess.items()}}


# The quality issue's targets per scene (realtime = "svgf", the defaults; quality = "quality preset")
REALTIME_MAX_BEHIND_DB = 1.0
REALTIME_MAX_EXCESS_FLICKER = 0.6
QUALITY_MIN_AHEAD_DB = 0.5
QUALITY_MAX_EXCESS_FLICKER = 0.5
MAX_BRIGHTNESS_ERROR = 0.01
_TOL = 1e-9  # a figure exactly at a threshold meets it (0.99 brightness, -1.00 dB)


def _yes(ok: bool) -> str:
    return "yes" if ok else "NO"


def targets(res: dict) -> list[str]:
    """The quality issue's per-scene targets, each "…: yes" or "…: NO" with the figures: SVGF (realtime) beats
    temporal-only and spatial-only on PSNR and FLIP, is within 1 dB of OIDN, has a mean brightness within 1% of
    the reference and at most 0.6x OIDN's excess flicker (above the reference's own); the quality preset is at
    least 0.5 dB above OIDN with a FLIP at or below OIDN's and at most 0.5x its excess flicker. The flicker
    lines need the reference's floor (`reference_floor`), else they compare the raw temporal errors."""
    m = res["mean"]
    s = m.get("svgf")
    out = []
    for base in ("temporal only", "spatial only"):
        if base not in m or "svgf" not in m:
            continue
        ok = s["psnr"] > m[base]["psnr"] and s["flip"] < m[base]["flip"]
        out.append(f"SVGF beats {base} on PSNR and FLIP: {_yes(ok)} "
                   f"({_f(s['psnr'])} vs {_f(m[base]['psnr'])} dB, {_f(s['flip'], 4)} vs {_f(m[base]['flip'], 4)})")
    if s and s.get("brightness") is not None:
        b = s["brightness"]
        out.append(f"SVGF mean brightness within {100 * MAX_BRIGHTNESS_ERROR:g}% of the reference: "
                   f"{_yes(abs(b - 1) <= MAX_BRIGHTNESS_ERROR + _TOL)} ({b:.3f})")
    o = m.get("oidn")
    if not s or not o:
        return out
    d = s["psnr"] - o["psnr"]
    out.append(f"SVGF within {REALTIME_MAX_BEHIND_DB:g} dB of OIDN: {_yes(d >= -REALTIME_MAX_BEHIND_DB - _TOL)} "
               f"({d:+.2f} dB: {_f(s['psnr'])} vs {_f(o['psnr'])})")
    a = res.get("analysis", {})
    ratios, floor = a.get("excess_temporal_vs_oidn"), a.get("reference_flicker")

    def flicker(name: str, label: str, limit: float) -> str | None:
        t, to = m[name].get("temporal"), o.get("temporal")
        if t is None or not to:
            return None
        if ratios and ratios.get(name) is not None:
            r = ratios[name]
            return (f"{label} excess flicker <= {limit:g}x OIDN's: {_yes(r <= limit + _TOL)} ({r:.2f}x: temporal error "
                    f"{_f(t, 4)} vs {_f(to, 4)}, the reference's own {_f(floor, 4)})")
        if floor is not None:  # OIDN's own flicker is at the floor: no ratio to judge by
            return (f"{label} excess flicker <= {limit:g}x OIDN's: NO (OIDN's temporal error {_f(to, 4)} is at the "
                    f"reference's own {_f(floor, 4)}; {label}'s {_f(t, 4)})")
        r = t / to
        return f"{label} temporal error <= {limit:g}x OIDN's (no floor known): {_yes(r <= limit + _TOL)} ({r:.2f}x)"

    out.append(flicker("svgf", "SVGF", REALTIME_MAX_EXCESS_FLICKER))
    qp = m.get("quality preset")
    if qp:
        d = qp["psnr"] - o["psnr"]
        out.append(f"quality preset >= OIDN + {QUALITY_MIN_AHEAD_DB:g} dB: {_yes(d >= QUALITY_MIN_AHEAD_DB - _TOL)} "
                   f"({d:+.2f} dB)")
        if qp.get("flip") is not None and o.get("flip") is not None:
            out.append(f"quality preset FLIP <= OIDN's: {_yes(qp['flip'] <= o['flip'])} "
                       f"({_f(qp['flip'], 4)} vs {_f(o['flip'], 4)})")
        out.append(flicker("quality preset", "quality preset", QUALITY_MAX_EXCESS_FLICKER))
    return [t for t in out if t is not None]


def summary_targets(seqs: list[dict]) -> list[str]:
    """The across-scenes target: SVGF's FLIP at or below OIDN's on at least half the scenes."""
    pairs = [(s["scene"], s["mean"]["svgf"]["flip"], s["mean"]["oidn"]["flip"]) for s in seqs
             if "svgf" in s["mean"] and "oidn" in s["mean"]
             and s["mean"]["svgf"].get("flip") is not None and s["mean"]["oidn"].get("flip") is not None]
    if not pairs:
        return []
    won = [sc for sc, a, b in pairs if a <= b]
    return [f"SVGF FLIP <= OIDN's on at least half the scenes: {_yes(2 * len(won) >= len(pairs))} "
            f"({len(won)}/{len(pairs)}{': ' + ', '.join(won) if won else ''})"]


def markdown(result: dict) -> str:
    seqs = result["sequences"]
    names = list(seqs[0]["mean"]) if seqs else []
    lines = [f"Dataset `{result['dataset']}` ({result['width']}x{result['height']}, 1 spp; means over frames after "
             f"{result['warmup']} warm-up frames; FLIP on every {result['flip_every']}th scored frame and the last). "
             f"PSNR dB (tonemapped) / FLIP (HDR) / temporal error (tonemapped).", ""]
    head = "| method | " + " | ".join(f"{s['scene']} ({s['reference_spp']} spp ref) PSNR | FLIP | temporal"
                                      for s in seqs) + " |"
    lines += [head, "|---" * (1 + 3 * len(seqs)) + "|"]
    for n in names:
        cells = []
        for s in seqs:
            m = s["mean"][n]
            cells += [_f(m["psnr"]), _f(m["flip"], 4), _f(m["temporal"], 4)]
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    floors = [(s["scene"], s["analysis"].get("reference_flicker")) for s in seqs]
    if any(f is not None for _, f in floors):
        lines += ["", "The references' own flicker (OIDN on the reference, the temporal error a noise-free output "
                      "would score): " + ", ".join(f"{sc} {_f(f, 4)}" for sc, f in floors) + "."]
    lines += [f"- {t}" for t in summary_targets(seqs)]
    for s in seqs:
        lines += ["", f"### {s['scene']}: {len(s['scored'])} scored frames ({s['scored'][0]}-{s['scored'][-1]}), "
                      f"reference {s['reference_spp']} spp, mean motion {_f(s['mean_motion_px'])} px/frame", "",
                  "| method | PSNR dB | SSIM | FLIP | relMSE | temporal err | brightness | ms/frame |",
                  "|---|---|---|---|---|---|---|---|"]
        for n, m in s["mean"].items():
            lines.append(f"| {n} | {_f(m['psnr'])} | {_f(m['ssim'], 4)} | {_f(m['flip'], 4)} | {_f(m['relmse'], 4)} "
                         f"| {_f(m['temporal'], 4)} | {_f(m.get('brightness'), 3)} | {_f(m['ms_per_frame'], 1)} |")
        lines.append("")
        lines += [f"- {t}" for t in targets(s)]
        a = s["analysis"]
        if a.get("still_frames"):
            ts, tm_ = a["temporal_still"], a["temporal_moving"]
            still = f"{a['still_frames'][0]}-{a['still_frames'][-1]}"
            lines.append(f"- temporal error, moving frames / still frames {still} (the animation has ended): "
                         + "; ".join(
                             f"{n} {_f(tm_[n], 4)} / {_f(ts[n], 4)}" for n in ("noisy", "svgf", "oidn") if n in ts)
                         + f". A perfect output would score {_f(a['reference_flicker_still'], 4)} on the still frames: "
                           "the reference's own frame-to-frame noise")
        if "frames_oidn_better_psnr" in a:
            lines.append(f"- frames where OIDN beats SVGF: PSNR {len(a['frames_oidn_better_psnr'])}/{len(s['scored'])} "
                         f"{a['frames_oidn_better_psnr']}, FLIP {len(a['frames_oidn_better_flip'])}/"
                         f"{len(s['flip_frames'])} {a['frames_oidn_better_flip']}")
            reg = a["psnr_by_region"]
            lines.append(f"- pixels with < {FRESH_HISTORY} frames of SVGF history (disoccluded): "
                         f"{100 * a['fresh_pixel_share']:.1f}% of hits; PSNR there SVGF {_f(reg['svgf']['fresh'])} "
                         f"vs OIDN {_f(reg['oidn']['fresh'])} dB; elsewhere {_f(reg['svgf']['history'])} vs "
                         f"{_f(reg['oidn']['history'])} dB")
            cols = [c for c in ("noisy", "temporal only", "spatial only", "svgf", "svgf, history clamping on",
                                "svgf, history clamping off", "svgf, 4 iterations", "svgf, 5 iterations", "oidn")
                    if c in s["mean"]]
            lines += ["", "PSNR dB by object (hit pixels of that object id, pooled over the scored frames):", "",
                      "| object (material, share) | " + " | ".join(cols) + " |", "|---" * (1 + len(cols)) + "|"]
            for k, v in a["psnr_by_object"].items():
                lines.append(f"| {k} ({v['material']}, {100 * v['pixel_share']:.0f}%) | "
                             + " | ".join(_f(v.get(c)) for c in cols) + " |")
            lines.append("")
            worse = [(k, v) for k, v in a["psnr_by_object"].items()
                     if v["svgf"] is not None and v["oidn"] is not None and v["oidn"] > v["svgf"]]
            if worse:
                lines.append("- objects where OIDN beats SVGF (PSNR dB, SVGF vs OIDN, share of the image): "
                             + "; ".join(
                    f"{k} ({v['material']}) {_f(v['svgf'])} vs {_f(v['oidn'])}, {100 * v['pixel_share']:.0f}%"
                    for k, v in worse))
        lines += class_table(s)
    return "\n".join(lines)


def class_table(seq_result: dict) -> list[str]:
    """Markdown lines: PSNR by pixel class for SVGF, OIDN and the quality preset (those scored), SVGF - OIDN, and
    the class where SVGF is furthest behind OIDN. Empty for a result without psnr_by_class (older JSON)."""
    pc = seq_result["analysis"].get("psnr_by_class")
    if not pc:
        return []
    cols = [c for c in ("svgf", "oidn", "quality preset") if c in seq_result["mean"]]
    diff = "svgf" in cols and "oidn" in cols
    lines = ["", "PSNR dB by pixel class (pooled over the scored frames; classes overlap except static and moving; "
                 "definitions: benchmarks/quality.py and the JSON's analysis.class_definitions):", "",
             "| class (share of pixels) | " + " | ".join(cols) + (" | SVGF - OIDN |" if diff else " |"),
             "|---" * (1 + len(cols) + diff) + "|"]
    gaps = {}
    for c, v in pc.items():
        share = "n/a" if v["pixel_share"] is None else f"{100 * v['pixel_share']:.1f}%"
        cells = [_f(v.get(m)) for m in cols]
        if diff:
            a, b = v.get("svgf"), v.get("oidn")
            ok = a is not None and b is not None and np.isfinite(a) and np.isfinite(b)
            if ok:
                gaps[c] = a - b
            cells.append(f"{a - b:+.2f}" if ok else "-")
        lines.append(f"| {c} ({share}) | " + " | ".join(cells) + " |")
    if gaps:
        worst = min(gaps, key=gaps.get)
        lines += ["", f"- SVGF's largest deficit against OIDN by class: {worst} ({gaps[worst]:+.2f} dB)"
                  if gaps[worst] < 0 else "- SVGF is at or above OIDN in every class"]
    return lines


def _git_describe() -> str | None:
    """The commit the numbers were measured at (``+dirty`` with uncommitted changes), if in a git checkout."""
    import subprocess

    here = Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=here, capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return head + ("+dirty" if dirty else "")


def run(dataset: str = "bench-small", root=None, out="benchmarks/results", scenes=None, device=None,
        flip_every: int = 4, oidn: bool | None = None, sheets: bool = True, echo=print) -> dict:
    ds = get(dataset)
    ds_root = dataset_dir(dataset, root)
    manifest = load_manifest(dataset, root)
    if manifest is None:
        raise FileNotFoundError(f"{ds_root}/manifest.json: dataset not built (svgf datasets build {dataset})")
    use_oidn = oidn_available() if oidn is None else oidn
    if not use_oidn:
        echo("OIDN column skipped (pyoidn not installed, or --no-oidn)")
    dev = device if isinstance(device, Device) else Device.select(device)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    result = {"benchmark": "quality", "dataset": dataset, "width": manifest["width"], "height": manifest["height"],
              "warmup": manifest.get("warmup", ds.warmup), "flip_every": flip_every, "device": dev.describe(),
              "host": platform.node(), "time": time.strftime("%Y-%m-%dT%H:%M:%S"), "git": _git_describe(),
              "settings_default": DenoiserSettings().to_dict(),
              "methods": {n: (s.to_dict() if isinstance(s, DenoiserSettings) else s) for n, s in methods(use_oidn)},
              "sequences": []}
    for seq in manifest["sequences"]:
        if scenes and seq["scene"] not in scenes:
            continue
        if not seq.get("frames_done"):
            echo(f"{seq['scene']}: not rendered yet, skipped")
            continue
        echo(f"{dataset}/{seq['scene']}: {seq['frames_done']}/{len(manifest['frames'])} frames")
        sheet = out / f"quality_{dataset}_{seq['scene']}.png" if sheets else None
        result["sequences"].append(score_sequence(ds_root, manifest, seq, dev, flip_every=flip_every,
                                                  oidn=use_oidn, sheet=sheet, echo=echo))
    if not result["sequences"]:
        raise ValueError(f"{dataset}: no rendered sequence to score")
    md = markdown(result)
    (out / f"quality_{dataset}.md").write_text(md + "\n")
    (out / f"quality_{dataset}.json").write_text(to_json(result) + "\n")
    write_plots(result, out, dataset, echo)
    return result


def write_plots(result: dict, out, dataset: str, echo=print) -> list[str]:
    """``quality_<dataset>_curves.png`` (per-frame PSNR, FLIP, temporal error) and ``_classes.png`` (PSNR by
    pixel class and object) beside the Markdown table; skipped, saying so, without matplotlib."""
    try:
        from svgf.jobs.plots import scoreboard_plots
    except ImportError as exc:  # pragma: no cover
        echo(f"plots skipped ({exc})")
        return []
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        echo("plots skipped (pip install matplotlib, or the [cli] extra)")
        return []
    return list(scoreboard_plots(result, out, f"quality_{dataset}"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", default="bench-small")
    ap.add_argument("--root", default=None, help="Datasets folder [SVGF_DATASETS or ./datasets].")
    ap.add_argument("--out", default="benchmarks/results")
    ap.add_argument("--scenes", default=None, help="Comma-separated subset of the dataset's scenes.")
    ap.add_argument("--device", default=None)
    ap.add_argument("--flip-every", type=int, default=4, help="FLIP on every Nth scored frame (and the last).")
    ap.add_argument("--extra", action="append", default=[], metavar="FIELD=VALUE[,..]",
                    help="Another SVGF variant to score (repeatable), e.g. --extra clamp_k=2.5")
    ap.add_argument("--no-oidn", action="store_true")
    ap.add_argument("--no-sheets", action="store_true")
    ap.add_argument("-q", "--quiet", action="store_true", help="Only the final tables.")
    ap.add_argument("--plots-from", default=None, metavar="JSON", help="Only redraw the plots of an earlier "
                    "run's quality_<dataset>.json into --out.")
    a = ap.parse_args(argv)
    if a.plots_from:
        import json

        res = json.loads(Path(a.plots_from).read_text())
        for p in write_plots(res, Path(a.out), res["dataset"]):
            print(f"wrote {p}")
        return 0
    log = (lambda s: None) if a.quiet else (lambda s: print(s, file=sys.stderr, flush=True))
    try:
        for spec in a.extra:
            parse_extra(spec)
        EXTRA[:] = a.extra
        res = run(a.dataset, a.root, a.out, a.scenes.split(",") if a.scenes else None, a.device, a.flip_every,
                  False if a.no_oidn else None, not a.no_sheets, echo=log)
    except (FileNotFoundError, ValueError, KeyError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(markdown(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
