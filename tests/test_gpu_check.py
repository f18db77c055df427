"""benchmarks/gpu_check.sh runs anywhere: on a machine without a GPU it says so and exits 0."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _has_gpu() -> bool:
    try:
        from denoiser.device import list_devices

        return any(r.kind == "GPU" for r in list_devices())
    except Exception:
        return False


@pytest.mark.skipif(_has_gpu(), reason="a GPU is present: the script would run the full check")
def test_gpu_check_falls_back_cleanly_without_a_gpu():
    proc = subprocess.run(["bash", str(ROOT / "benchmarks" / "gpu_check.sh")], capture_output=True, text=True,
                          timeout=120, cwd=ROOT, env={"PATH": str(Path(sys.executable).parent) + ":/usr/bin:/bin",
                                                      "PYTHON": sys.executable, "HOME": str(Path.home())})
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "no GPU found" in proc.stdout
