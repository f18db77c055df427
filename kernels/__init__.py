"""OpenCL C sources of the project, shipped as package data: ``denoise/`` (the denoiser's passes
and their shared ``common.h``) and ``trace/`` (the path tracer).

`source(name)` returns the text of kernel file `name` (e.g. ``"atrous.cl"``, found in either folder);
`include_dir(name)` is the folder holding its headers; `build_source(name)` is the text to compile, with
its ``#include "..."`` headers written in (the compiler never looks for them).
"""

from __future__ import annotations

import re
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


_INCLUDE = re.compile(r'^[ \t]*#[ \t]*include[ \t]*"([^"]+)"[ \t]*$', re.M)


def build_source(name: str) -> str:
    """The text to compile for kernel file `name`: its ``#include "..."`` lines replaced by the headers of
    its own folder (each once, with ``#line`` markers so compiler messages name the right file and
    line). The compiler never searches for them: a ``common.h`` in the process's working folder, which
    the OpenCL compiler looks in before ``-I`` folders, once shadowed the project's own."""
    folder = include_dir(name)
    seen: set[str] = set()

    def expand(fname: str, text: str) -> str:
        out, last = [], 0
        for m in _INCLUDE.finditer(text):
            out.append(text[last:m.start()])
            inc = m.group(1)
            p = folder / inc
            if not p.is_file():
                raise FileNotFoundError(f"{fname}: #include \"{inc}\": no such file in {folder}")
            line = text.count("\n", 0, m.end()) + 2  # the line after the #include
            if inc not in seen:
                seen.add(inc)
                out.append(f'#line 1 "{inc}"\n{expand(inc, p.read_text())}\n')
            out.append(f'#line {line} "{fname}"')
            last = m.end()
        out.append(text[last:])
        return "".join(out)

    return expand(name, source(name))
