"""The batch planner: shots (a manifest, or one long shot) become units of work. No engine code.

A *shot* is one input sequence with its output pattern, its frames and its reset cuts (frames where
the history is dropped). A *unit* is what one worker does in one go: a run of consecutive frames of
one shot, denoised in order from a fresh history. Its first frames may be *warm-up*: denoised (to
build the temporal history) but not written, because a neighbouring unit writes them.

* Without ``chunk`` a unit is a whole shot, or the part of it between two reset cuts (a cut drops
  the history anyway, so the parts are independent and exact).
* With ``chunk=N`` each part is cut into chunks of N frames; a chunk's unit starts ``warmup`` frames
  earlier (never before the shot's start or its last cut). ``warmup="all"`` starts every unit at
  the part's first frame: the output is the same as one process denoising the whole shot.
* Outputs are written atomically (``name.part`` renamed when complete), so an output file that
  exists is finished: its frame is not written again. A unit whose outputs all exist is not
  scheduled; one with some missing denoises from its start up to its last missing frame (the ones
  that exist on the way are warm-up) and writes only the missing ones, so a resumed batch writes
  the same bytes as an uninterrupted one.

The manifest is JSON: a list of shots, or an object ``{"shots": [...]}``. A shot::

    {"name": "sh010",                       # optional, default: shot1, shot2, ...
     "input": "plates/sh010/frame_####.exr", # or "inputs": {"color": "...", "normal": "...", ...}
     "output": "den/sh010/frame_####.exr",
     "frames": "1-240",                     # optional (default: what is on disk); "1-240" or [1, 2, ...]
     "reset_at": [1, 97],                   # optional: cuts, as for svgf denoise --reset-at
     "aovs": ["variance"], "float": false, "compression": "zip", "map": ["normal=N.X,N.Y,N.Z"]}

Relative paths are relative to the manifest's folder. Every path must be visible at the same
place on every node of a cluster (shared storage).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

from svgf.jobs.args import parse_frames, parse_index_list
from svgf.jobs.sequence import SequenceError, check_output_dirs, check_outputs, frame_path, output_paths, resolve

ALL = "all"
_SHOT_KEYS = {"name", "input", "inputs", "output", "frames", "reset_at", "aovs", "float", "compression", "map"}


class PlanError(SequenceError):
    """A manifest or a shot that cannot be planned; the message names the shot and the field."""


@dataclass(frozen=True)
class Shot:
    """One input sequence and where its denoised frames go."""

    name: str
    inputs: Mapping[str, str]  # source key ("frame", or a field such as "color") -> pattern
    output: str  # output pattern (out/frame_####.exr) or folder
    frames: tuple[int, ...] | None = None  # None: what is on disk
    reset_at: frozenset[int] = frozenset()
    aovs: tuple[str, ...] = ()
    half: bool = True
    compression: str = "zip"
    mapping: tuple[str, ...] | None = None
    # per frame, every file it writes, the output first (a job of svgf denoise with view layers or previews);
    # None: the output of `output`. A frame is done when all of them exist.
    files: tuple[tuple[str, ...], ...] | None = None


@dataclass(frozen=True)
class UnitFrame:
    index: int
    inputs: Mapping[str, str]  # source key -> path
    output: str | None  # None: warm-up (denoised, not written)


@dataclass(frozen=True)
class Unit:
    """Consecutive frames of one shot, denoised in order from a fresh history."""

    shot: str
    span: tuple[int, int]  # first and last frame this unit is responsible for (its chunk)
    frames: tuple[UnitFrame, ...]
    aovs: tuple[str, ...] = ()
    half: bool = True
    compression: str = "zip"
    mapping: tuple[str, ...] | None = None

    @property
    def id(self) -> str:
        return f"{self.shot}:{self.span[0]}-{self.span[1]}"

    @property
    def written(self) -> list[UnitFrame]:
        return [f for f in self.frames if f.output is not None]

    @property
    def warmup(self) -> int:
        """Frames denoised but not written (before and between the written ones)."""
        return len(self.frames) - len(self.written)

    @property
    def outputs(self) -> list[str]:
        return [f.output for f in self.frames if f.output is not None]


@dataclass(frozen=True)
class RenderUnit:
    """Frames of one render (``svgf render``, or a dataset's sequence), each traced on its own: a
    frame's pixels depend on the scene, the seed and its index only, so any split writes the same
    files. `frames[k].output` is frame k's noisy EXR, `references[k]` its reference (when
    `reference_spp`), traced with ``tracer.reference_seed(seed)``."""

    shot: str
    scene: str
    frames: tuple[UnitFrame, ...]
    size: tuple[int, int]
    spp: int = 1
    reference_spp: int | None = None
    references: tuple[str, ...] = ()
    seed: int = 0
    max_depth: int = 4
    half: bool = False
    gbuffer: str = "centre"  # tracer.PathTracer's G-buffer ray: "centre" or "sample"

    @property
    def id(self) -> str:
        return f"{self.shot}:{self.frames[0].index}-{self.frames[-1].index}"

    @property
    def span(self) -> tuple[int, int]:
        return self.frames[0].index, self.frames[-1].index

    @property
    def written(self) -> list[UnitFrame]:
        return list(self.frames)

    @property
    def warmup(self) -> int:
        return 0

    @property
    def outputs(self) -> list[str]:
        return [f.output for f in self.frames] + list(self.references)


@dataclass
class Plan:
    units: list[Unit] | list[RenderUnit]
    shots: list[Shot]
    frames_total: int = 0  # output frames of all shots
    frames_done: int = 0  # outputs that exist already (not scheduled)
    chunk: int | None = None
    warmup: int | str = 0

    @property
    def frames_to_write(self) -> int:
        return sum(len(u.written) for u in self.units)

    @property
    def frames_to_denoise(self) -> int:
        return sum(len(u.frames) for u in self.units)

    def describe(self) -> list[str]:
        """One line per unit and a total (for --dry-run)."""
        lines = [f"{u.id}: denoise {len(u.frames)} frames ({u.frames[0].index}-{u.frames[-1].index}), "
                 f"write {len(u.written)}, warm-up {u.warmup}" for u in self.units]
        lines.append(f"{len(self.units)} units over {len(self.shots)} shots: write {self.frames_to_write} of "
                     f"{self.frames_total} frames ({self.frames_done} done already), denoise "
                     f"{self.frames_to_denoise}")
        return lines


# --- shots ------------------------------------------------------------------------------------------------
def parse_warmup(value: int | str | None) -> int | str:
    """``8`` / ``"8"`` -> 8; ``"all"`` -> "all"; None -> 0. PlanError naming ``warmup`` otherwise."""
    if value is None:
        return 0
    if isinstance(value, str):
        v = value.strip().lower()
        if v == ALL:
            return ALL
        if not v.isdigit():
            raise PlanError(f"warmup: expected a number of frames or 'all', got {value!r}")
        value = int(v)
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise PlanError(f"warmup: expected a number of frames >= 0 or 'all', got {value!r}")
    return value


def shot(inputs: str | Mapping[str, str], output: str, *, name: str = "shot", frames=None, reset_at=None,
         aovs: str | Iterable[str] = (), half: bool = True, compression: str = "zip", mapping=None) -> Shot:
    """A `Shot` from CLI-style values (``frames="1-100"``, ``reset_at="1,50"``, ``aovs="variance"``)."""
    if isinstance(inputs, str):
        inputs = {"frame": inputs}
    if isinstance(frames, str) or frames is None:
        frame_list = parse_frames(frames)
    else:
        frame_list = sorted({int(v) for v in frames})
    if isinstance(aovs, str):
        aovs = [a.strip() for a in aovs.split(",") if a.strip()]
    if isinstance(mapping, str):
        mapping = [mapping]
    return Shot(name, dict(inputs), str(output), tuple(frame_list) if frame_list is not None else None,
                frozenset(parse_index_list(reset_at, "reset_at")), tuple(aovs), bool(half), compression,
                tuple(mapping) if mapping else None)


def shot_from_job(job, inputs: Mapping[str, str], output: str, name: str = "shot") -> Shot:
    """The shot of a planned ``svgf denoise`` (a `svgf.jobs.denoise.DenoiseJob` in rgb mode, planned
    from the patterns `inputs` and `output`): its frames as resolved (missing ones skipped), its cuts
    and, after each skipped frame, a cut (``svgf denoise`` drops the history after a gap)."""
    idx = [i for i, _ in job.items]
    gaps = {b for a, b in zip(idx, idx[1:], strict=False) if b != a + 1} if job.skipped else set()
    files = []
    for k in range(len(job.items)):
        f = [job.outputs[k], *(paths[k] for d in (job.layer_outputs or {}, job.layer_previews or {})
                               for paths in d.values()), *([job.previews[k]] if job.previews else [])]
        files.append(tuple(dict.fromkeys(str(p) for p in f)))
    return Shot(name, dict(inputs), str(output), tuple(idx), frozenset(set(job.reset_at) | gaps), tuple(job.aovs),
                bool(job.half), job.compression or "zip",
                tuple(job.mapping) if isinstance(job.mapping, (list, tuple)) and job.mapping else None, tuple(files))


def load_manifest(path: str | os.PathLike) -> list[Shot]:
    """The shots of a JSON manifest (see the module docstring); PlanError naming the shot and field."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise PlanError(f"{path}: cannot be read ({exc.strerror or exc})") from exc
    except json.JSONDecodeError as exc:
        raise PlanError(f"{path}: not valid JSON ({exc})") from exc
    return shots_from_data(data, base=path.parent, source=str(path))


def shots_from_data(data, base: str | os.PathLike = ".", source: str = "manifest") -> list[Shot]:
    if isinstance(data, dict):
        data = data.get("shots")
    if not isinstance(data, list) or not data:
        raise PlanError(f"{source}: expected a non-empty list of shots (or {{\"shots\": [...]}})")
    base = Path(base)

    def at(p) -> str:
        if not isinstance(p, str) or not p:
            raise ValueError("expected a path")
        return p if os.path.isabs(p) else str(base / p)

    shots, names = [], set()
    for n, entry in enumerate(data, 1):
        label = f"{source}: shot {n}"
        if not isinstance(entry, dict):
            raise PlanError(f"{label}: expected an object with input and output")
        unknown = sorted(set(entry) - _SHOT_KEYS)
        if unknown:
            raise PlanError(f"{label}: unknown field {unknown[0]!r} (known: {', '.join(sorted(_SHOT_KEYS))})")
        name = str(entry.get("name") or f"shot{n}")
        label = f"{source}: {name}"
        if name in names:
            raise PlanError(f"{label}: name: two shots have this name")
        names.add(name)
        try:
            if "inputs" in entry:
                if not isinstance(entry["inputs"], dict) or not entry["inputs"]:
                    raise ValueError("inputs: expected an object {\"color\": pattern, ...}")
                inputs = {str(k): at(v) for k, v in entry["inputs"].items()}
            elif "input" in entry:
                inputs = {"frame": at(entry["input"])}
            else:
                raise ValueError("input: missing (or give inputs)")
            if "output" not in entry:
                raise ValueError("output: missing")
            out = at(entry["output"])
            frames = entry.get("frames")
            if frames is not None and not isinstance(frames, (str, list)):
                raise ValueError("frames: expected \"1-100\" or a list of numbers")
            shots.append(shot(inputs, out, name=name, frames=frames, reset_at=entry.get("reset_at"),
                              aovs=entry.get("aovs", ()), half=not entry.get("float", False),
                              compression=entry.get("compression", "zip"), mapping=entry.get("map")))
        except (ValueError, TypeError) as exc:
            raise PlanError(f"{label}: {exc}") from exc
    return shots


# --- units ------------------------------------------------------------------------------------------------
def plan(shots: Iterable[Shot], chunk: int | None = None, warmup: int | str = 0, force: bool = False) -> Plan:
    """Units for `shots` (see the module docstring). `force`: write every frame, also existing outputs.

    PlanError (a SequenceError) for a missing input frame, an output that would overwrite an input or
    two shots writing the same file; before any unit is made."""
    warmup = parse_warmup(warmup)
    if chunk is not None and (isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 0):
        raise PlanError(f"chunk: expected a number of frames >= 1, got {chunk!r}")
    chunk = chunk or None
    shots = list(shots)
    result = Plan([], shots, chunk=chunk, warmup=warmup)
    claimed: dict[str, str] = {}
    for s in shots:
        try:
            items, _ = resolve(s.inputs, list(s.frames) if s.frames is not None else None)
            if s.files is not None and len(s.files) != len(items):
                raise SequenceError(f"files: {len(s.files)} frames listed for {len(items)} inputs")
            outs = output_paths(s.output, items) if s.files is None else [Path(f[0]) for f in s.files]
            check_output_dirs(outs, s.output)
            check_outputs(outs, [p for _, paths in items for p in paths.values()], force=True)
        except SequenceError as exc:
            raise PlanError(f"{s.name}: {exc}") from exc
        for p in outs:
            rp = os.path.realpath(p)
            if rp in claimed:
                raise PlanError(f"{s.name}: {p}: {claimed[rp]} writes this file too")
            claimed[rp] = s.name
        result.frames_total += len(items)
        every = [[p] for p in outs] if s.files is None else [[Path(x) for x in f] for f in s.files]
        exists = [False if force else all(p.exists() for p in ps) for ps in every]
        result.frames_done += sum(exists)
        for a, b, w in _spans(items, s.reset_at, chunk, warmup):
            missing = [k for k in range(a, b) if not exists[k]]
            if not missing:
                continue
            # absolute paths: a unit opens them on another node, in a worker whose working folder is not ours
            frames = tuple(UnitFrame(items[k][0], {key: os.path.abspath(p) for key, p in items[k][1].items()},
                                     None if (k < a or exists[k]) else os.path.abspath(outs[k]))
                           for k in range(w, missing[-1] + 1))
            result.units.append(Unit(s.name, (items[a][0], items[b - 1][0]), frames, s.aovs, s.half,
                                     s.compression, s.mapping))
    return result


def _spans(items, reset_at: Iterable[int], chunk: int | None, warmup: int | str):
    """(first written, end, first denoised) positions in `items` of each unit of one shot."""
    cuts = set(reset_at)
    starts = [0] + [k for k in range(1, len(items)) if items[k][0] in cuts]
    ends = starts[1:] + [len(items)]
    for s, e in zip(starts, ends, strict=True):
        step = chunk or (e - s)
        for a in range(s, e, step):
            w = s if warmup == ALL else max(s, a - warmup)
            yield a, min(a + step, e), w


# --- renders ----------------------------------------------------------------------------------------------
RENDER_CHUNK = 8  # frames a render unit traces when no chunk is given: a tracer's setup is amortised over them


def render_units(name: str, scene: str, frames: Iterable[int], output: str, *, size: tuple[int, int],
                 spp: int = 1, reference_spp: int | None = None, reference_out: str | None = None, seed: int = 0,
                 max_depth: int = 4, half: bool = False, chunk: int | None = None,
                 gbuffer: str = "centre") -> list[RenderUnit]:
    """`frames` of `scene` as units of `chunk` frames (default `RENDER_CHUNK`), writing to the patterns
    `output` (and `reference_out`). PlanError naming the argument for a bad pattern or chunk."""
    if chunk is not None and (isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1):
        raise PlanError(f"chunk: expected a number of frames >= 1, got {chunk!r}")
    frames = list(frames)
    if not frames:
        raise PlanError("frames: nothing to render")
    if (reference_spp is None) != (reference_out is None):
        raise PlanError("reference_spp: goes with reference_out")
    from tracer.pathtracer import GBUFFER_RAYS

    if gbuffer not in GBUFFER_RAYS:
        raise PlanError(f"gbuffer: expected one of {', '.join(GBUFFER_RAYS)}, got {gbuffer!r}")
    try:
        outs = [str(frame_path(output, f, "output")) for f in frames]
        refs = [str(frame_path(reference_out, f, "reference_out")) for f in frames] if reference_out else []
    except SequenceError as exc:
        raise PlanError(str(exc)) from exc
    step = chunk or RENDER_CHUNK
    units = []
    for a in range(0, len(frames), step):
        b = min(a + step, len(frames))
        units.append(RenderUnit(name, scene, tuple(UnitFrame(frames[k], {}, outs[k]) for k in range(a, b)),
                                tuple(size), spp, reference_spp, tuple(refs[a:b]), seed, max_depth, half, gbuffer))
    return units


__all__ = ["ALL", "PlanError", "Shot", "Unit", "UnitFrame", "Plan", "RenderUnit", "RENDER_CHUNK", "render_units",
           "parse_warmup", "shot", "shot_from_job", "load_manifest", "shots_from_data", "plan"]
