"""`Denoiser`: orchestration of the OpenCL passes (DESIGN §4), and `denoise_sequence`.

Per frame: upload -> demodulate -> outlier removal -> back projection + temporal accumulation ->
variance -> N à-trous iterations (iteration `feedback_tap` becomes the colour history) ->
remodulate -> read back.

Device memory (planar buffers, n = W*H): two scratch colour buffers (3n float, one doubles as the
upload staging area), two variance planes that first hold the motion vectors, the colour history
(3n float), two moment buffers (m1, m2, length), two G-buffers (depth float, normal half3, id uint:
current and previous) and, once a frame brings them, albedo and emission (half3): 96 bytes per pixel,
102 with albedo, 108 with albedo and emission.
"""

from __future__ import annotations

import logging

import numpy as np

from denoiser.device import Device
from denoiser.frame import Frame
from denoiser.passes import Passes
from denoiser.settings import DenoiserSettings

log = logging.getLogger("svgf.denoiser")


class Denoiser:
    """Temporal-spatial SVGF denoiser for one stream of frames at a fixed resolution.

    ``denoise(frame)`` returns the clean (H,W,3) float32 image and updates the history; ``reset()``
    drops the history (use it at camera cuts). A new resolution needs a new Denoiser.
    """

    def __init__(self, width: int, height: int, settings: DenoiserSettings | None = None,
                 device: Device | None = None):
        if not (isinstance(width, (int, np.integer)) and isinstance(height, (int, np.integer))) or width < 1 \
                or height < 1:
            raise ValueError(f"width, height: expected positive ints, got {width!r} x {height!r}")
        self.width, self.height = int(width), int(height)
        self.settings = settings if settings is not None else DenoiserSettings()
        if not isinstance(self.settings, DenoiserSettings):
            raise ValueError(f"settings: expected DenoiserSettings, got {type(self.settings).__name__}")
        self.device = device if device is not None else Device.default()
        self.passes = Passes(self.device, self.width, self.height, self.settings)
        cl, ctx = self.device.cl, self.device.context
        n = self.n = self.width * self.height
        rw = cl.mem_flags.READ_WRITE
        self._buffers: list = []

        def buf(nbytes):
            b = cl.Buffer(ctx, rw, size=max(int(nbytes), 4))
            self._buffers.append(b)
            return b

        # three colour buffers (3n float): the history (feedback tap output) and two scratch ones,
        # whichever they are this frame; the second scratch one doubles as the upload staging area
        self._colour = [buf(12 * n), buf(12 * n), buf(12 * n)]
        self._hist = self._colour[2]
        align = max(self.device.device.mem_base_addr_align // 8, 4)
        off = -(-4 * n // align) * align
        self._vbuf = buf(off + 4 * n)  # holds the motion vectors (8n bytes) until accumulation is done
        self._var = [self._vbuf.get_sub_region(0, 4 * n), self._vbuf.get_sub_region(off, 4 * n)]
        self._mom = [buf(12 * n), buf(12 * n)]  # m1, m2, history length
        self._depth = [buf(4 * n), buf(4 * n)]
        self._normal = [buf(6 * n), buf(6 * n)]
        self._ids = [buf(4 * n), buf(4 * n)]
        self._buf = buf
        self._albedo = self._emission = None  # allocated by the first frame that has them
        self._cur = 0
        self._has_history = False
        self._had_ids = False
        self._last_var = None
        self.frames = 0

    # -- public API -------------------------------------------------------------------------------
    def memory_bytes(self) -> int:
        """Device memory held by this denoiser (all buffers)."""
        return int(sum(b.size for b in self._buffers))

    def reset(self) -> None:
        """Drop the temporal history: the next frame starts fresh (history length 0)."""
        self._has_history = False

    def history_length(self) -> np.ndarray:
        """(H,W) float32 history length of the last denoised frame (0 = disoccluded/sky)."""
        if self.frames == 0:
            return np.zeros((self.height, self.width), np.float32)
        return self._read_plane(self._mom[1 - self._cur], 2)

    def variance(self) -> np.ndarray:
        """(H,W) float32 luminance variance of the last frame after filtering (debug AOV)."""
        if self.frames == 0:
            return np.zeros((self.height, self.width), np.float32)
        if self._last_var is None:
            m = self._read_plane(self._mom[1 - self._cur], 0), self._read_plane(self._mom[1 - self._cur], 1)
            return np.maximum(m[1] - m[0] * m[0], 0).astype(np.float32)
        return self._read_plane(self._last_var, 0)

    def denoise(self, frame: Frame) -> np.ndarray:
        """Denoise one frame (the next in the stream) and return (H,W,3) float32 linear radiance."""
        if not isinstance(frame, Frame):
            raise ValueError(f"frame: expected a denoiser.Frame, got {type(frame).__name__}")
        frame.validate(self.height, self.width)
        s, p, q, cl = self.settings, self.passes, self.device.queue, self.device.cl
        g = frame.gbuffer
        cur, prev = self._cur, 1 - self._cur
        c0, c1 = (b for b in self._colour if b is not self._hist)
        stage = c1
        keep = []  # host arrays of the non-blocking uploads stay alive until the final read

        def upload(dst, arr):
            a = np.ascontiguousarray(arr)
            keep.append(a)
            cl.enqueue_copy(q, dst, a, is_blocking=False)

        albedo = emission = None
        if s.demodulate and g.albedo is not None:
            if self._albedo is None:
                self._albedo = self._buf(6 * self.n)
            albedo = self._albedo
        if g.emission is not None:
            if self._emission is None:
                self._emission = self._buf(6 * self.n)
            emission = self._emission
        if albedo is not None:
            upload(stage, g.albedo)
            p.pack_half3(stage, albedo)
        if emission is not None:
            upload(stage, g.emission)
            p.pack_half3(stage, emission)
        upload(stage, g.normal)
        p.pack_half3(stage, self._normal[cur])
        upload(self._depth[cur], g.depth)
        has_ids = g.object_id is not None
        if has_ids:
            upload(self._ids[cur], g.object_id)
        upload(stage, frame.color)
        p.demodulate(stage, albedo, emission, self._depth[cur], c0, s)
        illum, free = c0, c1
        if s.outlier_removal:
            p.outlier_removal(illum, self._depth[cur], free, s)
            illum, free = free, illum
        motion = None
        if g.motion is not None:
            upload(self._vbuf, g.motion)
            motion = self._vbuf
        has_history = self._has_history and s.temporal
        p.temporal_accumulate(illum, motion, self._depth[cur], self._normal[cur], self._ids[cur] if has_ids else None,
                              self._depth[prev], self._normal[prev],
                              self._ids[prev] if (has_ids and self._had_ids) else None, self._hist,
                              self._mom[prev], free, self._mom[cur], has_history, s)
        integ, other = free, illum  # `other` (the current illumination) is dead from here on
        tap = s.effective_feedback_tap
        if tap < 0:  # history = unfiltered accumulated colour: swap roles instead of copying
            self._hist, integ = integ, self._hist
            src = self._hist
        else:
            src = integ
        if s.effective_iterations == 0:
            final, final_var = src, None
        else:
            p.estimate_variance(src, self._mom[cur], self._depth[cur], self._normal[cur], other, self._var[1], s)
            cin, vin = other, self._var[1]
            scratch = [integ, other]
            for it in range(s.effective_iterations):
                if it == tap:
                    cout = self._hist
                else:
                    cout = scratch[0] if scratch[0] is not cin else scratch[1]
                vout = self._var[0] if vin is self._var[1] else self._var[1]
                p.atrous(cin, vin, self._depth[cur], self._normal[cur], cout, vout, 1 << it, s)
                cin, vin = cout, vout
            final, final_var = cin, vin
        out_buf = integ if integ is not final else other
        p.remodulate(final, albedo, emission, self._depth[cur], out_buf, s)
        out = np.empty((self.height, self.width, 3), np.float32)
        cl.enqueue_copy(q, out, out_buf, is_blocking=True)
        keep.clear()  # the blocking read above finished every queued upload
        self._last_var = final_var
        self._had_ids = has_ids
        self._has_history = True
        self._cur = prev
        self.frames += 1
        return out

    # -- helpers ----------------------------------------------------------------------------------
    def _read_plane(self, buf, plane: int) -> np.ndarray:
        out = np.empty((self.height, self.width), np.float32)
        self.device.cl.enqueue_copy(self.device.queue, out, buf, src_offset=plane * 4 * self.n, is_blocking=True)
        return out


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
