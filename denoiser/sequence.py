"""Frame sequences on disk and the streaming denoise loop behind ``svgf denoise``.

Patterns: ``frame_####.exr`` (as many digits as ``#``, more allowed), ``frame_%04d.exr`` / ``%d``, a
single file, or a folder holding one numbered sequence. ``frames="1-100"`` (also ``"1-100:2"``,
``"1,5,9-12"``) lists the indices; without it the pattern is matched on disk and a gap in the
numbers counts as a missing frame.

The loop streams: one frame is denoised while a reader thread reads the next (never more than the
current frame and the next one in memory) and a writer thread writes the previous result;
``io_threads=N`` reads N frames ahead (and writes N behind) in parallel, for fast GPU denoisers.

Outputs are written to ``<name>.part`` and renamed when complete; after the run, also after any error,
no ``.part`` of the job's outputs is left. Half outputs are clamped to ±65504 (a warning per frame says
how many values were, and the summary the total).
"""

from __future__ import annotations

import logging
import os
import queue
import re
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from denoiser.io.canonical import COMPRESSIONS, FrameFormatError, remove_part, write_image
from denoiser.io.header import MAX_DECODED_BYTES
from denoiser.io.preview import write_png
from denoiser.io.reader import read_aov_frame, read_frame

log = logging.getLogger("svgf.sequence")

_PLACEHOLDER = re.compile(r"#+|%(0?\d*)d")
AOVS = ("variance", "history")


class SequenceError(ValueError):
    """A sequence that cannot be processed as asked: missing frame, resolution change, would overwrite..."""


# --- patterns -----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FramePattern:
    """``render/frame_####.exr``: a path with at most one frame-number placeholder."""

    text: str

    def __post_init__(self):
        if len(_PLACEHOLDER.findall(os.path.basename(self.text))) > 1:
            raise SequenceError(f"{self.text}: more than one frame-number placeholder (#### or %04d)")
        if _PLACEHOLDER.search(os.path.dirname(self.text)):
            raise SequenceError(f"{self.text}: the frame-number placeholder must be in the file name")

    @property
    def is_sequence(self) -> bool:
        return _PLACEHOLDER.search(self.text) is not None

    def _match(self) -> re.Match:
        return _PLACEHOLDER.search(self.text)

    @property
    def width(self) -> int:
        m = self._match()
        if m.group(0).startswith("#"):
            return len(m.group(0))
        return int(m.group(1) or 0)

    def path(self, index: int) -> Path:
        if not self.is_sequence:
            return Path(self.text)
        m = self._match()
        num = f"{index:0{self.width}d}" if self.width else str(index)
        return Path(self.text[:m.start()] + num + self.text[m.end():])

    def scan(self) -> dict[int, Path]:
        """Frame index -> path of every file on disk that matches."""
        if not self.is_sequence:
            p = Path(self.text)
            return {single_index(p): p} if p.exists() else {}
        folder = Path(os.path.dirname(self.text) or ".")
        name = os.path.basename(self.text)
        nm = _PLACEHOLDER.search(name)
        width = self.width
        rx = re.compile(re.escape(name[:nm.start()]) + r"(\d{" + str(max(width, 1)) + r",})"
                        + re.escape(name[nm.end():]) + "$")
        found: dict[int, Path] = {}
        if not folder.is_dir():
            return found
        for entry in os.scandir(folder):
            mm = rx.match(entry.name)
            if mm:
                found.setdefault(int(mm.group(1)), Path(os.path.join(os.path.dirname(self.text), entry.name)))
        return dict(sorted(found.items()))

    def __str__(self) -> str:
        return self.text


def infer_pattern(folder: str | os.PathLike, suffix: str = ".exr") -> str:
    """The one numbered sequence in `folder` (``render/`` -> ``render/shot_####.exr``); SequenceError if
    there is none or there are several."""
    groups: dict[tuple[str, int], int] = {}
    for entry in os.scandir(folder):
        if not entry.name.lower().endswith(suffix) or entry.name.endswith(".part"):
            continue
        m = re.fullmatch(r"(.*?)(\d+)", entry.name[: -len(suffix)])
        if m:
            key = (m.group(1), len(m.group(2)))
            groups[key] = groups.get(key, 0) + 1
    if not groups:
        raise SequenceError(f"{folder}: no numbered {suffix} files in this folder")
    if len(groups) > 1:
        found = ", ".join(f"{p}{'#' * w}{suffix} ({n} files)" for (p, w), n in sorted(groups.items()))
        raise SequenceError(f"{folder}: several sequences in this folder ({found}); give a pattern")
    (prefix, width), = groups
    return os.path.join(os.fspath(folder), prefix + "#" * width + suffix)


def single_index(path: Path) -> int:
    """The frame number at the end of a file's stem (``shot_0042.exr`` -> 42), else 0."""
    m = re.search(r"(\d+)$", Path(path).stem)
    return int(m.group(1)) if m else 0


def parse_frames(spec: str | None) -> list[int] | None:
    """``"1-100"``, ``"1-100:2"``, ``"1,5,9-12"`` -> sorted unique indices; None stays None."""
    if spec is None or str(spec).strip() == "":
        return None
    out: set[int] = set()
    for part in str(spec).split(","):
        part = part.strip()
        m = re.fullmatch(r"(-?\d+)(?:\s*-\s*(-?\d+)(?::(\d+))?)?", part)
        if not m:
            raise SequenceError(f"--frames: {part!r} is not N, A-B or A-B:STEP")
        a = int(m.group(1))
        b = int(m.group(2)) if m.group(2) is not None else a
        step = int(m.group(3) or 1)
        if b < a or step < 1:
            raise SequenceError(f"--frames: {part!r} is an empty range")
        out.update(range(a, b + 1, step))
    return sorted(out)


def parse_index_list(spec: str | Iterable[int] | None) -> set[int]:
    """``"1,50"`` or ``"1-3,50"`` -> {1, 2, 3, 50} (for --reset-at and --sheet-frames)."""
    if spec is None:
        return set()
    if not isinstance(spec, str):
        return {int(v) for v in spec}
    return set(parse_frames(spec) or [])


def resolve(patterns: Mapping[str, str], frames: list[int] | None = None,
            skip_missing: bool = False) -> tuple[list[tuple[int, dict[str, Path]]], list[Path]]:
    """The frames to process: ([(index, {key: path})], [missing paths skipped]).

    `patterns` maps a source key (``"frame"`` or a field such as ``"color"``) to a pattern; the first of
    ``frame``/``color`` (else any) drives the scan. SequenceError names the first missing file unless
    `skip_missing`.
    """
    pats = {k: FramePattern(infer_pattern(v) if os.path.isdir(v) else str(v))
            for k, v in patterns.items() if v is not None}
    if not pats:
        raise SequenceError("no input given")
    lead_key = next((k for k in ("frame", "color") if k in pats), next(iter(pats)))
    lead = pats[lead_key]
    if frames is None:
        found = lead.scan()
        if not found:
            raise SequenceError(f"{lead}: no such file" if not lead.is_sequence
                                else f"{lead}: no files match this pattern")
        idx = list(found)
        wanted = list(range(idx[0], idx[-1] + 1)) if lead.is_sequence else idx
    else:
        wanted = frames if lead.is_sequence else frames[:1]
    out, missing = [], []
    for i in wanted:
        paths = {k: p.path(i) for k, p in pats.items()}
        gone = [p for p in paths.values() if not p.exists()]
        if gone:
            if not skip_missing:
                raise SequenceError(f"{gone[0]}: frame {i} is missing "
                                    "(pass --skip-missing to go on without it)")
            missing.extend(gone)
            continue
        out.append((i, paths))
    if not out:
        raise SequenceError(f"{lead}: none of the requested frames exist")
    return out, missing


def output_paths(output: str, items: list[tuple[int, dict[str, Path]]], suffix: str = ".exr") -> list[Path]:
    """One output path per frame: OUTPUT is a pattern (``out/den_####.exr``), a file (one frame only),
    or a folder (the input's file name is kept)."""
    pat = FramePattern(output)
    if pat.is_sequence:
        return [pat.path(i) for i, _ in items]
    if output.lower().endswith(suffix):
        if len(items) > 1:
            raise SequenceError(f"{output}: names one file but there are {len(items)} frames; "
                                f"use a pattern (out/frame_####{suffix}) or a folder")
        return [Path(output)]
    out = []
    for _, paths in items:
        src = paths.get("frame") or paths.get("color") or next(iter(paths.values()))
        out.append(Path(output) / (src.stem + suffix))
    return out


def check_output_dirs(outputs: Iterable[Path], output: str) -> None:
    """Every output can be written: its folder is a folder (or can be made, under a writable one) and the
    output is not itself a folder. SequenceError names the path and the -o value."""
    seen: set[Path] = set()
    for p in outputs:
        if p.is_dir():
            raise SequenceError(f"{p}: is a folder, expected an output file path (-o {output}; a folder, a "
                                "pattern out/frame_####.exr or one .exr file)")
        if p.parent in seen:
            continue
        seen.add(p.parent)
        anc = p.parent
        while not os.path.lexists(anc) and anc.parent != anc:
            anc = anc.parent
        if os.path.lexists(anc) and not anc.is_dir():
            raise SequenceError(f"{anc}: is a file, expected a folder to write the outputs in (-o {output})")
        if anc.is_dir() and not os.access(anc, os.W_OK | os.X_OK):
            raise SequenceError(f"{anc}: folder is not writable, expected one the outputs can be written in "
                                f"(-o {output})")


def check_outputs(outputs: Iterable[Path], inputs: Iterable[Path], force: bool) -> None:
    """Never overwrite an input; an existing output needs `force`."""
    ins = {os.path.realpath(p) for p in inputs}
    seen = set()
    for p in outputs:
        rp = os.path.realpath(p)
        if rp in ins:
            raise SequenceError(f"{p}: is an input file; refusing to overwrite it (choose another -o)")
        if rp in seen:
            raise SequenceError(f"{p}: two frames would be written to this file")
        seen.add(rp)
        if p.exists() and not force:
            raise SequenceError(f"{p}: already exists (pass --force to overwrite)")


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
        raise SequenceError(f"--aov: {', '.join(bad)} unknown (choose from {', '.join(AOVS)})")
    if compression not in COMPRESSIONS:
        raise SequenceError(f"--compression: {compression!r} is not one of {', '.join(COMPRESSIONS)}")
    if preview not in (None, "", "png"):
        raise SequenceError(f"--preview: {preview!r} is not supported (png)")
    items, skipped = resolve(inputs, parse_frames(frames), skip_missing)
    outs = output_paths(output, items)
    previews = [p.with_suffix(".png") for p in outs] if preview else None
    all_inputs = [p for _, paths in items for p in paths.values()]
    check_output_dirs(outs + (previews or []), output)
    check_outputs(outs + (previews or []), all_inputs, force)
    return DenoiseJob(items, outs, previews, tuple(aovs), half, compression, mapping,
                      parse_index_list(reset_at), skipped, max_decoded_bytes)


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
        raise SequenceError(f"--io-threads: {io_threads} must be >= 1")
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
            src = paths.get("frame") or paths.get("color") or next(iter(paths.values()))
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
                log.info("frame %d: history reset (%s)", i, "--reset-at" if i in job.reset_at else "gap")
            summ.sanitized += fr.sanitized
            t = time.perf_counter()
            rgb = den.denoise(fr)
            aov = {}
            if "variance" in job.aovs:
                aov["variance"] = den.variance()
            if "history" in job.aovs:
                aov["history"] = den.history_length()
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


def make_denoiser_factory(settings=None, device: str | None = None, reference: bool = False):
    """`make_denoiser(width, height)` for `run_denoise`: the OpenCL `Denoiser` or the numpy reference."""

    def make(width: int, height: int):
        import denoiser as pkg

        kw = {}
        if settings is not None:
            kw["settings"] = settings
        if reference:
            return pkg.ReferenceDenoiser(width, height, **kw)
        from denoiser.device import Device

        dev = Device.select(device) if device else None
        return pkg.Denoiser(width, height, device=dev, **kw)

    return make


__all__ = ["FramePattern", "SequenceError", "FrameFormatError", "parse_frames", "resolve", "output_paths",
           "check_outputs", "check_output_dirs", "plan_denoise", "run_denoise", "DenoiseJob", "DenoiseSummary",
           "make_denoiser_factory"]
