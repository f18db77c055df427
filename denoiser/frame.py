"""`Frame` and `GBuffer`: the data contract (docs/design.md §3).

Arrays are numpy, row-major ``(H, W, C)``, row 0 at the top, x right, y down; pixel centres at
``(x + 0.5, y + 0.5)``. Construction validates shapes and dtypes (``InvalidArgument``, a ``ValueError``,
naming the field) and sanitizes values: non-finite ones are replaced, finite ones past the documented
ceilings below (colour and emission 1e8, motion 1e6 pixels, normals longer than unit) are clamped, so
no NaN or inf can reach the denoiser's history from any field. What was replaced is counted in ``frame.stats``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from denoiser.errors import InvalidArgument

MISS_DEPTH = 1e9
"""Depth at or above this (or ``inf``) marks a pixel whose primary ray missed (sky)."""

VALUE_CEILING = 1e8
"""Largest magnitude accepted in colour and position (a 1-spp firefly of a real renderer
is far below it). Larger finite values are clamped to it and counted like NaN: a colour of 1e36 is
finite, but its squared luminance (the second moment) overflows to inf and turned thousands of output
values NaN for every later frame. With the ceiling, the largest demodulated value squared (1e8 over the
smallest albedo_epsilon, 1e-6, squared: 1e28) stays far inside float32."""

EMISSION_CEILING = VALUE_CEILING
"""Largest emission: the colour's ceiling (the emission is part of the colour; 3e38 would become inf in
the output once added back). The device keeps it as float32 (it is uploaded where it is used)."""

MOTION_CEILING = 1e6
"""Largest motion-vector component in pixels; larger ones are clamped (a disocclusion either way)
and counted, so no pixel coordinate computed from them overflows an int in a kernel."""

_FLOAT3 = ("albedo", "normal", "position", "emission")


def _check(name: str, arr, shape: tuple[int, ...], dtype) -> None:
    if not isinstance(arr, np.ndarray):
        raise InvalidArgument(f"{name}: expected a numpy array of shape {shape} and dtype {np.dtype(dtype).name}, "
                         f"got {type(arr).__name__}")
    if arr.shape != shape:
        raise InvalidArgument(f"{name}: expected shape {shape}, got {arr.shape}")
    if arr.dtype != np.dtype(dtype):
        raise InvalidArgument(f"{name}: expected dtype {np.dtype(dtype).name}, got {arr.dtype.name}")


def _sanitize(arr: np.ndarray, bad: np.ndarray, value: float) -> tuple[np.ndarray, int]:
    n = int(np.count_nonzero(bad))
    if n == 0:
        return arr, 0
    out = arr.copy()
    out[bad] = value
    return out, n


def _bounded(arr: np.ndarray, lo: float, hi: float, clamp_low: bool = False) -> tuple[np.ndarray, int]:
    """`arr` with NaN and inf set to 0, values above `hi` set to `hi` and values below `lo` set to 0
    (to `lo` with `clamp_low`), and how many were replaced. Two reductions when nothing is wrong (NaN
    fails both comparisons)."""
    if arr.size == 0 or (arr.min() >= lo and arr.max() <= hi):
        return arr, 0
    finite = np.isfinite(arr)
    low, high = finite & (arr < lo), finite & (arr > hi)
    out, n = _sanitize(arr, ~finite | (low if not clamp_low else False), 0.0)
    m = int(np.count_nonzero(high)) + (int(np.count_nonzero(low)) if clamp_low else 0)
    if m:
        out = out.copy() if out is arr else out
        out[high] = hi
        if clamp_low:
            out[low] = lo
    return out, n + m


def _unit_normals(n: np.ndarray) -> tuple[np.ndarray, int]:
    """Normals with non-finite components zeroed (a miss) and those longer than unit rescaled to unit
    length (a normal of 1e30 would become inf in the device's half storage), and how many pixels changed."""
    if n.size == 0 or (n.min() >= -1.001 and n.max() <= 1.001):
        return n, 0
    finite = np.isfinite(n).all(axis=-1)
    big = finite & (np.abs(n).max(axis=-1) > 1.001)
    out = np.where(finite[..., None], n, np.float32(0.0)).astype(np.float32)
    if big.any():
        v = out[big].astype(np.float64)
        v /= np.abs(v).max(axis=-1, keepdims=True)  # no overflow when squaring below
        out[big] = (v / np.linalg.norm(v, axis=-1, keepdims=True)).astype(np.float32)
    return out, int(np.count_nonzero(~finite | big))


@dataclass(frozen=True)
class GBuffer:
    """Noise-free first-hit data for one frame (docs/design.md §3.2).

    normal: (H,W,3) float32, world-space unit shading normal; (0,0,0) where the ray missed.
    depth: (H,W) float32, linear view-space depth > 0; ``inf`` (or >= 1e9) where the ray missed.
    albedo: (H,W,3) float32 in [0,1] or None (then no demodulation).
    position: (H,W,3) float32 world position or None.
    object_id: (H,W) uint32, 0 = miss, or None (then the id test is skipped).
    motion: (H,W,2) float32 pixels, **previous minus current**: the surface at pixel centre p was at
        ``p + motion`` in the previous frame. None means zero motion.
    emission: (H,W,3) float32 first-hit emitted radiance or None.
    """

    normal: np.ndarray
    depth: np.ndarray
    albedo: np.ndarray | None = None
    position: np.ndarray | None = None
    object_id: np.ndarray | None = None
    motion: np.ndarray | None = None
    emission: np.ndarray | None = None
    stats: dict = field(default_factory=dict, compare=False)

    def __post_init__(self):
        self.validate()
        stats = dict(self.stats)
        d = self.depth
        # A non-finite, negative or zero depth cannot be a surface: treat it as a miss (inf).
        bad = ~(d > 0) | np.isnan(d)
        d, n = _sanitize(d, bad & ~np.isposinf(d), np.inf)
        if n:
            stats["depth"] = n
        object.__setattr__(self, "depth", d)
        bounds = {"albedo": (0.0, np.inf), "emission": (0.0, EMISSION_CEILING),
                  "position": (-VALUE_CEILING, VALUE_CEILING), "motion": (-MOTION_CEILING, MOTION_CEILING)}
        for name in ("normal", "albedo", "position", "motion", "emission"):
            a = getattr(self, name)
            if a is None:
                continue
            if name == "normal":
                a, n = _unit_normals(a)
            else:
                a, n = _bounded(a, *bounds[name], clamp_low=name in ("position", "motion"))
            if name == "albedo" and a.max(initial=0.0) > 1.0:
                a = np.minimum(a, np.float32(1.0))
            if n:
                stats[name] = n
            object.__setattr__(self, name, a)
        object.__setattr__(self, "stats", stats)

    @property
    def height(self) -> int:
        return int(self.depth.shape[0]) if isinstance(self.depth, np.ndarray) and self.depth.ndim == 2 else -1

    @property
    def width(self) -> int:
        return int(self.depth.shape[1]) if isinstance(self.depth, np.ndarray) and self.depth.ndim == 2 else -1

    def validate(self, height: int | None = None, width: int | None = None) -> None:
        """Raise InvalidArgument (a ValueError) naming the first field whose shape or dtype is wrong."""
        if not isinstance(self.depth, np.ndarray) or self.depth.ndim != 2:
            got = getattr(self.depth, "shape", type(self.depth).__name__)
            raise InvalidArgument(f"depth: expected a 2-D (H,W) float32 array, got {got}")
        h, w = self.depth.shape
        if height is not None and (h, w) != (height, width):
            raise InvalidArgument(f"depth: expected resolution {width}x{height} (W x H), got {w}x{h}")
        if h < 1 or w < 1:
            raise InvalidArgument(f"depth: empty image {w}x{h}")
        _check("depth", self.depth, (h, w), np.float32)
        _check("normal", self.normal, (h, w, 3), np.float32)
        for name in ("albedo", "position", "emission"):
            a = getattr(self, name)
            if a is not None:
                _check(name, a, (h, w, 3), np.float32)
        if self.motion is not None:
            _check("motion", self.motion, (h, w, 2), np.float32)
        if self.object_id is not None:
            _check("object_id", self.object_id, (h, w), np.uint32)

    def miss_mask(self) -> np.ndarray:
        """True where the primary ray missed (depth >= 1e9 or inf)."""
        return ~(self.depth < MISS_DEPTH)


@dataclass(frozen=True)
class Reshade:
    """Re-shaded samples for true temporal gradients (A-SVGF; docs/design.md §4.6): one sample per
    ``block`` x ``block`` block of the frame, traced again with the *previous* frame's scene (lights,
    objects) but this frame's camera and random numbers. Where only the camera moved it equals the
    frame's own colour at that pixel; where the lighting changed it differs by the change alone.

    block: the block size in pixels, 2..16 (the denoiser needs its ``antilag_block``).
    pixel: (ceil(H/block), ceil(W/block)) int32, the flat index ``y * W + x`` of the block's sample (a
        pixel of that block), or -1 where the block has none.
    color: (ceil(H/block), ceil(W/block), 3) float32, that sample's radiance in the previous scene
        (sanitized like ``Frame.color``). `tracer.PathTracer.render` makes them (``reshade_block``).
    """

    block: int
    pixel: np.ndarray
    color: np.ndarray

    def luminances(self, color: np.ndarray) -> np.ndarray:
        """(2, GH, GW) float32: the luminance of the frame's `color` at each block's sample (lc), then of
        the re-shaded sample (lo); -1 in both where the block has none. The denoiser's gradient input."""
        from denoiser.settings import LUMINANCE_WEIGHTS

        w = np.asarray(LUMINANCE_WEIGHTS, np.float32)
        has = self.pixel >= 0
        cur = color.reshape(-1, 3)[np.where(has, self.pixel, 0)]
        lum = lambda c: c[..., 0] * w[0] + c[..., 1] * w[1] + c[..., 2] * w[2]  # noqa: E731
        out = np.stack([lum(cur), lum(self.color)]).astype(np.float32)
        out[:, ~has] = -1.0
        return out

    def validate(self, height: int, width: int) -> None:
        if not isinstance(self.block, (int, np.integer)) or not 2 <= int(self.block) <= 16:
            raise InvalidArgument(f"reshade.block: expected an int in [2, 16], got {self.block!r}")
        b = int(self.block)
        gh, gw = -(-height // b), -(-width // b)
        _check("reshade.pixel", self.pixel, (gh, gw), np.int32)
        _check("reshade.color", self.color, (gh, gw, 3), np.float32)
        p = self.pixel
        x, y = p % width, p // width
        by, bx = np.indices((gh, gw))
        inside = (p == -1) | ((p >= 0) & (p < height * width) & (x // b == bx) & (y // b == by))
        if not inside.all():
            k = np.argwhere(~inside)[0]
            raise InvalidArgument(f"reshade.pixel: block ({k[1]}, {k[0]}) names pixel {int(p[tuple(k)])}, which is "
                                  f"not inside it (expected y * {width} + x with x // {b} = {k[1]}, y // {b} = {k[0]}, "
                                  "or -1)")


@dataclass(frozen=True)
class Frame:
    """One noisy frame: ``color`` (H,W,3) float32 linear HDR radiance, its `GBuffer`, its index, and
    optionally the renderer's re-shaded samples (`Reshade`: true temporal gradients for the anti-lag).

    ``stats`` counts the values replaced on construction, per field (``{"color": 3, ...}``): NaN,
    inf and negative colour become 0, colour above :data:`VALUE_CEILING` becomes the ceiling.
    """

    color: np.ndarray
    gbuffer: GBuffer
    index: int = 0
    stats: dict = field(default_factory=dict, compare=False)
    reshade: Reshade | None = None

    def __post_init__(self):
        self.validate()
        stats = dict(self.gbuffer.stats)
        stats.update(self.stats)
        c, n = _bounded(self.color, 0.0, VALUE_CEILING)
        if n:
            stats["color"] = n
        object.__setattr__(self, "color", c)
        if self.reshade is not None:
            rc, n = _bounded(self.reshade.color, 0.0, VALUE_CEILING)
            if n:
                stats["reshade"] = n
                object.__setattr__(self, "reshade", Reshade(self.reshade.block, self.reshade.pixel, rc))
        object.__setattr__(self, "stats", stats)

    @property
    def height(self) -> int:
        return self.gbuffer.height

    @property
    def width(self) -> int:
        return self.gbuffer.width

    def validate(self, height: int | None = None, width: int | None = None) -> None:
        """Raise InvalidArgument (a ValueError) naming the field that is wrong (shape, dtype, resolution)."""
        if not isinstance(self.gbuffer, GBuffer):
            raise InvalidArgument(f"gbuffer: expected a GBuffer, got {type(self.gbuffer).__name__}")
        self.gbuffer.validate(height, width)
        _check("color", self.color, (self.gbuffer.height, self.gbuffer.width, 3), np.float32)
        if not isinstance(self.index, (int, np.integer)):
            raise InvalidArgument(f"index: expected an int, got {type(self.index).__name__}")
        if self.reshade is not None:
            if not isinstance(self.reshade, Reshade):
                raise InvalidArgument(f"reshade: expected a denoiser.frame.Reshade or None, got "
                                      f"{type(self.reshade).__name__}")
            self.reshade.validate(self.gbuffer.height, self.gbuffer.width)

    @property
    def sanitized(self) -> int:
        """How many values were replaced on construction, all fields together."""
        return int(sum(self.stats.values()))
