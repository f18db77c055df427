"""Frame sequences on disk, for the jobs: the file of frame N, which frames there are, which are asked
for, where their outputs go, and that the outputs can be written without overwriting an input.

Patterns: ``render/frame_####.exr`` (as many digits as ``#``, more allowed) or ``render/frame_%04d.exr``
/ ``%d``: at most one placeholder, in the file name; a path without one names a single file; a folder
holding one numbered sequence stands for it. A list of frame numbers (``"1-100"``, see
`svgf.jobs.args.parse_frames`) picks the frames; without it the pattern is matched on disk and a gap
in the numbers counts as a missing frame.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

PLACEHOLDER = re.compile(r"#+|%(0?\d*)d")


class SequenceError(ValueError):
    """A sequence that cannot be processed as asked: bad pattern, missing frame, resolution change..."""


@dataclass(frozen=True)
class FramePattern:
    """``render/frame_####.exr``: a path with at most one frame-number placeholder."""

    text: str

    def __post_init__(self):
        if len(PLACEHOLDER.findall(os.path.basename(self.text))) > 1:
            raise SequenceError(f"{self.text}: more than one frame-number placeholder (#### or %04d)")
        if PLACEHOLDER.search(os.path.dirname(self.text)):
            raise SequenceError(f"{self.text}: the frame-number placeholder must be in the file name")

    @property
    def is_sequence(self) -> bool:
        return PLACEHOLDER.search(self.text) is not None

    @property
    def width(self) -> int:
        m = PLACEHOLDER.search(self.text)
        if m.group(0).startswith("#"):
            return len(m.group(0))
        return int(m.group(1) or 0)

    def path(self, index: int) -> Path:
        if not self.is_sequence:
            return Path(self.text)
        m = PLACEHOLDER.search(self.text)
        num = f"{index:0{self.width}d}" if self.width else str(index)
        return Path(self.text[:m.start()] + num + self.text[m.end():])

    def __str__(self) -> str:
        return self.text


def frame_path(pattern: str | os.PathLike, index: int, field: str = "pattern") -> Path:
    """The file of frame `index` in `pattern`, which must hold a placeholder (SequenceError naming
    `field` if it does not)."""
    pat = FramePattern(os.fspath(pattern))
    if not pat.is_sequence:
        raise SequenceError(f"{field}: {pat.text!r} has no frame-number placeholder "
                            "(use frame_####.exr or frame_%04d.exr)")
    return pat.path(index)


def scan(pattern: FramePattern) -> dict[int, Path]:
    """Frame index -> path of every file on disk that matches `pattern`."""
    if not pattern.is_sequence:
        p = Path(pattern.text)
        return {single_index(p): p} if p.exists() else {}
    folder = Path(os.path.dirname(pattern.text) or ".")
    name = os.path.basename(pattern.text)
    nm = PLACEHOLDER.search(name)
    rx = re.compile(re.escape(name[:nm.start()]) + r"(\d{" + str(max(pattern.width, 1)) + r",})"
                    + re.escape(name[nm.end():]) + "$")
    found: dict[int, Path] = {}
    if not folder.is_dir():
        return found
    for entry in os.scandir(folder):
        mm = rx.match(entry.name)
        if mm:
            found.setdefault(int(mm.group(1)), Path(os.path.join(os.path.dirname(pattern.text), entry.name)))
    return dict(sorted(found.items()))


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


def lead_path(paths: Mapping[str, Path]) -> Path:
    """The file that names a frame in messages and outputs: its ``frame`` file, else ``color``, else any."""
    return paths.get("frame") or paths.get("color") or next(iter(paths.values()))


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
        found = scan(lead)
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
        out.append(Path(output) / (lead_path(paths).stem + suffix))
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


__all__ = ["PLACEHOLDER", "SequenceError", "FramePattern", "frame_path", "scan", "infer_pattern", "single_index",
           "resolve", "output_paths", "check_output_dirs", "check_outputs", "lead_path"]
