"""OpenCL C sources of the project, shipped as package data: ``denoise/`` (the denoiser's passes
and their shared ``common.h``) and ``trace/`` (the path tracer).

`source(name)` returns the text of kernel file `name` (e.g. ``"atrous.cl"``, found in either folder);
`include_dir(name)` is the folder to pass as ``-I`` so its kernels can ``#include`` their headers.
"""

from __future__ import annotations

from pathlib import Path

_DIR = Path(__file__).resolve().parent
FOLDERS = ("denoise", "trace")


def path(name: str) -> Path:
    """The file of kernel source `name`; FileNotFoundError naming what exists."""
    for folder in FOLDERS:
        p = _DIR / folder / name
        if p.is_file():
            return p
    have = ", ".join(sorted(f"{p.parent.name}/{p.name}" for p in files()))
    raise FileNotFoundError(f"no kernel source {name!r} in {_DIR} (have: {have})")


def files() -> list[Path]:
    """Every ``.cl`` and ``.h`` file."""
    return sorted(p for folder in FOLDERS for p in (_DIR / folder).iterdir() if p.suffix in (".cl", ".h"))


def include_dir(name: str = "common.h") -> Path:
    """Folder holding kernel file `name` and the headers it includes (pass it to the compiler as ``-I``)."""
    return path(name).parent


def source(name: str) -> str:
    """Text of the kernel file `name`."""
    return path(name).read_text()
