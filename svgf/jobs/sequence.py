"""Frame sequences on disk, for the jobs: the file of frame N, which frames there are, which are asked
for, where their outputs go, and that the outputs can be written without overwriting an input.

Patterns, as the VFX tools write them (at most one placeholder, in the file name):

* ``frame_####.exr`` (Blender, Nuke) or ``frame_@@@@.exr``: each ``#`` or ``@`` is one digit of zero
  padding, so ``####`` is frame 7 as ``0007``; a number wider than the padding is written as it is
  (``12345``), and ``#`` alone is an unpadded number (``7``, ``12``). On disk a file matches only if it
  is the frame number written that way: ``#.exr`` does not match ``0001.exr`` (the error says which
  padding the files have);
* ``frame_%04d.exr`` (printf, Nuke, ffmpeg) or ``%d`` (unpadded);
* ``frame_$F4.exr`` (Houdini: four digits) or ``$F`` (unpadded); ``${F4}`` too.

A path without a placeholder names a single file; a folder holding one numbered sequence stands for
it. A frame list (:func:`parse_frame_range`: ``"1-100"``, ``"1-100x2"`` or ``"1-100:2"`` every second
frame, ``"1-10,20,30-40"``) picks the frames; without it the pattern is matched on disk and a gap in the
numbers counts as a missing frame.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

PLACEHOLDER = re.compile(r"[#@]+|%(\d*)d|\$\{F(\d*)\}|\$F(\d*)(?![A-Za-z_])")
"""One frame-number placeholder: ``####``/``@@@@``, ``%04d``/``%d``, ``$F4``/``$F``/``${F4}``."""

PLACEHOLDER_FORMS = "frame_####.exr, frame_%04d.exr or frame_$F4.exr"

FOLDER_PLACEHOLDER = re.compile(r"#+|%(\d*)d|\$\{F(\d*)\}|\$F(\d*)(?![A-Za-z_])")
"""What reads as a misplaced placeholder in a folder name (``@`` does not: ``me@corp/`` is a folder)."""

MAX_FRAMES = 1_000_000
"""Most frames one frame list may name (a typo such as ``1-1000000000`` is refused, not expanded)."""

_RANGE = re.compile(r"(-?\d+)(?:\s*-\s*(-?\d+)(?:\s*([x:])\s*(-?\d+))?)?")


class SequenceError(ValueError):
    """A sequence that cannot be processed as asked: bad pattern, missing frame, resolution change..."""


def _placeholder_width(m: re.Match, text: str) -> int:
    """Digits of zero padding a placeholder asks for (0: unpadded); SequenceError for ``%4d`` (spaces)."""
    tok = m.group(0)
    if tok[0] in "#@":
        return 0 if len(tok) == 1 else len(tok)
    if tok.startswith("%"):
        digits = m.group(1)
        if digits and not digits.startswith("0"):
            raise SequenceError(f"{text}: {tok} pads with spaces; expected %0{digits}d (zero padding) or %d")
        return int(digits or 0)
    digits = m.group(2) if tok.startswith("${") else m.group(3)
    return int(digits or 0)


def written_as(number: str, width: int) -> bool:
    """Whether the digits `number` are a frame number written with `width` digits of zero padding
    (``"0007"`` for 4, ``"12345"`` for 4, ``"7"`` for 0 or 1; not ``"0007"`` for 1)."""
    if not number.isdigit():
        return False
    return len(number) == max(width, 1) or (len(number) > max(width, 1) and number[0] != "0")


@dataclass(frozen=True)
class FramePattern:
    """``render/frame_####.exr``: a path with at most one frame-number placeholder (see the module doc)."""

    text: str

    def __post_init__(self):
        if os.path.isfile(self.text):  # an existing file is itself, whatever its name holds (beauty@2x.exr)
            return
        name = os.path.basename(self.text)
        found = list(PLACEHOLDER.finditer(name))
        if len(found) > 1:
            raise SequenceError(f"{self.text}: more than one frame-number placeholder "
                                f"({', '.join(m.group(0) for m in found)}); expected one, as in {PLACEHOLDER_FORMS}")
        if FOLDER_PLACEHOLDER.search(os.path.dirname(self.text)):
            raise SequenceError(f"{self.text}: the frame-number placeholder must be in the file name, not the "
                                "folder")
        if found:
            _placeholder_width(found[0], self.text)

    def _match(self) -> re.Match | None:
        if os.path.isfile(self.text):
            return None
        return PLACEHOLDER.search(os.path.basename(self.text))

    @property
    def is_sequence(self) -> bool:
        return self._match() is not None

    @property
    def width(self) -> int:
        """Digits of zero padding (0: unpadded)."""
        return _placeholder_width(self._match(), self.text)

    def _split(self) -> tuple[str, str]:
        """The text before and after the placeholder (the folder is in the first)."""
        m = self._match()
        off = len(self.text) - len(os.path.basename(self.text))
        return self.text[:off + m.start()], self.text[off + m.end():]

    def path(self, index: int) -> Path:
        if not self.is_sequence:
            return Path(self.text)
        head, tail = self._split()
        num = f"{index:0{self.width}d}" if self.width else str(index)
        return Path(head + num + tail)

    def __str__(self) -> str:
        return self.text


def frame_path(pattern: str | os.PathLike, index: int, field: str = "pattern") -> Path:
    """The file of frame `index` in `pattern`, which must hold a placeholder (SequenceError naming
    `field` if it does not)."""
    pat = FramePattern(os.fspath(pattern))
    if not pat.is_sequence:
        raise SequenceError(f"{field}: {pat.text!r} has no frame-number placeholder "
                            f"(expected one, as in {PLACEHOLDER_FORMS})")
    return pat.path(index)


def _numbered(pattern: FramePattern) -> list[tuple[str, str]]:
    """(digits, file name) of every file in the pattern's folder named like it with any number."""
    folder = Path(os.path.dirname(pattern.text) or ".")
    name = os.path.basename(pattern.text)
    m = PLACEHOLDER.search(name)
    rx = re.compile(re.escape(name[:m.start()]) + r"(\d+)" + re.escape(name[m.end():]) + "$")
    if not folder.is_dir():
        return []
    out = []
    for entry in os.scandir(folder):
        mm = rx.match(entry.name)
        if mm:
            out.append((mm.group(1), entry.name))
    return out


def scan(pattern: FramePattern) -> dict[int, Path]:
    """Frame index -> path of every file on disk that matches `pattern` (its number written with the
    pattern's padding: see :func:`written_as`)."""
    if not pattern.is_sequence:
        p = Path(pattern.text)
        return {single_index(p): p} if p.exists() else {}
    found: dict[int, Path] = {}
    width = pattern.width
    for digits, fname in _numbered(pattern):
        if written_as(digits, width):
            found.setdefault(int(digits), Path(os.path.join(os.path.dirname(pattern.text), fname)))
    return dict(sorted(found.items()))


def _padding_hint(pattern: FramePattern) -> str:
    """Why nothing matched when files with other padding are there: ``; found 3 files numbered with 4
    digits (frame_0001.exr): use frame_####.exr``."""
    near = _numbered(pattern)
    if not near:
        return ""
    widths = sorted({len(d) if d.startswith("0") else 0 for d, _ in near} - {0}) or [0]
    w = widths[0]
    head, tail = pattern._split()
    example = min(fname for d, fname in near)
    use = os.path.basename(head + ("#" * w if w > 1 else "#") + tail)
    digits = f"{w}-digit zero-padded numbers" if w > 1 else "unpadded numbers"
    return (f"; {len(near)} file(s) here have {digits} ({example}): use {use}"
            f" (each # is one digit of padding)")


def infer_pattern(folder: str | os.PathLike, suffix: str = ".exr") -> str:
    """The one numbered sequence in `folder` (``render/`` -> ``render/shot_####.exr``, ``render/#.exr`` for
    unpadded numbers); SequenceError if there is none or there are several."""
    by_prefix: dict[str, list[str]] = {}
    for entry in os.scandir(folder):
        if not entry.name.lower().endswith(suffix) or entry.name.endswith(".part"):
            continue
        m = re.fullmatch(r"(.*?)(\d+)", entry.name[: -len(suffix)])
        if m:
            by_prefix.setdefault(m.group(1), []).append(m.group(2))
    groups: dict[tuple[str, int], int] = {}
    for prefix, numbers in by_prefix.items():
        # the padding is the narrowest number's width; numbers not written with it are another sequence
        width = min(len(d) for d in numbers)
        for d in numbers:
            w = width if written_as(d, width) else len(d)
            groups[(prefix, w)] = groups.get((prefix, w), 0) + 1
    if not groups:
        raise SequenceError(f"{folder}: no numbered {suffix} files in this folder")
    if len(groups) > 1:
        found = ", ".join(f"{p}{'#' * w}{suffix} ({n} files)" for (p, w), n in sorted(groups.items()))
        raise SequenceError(f"{folder}: several sequences in this folder ({found}); give a pattern")
    (prefix, width), = groups
    return os.path.join(os.fspath(folder), prefix + "#" * width + suffix)


def parse_frame_range(spec: str | None, field: str = "frames") -> list[int] | None:
    """A frame list as the VFX tools write it -> sorted unique frame numbers; None or "" -> None.

    Comma-separated items, each ``N``, ``A-B`` (inclusive), ``A-BxS`` (every S-th frame from A, as in
    Nuke, Houdini and fileseq) or ``A-B:S`` (the same); ``1-10,20,30-40``, ``1-100x2``. Negative frames
    as ``-5--1``. SequenceError naming `field`, the item and the forms expected.
    """
    if spec is None or str(spec).strip() == "":
        return None
    out: set[int] = set()
    for part in str(spec).split(","):
        part = part.strip()
        m = _RANGE.fullmatch(part)
        if not m:
            raise SequenceError(f"{field}: {part!r} in {str(spec)!r} is not a frame list item; expected N, A-B "
                                "or A-BxSTEP (A-B:STEP), comma-separated: 1-10,20,30-40x2")
        a = int(m.group(1))
        b = int(m.group(2)) if m.group(2) is not None else a
        step = int(m.group(4)) if m.group(4) is not None else 1
        if step < 1:
            raise SequenceError(f"{field}: {part!r} has step {step}; expected a step of 1 or more")
        if b < a:
            raise SequenceError(f"{field}: {part!r} is an empty range (expected A <= B in A-B)")
        count = (b - a) // step + 1
        if len(out) + count > MAX_FRAMES:
            raise SequenceError(f"{field}: {str(spec)!r} names more than {MAX_FRAMES} frames; expected a "
                                "shot's frame range")
        out.update(range(a, b + 1, step))
    return sorted(out)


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
                                else f"{lead}: no files match this pattern{_padding_hint(lead)}")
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
                pat = next(q for q in pats.values() if q.path(i) == gone[0])
                hint = _padding_hint(pat) if pat.is_sequence and not scan(pat) else ""
                raise SequenceError(f"{gone[0]}: frame {i} is missing "
                                    f"(pass --skip-missing to go on without it){hint}")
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
           "parse_frame_range", "written_as", "MAX_FRAMES",
           "resolve", "output_paths", "check_output_dirs", "check_outputs", "lead_path"]
