"""The core install (``pip install svgf-denoiser``, no extras) is the embeddable library alone.

A fresh venv gets the project without extras; in it `denoiser` imports (every module of it), no
application dependency is present, a frame denoises on the wheel's OpenCL CPU runtime, and the
`svgf` command says which extra to install. Needs a package index (PyPI or a mirror pip is set up
for): without one the test skips, naming what pip said. A few minutes the first time (numpy,
pyopencl and PoCL wheels), well under one from pip's cache.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHIPPED = ("pyproject.toml", "README.md", "kernels", "denoiser", "tracer", "server", "datasets_gen", "svgf", "cluster")
"""What the package is built from (everything else in the tree stays out of the copy)."""

EXTRAS_ONLY = ("fastapi", "uvicorn", "starlette", "click", "trimesh", "tqdm", "PIL", "flip_evaluator", "OpenImageIO",
               "ray")
"""Modules of the extras ([cli], [tracer], [server], [cluster]) that the core install must not bring."""

NO_INDEX = ("Could not find a version that satisfies", "No matching distribution found",
            "Failed to establish a new connection", "Temporary failure in name resolution",
            "Name or service not known", "Network is unreachable", "Connection refused", "ProxyError",
            "ConnectTimeoutError", "ReadTimeoutError", "Max retries exceeded", "SSLError")
"""pip's words when it cannot reach a package index (skip), as opposed to a broken package (fail)."""

PIP_TIMEOUT_S = 600

CHECK = textwrap.dedent("""
    import importlib, importlib.util, pkgutil, sys
    from pathlib import Path

    import numpy as np

    import denoiser
    import kernels

    assert Path(denoiser.__file__).resolve().is_relative_to(Path(sys.prefix).resolve()), denoiser.__file__
    present = [m for m in {extras!r} if importlib.util.find_spec(m) is not None]
    assert not present, f"the core install brings extras' modules: {{present}}"
    for pkg in (denoiser, kernels):  # no module of the library imports an extra at import time
        for mod in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
            importlib.import_module(mod.name)
    assert kernels.source("atrous.cl")  # the kernel sources are package data of the wheel

    from denoiser import Denoiser, Frame, GBuffer

    rng = np.random.default_rng(0)
    h, w = 16, 32
    normal = np.zeros((h, w, 3), np.float32)
    normal[..., 2] = 1.0
    depth = np.full((h, w), 3.0, np.float32)
    albedo = np.full((h, w, 3), 0.7, np.float32)
    den = Denoiser(32, 16)
    for i in range(3):
        color = rng.random((h, w, 3), dtype=np.float32)
        out = den.denoise(Frame(color, GBuffer(normal=normal, depth=depth, albedo=albedo), index=i))
    assert out.shape == (h, w, 3) and out.dtype == np.float32, (out.shape, out.dtype)
    assert np.isfinite(out).all() and out.std() < color.std(), (out.std(), color.std())
    print("core ok:", den.device.describe() if hasattr(den, "device") else "")
""")


def _env(venv: Path | None = None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    env["PIP_NO_INPUT"] = "1"
    if venv is not None:
        env["VIRTUAL_ENV"] = str(venv)
        env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    return env


def _copy_sources(dst: Path) -> Path:
    """The shipped part of the tree, so the build writes nothing into the repository."""
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info", "build", "dist")
    dst.mkdir(parents=True)
    for name in SHIPPED:
        src = REPO / name
        if src.is_dir():
            shutil.copytree(src, dst / name, ignore=ignore)
        else:
            shutil.copy2(src, dst / name)
    return dst


def test_core_install_is_the_library_alone(tmp_path):
    src = _copy_sources(tmp_path / "src")
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120, env=_env())
    py = venv / "bin" / "python"
    try:
        pip = subprocess.run([str(py), "-m", "pip", "install", str(src)], capture_output=True, text=True,
                             timeout=PIP_TIMEOUT_S, env=_env(venv), cwd=tmp_path)
    except subprocess.TimeoutExpired as exc:
        pytest.fail(f"pip install of the core package ran past {PIP_TIMEOUT_S} s:\n{exc.stdout}\n{exc.stderr}")
    if pip.returncode != 0:
        said = pip.stdout + pip.stderr
        hit = next((s for s in NO_INDEX if s in said), None)
        if hit is not None:
            pytest.skip(f"no package index reachable (pip: {hit!r}): {said.strip().splitlines()[-1]}")
        pytest.fail(f"pip install of the core package failed ({pip.returncode}):\n{said}")

    script = tmp_path / "check_core.py"  # run from tmp_path: the repository is not on sys.path
    script.write_text(CHECK.format(extras=EXTRAS_ONLY))
    run = subprocess.run([str(py), str(script)], capture_output=True, text=True, timeout=300,
                         env=_env(venv), cwd=tmp_path)
    assert run.returncode == 0, f"{run.stdout}\n{run.stderr}"
    assert "core ok" in run.stdout

    svgf = subprocess.run([str(venv / "bin" / "svgf"), "devices"], capture_output=True, text=True, timeout=120,
                          env=_env(venv), cwd=tmp_path)
    assert svgf.returncode == 1, (svgf.returncode, svgf.stdout, svgf.stderr)
    assert "pip install 'svgf-denoiser[cli]'" in svgf.stderr and "Traceback" not in svgf.stderr, svgf.stderr


@pytest.mark.parametrize(("argv", "missing", "extra"), [
    (["serve"], "fastapi", "server"),
    (["render", "cornell-moving"], "tqdm", "tracer"),
    (["compare", "a.exr", "b.exr"], "flip_evaluator", "cli"),
])
def test_a_command_without_its_extra_names_the_extra(argv, missing, extra, monkeypatch, capsys):
    from svgf.cli import main

    monkeypatch.setitem(sys.modules, missing, None)  # find_spec: not installed
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    err = capsys.readouterr().err
    assert exit_.value.code == 1, err
    assert f"svgf {argv[0]} needs {missing}" in err and f"pip install 'svgf-denoiser[{extra}]'" in err, err
