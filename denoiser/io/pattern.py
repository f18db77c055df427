"""Frame-number patterns: the file of frame N of a sequence.

``render/frame_####.exr`` (as many digits as ``#``, more allowed) or ``render/frame_%04d.exr`` / ``%d``:
at most one placeholder, in the file name. A path without one names a single file. The one expansion
used by every reader and writer of frame sequences (renders, datasets, denoise and compare runs).
"""

from __future__ import annotations

import os
import re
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


__all__ = ["PLACEHOLDER", "SequenceError", "FramePattern", "frame_path"]
