"""Every OpenCL C file in kernels/ is in the one style of .clang-format (braces, width 120)."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

import kernels

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(shutil.which("clang-format") is None, reason="clang-format not installed (it comes with [dev])")
def test_kernels_follow_clang_format():
    files = [str(p) for p in kernels.files()]
    assert len(files) >= 10
    proc = subprocess.run(["clang-format", "--dry-run", "-Werror", f"--style=file:{ROOT / '.clang-format'}", *files],
                          capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, f"run `clang-format -i kernels/*/*` to fix:\n{proc.stderr[-3000:]}"


def test_kernel_folders_keep_denoiser_and_tracer_apart():
    names = {p.parent.name: set() for p in kernels.files()}
    for p in kernels.files():
        names[p.parent.name].add(p.name)
    assert "common.h" in names["denoise"] and "trace.cl" in names["trace"]
    for p in kernels.files():  # a tracer file never includes the denoiser's header, nor the reverse
        src = p.read_text()
        other = "denoise" if p.parent.name == "trace" else "trace"
        for inc in names[other]:
            assert f'#include "{inc}"' not in src, f"{p.name} includes {inc} from kernels/{other}/"
