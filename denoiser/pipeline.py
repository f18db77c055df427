"""`Denoiser`: orchestration of the OpenCL passes (docs/design.md §4-5), and `denoise_sequence`.

Per frame: upload -> demodulate -> outlier removal -> back projection + temporal accumulation ->
variance -> N à-trous iterations (iteration `feedback_tap` becomes the colour history) ->
energy correction (per block, the accumulated illumination's luminance sum over the filtered one's) ->
remodulate -> read back.

Device memory (planar buffers, n = W*H): two scratch colour buffers (3n float, one doubles as the
upload staging area), two variance planes that first hold the motion vectors, the colour history
(7 bytes a pixel: three 16-bit fractions and a shared exponent), two moment buffers (m1, m2 float,
length half), two G-buffers (depth float, normal half3: current and previous) and, once a frame
brings them, two 16-bit id planes and the albedo's history (two buffers of 4 half planes, with
albedo_accumulate; this frame's albedo arrives in planes 0-2 of one): 79 bytes per pixel, 83 with
ids, 99 with ids and an albedo (89 without albedo_accumulate: a half3 albedo buffer), plus 12 bytes
per antilag_block^2 block once history exists and 4 per energy_block^2 block. The emission has no
buffer (it is uploaded where it is consumed), nor have re-shaded samples (they use a scratch buffer
while it is free).
"""

from __future__ import annotations

import inspect
import logging
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from denoiser.device import BufferPool, Device
from denoiser.errors import InvalidArgument, device_errors
from denoiser.frame import Frame
from denoiser.passes import Passes
from denoiser.settings import DenoiserSettings

log = logging.getLogger("svgf.denoiser")


AOVS = ("variance", "history")
"""Debug outputs a denoiser can read back after a frame (`Denoiser.aovs`): the filtered luminance
variance and the history length in frames."""


class FrameDenoiser(Protocol):
    """What `Denoiser` (OpenCL) and `ReferenceDenoiser` (numpy) both provide."""

    width: int
    height: int

    def denoise(self, frame: Frame, half: bool = False) -> np.ndarray: ...
    def reset(self) -> None: ...
    def history_length(self) -> np.ndarray: ...
    def variance(self) -> np.ndarray: ...
    def memory_bytes(self) -> int: ...


def denoises_half(den) -> bool:
    """Whether ``den.denoise`` takes ``half=True`` (Denoiser: converted on its device; ReferenceDenoiser and
    the quality preset: on the host); other frame denoisers (a remote worker's, a test's) return float32."""
    try:
        return "half" in inspect.signature(den.denoise).parameters
    except (AttributeError, TypeError, ValueError):
        return False


def read_aovs(den: FrameDenoiser, names) -> dict[str, np.ndarray]:
    """{name: (H,W) float32} of the debug outputs `names` (a subset of :data:`AOVS`) of `den`'s last frame."""
    bad = [n for n in names if n not in AOVS]
    if bad:
        raise InvalidArgument(f"aovs: {', '.join(map(repr, bad))} not one of {', '.join(AOVS)}")
    read = {"variance": den.variance, "history": den.history_length}
    return {n: np.asarray(read[n](), np.float32) for n in names}


@dataclass
class Buffers:
    """The device memory of one Denoiser (planar, n = W*H per plane).

    Permanent, kept between frames:
      history       7n bytes   colour history (the output of à-trous iteration `feedback_tap`, packed by
                               pack_history: three 16-bit fraction planes and a byte plane of shared exponents)
      moments[2]    10n bytes  m1, m2 (float planes), history length (a half plane): [parity] this frame's,
                               [1 - parity] the last one's
      depth[2], normal[2] (half3), ids[2] (16-bit, pack_ids; allocated by the first frame with ids): this
                               frame's and the last frame's G-buffer, same parity rule
    Transient, one frame:
      scratch[2]    3n float   illumination, its accumulation, the à-trous ping-pong, the output
      motion        8n bytes   the motion vectors until accumulation has read them
      albedo (half3) this frame's, only without albedo_accumulate, allocated by the first frame that has one
      emission      none: uploaded twice, into scratch[0] before demodulation and into the output buffer
                    before remodulation, in the host's interleaved float32 layout
    Permanent once a frame has an albedo (with albedo_accumulate):
      albedo_hist[2] 4n half  accumulated albedo R, G, B and its luminance's second moment (parity rule);
                              this frame's albedo is uploaded into planes 0-2 of [parity] and accumulated in
                              place; demodulation and remodulation derive the albedo they use from it
    Once history exists (with antilag): antilag, three floats per antilag_block^2 pixels (the gradient's
      lambda plane, its relighting ratio plane, then the adaptive gate's change statistic, kept between frames)
    With energy_block > 0 and à-trous: energy, one float per energy_block^2 pixels (a frame's accumulated
      luminance sums, then its ratios; allocated by the first frame)
    Aliases (same memory, never live at once):
      staging       = scratch[1]: host uploads land here before packing (albedo, normal, ids) and demodulation
      variance[0/1] = two 4n sub-regions of `motion`, written only after accumulation
    The two scratch buffers swap roles (illumination, accumulation, the à-trous ping-pong, the output).
    """

    history: object
    scratch: list
    moments: list
    depth: list
    normal: list
    ids: list | None
    motion: object
    variance: list
    albedo: object = None
    albedo_hist: list | None = None
    antilag: object = None
    energy: object = None


class Denoiser:
    """Temporal-spatial SVGF denoiser for one stream of frames at a fixed resolution.

    ``denoise(frame)`` returns the clean (H,W,3) float32 image and updates the history; ``reset()``
    drops the history (use it at camera cuts). A new resolution needs a new Denoiser.
    """

    def __init__(self, width: int, height: int, settings: DenoiserSettings | None = None,
                 device: Device | str | None = None):
        if not (isinstance(width, (int, np.integer)) and isinstance(height, (int, np.integer))) or width < 1 \
                or height < 1:
            raise InvalidArgument(f"width, height: expected positive ints, got {width!r} x {height!r}")
        self.width, self.height = int(width), int(height)
        self.settings = settings if settings is not None else DenoiserSettings()
        if not isinstance(self.settings, DenoiserSettings):
            raise InvalidArgument(f"settings: expected DenoiserSettings, got {type(self.settings).__name__}")
        self.device = Device.resolve(device)
        n = self.n = self.width * self.height
        self._pool = BufferPool(self.device)
        self._alloc = self._pool.alloc
        with device_errors(f"allocating a {self.width}x{self.height} denoiser on {self.device.describe()}"):
            self.passes = Passes(self.device, self.width, self.height, self.settings)
            align = max(self.device.device.mem_base_addr_align // 8, 4)
            off = -(-4 * n // align) * align
            motion = self._alloc(off + 4 * n)  # 8n bytes of motion, later the two variance planes
            self.buffers = Buffers(
                history=self._alloc(7 * n), scratch=[self._alloc(12 * n), self._alloc(12 * n)],
                moments=[self._alloc(10 * n), self._alloc(10 * n)], depth=[self._alloc(4 * n), self._alloc(4 * n)],
                normal=[self._alloc(6 * n), self._alloc(6 * n)], ids=None,
                motion=motion, variance=[motion.get_sub_region(0, 4 * n), motion.get_sub_region(off, 4 * n)])
        self._parity = 0  # which of the [2] buffers hold this frame's data
        self._has_history = False
        self._had_ids = False
        self._albedo_hist_ok = False  # the last frame accumulated an albedo (so albedo_hist[prev] is valid)
        self._antilag_grid, self._antilag_state = None, False  # the gradient buffer's block grid; its e is valid
        self._energy_grid = None  # the energy buffer's block grid
        self._last_var = None
        self.frames = 0

    # -- public API -------------------------------------------------------------------------------
    def memory_bytes(self) -> int:
        """Device memory held by this denoiser (all buffers)."""
        return self._pool.nbytes()

    def reset(self) -> None:
        """Drop the temporal history: the next frame starts fresh (history length 0)."""
        self._has_history = False

    def history_length(self) -> np.ndarray:
        """(H,W) float32 history length of the last denoised frame (0 = disoccluded/sky)."""
        if self.frames == 0:
            return np.zeros((self.height, self.width), np.float32)
        out = np.empty((self.height, self.width), np.float16)
        with device_errors("reading back a debug output"):
            self.device.cl.enqueue_copy(self.device.queue, out, self.buffers.moments[1 - self._parity],
                                        src_offset=8 * self.n, is_blocking=True)
        return out.astype(np.float32)

    def variance(self) -> np.ndarray:
        """(H,W) float32 luminance variance of the last frame after filtering (debug AOV)."""
        if self.frames == 0:
            return np.zeros((self.height, self.width), np.float32)
        if self._last_var is None:
            mom = self.buffers.moments[1 - self._parity]
            m1, m2 = self._read_plane(mom, 0), self._read_plane(mom, 1)
            return np.maximum(m2 - m1 * m1, 0).astype(np.float32)
        return self._read_plane(self._last_var, 0)

    def aovs(self, names) -> dict[str, np.ndarray]:
        """The debug outputs `names` (of :data:`AOVS`) of the last frame."""
        return read_aovs(self, names)

    def denoise(self, frame: Frame, half: bool = False) -> np.ndarray:
        """Denoise one frame (the next in the stream) and return (H,W,3) float32 linear radiance.

        `half`: return it as float16 instead, converted on the device (round to nearest even, as numpy's
        ``astype(np.float16)``; values beyond half's range are infinite, NaN stays NaN): for an output
        stored as half, this spares the host its slow conversion and reads back half the bytes."""
        if not isinstance(frame, Frame):
            raise InvalidArgument(f"frame: expected a denoiser.Frame, got {type(frame).__name__}")
        frame.validate(self.height, self.width)
        s = self.settings
        if frame.reshade is not None and s.antilag and s.antilag_reshade and frame.reshade.block != s.antilag_block:
            raise InvalidArgument(f"reshade: the frame's samples are one per {frame.reshade.block}x"
                                  f"{frame.reshade.block} block, the settings' antilag_block is {s.antilag_block} "
                                  "(render with reshade_block = antilag_block, or set antilag_reshade=False)")
        keep: list = []  # host arrays of the non-blocking uploads stay alive until the final read
        with device_errors(f"denoising frame {frame.index} on {self.device.describe()}"):
            f = self._upload(frame, keep)
            self._demodulate(f)
            self._reproject_accumulate(f)
            self._filter(f)
            out = self._remodulate(f, bool(half))
        keep.clear()  # the blocking read in _remodulate finished every queued upload
        self._last_var = f.final_var
        self._had_ids = f.has_ids
        self._albedo_hist_ok = f.albedo_accumulated
        self._has_history = True
        self._parity = 1 - self._parity
        self.frames += 1
        return out

    # -- the steps of one frame ----------------------------------------------------------------------
    def _upload(self, frame: Frame, keep: list) -> _Frame:
        """G-buffer to the device (albedo and normal packed to half, ids folded to 16 bits, via the staging
        area; the emission into scratch[0]), then the colour into the staging area."""
        b, s, g, q = self.buffers, self.settings, frame.gbuffer, self.device.queue
        cur, stage = self._parity, b.scratch[1]

        def upload(dst, arr):
            a = np.ascontiguousarray(arr)
            keep.append(a)
            self.device.cl.enqueue_copy(q, dst, a, is_blocking=False)

        albedo = None
        if s.demodulate and g.albedo is not None:  # this frame's albedo: planes 0-2 of albedo_hist[cur], or albedo
            if s.albedo_accumulate:
                if b.albedo_hist is None:
                    b.albedo_hist = [self._alloc(8 * self.n), self._alloc(8 * self.n)]
                albedo = b.albedo_hist[cur]
            else:
                if b.albedo is None:
                    b.albedo = self._alloc(6 * self.n)
                albedo = b.albedo
        for dst, arr in ((albedo, g.albedo), (b.normal[cur], g.normal)):
            if dst is not None:
                upload(stage, arr)
                self.passes.pack_half3(stage, dst)
        if g.emission is not None:  # no buffer of its own: held by scratch[0] until subtract_emission reads it
            upload(b.scratch[0], g.emission)
        if g.object_id is not None:
            if b.ids is None:
                b.ids = [self._alloc(2 * self.n), self._alloc(2 * self.n)]
            upload(stage, g.object_id)
            self.passes.pack_ids(stage, b.ids[cur])
        upload(b.depth[cur], g.depth)
        if g.motion is not None:
            upload(b.motion, g.motion)
        upload(stage, frame.color)
        emission = np.ascontiguousarray(g.emission) if g.emission is not None else None
        reshade = None  # uploaded by _reproject_accumulate into the scratch buffer that is free then
        if frame.reshade is not None and s.antilag and s.antilag_reshade and self._has_history and s.temporal:
            reshade = frame.reshade.luminances(frame.color)
            keep.append(reshade)
        return _Frame(cur, 1 - cur, albedo, emission, g.object_id is not None, g.motion is not None,
                      reshade=reshade)

    def _demodulate(self, f: _Frame) -> None:
        """Colour (in the staging area) -> illumination in scratch[0], then outlier removal."""
        b, p, s = self.buffers, self.passes, self.settings
        f.illum, f.free = b.scratch
        if f.albedo is not None and s.albedo_accumulate:  # f.albedo is albedo_hist[cur]: accumulated in place
            cur, prev = f.cur, f.prev
            p.albedo_accumulate(
                f.albedo, b.motion if f.has_motion else None, b.depth[cur], b.normal[cur],
                b.ids[cur] if f.has_ids else None, b.depth[prev], b.normal[prev],
                b.ids[prev] if (f.has_ids and self._had_ids) else None, b.albedo_hist[prev], b.moments[prev],
                self._has_history and s.temporal and self._albedo_hist_ok, s)
            f.albedo_accumulated = True
        if f.emission is not None:  # the emission was uploaded into f.illum (scratch[0]); the colour is in f.free
            p.subtract_emission(f.free, f.illum, b.depth[f.cur], s)
        p.demodulate(f.free, f.albedo, b.depth[f.cur], f.illum, s, accumulated=f.albedo_accumulated)
        if s.outlier_removal:
            p.outlier_removal(f.illum, b.depth[f.cur], f.free, s)
            f.illum, f.free = f.free, f.illum

    def _reproject_accumulate(self, f: _Frame) -> None:
        """Back projection and temporal accumulation into the free scratch buffer (`f.integ`); with
        feedback_tap -1 the accumulated colour is packed into the history (pack_history) at once."""
        b, s = self.buffers, self.settings
        cur, prev = f.cur, f.prev
        has_history = self._has_history and s.temporal
        antilag = None
        if has_history and s.antilag:
            grid = self.passes.gradient_grid(s)
            if b.antilag is None or self._antilag_grid != grid:  # a new block grid (antilag_block): no state
                if b.antilag is not None:
                    self._pool.free(b.antilag)
                b.antilag = self._alloc(12 * grid[0] * grid[1])  # lambda, the relighting ratio, the gate's e
                self._antilag_grid, self._antilag_state = grid, False
            antilag = b.antilag
            samples = None
            if f.reshade is not None:  # the samples' 2 planes + their lambda (3 floats a block) in f.free, which
                samples = f.free       # nothing reads before temporal_accumulate writes its output there
                self.device.cl.enqueue_copy(self.device.queue, samples, f.reshade, is_blocking=False)
                self.passes.reshade_gradient(samples, s)
            self.passes.temporal_gradient(
                f.illum, b.motion if f.has_motion else None, b.depth[cur], b.normal[cur],
                b.ids[cur] if f.has_ids else None, b.depth[prev], b.normal[prev],
                b.ids[prev] if (f.has_ids and self._had_ids) else None, b.moments[prev], antilag, s,
                has_state=self._antilag_state, reshade=samples)
        self._antilag_state = antilag is not None  # the gate's statistic is only valid from one frame to the next
        self.passes.temporal_accumulate(
            f.illum, b.motion if f.has_motion else None, b.depth[cur], b.normal[cur], b.ids[cur] if f.has_ids else None,
            b.depth[prev], b.normal[prev], b.ids[prev] if (f.has_ids and self._had_ids) else None, b.history,
            b.moments[prev], f.free, b.moments[cur], has_history, s, antilag=antilag)
        f.integ, f.other = f.free, f.illum  # the current illumination is dead from here on
        f.final = f.integ
        # the sums before à-trous overwrites f.integ (none without history: no length reaches a minimum above 1)
        if s.energy_block > 0 and s.effective_iterations > 0 and (s.temporal or s.variance_min_history <= 1):
            grid = self.passes.energy_grid(s)
            if b.energy is None or self._energy_grid != grid:
                if b.energy is not None:
                    self._pool.free(b.energy)
                b.energy = self._alloc(4 * grid[0] * grid[1])
                self._energy_grid = grid
            self.passes.energy_blocks(f.integ, b.depth[cur], b.moments[cur], b.energy, s, finish=False)
            f.energy = b.energy
        if s.temporal and s.effective_feedback_tap < 0:  # after accumulation has read the old history
            self.passes.pack_history(f.integ, b.history)

    def _filter(self, f: _Frame) -> None:
        """Variance, then the à-trous iterations (steps 1, 2, 4, ...) ping-ponging between the two
        scratch roles; iteration `feedback_tap`'s output is packed into the history."""
        b, p, s = self.buffers, self.passes, self.settings
        if s.effective_iterations == 0:
            return
        cur, tap = f.cur, s.effective_feedback_tap
        p.estimate_variance(f.final, b.moments[cur], b.depth[cur], b.normal[cur], f.other, b.variance[1], s)
        cin, vin = f.other, b.variance[1]
        for it in range(s.effective_iterations):
            cout = f.integ if f.integ is not cin else f.other
            vout = b.variance[0] if vin is b.variance[1] else b.variance[1]
            p.atrous(cin, vin, b.moments[cur], b.depth[cur], b.normal[cur], cout, vout, 1 << it, s)
            if it == tap and s.temporal:
                p.pack_history(cout, b.history)
            cin, vin = cout, vout
        f.final, f.final_var = cin, vin
        if f.energy is not None:
            p.energy_blocks(f.final, b.depth[cur], b.moments[cur], f.energy, s, finish=True)

    def _remodulate(self, f: _Frame, half: bool = False) -> np.ndarray:
        """Remodulate into a scratch buffer that is not the result, and read it back (blocking); `half`:
        converted to half first, into f.final (read by nothing after remodulation)."""
        out_buf = f.integ if f.integ is not f.final else f.other
        if f.emission is not None:  # uploaded a second time, into the output it is added to (f holds the array)
            self.device.cl.enqueue_copy(self.device.queue, out_buf, f.emission, is_blocking=False)
        self.passes.remodulate(f.final, f.albedo, self.buffers.depth[f.cur], out_buf, self.settings,
                               out_holds_emission=f.emission is not None, accumulated=f.albedo_accumulated,
                               energy=f.energy)
        if half:
            self.passes.to_half(out_buf, f.final, 3 * self.n)
            out_buf = f.final
        out = np.empty((self.height, self.width, 3), np.float16 if half else np.float32)
        self.device.cl.enqueue_copy(self.device.queue, out, out_buf, is_blocking=True)
        return out

    # -- helpers ----------------------------------------------------------------------------------
    def _read_plane(self, buf, plane: int) -> np.ndarray:
        out = np.empty((self.height, self.width), np.float32)
        with device_errors("reading back a debug output"):
            self.device.cl.enqueue_copy(self.device.queue, out, buf, src_offset=plane * 4 * self.n, is_blocking=True)
        return out


@dataclass
class _Frame:
    """The buffer roles of the frame being denoised."""

    cur: int
    prev: int
    albedo: object
    emission: object  # the host's (H,W,3) float32 emission (uploaded twice), or None
    has_ids: bool
    has_motion: bool
    albedo_accumulated: bool = False
    illum: object = None
    free: object = None
    integ: object = None
    other: object = None
    final: object = None
    final_var: object = None
    energy: object = None  # the energy buffer when this frame is corrected
    reshade: object = None  # the re-shaded samples' luminances (host, Reshade.luminances; antilag_reshade), or None


def denoise_sequence(frames, settings: DenoiserSettings | None = None, device: Device | None = None):
    """Denoise an iterable of Frames in order; yields the (H,W,3) outputs. The Denoiser is created
    from the first frame's resolution; a resolution change raises ValueError naming the frame."""
    den = None
    for f in frames:
        if den is None:
            den = Denoiser(f.width, f.height, settings, device)
        elif (f.width, f.height) != (den.width, den.height):
            raise ValueError(f"frame {f.index}: resolution {f.width}x{f.height} differs from the sequence's "
                             f"{den.width}x{den.height}")
        yield den.denoise(f)
