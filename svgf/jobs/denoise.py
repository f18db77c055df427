"""``svgf denoise``: the streaming denoise loop over an EXR sequence.

`plan_denoise` resolves the inputs (`svgf.jobs.sequence`) and checks every output before any work
starts; `run_denoise` streams: one frame is denoised while a reader thread reads the next (never more
than the current frame and the next one in memory) and a writer thread writes the previous result;
``io_threads=N`` reads N frames ahead (and writes N behind) in parallel, for fast GPU denoisers.

Outputs are written to ``<name>.part`` and renamed when complete; after the run, also after any error,
no ``.part`` of the job's outputs is left. Half outputs are clamped to ±65504 (a warning per frame says
how many values were, and the summary the total). Errors name the argument (``aovs: ...``) or the file.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from denoiser.io.canonical import COMPRESSIONS, remove_part, write_image
from denoiser.io.header import MAX_DECODED_BYTES
from denoiser.io.preview import write_png
from denoiser.io.reader import read_aov_frame, read_frame
from denoiser.pipeline import AOVS, read_aovs
from svgf.jobs.args import parse_frames, parse_index_list
from svgf.jobs.sequence import SequenceError, check_output_dirs, check_outputs, lead_path, output_paths, resolve

log = logging.getLogger("svgf.sequence")


# --- the streaming loop ---------------------------------------------------------------------------------
@dataclass
class DenoiseSummary:
    frames: int = 0
    width: int = 0
    height: int = 0
    wall_s: float = 0.0
    read_s: float = 0.0  # reader thread busy (overlapped)
    write_s: float = 0.0  # writer thread busy (overlapped)
    denoise_s: float = 0.0  # main thread in Denoiser.denoise + AOV readback
    wait_read_s: float = 0.0  # main thread waiting for a frame: reading not hidden
    wait_write_s: float = 0.0  # main thread waiting for the writer
    setup_s: float = 0.0  # building the denoiser (device, kernel compilation): not part of the shares
    skipped: list[str] = field(default_factory=list)
    resets: list[int] = field(default_factory=list)
    sanitized: int = 0
    clamped: int = 0  # output values clamped to the half range (half outputs)
    outputs: list[str] = field(default_factory=list)

    @property
    def fps(self) -> float:
        return self.frames / self.run_s if self.run_s > 0 else 0.0

    @property
    def run_s(self) -> float:
        """Wall time without the denoiser's setup."""
        return max(self.wall_s - self.setup_s, 0.0)

    @property
    def io_share(self) -> float:
        """Share of the run (wall minus setup) not spent denoising: the I/O that was not hidden."""
        return 1.0 - self.denoise_s / self.run_s if self.run_s > 0 else 0.0

    def line(self) -> str:
        where = (os.path.dirname(self.outputs[0]) or ".") if self.outputs else "-"
        extra = ""
        if self.skipped:
            extra += f"; skipped {len(self.skipped)} missing"
        if self.sanitized:
            extra += f"; {self.sanitized} non-finite values replaced"
        if self.clamped:
            extra += f"; {self.clamped} output values clamped to the half range (±65504; --float keeps them)"
        return (f"denoised {self.frames} frames ({self.width}x{self.height}) in {self.wall_s:.2f} s "
                f"(setup {self.setup_s:.2f} s), {self.fps:.2f} fps: denoise {self.denoise_s:.2f} s, "
                f"read {self.read_s:.2f} s, "
                f"write {self.write_s:.2f} s (I/O not hidden: {self.io_share:.0%} of wall){extra} -> {where}")


@dataclass
class DenoiseJob:
    """Everything `run_denoise` needs; built by :func:`plan_denoise` from CLI-style arguments."""

    items: list[tuple[int, dict[str, Path]]]
    outputs: list[Path]
    previews: list[Path] | None = None
    aovs: tuple[str, ...] = ()
    half: bool = True
    compression: str = "zip"
    mapping: object = None
    reset_at: set[int] = field(default_factory=set)
    skipped: list[Path] = field(default_factory=list)
    max_decoded_bytes: int | None = MAX_DECODED_BYTES  # per input EXR, checked from its header


def plan_denoise(inputs: Mapping[str, str], output: str, frames: str | None = None,
                 aovs: str | Iterable[str] = (), preview: str | None = None, half: bool = True,
                 compression: str = "zip", mapping=None, reset_at=None, force: bool = False,
                 skip_missing: bool = False, max_decoded_bytes: int | None = MAX_DECODED_BYTES) -> DenoiseJob:
    """Resolve inputs and outputs and check them all before any work starts (SequenceError if bad).

    `max_decoded_bytes` limits each input EXR's decoded size (from its header, before decoding)."""
    if isinstance(aovs, str):
        aovs = [a.strip() for a in aovs.split(",") if a.strip()]
    bad = [a for a in aovs if a not in AOVS]
    if bad:
        raise SequenceError(f"aovs: {', '.join(bad)} unknown (choose from {', '.join(AOVS)})")
    if compression not in COMPRESSIONS:
        raise SequenceError(f"compression: {compression!r} is not one of {', '.join(COMPRESSIONS)}")
    if preview not in (None, "", "png"):
        raise SequenceError(f"preview: {preview!r} is not supported (png)")
    items, skipped = resolve(inputs, parse_frames(frames), skip_missing)
    outs = output_paths(output, items)
    previews = [p.with_suffix(".png") for p in outs] if preview else None
    all_inputs = [p for _, paths in items for p in paths.values()]
    check_output_dirs(outs + (previews or []), output)
    check_outputs(outs + (previews or []), all_inputs, force)
    return DenoiseJob(items, outs, previews, tuple(aovs), half, compression, mapping,
                      parse_index_list(reset_at, "reset_at"), skipped, max_decoded_bytes)


_END = object()


def _read_item(index: int, paths: dict[str, Path], mapping, log_key: str | None = None,
               max_decoded_bytes: int | None = MAX_DECODED_BYTES):
    if set(paths) == {"frame"}:
        return read_frame(paths["frame"], index=index, mapping=mapping, log_key=log_key,
                          max_decoded_bytes=max_decoded_bytes)
    return read_aov_frame(paths, index=index, mapping=mapping, log_key=log_key,
                          max_decoded_bytes=max_decoded_bytes)


def run_denoise(job: DenoiseJob, make_denoiser: Callable[[int, int], object], progress: bool = False,
                on_frame: Callable[[int], None] | None = None, io_threads: int = 1) -> DenoiseSummary:
    """Denoise `job`'s frames in order, streaming: read ahead, write behind, on background threads.

    `io_threads` readers decode the next frames in parallel (and as many writers encode finished
    ones): at most the frame being denoised plus `io_threads` more are in memory. 1 (the default)
    is "one frame in memory, the next one being read"; more helps when decoding a frame takes longer
    than denoising it and there are cores to spare (a GPU denoiser on a many-core host).

    `make_denoiser(width, height)` builds the denoiser for the first frame's resolution (an object with
    ``denoise(frame)``, ``reset()``, and ``variance()`` / ``history_length()`` if AOVs are asked for).
    FrameFormatError / SequenceError name the file that was wrong; outputs written so far stay.
    """
    if io_threads < 1:
        raise SequenceError(f"io_threads: {io_threads} must be >= 1")
    summ = DenoiseSummary(skipped=[str(p) for p in job.skipped])
    stop = threading.Event()
    tokens = threading.Semaphore(io_threads)  # frames the readers may hold beyond the one being denoised
    ready: dict[int, tuple] = {}
    cond = threading.Condition()
    cursor = [0]
    write_q: queue.Queue = queue.Queue(maxsize=io_threads)
    times = {"read": 0.0, "write": 0.0}
    lock = threading.Lock()
    log_key = f"sequence-{id(job)}-{time.monotonic_ns()}"  # the mapping line once per run (and on change)
    n = len(job.items)

    def reader():
        while True:
            tokens.acquire()
            with cond:
                k = cursor[0]
                if stop.is_set() or k >= n:
                    tokens.release()  # let the other readers see the end too
                    return
                cursor[0] += 1
            i, paths = job.items[k]
            t = time.perf_counter()
            try:
                fr = _read_item(i, paths, job.mapping, log_key, job.max_decoded_bytes)
            except BaseException as exc:  # handed to the main thread, which raises it in frame order
                fr = exc
            with cond:
                times["read"] += time.perf_counter() - t
                ready[k] = (i, paths, fr)
                cond.notify_all()

    write_err: list[BaseException] = []

    def writer():
        while True:
            item = write_q.get()
            if item is _END:
                return
            if write_err:
                continue
            out, rgb, aovs, prev = item
            t = time.perf_counter()
            clamped = 0
            target = out
            try:
                clamped = write_image(out, rgb, aovs, half=job.half, compression=job.compression)
                if prev is not None:
                    target = prev
                    write_png(prev, rgb)
            except OSError as exc:  # disk full, permissions...: an error naming the file, not a traceback
                err = SequenceError(f"{target}: cannot be written ({exc.strerror or exc})")
                err.__cause__ = exc
                write_err.append(err)
            except BaseException as exc:
                write_err.append(exc)
            if clamped:
                log.warning("%s: %d values outside the half-float range clamped to ±65504 (NaN -> 0; "
                            "--float keeps them)", out, clamped)
            with lock:
                times["write"] += time.perf_counter() - t
                summ.clamped += clamped

    readers = [threading.Thread(target=reader, name=f"svgf-reader-{j}", daemon=True)
               for j in range(io_threads)]
    writers = [threading.Thread(target=writer, name=f"svgf-writer-{j}", daemon=True)
               for j in range(io_threads)]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n, unit="frame", dynamic_ncols=True, leave=False)
    t0 = time.perf_counter()
    for th in readers + writers:
        th.start()
    den = None
    first_src = None
    prev_index = None
    gaps = _gap_starts(job)
    try:
        for k in range(n):
            t = time.perf_counter()
            with cond:
                while k not in ready:
                    cond.wait()
                i, paths, fr = ready.pop(k)
            summ.wait_read_s += time.perf_counter() - t
            if isinstance(fr, BaseException):
                raise fr
            tokens.release()  # a reader may start on a further frame while this one is denoised
            src = lead_path(paths)
            if den is None:
                summ.width, summ.height, first_src = fr.width, fr.height, src
                t = time.perf_counter()
                den = make_denoiser(fr.width, fr.height)
                summ.setup_s = time.perf_counter() - t
            elif (fr.width, fr.height) != (summ.width, summ.height):
                raise SequenceError(f"{src}: resolution {fr.width}x{fr.height} differs from the sequence's "
                                    f"{summ.width}x{summ.height} (first frame {first_src}); a new resolution "
                                    f"needs a separate run")
            if prev_index is not None and (i in job.reset_at or i in gaps):
                den.reset()
                summ.resets.append(i)
                log.info("frame %d: history reset (%s)", i, "reset_at" if i in job.reset_at else "gap")
            summ.sanitized += fr.sanitized
            t = time.perf_counter()
            rgb = den.denoise(fr)
            aov = read_aovs(den, job.aovs)
            summ.denoise_s += time.perf_counter() - t
            del fr
            if write_err:
                raise write_err[0]
            t = time.perf_counter()
            write_q.put((job.outputs[k], rgb, aov, job.previews[k] if job.previews else None))
            summ.wait_write_s += time.perf_counter() - t
            summ.outputs.append(str(job.outputs[k]))
            summ.frames += 1
            prev_index = i
            if bar is not None:
                bar.update(1)
            if on_frame is not None:
                on_frame(i)
    finally:
        stop.set()
        for _ in readers:
            tokens.release()
        # let the writers finish the frames already denoised (also after an error), then stop them
        t = time.perf_counter()
        for _ in writers:
            write_q.put(_END)
        for th in writers:
            th.join()
        summ.wait_write_s += time.perf_counter() - t
        for p in job.outputs + (job.previews or []):  # complete outputs were renamed: any .part is a leftover
            remove_part(p)
        if bar is not None:
            bar.close()
    if write_err:
        raise write_err[0]
    summ.wall_s = time.perf_counter() - t0
    summ.read_s, summ.write_s = times["read"], times["write"]
    return summ


def _gap_starts(job: DenoiseJob) -> set[int]:
    """Indices that follow a skipped (missing) frame: their history must not come from before the gap."""
    if not job.skipped:
        return set()
    idx = [i for i, _ in job.items]
    return {b for a, b in zip(idx, idx[1:], strict=False) if b != a + 1}


def make_denoiser_factory(settings=None, device: str | None = None, reference: bool = False,
                          preset: str = "realtime"):
    """`make_denoiser(width, height)` for `run_denoise`: a denoiser of `preset` (realtime: the OpenCL
    `Denoiser`; quality: OIDN + the stabiliser), or with `reference` the numpy twin of realtime."""

    def make(width: int, height: int):
        import denoiser as pkg
        from denoiser.stabilize import make_denoiser

        if reference:
            return pkg.ReferenceDenoiser(width, height, settings)
        return make_denoiser(width, height, preset, settings, device or None)

    return make


__all__ = ["plan_denoise", "run_denoise", "DenoiseJob", "DenoiseSummary", "make_denoiser_factory"]
