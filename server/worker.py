"""Crash isolation: the service's OpenCL work runs in a supervised child process.

A kernel can take its whole process down natively (a segfault in the OpenCL runtime), or spin in a
kernel that no signal interrupts. `WorkerEngine` keeps the device, every session's `Denoiser` and
their history in one child process (``svgf-opencl-worker``), so the HTTP front end outlives it:

- a call that finds the child dead, or that runs past ``deadline_s`` (the child is then killed),
  raises `server.engine.WorkerLost`; the front end answers 503 with Retry-After and says the
  session's history was reset. Sessions made on the dead child raise WorkerLost on their next call
  too (their history is gone), then the front end makes them a new denoiser;
- the child is restarted at once in the background (and warmed up with the settings it last had);
  until it is up, calls raise WorkerLost, `status()` says why, and /healthz keeps answering.

Frames cross the process boundary through one shared-memory block per session (a file in /dev/shm,
else the temp folder, mapped by both sides): the front end copies the decoded planes in, the child
denoises from views of them and writes the result and the history length back; only small messages
(operation, session key, which fields are present) go through the pipe. Sessions' frames still run
one at a time each (the front end's turns); different sessions run concurrently on ``threads`` child
threads sharing the device's queue, as they did in one process.
"""

from __future__ import annotations

import atexit
import collections
import itertools
import logging
import mmap
import multiprocessing as mp
import os
import secrets
import signal
import tempfile
import threading
import time
import weakref
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout

import numpy as np

from denoiser.errors import InvalidArgument
from denoiser.settings import DenoiserSettings
from server.engine import RemoteDeviceError, WorkerLost
from server.heap import retain_heap

log = logging.getLogger("svgf.server")

# (field, channels, dtype) of the input planes, then the outputs, in block order
INPUTS = (("color", 3, np.float32), ("normal", 3, np.float32), ("depth", 1, np.float32),
          ("albedo", 3, np.float32), ("emission", 3, np.float32), ("motion", 2, np.float32),
          ("object_id", 1, np.uint32))
OUTPUTS = (("out", 3, np.float32), ("history", 1, np.float32))
GBUFFER_FIELDS = ("normal", "depth", "albedo", "emission", "motion", "object_id")


def block_layout(width: int, height: int) -> tuple[dict[str, tuple[int, tuple[int, ...], type]], int]:
    """{name: (byte offset, shape, dtype)} of a session's shared block and its size in bytes."""
    layout, off = {}, 0
    for name, ch, dt in INPUTS + OUTPUTS:
        shape = (height, width, ch) if ch > 1 else (height, width)
        layout[name] = (off, shape, dt)
        off += int(np.prod(shape)) * np.dtype(dt).itemsize
    return layout, off


def _reserved_file(size: int, folder: str | None) -> tuple[int, str]:
    """(fd, path) of a new file of `size` bytes whose pages are reserved (posix_fallocate): in `folder`
    (/dev/shm), else, when that is full (a container's 64 MiB /dev/shm), in the temp folder. A sparse
    file would instead kill the process with SIGBUS on the first write past the free space."""
    last: OSError | None = None
    for where in dict.fromkeys(d for d in (folder, tempfile.gettempdir()) if d):
        fd, path = tempfile.mkstemp(prefix="svgf-frame-", dir=where)
        try:
            os.posix_fallocate(fd, 0, size)
            return fd, path
        except OSError as exc:
            os.close(fd)
            os.unlink(path)
            last = exc
    raise OSError(last.errno if last else 0, f"no room for a {size}-byte frame block in {folder} or the temp "
                  f"folder ({last.strerror if last else ''}): give the container more shared memory (--shm-size)")


class SharedBlock:
    """A file-backed memory map both processes open by path (tmpfs /dev/shm where there is one)."""

    def __init__(self, size: int, path: str | None = None):
        self.size = max(int(size), 1)
        if path is None:
            folder = "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None
            fd, path = _reserved_file(self.size, folder)
            self.owner = True
        else:
            fd = os.open(path, os.O_RDWR)
            self.owner = False
        self.path = path
        try:
            self.map = mmap.mmap(fd, self.size)
        finally:
            os.close(fd)

    def views(self, width: int, height: int) -> dict[str, np.ndarray]:
        """Each plane's array; ``out_half``: the first half of ``out``'s bytes as (H, W, 3) float16 (a colour
        the worker's denoiser rounded to half for a half answer)."""
        layout, _ = block_layout(width, height)
        v = {k: np.ndarray(shape, dt, buffer=self.map, offset=off) for k, (off, shape, dt) in layout.items()}
        off, shape, _ = layout["out"]
        v["out_half"] = np.ndarray(shape, np.float16, buffer=self.map, offset=off)
        return v

    def unlink(self) -> None:
        """Remove the file: the memory stays mapped in both processes and is freed with the last map,
        so a crash on either side leaves nothing behind."""
        if self.owner:
            try:
                os.unlink(self.path)
            except FileNotFoundError:
                pass

    def close(self) -> None:
        self.unlink()
        try:
            self.map.close()
        except (BufferError, ValueError):  # a view still exported: the map goes with the last view
            pass


# --- the child process ------------------------------------------------------------------------------
def _child_main(conn, spec: str | None, threads: int, heap_retain_mib: int = 0) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the front end, which stops the child
    retain_heap(heap_retain_mib)
    try:
        from denoiser.device import Device

        dev = Device.select(spec)
        conn.send(("ready", dev.info, dev.describe()))
    except BaseException as exc:  # a bad spec, no OpenCL: the front end fails start-up with this text
        conn.send(("error", *_error_reply(exc)))
        return
    child = _Child(dev)
    lock = threading.Lock()
    pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="svgf-opencl")

    def handle(rid, op, args):
        try:
            reply = (rid, True, getattr(child, "op_" + op)(*args))
        except BaseException as exc:
            reply = (rid, False, _error_reply(exc))
        if rid is not None:
            with lock:
                conn.send(reply)

    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):  # the front end is gone
            break
        if msg is None:
            break
        pool.submit(handle, *msg)
    pool.shutdown(wait=True)


def _error_reply(exc: BaseException) -> tuple[str, str, str]:
    """(kind, type name, message) of a failure in the worker: "device" for the library's DeviceError
    (or a pyopencl error it let through), "value" for a bad argument, else "other"."""
    from denoiser.errors import is_device_failure

    device = is_device_failure(exc)
    kind = "device" if device else "value" if isinstance(exc, ValueError) else "other"
    return kind, type(exc).__name__, str(exc)


class _Child:
    """The worker's state: the device and one (Denoiser, shared block) per session key."""

    def __init__(self, device):
        self.device = device
        self.sessions: dict[str, tuple[object, SharedBlock, dict[str, np.ndarray]]] = {}

    def op_warm(self, settings: dict) -> None:
        from server.engine import Engine

        Engine(self.device).warm_up(DenoiserSettings.from_dict(settings))

    def op_create(self, key: str, width: int, height: int, settings: dict, path: str, preset: str) -> int:
        from denoiser.stabilize import make_denoiser

        den = make_denoiser(width, height, preset, DenoiserSettings.from_dict(settings), self.device)
        block = SharedBlock(block_layout(width, height)[1], path)
        self.sessions[key] = (den, block, block.views(width, height))
        return den.memory_bytes()

    def op_denoise(self, key: str, present: tuple[str, ...], index: int, half: bool = False) -> tuple[int, bool]:
        """Denoise the block's frame into ``out`` (float32), or with `half` into ``out_half`` where the
        denoiser rounds it (on its device); returns (device memory, whether ``out_half`` was written)."""
        from denoiser.frame import Frame, GBuffer
        from denoiser.pipeline import denoises_half

        den, _, v = self.sessions[key]
        gb = GBuffer(**{k: v[k] for k in GBUFFER_FIELDS if k in present})
        frame = Frame(v["color"], gb, index=index)
        half = bool(half) and denoises_half(den)
        if half:
            v["out_half"][...] = den.denoise(frame, half=True)
        else:
            v["out"][...] = den.denoise(frame)
        v["history"][...] = den.history_length()
        return den.memory_bytes(), half

    def op_variance(self, key: str) -> np.ndarray:
        return self.sessions[key][0].variance()

    def op_reset(self, key: str) -> None:
        self.sessions[key][0].reset()

    def op_drop(self, key: str) -> None:
        entry = self.sessions.pop(key, None)
        if entry is not None:
            entry[2].clear()
            entry[1].close()

    def op_pid(self) -> int:
        return os.getpid()


# --- the front end's side -----------------------------------------------------------------------------
class _Worker:
    """One started child: its process, pipe, pending calls and reader thread."""

    def __init__(self, spec: str | None, threads: int, start_timeout_s: float, on_exit, heap_retain_mib: int = 0):
        ctx = mp.get_context("spawn")  # never fork a process that holds an OpenCL context
        self.conn, child_end = ctx.Pipe()
        self.proc = ctx.Process(target=_child_main, args=(child_end, spec, threads, heap_retain_mib),
                                name="svgf-opencl-worker", daemon=True)
        self.proc.start()
        child_end.close()
        self.pending: dict[int, Future] = {}
        self.lock = threading.Lock()
        self.alive = True
        self.kill_reason = ""
        self.generation = 0  # set by the engine that starts it
        self.retry_after_s = 1.0  # how long a restart is expected to take (set by the engine)
        if not self.conn.poll(start_timeout_s):
            self.kill()
            raise RuntimeError(f"OpenCL worker did not start within {start_timeout_s:g} s")
        try:
            msg = self.conn.recv()
        except (EOFError, OSError) as exc:
            raise RuntimeError(f"OpenCL worker exited while starting (exit code {self.proc.exitcode})") from exc
        if msg[0] == "error":
            self.proc.join(5)
            kind, _, text = msg[1:]
            raise (ValueError if kind == "value" else RemoteDeviceError if kind == "device" else RuntimeError)(text)
        _, self.info, self.description = msg
        self._on_exit = on_exit
        threading.Thread(target=self._read, name="svgf-worker-reader", daemon=True).start()

    def _read(self) -> None:
        while True:
            try:
                rid, ok, value = self.conn.recv()
            except (EOFError, OSError):
                break
            with self.lock:
                fut = self.pending.pop(rid, None)
            if fut is not None:
                fut.set_result((ok, value))
        self.proc.join(5)
        self._fail(self.kill_reason or f"the OpenCL worker process exited ({_exit_text(self.proc.exitcode)})")

    def _fail(self, why: str) -> None:
        with self.lock:
            if not self.alive:
                return
            self.alive = False
            pending, self.pending = self.pending, {}
        for fut in pending.values():
            fut.set_exception(WorkerLost(why, self.retry_after_s))
        self._on_exit(self, why)

    def send(self, rid, op: str, args) -> Future | None:
        fut = Future() if rid is not None else None
        with self.lock:
            if not self.alive:
                raise WorkerLost("the OpenCL worker process is restarting", self.retry_after_s)
            if fut is not None:
                self.pending[rid] = fut
            try:
                self.conn.send((rid, op, args))
            except (OSError, ValueError) as exc:
                self.pending.pop(rid, None)
                raise WorkerLost(f"the OpenCL worker process is gone ({exc})", self.retry_after_s) from exc
        return fut

    def kill(self, reason: str = "") -> None:
        self.kill_reason = self.kill_reason or reason
        if self.proc.is_alive():
            self.proc.kill()

    def stop(self, timeout: float = 5.0) -> None:
        with self.lock:
            self.alive = False
            pending, self.pending = self.pending, {}
        for fut in pending.values():  # calls in flight end now, not at their deadline
            fut.set_exception(WorkerLost("the server is shutting down", self.retry_after_s))
        try:
            self.conn.send(None)
        except (OSError, ValueError):
            pass
        self.proc.join(timeout)
        self.kill()
        self.conn.close()


def _exit_text(code: int | None) -> str:
    if code is None:
        return "still running"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


class WorkerEngine:
    """`server.engine.Engine`'s interface, with the device in a supervised child process.

    `deadline_s`: longest a call may take (a frame, a session's allocation and warm-up) before the
    child is killed as stuck. `restart_delay_s`: pause before a restart after a crash (a device
    that crashes at once again does not spin). `heap_retain_mib`: the child's `server.heap.retain_heap`.
    """

    def __init__(self, spec: str | None = None, *, threads: int = 4, deadline_s: float = 60.0,
                 start_timeout_s: float = 120.0, restart_delay_s: float = 0.5, heap_retain_mib: int = 0):
        self.spec, self.threads, self.deadline_s = spec, int(threads), float(deadline_s)
        self.heap_retain_mib = int(heap_retain_mib)
        self.start_timeout_s, self.restart_delay_s = float(start_timeout_s), float(restart_delay_s)
        self._ids = itertools.count()
        self._lock = threading.Lock()
        self._drops: collections.deque = collections.deque()
        self._failures = 0  # restarts that failed in a row (the pause before the next one doubles)
        self._warm_settings: DenoiserSettings | None = None
        self.restarts = 0
        self.last_loss = ""
        self._closed = False
        self._worker: _Worker | None = None
        self._start()  # in the caller: a bad spec fails here, like Engine.open
        self.device = _DeviceView(self._worker.info)
        atexit.register(_close_at_exit, weakref.ref(self))

    # -- life cycle --------------------------------------------------------------------------------
    def _start(self) -> None:
        t0 = time.monotonic()
        w = _Worker(self.spec, self.threads, self.start_timeout_s, self._exited, self.heap_retain_mib)
        # a restart: the delay, a start like this one, the warm-up (kernels from PoCL's cache: about as long)
        w.retry_after_s = self.restart_delay_s + 2 * (time.monotonic() - t0)
        with self._lock:
            w.generation = self.generation + 1
            self._worker = w  # one store: a reader never sees the new child with the old generation
        self.description = w.description

    @property
    def generation(self) -> int:
        """How many children have been started: the current child's number (0 before the first)."""
        w = self._worker
        return w.generation if w is not None else 0

    def _exited(self, worker: _Worker, why: str) -> None:
        with self._lock:
            if worker is not self._worker or self._closed:
                return
            self.last_loss = why
            self.restarts += 1
        log.error("event=worker_lost reason=%r generation=%d: restarting the OpenCL worker", why, self.generation)
        threading.Thread(target=self._restart, name="svgf-worker-restart", daemon=True).start()

    def _restart(self) -> None:
        """Start a new child (after a pause that doubles, up to 30 s, while restarts keep failing). A child
        whose warm-up fails is killed: its reader then reports the loss, which schedules the next try,
        so there is never more than one restart in flight."""
        while not self._closed:
            time.sleep(min(self.restart_delay_s * 2 ** self._failures, 30.0))
            try:
                self._start()
            except Exception as exc:  # could not even start: try again; status() says why
                if self._closed:
                    return
                self._failures += 1
                self.last_loss = f"restart failed: {exc}"
                log.error("event=worker_restart_failed reason=%r", str(exc))
                continue
            w = self._worker
            try:
                if self._warm_settings is not None:
                    self._call("warm", self._warm_settings.to_dict())
            except Exception as exc:
                self._failures += 1
                w.kill(f"warm-up after a restart failed: {exc}")
                return
            self._failures = 0
            log.info("event=worker_restarted generation=%d pid=%s", self.generation, w.proc.pid)
            return

    def close(self) -> None:
        self._closed = True
        w = self._worker
        if w is not None:
            w.stop()

    def status(self) -> tuple[bool, str]:
        """(ready, reason): False while the child is down or restarting."""
        w = self._worker
        if w is None or not w.alive:
            return False, f"OpenCL worker restarting after: {self.last_loss}"
        return True, ""

    @property
    def pid(self) -> int | None:
        w = self._worker
        return w.proc.pid if w is not None else None

    # -- calls -------------------------------------------------------------------------------------
    def _call(self, op: str, *args, generation: int | None = None):
        self._send_drops()
        w = self._worker
        if w is not None and generation is not None and generation != w.generation:
            raise WorkerLost("the OpenCL worker restarted since this session began: its history is gone")
        if w is None or not w.alive:
            raise WorkerLost(f"the OpenCL worker process is restarting (after: {self.last_loss})",
                             w.retry_after_s if w is not None else 1.0)
        fut = w.send(next(self._ids), op, args)
        try:
            ok, value = fut.result(timeout=self.deadline_s)
        except FutureTimeout:
            why = f"{op} ran past the {self.deadline_s:g} s deadline (SVGF_FRAME_DEADLINE): the worker was killed"
            w.kill(why)  # the reader sees the pipe close, fails every pending call and restarts the child
            raise WorkerLost(why) from None
        if ok:
            return value
        kind, name, text = value
        if kind == "device":
            raise RemoteDeviceError(f"{name}: {text}")
        if kind == "value":
            raise ValueError(text)
        raise RuntimeError(f"{name} in the OpenCL worker: {text}")

    def _queue_drop(self, key: str, generation: int) -> None:
        """Forget a session in the child of `generation`, on the next call. (Called from a finalizer,
        which may run inside any thread's `send` while it holds the pipe's lock: queue, never send.)"""
        self._drops.append((key, generation))

    def _send_drops(self) -> None:
        """Send the queued drops (fire and forget) to the current child; older generations' are moot."""
        w = self._worker
        while self._drops:
            try:
                key, generation = self._drops.popleft()
            except IndexError:
                return
            if w is not None and w.alive and generation == w.generation:
                try:
                    w.send(None, "drop", (key,))
                except WorkerLost:
                    return

    # -- Engine's interface --------------------------------------------------------------------------
    def describe(self) -> str:
        return f"{self.description} (in worker process {self.pid})"

    def denoiser(self, width: int, height: int, settings: DenoiserSettings, preset: str = "realtime"):
        return RemoteDenoiser(self, width, height, settings, preset)

    def warm_up(self, settings: DenoiserSettings) -> None:
        self._warm_settings = settings
        self._call("warm", settings.to_dict())

    def kill_worker(self, sig: int = signal.SIGKILL) -> None:
        """Send `sig` to the child (tests, soak benchmark: a native crash is SIGSEGV)."""
        pid = self.pid
        if pid is not None:
            os.kill(pid, sig)


def _close_at_exit(ref) -> None:
    engine = ref()
    if engine is not None:
        engine.close()


class _DeviceView:
    """What the front end reads of the device (``engine.device.info``) without holding it."""

    def __init__(self, info):
        self.info = info


class RemoteDenoiser:
    """A `Denoiser` in the worker: ``denoise``, ``reset``, ``history_length``, ``variance``,
    ``memory_bytes`` as the in-process one. Made on one child; if that child dies every call raises
    `WorkerLost` (its history is gone) and the owner makes a new one."""

    def __init__(self, engine: WorkerEngine, width: int, height: int, settings: DenoiserSettings,
                 preset: str = "realtime"):
        self.width, self.height, self.settings = int(width), int(height), settings
        self._engine = engine
        self.generation = engine.generation
        self.key = secrets.token_hex(8)
        self._block = SharedBlock(block_layout(self.width, self.height)[1])
        self._views = self._block.views(self.width, self.height)
        self._finalizer = weakref.finalize(self, _release, weakref.ref(engine), self.key, self.generation,
                                           self._block, self._views)
        try:
            self._memory = engine._call("create", self.key, self.width, self.height, settings.to_dict(),
                                        self._block.path, preset, generation=self.generation)
        finally:
            self._block.unlink()  # the child has it mapped (or failed): nothing stays in /dev/shm
        self._history: np.ndarray | None = None

    def denoise(self, frame, half: bool = False) -> np.ndarray:
        """The colour (H, W, 3) float32, or with `half` float16 rounded by the worker's denoiser."""
        frame.validate(self.height, self.width)
        if getattr(frame, "reshade", None) is not None:
            raise InvalidArgument("reshade: re-shaded samples are not carried to the service's worker processes "
                                  "(denoise in process with denoiser.Denoiser to use them)")
        v = self._views
        present = ["color"]
        v["color"][...] = frame.color
        for k in GBUFFER_FIELDS:
            a = getattr(frame.gbuffer, k)
            if a is not None:
                v[k][...] = a
                present.append(k)
        self._memory, in_half = self._engine._call("denoise", self.key, tuple(present), int(frame.index), bool(half),
                                                   generation=self.generation)
        self._history = v["history"].copy()
        return v["out_half"].copy() if in_half else v["out"].copy()

    def history_length(self) -> np.ndarray:
        if self._history is None:
            return np.zeros((self.height, self.width), np.float32)
        return self._history.copy()

    def variance(self) -> np.ndarray:
        return self._engine._call("variance", self.key, generation=self.generation)

    def reset(self) -> None:
        self._history = None
        self._engine._call("reset", self.key, generation=self.generation)

    def memory_bytes(self) -> int:
        return int(self._memory)

    def close(self) -> None:
        self._finalizer()


def _release(engine_ref, key: str, generation: int, block: SharedBlock, views: dict) -> None:
    engine = engine_ref()
    if engine is not None:
        engine._queue_drop(key, generation)
    views.clear()
    block.close()
