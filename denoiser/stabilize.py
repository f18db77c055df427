"""The `quality` preset: a per-frame denoiser (Intel OIDN) followed by a temporal stabiliser.

Per-frame denoisers give the best single frames but flicker: each frame's 1-spp noise leaves a
different residue. `Stabilizer` (kernels/denoise/stabilize.cl, numpy twin `reference.stabilize`)
blends each denoised frame with its own reprojected history, TAA-style: the history is fetched
with the SVGF back-projection tests, relit by the block-mean luminance ratio of the current frame to
that history (both are denoised, so the ratio is the clean low-frequency change of lighting),
clamped into the current denoised frame's mu +- k sigma box (so what the ratio cannot follow, a
shadow edge, a missed disocclusion, does not lag either), and blended with ``max(alpha, 1 / (n + 1))``.
`QualityDenoiser` chains OIDN (pyoidn, the ``[quality]`` extra) and
the stabiliser behind the same interface as `Denoiser`.

An independent study of Blender renders found this ordering (OIDN first, then a gradient-gated
TAA-like stabiliser with alpha about 0.2-0.33) the only variant above per-frame OIDN in both PSNR
and flicker; accumulating first and running OIDN on the history did worse (lag feeds OIDN).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields

import numpy as np

from denoiser import params
from denoiser.device import BufferPool, Device
from denoiser.errors import InvalidArgument, device_errors
from denoiser.frame import Frame
from denoiser.settings import DenoiserSettings, validate_fields

OIDN_QUALITIES = ("high", "balanced", "fast")
OIDN_AUX = ("noisy", "clean")


def _f(default, lo, hi, doc):
    return field(default=default, metadata={"range": (lo, hi), "doc": doc})


@dataclass(frozen=True)
class StabilizerSettings:
    """The stabiliser's constants (the back-projection tests come from `DenoiserSettings`)."""

    alpha: float = _f(0.5, 0.02, 1.0, "Blend toward the current denoised frame: out = lerp(clamped history, "
                      "current, max(alpha, 1/(n+1), gate)). Lower: steadier, slower to follow (bench-quick and "
                      "blender-small against OIDN with noisy auxiliaries: 0.5 with box_k 0.75 and relight_block 8 was "
                      "above OIDN on all six scenes; 0.35 and 0.25 lost up to 0.3 and 1.0 dB on fence and "
                      "light-sweep).")
    box_radius: int = _f(1, 1, 3, "Window radius of the clamp box around the current denoised frame (1 = 3x3).")
    box_k: float = _f(0.75, 0.0, 100.0, "The history is clamped to mu +- k sigma (YCoCg) of that window, widened to "
                      "hold the pixel's own colour (so a still image stays still). With relight_block 8 and alpha "
                      "0.5: 0.75 beat 1.0 by 0.1-0.3 dB on light-sweep and pan-thin, lost 0.07 on fence; 0.5 lost "
                      "1.5 dB on cornell-moving.")
    relight_block: int = _f(8, 0, 64, "Relighting: the history is scaled by the ratio of the current to the "
                            "reprojected history's mean luminance over blocks of this many pixels square, bilinear "
                            "between block centres, before the clamp, so a smooth change of lighting is followed "
                            "at once instead of lagging (light-sweep: +2.0 dB over none; 16: 0.4 dB less, 4: equal). "
                            "0: off.")
    relight_tolerance: float = _f(0.1, 0.0, 1.0, "The ratio's dead zone: a block's relative change r - 1 is shrunk "
                                  "toward 0 by this much (soft threshold), so the per-frame denoiser's own blotchy "
                                  "residue is left to the box and the blend. A synthetic still scene flickered 0.94x "
                                  "OIDN's with 0, 0.84x with 0.1 (0.78x with relighting off); the six bench scenes "
                                  "scored within 0.07 dB of 0.")
    relight_max: float = _f(4.0, 1.0, 1000.0, "The ratio is limited to [1 / max, max] (a block whose history is "
                            "nearly black against a lit current frame).")
    history_cap: int = _f(16, 1, 255, "Largest history length n (frames).")
    gate_threshold: float = _f(0.3, 0.0, 1.0, "The gate: where the history's luminance differs from the current "
                               "pixel's by more than this relative change, |l_h - l_c| / (l_h + l_c), the blend rises "
                               "toward the current frame (0.3: an 86% change).")
    gate_gain: float = _f(0.0, 0.0, 100.0, "Slope of that rise: blend >= (change - gate_threshold) * gain; 0 (the "
                          "default) turns the gate off. On bench-quick the clamp box alone flickered least (fence, a "
                          "light sweeping over still geometry: 0.71x OIDN's temporal error without the gate, 0.91x "
                          "with threshold 0.3 and gain 4), at equal PSNR; the gate helps where a light switches on "
                          "over texture, which the box alone follows over a few frames.")
    oidn_quality: str = field(default="high", metadata={"choices": OIDN_QUALITIES, "doc": "OIDN's quality "
                              "mode for the per-frame pass: high, balanced or fast."})
    oidn_aux: str = field(default="noisy", metadata={"choices": OIDN_AUX, "doc": "How OIDN takes the albedo and "
                          "normal: noisy (its default model, for auxiliaries that may be noisy or disagree with the "
                          "colour samples) or clean (noise-free auxiliaries that match the colour). A 1-spp Blender "
                          "G-buffer is jittered, and the tracer's centre-ray G-buffer misses its jittered colour at "
                          "edges: noisy scored 0.0-1.9 dB above clean on all six bench-quick and blender-small "
                          "scenes."})

    def __post_init__(self):
        validate_fields(self)

    def replace(self, **changes) -> StabilizerSettings:
        unknown = set(changes) - {f.name for f in fields(self)}
        if unknown:
            raise InvalidArgument(f"{', '.join(sorted(unknown))}: no such StabilizerSettings field")
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def describe_fields(cls) -> list[tuple[str, object, object, str]]:
        return [(f.name, f.default, f.metadata.get("range", f.metadata.get("choices")), f.metadata["doc"])
                for f in fields(cls)]


def _kernel_values(w: int, h: int, has_history: bool, has_motion: bool, has_ids: bool, st: StabilizerSettings,
                   rs: DenoiserSettings) -> dict:
    """The StabilizeParams fields (shared by the kernel and the numpy twin)."""
    return dict(W=w, H=h, has_history=has_history, has_motion=has_motion, has_ids=has_ids, alpha=st.alpha,
                cap=st.history_cap, depth_tol=rs.reproj_depth_tolerance, depth_rel=rs.reproj_depth_relative,
                normal_cos=rs.reproj_normal_cos, min_weight=rs.reproj_min_weight, box_radius=st.box_radius,
                box_k=st.box_k, gate_threshold=st.gate_threshold, gate_gain=st.gate_gain,
                relight_block=st.relight_block, relight_tolerance=st.relight_tolerance, relight_max=st.relight_max)


class Stabilizer:
    """The OpenCL temporal stabiliser for one stream at a fixed resolution.

    ``step(frame, current)`` takes the frame (its G-buffer and motion) and its per-frame denoised
    colour (H,W,3) and returns the stabilised colour; ``reset()`` drops the history."""

    def __init__(self, width: int, height: int, settings: StabilizerSettings | None = None,
                 reprojection: DenoiserSettings | None = None, device: Device | str | None = None):
        self.width, self.height, n = int(width), int(height), int(width) * int(height)
        self._settings = settings or StabilizerSettings()
        self.reprojection = reprojection or DenoiserSettings()
        self.device = Device.resolve(device)
        cl = self.device.cl
        self._pool = BufferPool(self.device)
        self._alloc = self._pool.alloc
        with device_errors(f"allocating a {width}x{height} stabiliser on {self.device.describe()}"):
            from denoiser.passes import build_defines

            pre, d = params.prelude(), build_defines()
            self._pack = cl.Kernel(self.device.program(params.PACK.file, d, pre), params.PACK.name)
            self._pack_ids = cl.Kernel(self.device.program(params.PACK_IDS.file, d, pre), params.PACK_IDS.name)
            prog = self.device.program(params.STABILIZE.file, d, pre)
            self._reproj, self._ratio_k, self._stab = (cl.Kernel(prog, spec.name)
                                                       for spec in params.STABILIZER_KERNELS)
            for k, spec in zip((self._pack, self._pack_ids, self._reproj, self._ratio_k, self._stab),
                               (params.PACK, params.PACK_IDS, *params.STABILIZER_KERNELS), strict=True):
                k.set_scalar_arg_dtypes([None] * (len(spec.buffers) + 1))
            self._cur, self._motion = self._alloc(12 * n), self._alloc(8 * n)
            self._out = [self._alloc(12 * n), self._alloc(12 * n)]
            self._len = [self._alloc(4 * n), self._alloc(4 * n)]
            self._depth = [self._alloc(4 * n), self._alloc(4 * n)]
            self._normal = [self._alloc(6 * n), self._alloc(6 * n)]
            self._ids = None  # 16-bit (pack_ids), allocated by the first frame with ids
            self._hist = self._alloc(16 * n)
            b = self._settings.relight_block
            self._grid = (-(-self.width // b), -(-self.height // b)) if b else (1, 1)
            self._ratio = self._alloc(4 * self._grid[0] * self._grid[1])  # one float when off (never read)
        self._parity, self._has_history, self._had_ids, self.frames = 0, False, False, 0

    @property
    def settings(self) -> StabilizerSettings:
        """The constants (read-only: the ratio buffer is sized for their relight_block)."""
        return self._settings

    def memory_bytes(self) -> int:
        return self._pool.nbytes()

    def reset(self) -> None:
        self._has_history = False

    def history_length(self) -> np.ndarray:
        out = np.zeros((self.height, self.width), np.float32)
        if self.frames:
            self.device.cl.enqueue_copy(self.device.queue, out, self._len[1 - self._parity], is_blocking=True)
        return out

    def step(self, frame: Frame, current: np.ndarray) -> np.ndarray:
        frame.validate(self.height, self.width)
        current = np.ascontiguousarray(current, dtype=np.float32)
        if current.shape != (self.height, self.width, 3):
            raise InvalidArgument(f"current: expected shape {(self.height, self.width, 3)}, got {current.shape}")
        g, cl, q = frame.gbuffer, self.device.cl, self.device.queue
        cur, prev = self._parity, 1 - self._parity
        has_ids = g.object_id is not None
        n = self.width * self.height
        with device_errors(f"stabilising frame {frame.index} on {self.device.describe()}"):
            cl.enqueue_copy(q, self._cur, np.ascontiguousarray(g.normal))
            self.device.enqueue(self._pack, (-(-n // self.device.vector_width),), self._cur, self._normal[cur],
                                params.PACK.params.pack(n=n))
            cl.enqueue_copy(q, self._depth[cur], np.ascontiguousarray(g.depth))
            if has_ids:  # through the staging buffer, folded to 16 bits
                if self._ids is None:
                    self._ids = [self._alloc(2 * n), self._alloc(2 * n)]
                cl.enqueue_copy(q, self._cur, np.ascontiguousarray(g.object_id))
                self.device.enqueue(self._pack_ids, (-(-n // self.device.vector_width),), self._cur, self._ids[cur],
                                    params.PACK.params.pack(n=n))
            if g.motion is not None:
                cl.enqueue_copy(q, self._motion, np.ascontiguousarray(g.motion))
            cl.enqueue_copy(q, self._cur, current)
            values = _kernel_values(self.width, self.height, self._has_history, g.motion is not None,
                                    has_ids and self._had_ids, self.settings, self.reprojection)
            struct = params.STABILIZE.params.pack(**values)
            rows = (-(-self.width // self.device.vector_width), self.height)
            if self._has_history:
                self.device.enqueue(self._reproj, rows, self._out[prev], self._len[prev], self._motion,
                                    self._depth[cur], self._normal[cur], self._ids[cur] if has_ids else None,
                                    self._depth[prev], self._normal[prev],
                                    self._ids[prev] if has_ids and self._had_ids else None, self._hist, struct)
                if self.settings.relight_block > 0:
                    self.device.enqueue(self._ratio_k, self._grid, self._cur, self._hist, self._ratio, struct)
            self.device.enqueue(self._stab, rows, self._cur, self._hist, self._ratio, self._depth[cur],
                                self._out[cur], self._len[cur], struct)
            out = np.empty((self.height, self.width, 3), np.float32)
            cl.enqueue_copy(q, out, self._out[cur], is_blocking=True)
        self._has_history, self._had_ids = True, has_ids
        self._parity, self.frames = prev, self.frames + 1
        return out


def oidn_denoise(frame: Frame, quality: str = "high", aux: str = "noisy") -> np.ndarray:
    """Intel OIDN's RT filter on one frame (colour, albedo, normal; HDR) -> (H,W,3) float32; misses keep
    their input colour. `aux`: ``noisy`` (OIDN's default: auxiliaries that may be noisy) or ``clean``
    (``cleanAux``: noise-free auxiliaries that match the colour). Needs pyoidn (the ``[quality]`` extra)."""
    if aux not in OIDN_AUX:
        raise InvalidArgument(f"aux: {aux!r} is not one of {', '.join(OIDN_AUX)}")
    try:
        import pyoidn
    except ImportError as exc:
        raise InvalidArgument("the quality preset needs Intel OIDN: pip install 'svgf-denoiser[quality]' "
                              "(pyoidn)") from exc
    g = frame.gbuffer
    # OIDN takes a normal only together with an albedo
    normal = np.ascontiguousarray(g.normal) if g.albedo is not None else None
    out = pyoidn.denoise(np.ascontiguousarray(frame.color), g.albedo, normal, hdr=True, clean_aux=aux == "clean",
                         quality=quality)
    out = np.asarray(out, dtype=np.float32)
    miss = g.miss_mask()
    out[miss] = frame.color[miss]
    return out


class QualityDenoiser:
    """The `quality` preset behind `Denoiser`'s interface: OIDN per frame, then the `Stabilizer`.
    `variance()` is zeros (OIDN reports none)."""

    def __init__(self, width: int, height: int, settings: DenoiserSettings | None = None,
                 device: Device | str | None = None, stabilizer: StabilizerSettings | None = None):
        self.width, self.height = int(width), int(height)
        self.settings = settings or DenoiserSettings()
        self.stabilizer = Stabilizer(width, height, stabilizer, self.settings, device)
        self.device = self.stabilizer.device

    def denoise(self, frame: Frame, half: bool = False) -> np.ndarray:
        st = self.stabilizer.settings
        out = self.stabilizer.step(frame, oidn_denoise(frame, st.oidn_quality, st.oidn_aux))
        if half:
            with np.errstate(over="ignore"):  # beyond half's range: inf (canonical.to_half clamps it)
                return out.astype(np.float16)
        return out

    def reset(self) -> None:
        self.stabilizer.reset()

    def history_length(self) -> np.ndarray:
        return self.stabilizer.history_length()

    def variance(self) -> np.ndarray:
        return np.zeros((self.height, self.width), np.float32)

    def memory_bytes(self) -> int:
        return self.stabilizer.memory_bytes()


PRESETS = ("realtime", "quality")
"""`realtime`: the SVGF pipeline (`Denoiser`), the default. `quality`: `QualityDenoiser`."""


def make_denoiser(width: int, height: int, preset: str = "realtime", settings: DenoiserSettings | None = None,
                  device: Device | str | None = None, stabilizer: StabilizerSettings | None = None):
    """A denoiser of `preset` (one of :data:`PRESETS`)."""
    if preset == "realtime":
        from denoiser.pipeline import Denoiser

        return Denoiser(width, height, settings, device)
    if preset == "quality":
        return QualityDenoiser(width, height, settings, device, stabilizer)
    raise InvalidArgument(f"preset: {preset!r} is not one of {', '.join(PRESETS)}")
