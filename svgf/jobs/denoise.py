"""``svgf denoise``: the streaming denoise loop over an EXR sequence.

`plan_denoise` resolves the inputs (`svgf.jobs.sequence`), finds the colours to denoise (every Blender
view layer asked for, `svgf.jobs.outputs`) and checks every output before any work starts; `run_denoise`
streams: one frame is denoised while a reader thread reads the next (never more than the current frame
and the next one in memory) and a writer thread writes the previous result; ``io_threads=N`` reads N
frames ahead (and writes N behind) in parallel, for fast GPU denoisers.

Output modes (docs/outputs.md): ``rgb`` writes the denoised ``R G B`` (+ AOVs) in the source's data and
display windows; ``layer`` and ``replace`` write a copy of the source EXR (every other channel, attribute
and window kept bit for bit) that gains ``<layer>.Denoised.R/G/B`` or whose colour is replaced.
An ``-o`` ending in ``.tif``/``.tiff``, ``.hdr`` or ``.png`` writes the denoised colour in that format
instead (:func:`denoiser.io.images.write_output`: float32 TIFF, RGBE, 16-bit display-referred PNG; rgb only).

Outputs are written to ``<name>.part`` and renamed when complete; after the run, also after any error,
no ``.part`` of the job's outputs is left. Half outputs are clamped to ±65504 (a warning per frame says
how many values were, and the summary the total). Errors name the argument (``aovs: ...``) or the file.

Setup time counts building each denoiser and, for the OpenCL ones, a warm-up denoise of the first frame
(then dropped with ``reset()``): the device compiles its kernels on their first launch, so the fps that
the summary prints is the steady state.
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

import numpy as np

from denoiser.io.canonical import COMPRESSIONS, RESHADE_BLOCK, remove_part, to_half, write_image
from denoiser.io.exr import read_exr
from denoiser.io.header import MAX_DECODED_BYTES, check_decode_budget
from denoiser.io.images import INSTALL_HINT, output_format, write_output
from denoiser.io.layout import parse_mapping
from denoiser.io.preview import PreviewLook, resolve_look, write_png
from denoiser.io.reader import read_aov_frame, read_frame
from denoiser.io.writer import windows, write_edited_copy
from denoiser.pipeline import AOVS, denoises_half, read_aovs
from svgf.jobs.args import parse_frames, parse_index_list
from svgf.jobs.outputs import (
    OUTPUT_MODES,
    LayerTarget,
    check_copy_source,
    mapping_for_layer,
    per_layer_paths,
    plan_targets,
)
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
    denoise_s: float = 0.0  # main thread in Denoiser.denoise + AOV readback (steady state: after the warm-up)
    wait_read_s: float = 0.0  # main thread waiting for a frame: reading not hidden
    wait_write_s: float = 0.0  # main thread waiting for the writer
    setup_s: float = 0.0  # building the denoisers and warming them up (kernel builds): not part of the shares
    warmed: bool = False  # whether setup includes a warm-up denoise of the first frame
    layers: list[str] = field(default_factory=list)  # the view layers denoised (Blender input)
    output_mode: str = "rgb"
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
        """Wall time without the denoisers' setup (building, warm-up)."""
        return max(self.wall_s - self.setup_s, 0.0)

    @property
    def io_share(self) -> float:
        """Share of the run (wall minus setup) not spent denoising: the I/O that was not hidden."""
        return 1.0 - self.denoise_s / self.run_s if self.run_s > 0 else 0.0

    def line(self) -> str:
        where = "-"
        if self.outputs:  # the folder that holds them all (several layers' folders: their parent)
            where = os.path.commonpath([os.path.dirname(os.path.abspath(p)) for p in self.outputs])
            rel = os.path.relpath(where)
            where = rel if not rel.startswith("..") else where
        extra = ""
        if self.skipped:
            extra += f"; skipped {len(self.skipped)} missing"
        if self.sanitized:
            extra += f"; {self.sanitized} non-finite values replaced"
        if self.clamped:
            extra += f"; {self.clamped} output values clamped to the half range (±65504; --float keeps them)"
        what = f"{self.frames} frames ({self.width}x{self.height})"
        if len(self.layers) > 1:
            what += f" x {len(self.layers)} layers"
        setup = "setup incl. kernel build and a warm-up frame" if self.warmed else "setup"
        return (f"denoised {what} in {self.wall_s:.2f} s ({setup} {self.setup_s:.2f} s), "
                f"{self.fps:.2f} fps: denoise {self.denoise_s:.2f} s, read {self.read_s:.2f} s, "
                f"write {self.write_s:.2f} s (I/O not hidden: {self.io_share:.0%} of wall without setup)"
                f"{extra} -> {where}")


@dataclass
class DenoiseJob:
    """Everything `run_denoise` needs; built by :func:`plan_denoise` from CLI-style arguments.

    `outputs[k]` is frame k's EXR (rgb mode with several layers: the first layer's; `layer_outputs` has
    each layer's). `targets` are the colours denoised in each frame (one per Blender view layer)."""

    items: list[tuple[int, dict[str, Path]]]
    outputs: list[Path]
    previews: list[Path] | None = None
    aovs: tuple[str, ...] = ()
    half: bool = True  # rgb: half (else float); layer/replace: the source colour's type (else float)
    compression: str | None = None  # None: zip (rgb), the source's (layer/replace; lossy ones: zip)
    mapping: object = None
    reset_at: set[int] = field(default_factory=set)
    skipped: list[Path] = field(default_factory=list)
    max_decoded_bytes: int | None = MAX_DECODED_BYTES  # per input EXR, checked from its header
    output_mode: str = "rgb"
    targets: list[LayerTarget] | None = None  # None: one colour, as the reader finds it
    colour_key: str = "frame"  # which input file holds the colour (the file a copy is made of)
    layer_outputs: dict | None = None  # rgb mode: layer -> its EXR per frame
    layer_previews: dict | None = None  # layer -> its PNG per frame
    notes: list[str] = field(default_factory=list)  # what was found (view layers), for the user
    look: PreviewLook | None = None  # the previews' (and PNG outputs') OCIO view (None: Reinhard + sRGB)
    image_format: str | None = None  # "tiff", "hdr", "png": outputs written through OpenImageIO; None: EXR
    reshade_block: int | None = RESHADE_BLOCK  # canonical inputs' re-shaded samples read per block (None: not)

    def layer_names(self) -> list[str | None]:
        return [t.layer for t in self.targets] if self.targets else [None]

    def half_colour(self) -> bool:
        """Whether every denoised colour this job writes is stored as half (so the denoiser may return it
        converted): EXR outputs in half, and no previews (those are made from the float colour)."""
        if not self.half or self.image_format is not None or self.previews or self.layer_previews:
            return False
        if self.output_mode == "rgb":
            return True
        replace = self.output_mode == "replace"
        return bool(self.targets) and all((t.replace_type if replace else t.read_type) == "half"
                                          for t in self.targets)

    def mapping_for(self, layer: str | None):
        """The reader's mapping for one view layer (None: the job's mapping as given)."""
        if layer is None:
            return self.mapping
        return {**mapping_for_layer(parse_mapping(self.mapping), layer, self.layer_names()), "layer": (layer,)}

    def files(self, positions: Iterable[int] | None = None) -> list[Path]:
        """Every file the job writes; with `positions`, those of the frames at these positions of `items`."""
        keep = None if positions is None else set(positions)
        lists = [self.outputs, *(self.layer_outputs or {}).values(), *(self.layer_previews or {}).values(),
                 self.previews or []]
        out = [p for paths in lists for k, p in enumerate(paths) if keep is None or k in keep]
        return list(dict.fromkeys(out))


def plan_denoise(inputs: Mapping[str, str], output: str, frames: str | None = None,
                 aovs: str | Iterable[str] = (), preview: str | None = None, half: bool = True,
                 compression: str | None = None, mapping=None, reset_at=None, force: bool = False,
                 skip_missing: bool = False, max_decoded_bytes: int | None = MAX_DECODED_BYTES,
                 output_mode: str | None = None, layers: str | Iterable[str] | None = None,
                 ocio_config: str | None = None, view: str | None = None,
                 reshade_block: int | None = RESHADE_BLOCK) -> DenoiseJob:
    """Resolve inputs and outputs and check them all before any work starts (SequenceError if bad).

    `output_mode`: ``rgb``, ``layer`` or ``replace`` (None: ``layer`` for Blender multilayer input, else
    ``rgb``). `layers`: ``all`` or None (every Blender view layer that has the needed passes) or names.
    `compression` None: ZIP for rgb, the source's for copies. `max_decoded_bytes` limits each input EXR's
    decoded size (from its header, before decoding). Previews: `ocio_config` and `view` name an OCIO
    view; without them Blender input uses Blender's config (AgX, else Filmic) when one is installed, and
    anything else Reinhard + sRGB.

    An `output` ending in ``.tif``/``.tiff`` (32-bit float, linear), ``.hdr`` (RGBE, linear) or ``.png``
    (16-bit, display-referred through the previews' look) writes that format (rgb mode only, no AOVs;
    docs/outputs.md)."""
    if isinstance(aovs, str):
        aovs = [a.strip() for a in aovs.split(",") if a.strip()]
    bad = [a for a in aovs if a not in AOVS]
    if bad:
        raise SequenceError(f"aovs: {', '.join(bad)} unknown (choose from {', '.join(AOVS)})")
    if compression is not None and compression not in COMPRESSIONS:
        raise SequenceError(f"compression: {compression!r} is not one of {', '.join(COMPRESSIONS)}")
    if preview not in (None, "", "png"):
        raise SequenceError(f"preview: {preview!r} is not supported (png)")
    if output_mode is not None and output_mode not in OUTPUT_MODES:
        raise SequenceError(f"output_mode: {output_mode!r} is not one of {', '.join(OUTPUT_MODES)}")
    try:
        parsed = parse_mapping(mapping)
    except ValueError as exc:
        raise SequenceError(str(exc)) from exc
    image_format = _image_format(output)
    if image_format is not None:
        _check_image_output(output, image_format, output_mode, aovs, compression, preview)
    items, skipped = resolve(inputs, parse_frames(frames), skip_missing)
    outs = output_paths(output, items, Path(output).suffix.lower() if image_format else ".exr")
    colour_key = "color" if "color" in items[0][1] else ("frame" if "frame" in items[0][1] else None)
    first = items[0][1].get(colour_key) if colour_key else None
    targets, notes, blender = None, [], False
    if first is not None and first.suffix.lower() == ".exr":
        check_decode_budget(first, max_decoded_bytes)  # before its layout is looked at, as the reader does
        targets, notes = plan_targets(first, parsed, layers, colour_file=colour_key == "color")
        blender = any(t.blender for t in targets)
    elif layers is not None and str(layers).strip().lower() != "all":
        raise SequenceError(f"layers: {first or 'the input'} is not a Blender multilayer EXR")
    mode = output_mode or ("layer" if blender and image_format is None else "rgb")
    look = None
    if preview or image_format == "png":
        try:
            look = resolve_look(ocio_config, view, blender=blender)
        except ValueError as exc:
            raise SequenceError(str(exc)) from exc
        what = "previews" if preview else "PNG outputs"
        notes.append(f"{what}: {look.describe() if look else 'Reinhard + sRGB (no OCIO config)'}")
    elif ocio_config or view:
        raise SequenceError(f"{'view' if view else 'ocio_config'}: previews are off (add --preview png); "
                            ".png outputs (-o out/####.png) use it too")
    if mode != "rgb":
        check_copy_source(first if first is not None else lead_path(items[0][1]), mode)
    names = [t.layer for t in targets] if targets else [None]
    layer_outputs = None
    if mode == "rgb" and len(names) > 1:
        layer_outputs = per_layer_paths(outs, targets)
    layer_previews = None
    previews = [p.with_suffix(".png") for p in outs] if preview else None
    if previews and len(names) > 1:
        layer_previews, previews = per_layer_paths(previews, targets), None
    job = DenoiseJob(items, outs if not layer_outputs else layer_outputs[names[0]], previews, tuple(aovs), half,
                     compression, mapping, parse_index_list(reset_at, "reset_at"), skipped, max_decoded_bytes,
                     mode, targets, colour_key or "frame", layer_outputs, layer_previews, notes, look,
                     image_format, reshade_block)
    all_inputs = [p for _, paths in items for p in paths.values()]
    check_output_dirs(job.files(), output)
    check_outputs(job.files(), all_inputs, force)
    return job


def _image_format(output: str) -> str | None:
    """The image format an ``-o`` names by its suffix (a pattern or one file), None for EXR or a folder."""
    if os.path.isdir(output):
        return None  # a folder keeps the input's names (.exr)
    return output_format(output)


TIFF_COMPRESSIONS = ("none", "zip")
"""--compression values a TIFF output takes (both lossless)."""


def _check_image_output(output: str, fmt: str, output_mode: str | None, aovs, compression: str | None,
                        preview: str | None) -> None:
    """What an image output (TIFF, .hdr, PNG) cannot do, refused by the argument's name."""
    try:
        import OpenImageIO  # noqa: F401
    except ImportError:
        raise SequenceError(f"output: -o {output}: {fmt.upper()} outputs are written with OpenImageIO "
                            f"({INSTALL_HINT}); .exr outputs need only the core install") from None
    if output_mode in ("layer", "replace"):
        raise SequenceError(f"output_mode: {output_mode} writes a copy of the source EXR, so it needs an .exr output "
                            f"(-o {output}; or --output-mode rgb for a {fmt.upper()} of the denoised colour)")
    if aovs:
        raise SequenceError(f"aovs: {', '.join(aovs)}: AOV channels need an EXR output (-o {output} is "
                            f"{fmt.upper()}: the denoised R G B only)")
    if compression is not None and (fmt != "tiff" or compression not in TIFF_COMPRESSIONS):
        allowed = f"TIFF takes {' or '.join(TIFF_COMPRESSIONS)}" if fmt == "tiff" else f"{fmt.upper()} has its own"
        raise SequenceError(f"compression: {compression!r} is for EXR outputs ({allowed}; -o {output})")
    if preview and fmt == "png":
        raise SequenceError(f"preview: -o {output} already writes display-referred PNGs (drop --preview, or "
                            "write .exr/.tif outputs beside PNG previews)")


_END = object()


def _read_item(index: int, paths: dict[str, Path], mapping, log_key: str | None = None,
               max_decoded_bytes: int | None = MAX_DECODED_BYTES, reshade_block: int | None = RESHADE_BLOCK):
    if set(paths) == {"frame"}:
        return read_frame(paths["frame"], index=index, mapping=mapping, log_key=log_key,
                          max_decoded_bytes=max_decoded_bytes, reshade_block=reshade_block)
    return read_aov_frame(paths, index=index, mapping=mapping, log_key=log_key,
                          max_decoded_bytes=max_decoded_bytes)


def _read_layers(job: DenoiseJob, index: int, paths: dict[str, Path], log_key: str) -> dict:
    """layer -> Frame of one input frame (each layer is read with its own mapping; a multilayer file that
    holds them all is decoded once)."""
    out = {}
    layers = job.layer_names()
    channels = None
    if len(layers) > 1 and set(paths) == {"frame"}:
        channels = read_exr(paths["frame"], job.max_decoded_bytes)
    for layer in layers:
        key = log_key if layer is None else f"{log_key}-{layer}"
        if channels is not None:
            out[layer] = read_frame(paths["frame"], index=index, mapping=job.mapping_for(layer), log_key=key,
                                    channels=channels, reshade_block=job.reshade_block)
        else:
            out[layer] = _read_item(index, paths, job.mapping_for(layer), key, job.max_decoded_bytes,
                                    job.reshade_block)
    return out


def _pixels(a: np.ndarray, pixel_type: str, half: bool) -> tuple[np.ndarray, int]:
    """A denoised plane in the type it is written in: the source's half (clamped, counted) or float."""
    if half and pixel_type == "half":
        return to_half(a)
    return np.ascontiguousarray(a, dtype=np.float32), 0


class _FrameWriter:
    """Writes one denoised frame as the job's output mode asks (called on the writer threads)."""

    def __init__(self, job: DenoiseJob):
        self.job = job
        self._told = set()  # compression changes already logged
        self._lock = threading.Lock()

    def source(self, k: int) -> Path:
        return self.job.items[k][1][self.job.colour_key]

    def write(self, k: int, results: dict) -> tuple[int, list[Path]]:
        """Write frame k (`results`: layer -> (rgb, aovs)); returns clamped values and the files written."""
        job = self.job
        if job.output_mode == "rgb":
            return self._rgb(k, results)
        src = self.source(k)
        edits: dict[str, np.ndarray] = {}
        near: dict[str, str] = {}
        clamped = 0
        for t in job.targets:
            rgb, aovs = results[t.layer]
            replace = job.output_mode == "replace"
            names = t.replace if replace else t.add
            kind = t.replace_type if replace else t.read_type
            for i, c in enumerate(names):
                edits[c], n = _pixels(rgb[..., i], kind, job.half)
                near[c] = t.read[0]
                clamped += n
            for a, plane in aovs.items():
                c = t.aov_channel(a)
                edits[c], n = _pixels(plane, kind, job.half)
                near[c] = t.read[0]
                clamped += n
        out = job.outputs[k]
        used = write_edited_copy(src, out, edits, near, job.compression)
        if job.compression is None:
            self._tell_compression(src, used)
        return clamped, [out]

    def _rgb(self, k: int, results: dict) -> tuple[int, list[Path]]:
        job = self.job
        src = self.source(k) if job.colour_key in job.items[k][1] else None
        clamped, files = 0, []
        for t in job.targets or [None]:
            layer = t.layer if t else None
            rgb, aovs = results[layer]
            win = None
            if src is not None and src.suffix.lower() == ".exr":
                win = windows(src, t.read[0] if t else None)  # of the colour's part
            out = job.layer_outputs[layer][k] if job.layer_outputs else job.outputs[k]
            files.append(out)
            if job.image_format is not None:  # TIFF float32 / .hdr / PNG 16-bit: no AOVs, no windows
                write_output(out, rgb, look=job.look, compression=job.compression or "zip")
                continue
            clamped += write_image(out, rgb, aovs, half=job.half, compression=job.compression or "zip",
                                   windows=win)
        return clamped, files

    def _tell_compression(self, src: Path, used: list[tuple[str, str]]) -> None:
        changed = sorted({was for was, now in used if was != now})
        with self._lock:
            if not changed or "lossy" in self._told:
                return
            self._told.add("lossy")
        log.warning("%s: %s is lossy: the copies are written with ZIP so that the channels not denoised stay "
                    "exact (--compression chooses another)", src, ", ".join(changed))

    def previews(self, k: int, results: dict) -> list[Path]:
        job = self.job
        files = []
        for layer, (rgb, _) in results.items():
            p = job.layer_previews[layer][k] if job.layer_previews else job.previews[k] if job.previews else None
            if p is not None:
                write_png(p, rgb, look=job.look)
                files.append(p)
        return files


def run_denoise(job: DenoiseJob, make_denoiser: Callable[[int, int], object], progress: bool = False,
                on_frame: Callable[[int], None] | None = None, io_threads: int = 1,
                warmup: bool | None = None, write_only: set[int] | None = None) -> DenoiseSummary:
    """Denoise `job`'s frames in order, streaming: read ahead, write behind, on background threads.

    `io_threads` readers decode the next frames in parallel (and as many writers encode finished
    ones): at most the frame being denoised plus `io_threads` more are in memory. 1 (the default)
    is "one frame in memory, the next one being read"; more helps when decoding a frame takes longer
    than denoising it and there are cores to spare (a GPU denoiser on a many-core host).

    `make_denoiser(width, height)` builds the denoiser for the first frame's resolution (an object with
    ``denoise(frame)``, ``reset()``, and ``variance()`` / ``history_length()`` if AOVs are asked for);
    one per view layer, each with its own history. `warmup` (None: ``make_denoiser.warmup``, else off)
    denoises the first frame once more inside the setup time and drops that history, so the kernels are
    built before the timed frames. `write_only` (a cluster unit's chunk): only the frames with these
    indices are written; the others are denoised to build the history (warm-up frames). FrameFormatError /
    SequenceError name the file that was wrong; outputs written so far stay.
    """
    if io_threads < 1:
        raise SequenceError(f"io_threads: {io_threads} must be >= 1")
    if warmup is None:
        warmup = bool(getattr(make_denoiser, "warmup", False))
    layers = job.layer_names()
    summ = DenoiseSummary(skipped=[str(p) for p in job.skipped], output_mode=job.output_mode,
                          layers=[x for x in layers if x is not None], warmed=warmup)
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
    frame_writer = _FrameWriter(job)
    half = job.half_colour()  # the denoiser converts the colour to half (on the device: Denoiser)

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
                fr = _read_layers(job, i, paths, log_key)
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
            k, results = item
            t = time.perf_counter()
            clamped, files = 0, []
            target = job.outputs[k]
            try:
                clamped, files = frame_writer.write(k, results)
                target = job.previews[k] if job.previews else target
                frame_writer.previews(k, results)
            except OSError as exc:  # disk full, permissions...: an error naming the file, not a traceback
                name = os.fspath(exc.filename) if exc.filename else str(target)
                name = name.removesuffix(".part")  # the output, as the user named it
                err = SequenceError(f"{name}: cannot be written ({exc.strerror or exc})")
                err.__cause__ = exc
                write_err.append(err)
            except BaseException as exc:
                write_err.append(exc)
            if clamped:
                log.warning("%s: %d values outside the half-float range clamped to ±65504 (NaN -> 0; "
                            "--float keeps them)", job.outputs[k], clamped)
            with lock:
                times["write"] += time.perf_counter() - t
                summ.clamped += clamped
                summ.outputs.extend(str(f) for f in files)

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
    dens: dict = {}
    in_half: dict = {}  # layer -> whether its denoiser returns the colour in half (converted on its device)
    first_src = None
    prev_index = None
    gaps = _gap_starts(job)
    try:
        for k in range(n):
            t = time.perf_counter()
            with cond:
                while k not in ready:
                    cond.wait()
                i, paths, frs = ready.pop(k)
            summ.wait_read_s += time.perf_counter() - t
            if isinstance(frs, BaseException):
                raise frs
            tokens.release()  # a reader may start on a further frame while this one is denoised
            src = lead_path(paths)
            fr0 = next(iter(frs.values()))
            if not dens:
                summ.width, summ.height, first_src = fr0.width, fr0.height, src
                t = time.perf_counter()
                for layer, fr in frs.items():
                    den = dens[layer] = make_denoiser(fr.width, fr.height)
                    in_half[layer] = half and denoises_half(den)
                    if warmup:  # the first launches build the kernels: inside the setup time, not the fps
                        den.denoise(fr, half=True) if in_half[layer] else den.denoise(fr)
                        den.reset()
                summ.setup_s = time.perf_counter() - t
            for fr in frs.values():
                if (fr.width, fr.height) != (summ.width, summ.height):
                    raise SequenceError(f"{src}: resolution {fr.width}x{fr.height} differs from the sequence's "
                                        f"{summ.width}x{summ.height} (first frame {first_src}); a new "
                                        f"resolution needs a separate run")
            if prev_index is not None and (i in job.reset_at or i in gaps):
                for den in dens.values():
                    den.reset()
                summ.resets.append(i)
                log.info("frame %d: history reset (%s)", i, "reset_at" if i in job.reset_at else "gap")
            results = {}
            t = time.perf_counter()
            for layer, fr in frs.items():
                summ.sanitized += fr.sanitized
                den = dens[layer]
                rgb = den.denoise(fr, half=True) if in_half[layer] else den.denoise(fr)
                results[layer] = (rgb, read_aovs(den, job.aovs) if job.aovs else {})
            summ.denoise_s += time.perf_counter() - t
            del frs, fr0
            if write_err:
                raise write_err[0]
            t = time.perf_counter()
            if write_only is None or i in write_only:
                write_q.put((k, results))
            summ.wait_write_s += time.perf_counter() - t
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
        # complete outputs were renamed: any .part of this run's is a leftover (only this run's: a cluster
        # unit that denoises warm-up frames must not remove the .part another unit is writing for them)
        mine = None if write_only is None else [k for k, (i, _) in enumerate(job.items) if i in write_only]
        for p in job.files(mine):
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

    make.warmup = not reference  # OpenCL builds its kernels on the first launches: run_denoise warms up
    return make


__all__ = ["plan_denoise", "run_denoise", "DenoiseJob", "DenoiseSummary", "make_denoiser_factory"]
