"""The import graph runs one way: the library never imports the applications, the tracer never the server,
the server never the command line, the tracer or the datasets, the datasets never the command line or the
server, the batch runner (cluster) never the service or the benchmarks. Read from the sources (`ast`), so a
lazy import inside a function counts as much as one at the top."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

RULES = {
    "denoiser": ("svgf", "server", "tracer", "datasets_gen", "benchmarks", "cluster"),
    "tracer": ("server", "cluster"),
    "server": ("svgf", "tracer", "datasets_gen"),
    "datasets_gen": ("svgf", "server", "benchmarks", "cluster"),
    # the batch runner builds on the library, the jobs and the tracer; never on the service or the benchmarks
    "cluster": ("server", "benchmarks"),
}


def imported_packages(path: Path) -> set[tuple[str, int]]:
    """(top-level package, line) of every absolute import in the file at `path`."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found.update((alias.name.split(".")[0], node.lineno) for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add((node.module.split(".")[0], node.lineno))
    return found


def test_imported_packages_sees_lazy_and_from_imports(tmp_path):
    src = tmp_path / "m.py"
    src.write_text("import os.path\nfrom . import sibling\n\ndef f():\n    from svgf.jobs import demo\n")
    assert imported_packages(src) == {("os", 1), ("svgf", 5)}


@pytest.mark.parametrize("package", sorted(RULES))
def test_package_never_imports_the_layers_above(package):
    files = sorted((ROOT / package).rglob("*.py"))
    assert files, f"{package}/ has no modules"
    bad = [f"{f.relative_to(ROOT)}:{line} imports {name}" for f in files
           for name, line in sorted(imported_packages(f)) if name in RULES[package]]
    assert not bad, f"{package}/ must not import {', '.join(RULES[package])}:\n" + "\n".join(bad)


def test_cluster_uses_the_jobs_not_the_command_line():
    """cluster/ may import svgf.jobs (the sequence jobs) but not svgf.cli: the command line calls it."""
    bad = []
    for f in sorted((ROOT / "cluster").rglob("*.py")):
        for node in ast.walk(ast.parse(f.read_text(), filename=str(f))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module] if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module
                     else [])
            bad += [f"{f.relative_to(ROOT)}:{node.lineno} imports {n}" for n in names
                    if n == "svgf" or (n.startswith("svgf.") and not n.startswith("svgf.jobs"))]
    assert not bad, "\n".join(bad)
