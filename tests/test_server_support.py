"""Helpers shared by the tests/test_server*.py files (no tests here): synthetic frames as EXR bytes,
a numpy stand-in for the OpenCL engine, a free loopback port, a `svgf serve` subprocess, and the same
server (`server.serve.run`) on the numpy engine in a subprocess (``python tests/test_server_support.py``)."""

from __future__ import annotations

import contextlib
import io
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import OpenEXR

from denoiser.frame import Frame, GBuffer
from denoiser.io import write_canonical
from server.engine import Engine

ROOT = Path(__file__).resolve().parents[1]


def make_frame(w: int, h: int, seed: int = 0, index: int = 0) -> Frame:
    """A noisy frame of a slowly panning two-plane scene (deterministic in seed and index)."""
    rng = np.random.default_rng(seed * 100_003 + index)
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    base = 0.3 + 0.2 * np.sin((x + index + seed) * 0.3)[..., None] * np.array([1, 0.7, 0.4], np.float32)
    color = (base * rng.exponential(1.0, (h, w, 3))).astype(np.float32)
    normal = np.zeros((h, w, 3), np.float32)
    normal[..., 2] = 1.0
    depth = (2.0 + 0.01 * y + (x > w // 2) * 1.0).astype(np.float32)
    albedo = np.full((h, w, 3), 0.6, np.float32)
    motion = np.zeros((h, w, 2), np.float32)
    motion[..., 0] = -1.0 if index else 0.0
    oid = np.where(x > w // 2, 2, 1).astype(np.uint32)
    return Frame(
        color, GBuffer(normal=normal, depth=depth, albedo=albedo, motion=motion, object_id=oid), index=index
    )


def exr_bytes(frame: Frame) -> bytes:
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "f.exr"
        write_canonical(p, frame)
        return p.read_bytes()


def frame_bytes(w: int, h: int, seed: int = 0, index: int = 0) -> bytes:
    return exr_bytes(make_frame(w, h, seed, index))


def read_rgb(data: bytes) -> dict[str, np.ndarray]:
    """Channels of a response EXR."""
    with OpenEXR.File(io.BytesIO(data), separate_channels=True) as f:
        return {k: np.array(c.pixels) for k, c in f.channels().items()}


def rgb_of(data: bytes) -> np.ndarray:
    ch = read_rgb(data)
    return np.stack([ch["R"], ch["G"], ch["B"]], axis=-1).astype(np.float32)


class FakeDenoiser:
    """numpy stand-in with the Denoiser interface: an exponential moving average per pixel."""

    fail_next: list = []  # exceptions to raise from the next denoise() calls (class-wide, tests only)

    def __init__(self, width, height, settings):
        self.w, self.h, self.settings = width, height, settings
        self.reset()

    def reset(self):
        self.acc = None
        self.hist = np.zeros((self.h, self.w), np.float32)

    def denoise(self, frame):
        if FakeDenoiser.fail_next:
            raise FakeDenoiser.fail_next.pop(0)
        assert frame.color.shape == (self.h, self.w, 3)
        if self.acc is None or not self.settings.temporal:
            self.acc = frame.color.copy()
            self.hist[:] = 1
        else:
            self.hist = np.minimum(self.hist + 1, self.settings.history_cap)
            a = np.maximum(self.settings.alpha, 1.0 / self.hist)[..., None]
            self.acc = (1 - a) * self.acc + a * frame.color
        time.sleep(0.002)  # let other threads interleave
        return self.acc.astype(np.float32)

    def history_length(self):
        return self.hist.copy()

    def variance(self):
        return np.full((self.h, self.w), 0.25, np.float32)

    def memory_bytes(self):
        return self.w * self.h * 64


class FakeEngine(Engine):
    def __init__(self):
        super().__init__(device=None)
        self.warmed = 0

    def describe(self):
        return "fake numpy engine"

    def denoiser(self, width, height, settings, preset="realtime"):
        return FakeDenoiser(width, height, settings)

    def warm_up(self, settings):
        self.warmed += 1


def have_opencl_pipeline() -> str | None:
    """None when the real Denoiser can run here, else the reason to skip."""
    try:
        from denoiser import Denoiser  # noqa: F401
        from denoiser.device import list_devices
    except Exception as exc:  # the pipeline module may not be there yet
        return f"denoiser.Denoiser not importable: {exc}"
    try:
        if not list_devices():
            return "no OpenCL device"
    except Exception as exc:
        return f"OpenCL unavailable: {exc}"
    return None


def free_port() -> int:
    with contextlib.closing(socket.socket(socket.AF_INET, socket.SOCK_STREAM)) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def _spawn(cmd: list[str], port: int, env: dict | None, timeout: float, what: str):
    import httpx

    full_env = {**os.environ, **(env or {})}
    log = tempfile.TemporaryFile(mode="w+")  # a file, not a pipe: a chatty server never blocks
    proc = subprocess.Popen(cmd, cwd=ROOT, env=full_env, stdout=log, stderr=subprocess.STDOUT, text=True)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + timeout
        while True:
            if proc.poll() is not None:
                log.seek(0)
                raise RuntimeError(f"{what} exited with {proc.returncode}:\n{log.read()}")
            try:
                if httpx.get(url + "/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"{what} not ready after {timeout}s")
            time.sleep(0.2)
        yield url, proc, log
    finally:
        if proc.poll() is None:
            proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:  # pragma: no cover
            proc.kill()
            proc.wait()
        log.close()


@contextlib.contextmanager
def serve(*args: str, env: dict | None = None, timeout: float = 120.0):
    """Run ``python -m svgf serve`` on a free loopback port; yields the base URL once /readyz is 200."""
    port = free_port()
    cmd = [sys.executable, "-m", "svgf", "serve", "--host", "127.0.0.1", "--port", str(port), *args]
    with _spawn(cmd, port, env, timeout, "svgf serve") as (url, _proc, _log):
        yield url


@contextlib.contextmanager
def serve_fake(env: dict | None = None, timeout: float = 60.0):
    """`server.serve.run` (uvicorn, its limits and its drain) on `GateEngine` in a subprocess on a free
    loopback port; ``SVGF_*`` settings come from `env`. Yields (url, Popen, log file) once /readyz is 200."""
    port = free_port()
    env = {"SVGF_HOST": "127.0.0.1", "SVGF_PORT": str(port), "SVGF_WARMUP": "0", **(env or {})}
    with _spawn([sys.executable, str(Path(__file__).resolve())], port, env, timeout, "fake server") as got:
        yield got


class GateDenoiser(FakeDenoiser):
    """With ``SVGF_TEST_GATE=<dir>``: each denoise() creates ``<dir>/entered`` and then waits (30 s at
    most) until ``<dir>/release`` exists, so a test can hold a frame in flight across processes."""

    def denoise(self, frame):
        gate = os.environ.get("SVGF_TEST_GATE")
        if gate:
            Path(gate, "entered").touch()
            deadline = time.monotonic() + 30
            while not Path(gate, "release").exists() and time.monotonic() < deadline:
                time.sleep(0.02)
        return super().denoise(frame)


class GateEngine(FakeEngine):
    def denoiser(self, width, height, settings, preset="realtime"):
        return GateDenoiser(width, height, settings)


if __name__ == "__main__":  # serve_fake's server process
    import logging

    from server.config import ServerConfig
    from server.serve import run

    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    run(ServerConfig.from_env(), access_log=False, engine=GateEngine())
