"""Every kernel at a matrix of frame sizes, on every OpenCL device present, in a subprocess.

A kernel launch can crash the whole process natively (PoCL's default work-group choice segfaulted
``temporal_accumulate`` at 256x256, 512x512, 1024x1024 and 4096x4096): each platform's matrix runs
in a child process (tests/launch_matrix.py), so a crash fails the test with the size it died at
instead of killing pytest. Sizes: 1x1, 1xN and Nx1, odd, powers of two up to 4096x4096, the common
video sizes; the medium sizes run twice (the crash came on most runs, not all).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).with_name("launch_matrix.py")
SMALL = "1x1,1x2,2x1,1x17,17x1,1x4096,4096x1,15x15,16x16,31x33,64x64,127x129"
MEDIUM = "256x256,512x256,512x512,1024x1024,1280x720,2048x1024,1920x1080"
LARGE = "4096x4096"


def _platforms():
    try:
        from denoiser.device import list_devices

        rows = list_devices()
    except Exception:  # no OpenCL at all: the test below skips with the reason
        return []
    return rows


PLATFORMS = _platforms()


def _run(spec: str, sizes: str, *extra: str, env=None, timeout=900) -> None:
    cmd = [sys.executable, str(SCRIPT), "--device", spec, "--sizes", sizes, *extra]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env={**os.environ, **(env or {})},
                          cwd=str(SCRIPT.parent.parent))
    lines = proc.stdout.splitlines()
    started = [ln[6:] for ln in lines if ln.startswith("start ")]
    finished = {ln[3:] for ln in lines if ln.startswith("ok ")}
    died_at = next((s for s in reversed(started) if s not in finished), None)
    assert proc.returncode == 0 and lines and lines[-1] == "all ok", (
        f"device {spec}, exit code {proc.returncode} (139/-11 = segfault) during {died_at!r}\n"
        f"stdout tail:\n{chr(10).join(lines[-8:])}\nstderr tail:\n{proc.stderr[-2000:]}")


needs_cl = pytest.mark.skipif(not PLATFORMS, reason="no OpenCL platform: nothing to launch")
ids = [f"{r.spec}-{r.kind}" + "".join("-PoCL" + m for m in re.findall(r"PoCL (\d+\.\d+)", r.platform_version)[:1])
       for r in PLATFORMS]


@needs_cl
@pytest.mark.parametrize("spec", [r.spec for r in PLATFORMS] or ["none"], ids=ids or None)
def test_small_and_medium_sizes_run_every_kernel(spec):
    _run(spec, f"{SMALL},{MEDIUM}", "--repeat", "2", "--tracer-max-pixels", str(2048 * 1024))


@needs_cl
@pytest.mark.parametrize("spec", [r.spec for r in PLATFORMS] or ["none"], ids=ids or None)
def test_4096_squared_runs_the_pipeline(spec):
    _run(spec, LARGE, "--frames", "2", "--iterations", "1", "--tracer-max-pixels", "0")


@needs_cl
def test_gpu_code_path_one_pixel_per_work_item():
    """VW=1 (the GPU kernels) on the first CPU platform, where a wrong launch shape shows too."""
    cpu = next((r for r in PLATFORMS if r.kind == "CPU"), PLATFORMS[0])
    _run(cpu.spec, f"{SMALL},256x256,512x512", "--tracer-max-pixels", "0",
         env={"SVGF_VECTOR_WIDTH": "1"})
