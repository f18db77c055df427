"""OpenCL C sources of the project, shipped as package data.

`source(name)` returns the text of `name` (e.g. ``"atrous.cl"``); `include_dir()` is the folder to pass
as ``-I`` so kernels can ``#include "common.h"``.
"""

from __future__ import annotations

from pathlib import Path

_DIR = Path(__file__).resolve().parent


def include_dir() -> Path:
    """Folder holding every ``.cl`` and ``.h`` file (pass it to the compiler as ``-I``)."""
    return _DIR


def source(name: str) -> str:
    """Text of the kernel file `name`; raises FileNotFoundError naming what exists."""
    path = _DIR / name
    if not path.is_file():
        have = ", ".join(sorted(p.name for p in _DIR.iterdir() if p.suffix in (".cl", ".h")))
        raise FileNotFoundError(f"no kernel source {name!r} in {_DIR} (have: {have})")
    return path.read_text()
