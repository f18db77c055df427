"""Input checks that name the fix: settings of the renderer (mostly Blender's) that a file shows but
that do not stop it from being read, so they would otherwise fail silently.

* **all-zero Vector pass** (``motion_blur``): Cycles writes no motion vectors when motion blur is on,
  and the shot would be denoised as if nothing moved;
* **identical noise in consecutive frames** (``static_seed``): Blender's default seed is the same
  every frame, so temporal accumulation averages the same noise again. Detected by correlating the
  high-frequency residual of consecutive frames' colour (luminance minus its 3x3 mean, over pixels
  whose G-buffer is locally flat, so edges and texture do not count): independent noise correlates
  near 0, a repeated seed near 1;
* **all-zero IndexOB** (``no_pass_index``): without pass indices every object reads 0 and the
  object-id test is off;
* **several view layers** (``several_layers``): one is read, the others are named;
* **normal rebuilt** (``normal_rebuilt``, ``not_multilayer`` for a single-layer EXR): the file lacks
  the Normal pass, so normals come from position or depth (:mod:`denoiser.io.reconstruct`), and what
  that loses is named.

Each warning goes to the ``svgf.io`` logger once per sequence (the readers' `log_key`; once per process
for reads without one) and is kept: :func:`issued` returns those of a key. :func:`check_frame` runs the
one-frame checks on their own and returns what it found.
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from denoiser.io.layout import split_channel
from denoiser.io.reconstruct import LOST

log = logging.getLogger("svgf.io")

SEED_CORRELATION = 0.5
"""Residual correlation of two consecutive frames above which their noise is taken as the same
(independent 1-spp noise correlates near 0, a repeated seed at 0.9 and above)."""

SEED_MIN_PIXELS = 64
"""Fewest flat pixels (in both frames) the noise correlation is measured on; fewer: no verdict."""

SEED_MIN_NOISE = 4e-3
"""Smallest median absolute residual (of luminance tonemapped to [0, 1)) over the flat pixels taken as
noise: a converged or already denoised render has none to compare, and the sparse edges it has (hard
shadows, texture) do not move the median. Real 1-spp Cycles frames measure 0.007 (blender-small's dim
light-sweep) to 0.14; its 256-spp references 0.0009-0.0022, and at 2e-3 the references of pan-thin
(thin wires: an aliasing residual that repeats from frame to frame, correlation 0.50-0.55 with an
animated seed) were taken for repeated noise."""

SEED_WINDOW = 256
"""The noise check looks at the central window of at most this many pixels a side (65k pixels are
plenty for a correlation; a 4K frame costs no more than a small one)."""

SEED_PAIRS = 2
"""Consecutive pairs measured per sequence (the seed setting is the same for the whole shot)."""

FLAT_NORMAL = 0.98
"""Smallest dot product of a pixel's normal with each 3x3 neighbour's for it to count as flat."""

FLAT_DEPTH = 0.05
"""Largest relative depth change to a 3x3 neighbour for a pixel to count as flat."""

_MAX_KEYS = 256  # sequences remembered (oldest forgotten first)

MESSAGES = {
    "motion_blur": "the Vector pass is all zero: motion blur is on? Blender writes no motion vectors with it, "
                   "so the shot is denoised as if nothing moved. Fix: Render Properties > Motion Blur off "
                   "(a shot where nothing moves can ignore this)",
    "static_seed": "frames {a} and {b} have the same noise (correlation {corr:.2f}): the render used the same "
                   "seed every frame, so averaging frames cannot remove it. Fix: Render Properties > "
                   "Sampling > Advanced > Seed: enable Use Animated Seed (the clock icon)",
    "no_pass_index": "the {name} pass is all zero (no pass indices set), so the object-id test is off. Fix: "
                     "set Object Properties > Relations > Pass Index on each object (a different number each)",
    "normal_rebuilt": "no Normal pass: normals rebuilt from {source} ({lost}). Fix: enable View Layer "
                      "Properties > Passes > Data > Normal",
    "several_layers": "the file has view layers {layers}: reading {layer!r} only. Fix: --map layer=NAME for "
                      "another (svgf denoise reads every layer unless --layers names some)",
    "not_multilayer": "a single-layer EXR without the Normal pass: normals rebuilt from {source} ({lost}). "
                      "Fix: in Blender set Output Properties > Output > File Format to OpenEXR MultiLayer and "
                      "enable View Layer Properties > Passes > Data: Normal, Z, Vector and Denoising Data",
}


@dataclass(frozen=True)
class InputWarning:
    """One finding: `code` (a key of :data:`MESSAGES`), the file it was seen in, the text."""

    code: str
    source: str
    message: str

    def __str__(self) -> str:
        return f"{self.source}: {self.message}"


@dataclass
class _State:
    issued: list[InputWarning] = field(default_factory=list)
    residuals: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    pairs: int = 0


_states: OrderedDict[str, _State] = OrderedDict()
_lock = threading.Lock()
_DEFAULT_KEY = "\0process"


def _state(key: str | None) -> _State:
    k = _DEFAULT_KEY if key is None else key
    with _lock:
        st = _states.get(k)
        if st is None:
            st = _states[k] = _State()
            while len(_states) > _MAX_KEYS:
                _states.popitem(last=False)
        else:
            _states.move_to_end(k)
        return st


def issued(key: str | None) -> list[InputWarning]:
    """The warnings logged under `key` (one per code), in the order they were found."""
    with _lock:
        st = _states.get(_DEFAULT_KEY if key is None else key)
        return list(st.issued) if st else []


def _warn(st: _State, w: InputWarning) -> None:
    with _lock:
        if any(x.code == w.code for x in st.issued):
            return
        st.issued.append(w)
    log.warning("%s", w)


def check_frame(plan, arrays: Mapping[str, np.ndarray | None], source: str,
                single_layer: bool = False) -> list[InputWarning]:
    """The one-frame checks on a read plan (:class:`denoiser.io.layout.Plan`) and its field arrays
    (after :func:`denoiser.io.layout.extract`)."""
    out = []
    blender = plan.layout.startswith("blender")
    motion = arrays.get("motion")
    if blender and "motion" in plan.fields and motion is not None and not np.any(motion):
        out.append(InputWarning("motion_blur", source, MESSAGES["motion_blur"]))
    if "object_id" in plan.fields and arrays.get("object_id") is None:  # read, all zero, dropped
        ref = plan.fields["object_id"][0].name  # "<layer>.IndexOB.X", or "<file>:<channel>" (one file per AOV)
        name = split_channel(ref)[1] if ":" not in ref else ref
        name = name or ref
        out.append(InputWarning("no_pass_index", source, MESSAGES["no_pass_index"].format(name=name)))
    if plan.other_layers:
        layers = ", ".join(repr(x) for x in sorted((plan.layer, *plan.other_layers)))
        out.append(InputWarning("several_layers", source,
                                MESSAGES["several_layers"].format(layers=layers, layer=plan.layer)))
    src = plan.derived.get("normal")
    if src is not None:
        code = "not_multilayer" if single_layer else "normal_rebuilt"
        out.append(InputWarning(code, source, MESSAGES[code].format(source=src, lost=LOST[src])))
    return out


def _flat(normal: np.ndarray | None, depth: np.ndarray | None) -> np.ndarray:
    """Pixels whose normal and depth match all 8 neighbours (interior only; misses are not flat)."""
    if depth is None:
        raise ValueError("depth: needed to find flat pixels")
    h, w = depth.shape
    ok = np.zeros((h, w), bool)
    if h < 3 or w < 3:
        return ok
    d = np.where(np.isfinite(depth) & (depth > 0), depth, np.nan).astype(np.float32)
    c = d[1:-1, 1:-1]
    inner = np.isfinite(c)
    tol = FLAT_DEPTH * c
    # the normal's planes contiguous (a strided (H, W, 3) slice costs ~2x per operation); the dot product
    # summed x + y + z in the normal's own dtype, as before
    planes = None if normal is None else [np.ascontiguousarray(normal[..., k]) for k in range(3)]
    centre = None if planes is None else [q[1:-1, 1:-1] for q in planes]
    diff = np.empty_like(c)
    dot, tmp = (None, None) if planes is None else (np.empty(c.shape, planes[0].dtype) for _ in range(2))
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy == 0 and dx == 0:
                continue
            sl = (slice(1 + dy, h - 1 + dy), slice(1 + dx, w - 1 + dx))
            with np.errstate(invalid="ignore"):
                np.subtract(d[sl], c, out=diff)
                np.abs(diff, out=diff)
                inner &= diff <= tol
            if planes is not None:
                np.multiply(planes[0][sl], centre[0], out=dot)
                for k in (1, 2):
                    np.multiply(planes[k][sl], centre[k], out=tmp)
                    dot += tmp
                inner &= dot >= FLAT_NORMAL
    ok[1:-1, 1:-1] = inner
    return ok


def noise_residual(color: np.ndarray, normal: np.ndarray | None, depth: np.ndarray | None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(residual, mask): tonemapped luminance minus its 3x3 mean, and the flat pixels it is measured on,
    in the central :data:`SEED_WINDOW` square of the frame."""
    h, w = np.shape(color)[:2]
    y0, x0 = max(0, (h - SEED_WINDOW) // 2), max(0, (w - SEED_WINDOW) // 2)
    win = (slice(y0, y0 + SEED_WINDOW), slice(x0, x0 + SEED_WINDOW))
    color = np.asarray(color)[win]
    normal = None if normal is None else np.asarray(normal)[win]
    depth = None if depth is None else np.asarray(depth)[win]
    c = np.nan_to_num(np.asarray(color, np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    lum = 0.2126 * c[..., 0] + 0.7152 * c[..., 1] + 0.0722 * c[..., 2]
    t = lum / (1.0 + np.maximum(lum, 0.0))  # fireflies do not dominate the correlation
    p = np.pad(t, 1, mode="edge")
    h, w = t.shape
    mean = sum(p[1 + dy:h + 1 + dy, 1 + dx:w + 1 + dx] for dy in (-1, 0, 1) for dx in (-1, 0, 1)) / 9.0
    mask = _flat(normal, depth) if depth is not None else np.ones((h, w), bool)
    return (t - mean).astype(np.float32), mask


def noise_correlation(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]) -> float | None:
    """Correlation of two residuals (:func:`noise_residual`) over the pixels flat in both; None when
    there are too few or there is no noise."""
    (ra, ma), (rb, mb) = a, b
    if ra.shape != rb.shape:
        return None
    m = ma & mb
    if np.count_nonzero(m) < SEED_MIN_PIXELS:
        return None  # too little flat surface: edges would pass for noise that repeats
    x, y = ra[m].astype(np.float64), rb[m].astype(np.float64)
    if min(np.median(np.abs(x)), np.median(np.abs(y))) < SEED_MIN_NOISE:
        return None
    x -= x.mean()
    y -= y.mean()
    # sums of products, not x @ y: a float64 dot this long runs OpenBLAS's threaded ddot, whose worker
    # threads then spin and took CPU from the OpenCL denoiser (benchmarks/io_overhead.py, 640x360, 2
    # cores, two runs each: streamed overhead wall +53/+57% and CPU +50/+55% with it, +44/+45% and
    # +40/+34% without)
    sxy, sxx, syy = (float(np.sum(p * q)) for p, q in ((x, y), (x, x), (y, y)))
    return sxy / np.sqrt(sxx * syy)


def run_checks(plan, arrays: Mapping[str, np.ndarray | None], source: str, index: int,
               key: str | None, single_layer: bool = False) -> list[InputWarning]:
    """The one-frame checks and, with a `key` (one per sequence), the cross-frame noise check; each
    warning is logged once per key. Returns what this frame raised (logged or already known)."""
    st = _state(key)
    found = check_frame(plan, arrays, source, single_layer)
    if key is not None and arrays.get("color") is not None:
        found += _seed_check(st, arrays, source, int(index))
    for w in found:
        _warn(st, w)
    return found


def _seed_check(st: _State, arrays, source: str, index: int) -> list[InputWarning]:
    with _lock:
        if st.pairs >= SEED_PAIRS:
            return []
    res = noise_residual(arrays["color"], arrays.get("normal"), arrays.get("depth"))
    out = []
    with _lock:
        st.residuals[index] = res
        pairs = [(i, index) if i < index else (index, i) for i in (index - 1, index + 1) if i in st.residuals]
        measure = [(a, b, st.residuals[a], st.residuals[b]) for a, b in pairs] if st.pairs < SEED_PAIRS else []
        if len(st.residuals) > 2 * SEED_PAIRS + 2:  # frames read far apart: keep the newest
            for k in sorted(st.residuals)[: -(2 * SEED_PAIRS + 2)]:
                del st.residuals[k]
    for a, b, ra, rb in measure:
        corr = noise_correlation(ra, rb)
        if corr is None:  # too little flat, noisy surface in this pair (black or converged frames): no verdict
            continue
        with _lock:
            if st.pairs >= SEED_PAIRS:
                break
            st.pairs += 1
            if st.pairs >= SEED_PAIRS:
                st.residuals.clear()
        if corr > SEED_CORRELATION:
            out.append(InputWarning("static_seed", source, MESSAGES["static_seed"].format(a=a, b=b, corr=corr)))
    return out


__all__ = ["InputWarning", "MESSAGES", "check_frame", "run_checks", "issued", "noise_residual",
           "noise_correlation", "SEED_CORRELATION"]
