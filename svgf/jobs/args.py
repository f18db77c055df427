"""The text forms of the jobs' arguments, parsed in one place for the CLI, the jobs and the benchmarks.

* frame lists: ``"1-100"``, ``"1-100x2"`` or ``"1-100:2"`` (step), ``"1,5,9-12"`` -> sorted unique frame numbers;
* image sizes: ``"640x360"`` -> ``(640, 360)``.

Errors name the argument (``frames: '5-1' is an empty range``); the CLI says which flag it was.
"""

from __future__ import annotations

import re
from collections.abc import Iterable

from svgf.jobs.sequence import parse_frame_range

_SIZE = re.compile(r"\s*(\d+)\s*[xX]\s*(\d+)\s*")


def parse_frames(spec: str | None, field: str = "frames") -> list[int] | None:
    """``"1-100"``, ``"1-100x2"`` / ``"1-100:2"``, ``"1,5,9-12"`` -> sorted unique indices; None or "" -> None.
    SequenceError (naming `field`) for anything else (`svgf.jobs.sequence.parse_frame_range`)."""
    return parse_frame_range(spec, field)


def parse_index_list(spec: str | Iterable[int] | None, field: str = "frames") -> set[int]:
    """``"1,50"`` or ``"1-3,50"`` -> {1, 2, 3, 50}; an iterable of ints is taken as it is (history resets,
    frames of a contact sheet)."""
    if spec is None:
        return set()
    if not isinstance(spec, str):
        return {int(v) for v in spec}
    return set(parse_frames(spec, field) or [])


def parse_size(spec: str, field: str = "size") -> tuple[int, int]:
    """``"640x360"`` -> (640, 360); ValueError (naming `field`) unless both are whole numbers >= 1."""
    m = _SIZE.fullmatch(spec)
    if not m or int(m.group(1)) < 1 or int(m.group(2)) < 1:
        raise ValueError(f"{field}: expected WxH like 640x360, got {spec!r}")
    return int(m.group(1)), int(m.group(2))


__all__ = ["parse_frames", "parse_index_list", "parse_size"]
