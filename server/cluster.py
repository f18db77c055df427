"""Sessions on a Ray cluster: ``svgf serve --cluster auto|local|ray://HOST:PORT|HOST:PORT``.

Each session is a named, detached, restartable Ray actor (`SessionActor`, ``svgf-session-<id>`` in
the ``svgf`` namespace) that owns the session's `Denoiser` and its history on whichever node Ray
placed it (``cpus_per_session`` CPUs, ``gpus_per_session`` GPUs; a fraction shares a GPU). What a
session is lives with its actor, not with the front end:

- the token binding (the digest of the token that created it: another token gets 404);
- the frame order (the last index run, the next one expected, the reorder wait: a frame ahead of the
  next expected index waits up to ``reorder_wait_s`` for the ones before it, whichever front end they
  come through; a frame not after the last one is refused with 409);
- the idle TTL: an actor idle for ``session_ttl_s`` ends itself.

So several front ends (``svgf serve --cluster`` processes on the same cluster) serve the same sessions,
and a front end may restart without the sessions noticing: a front end that gets a request for a session
it never saw looks the actor up by name (`RayEngine.attach`). What a front end keeps is a cache: its turn
queue per session, and a replay buffer of the last ``replay_frames`` frames it forwarded.

An actor that dies (its process crashed, its node went away) is restarted by Ray with an empty history.
A frame that was running then, or that arrives while the actor restarts, gets 503 with Retry-After and
keeps the session (no ``X-History-Reset``): resend it. The first frame after the restart first replays
the buffered frames (denoised again, answers dropped) and answers ``X-History-Replayed: N``. When those
frames are every frame since the session's start or last reset, the history is exactly the one that was
lost; otherwise (a longer history, frames sent through another front end, ``replay_frames=0``) the
answer also says ``X-History-Reset: true``: the history restarted from what could be replayed.

Ray is imported lazily (the ``[cluster]`` extra); nothing else in the service depends on it.
"""

from __future__ import annotations

import collections
import hmac
import logging
import math
import os
import secrets
import threading
import time

import numpy as np

from denoiser.errors import InvalidArgument
from denoiser.settings import DenoiserSettings
from server.engine import RemoteDeviceError, WorkerLost, dummy_frame
from server.errors import ApiError

log = logging.getLogger("svgf.server")

NAMESPACE = "svgf"
PREFIX = "svgf-session-"
FIELDS = ("normal", "depth", "albedo", "emission", "motion", "object_id")


def actor_name(session_id: str) -> str:
    return PREFIX + session_id


# --- the actor ---------------------------------------------------------------------------------------------
class SessionActor:
    """One session on a node: its denoiser, history, owner, frame order and TTL (see the module text).

    Runs with several threads (``max_concurrency``): frames wait for their turn on a condition, so a
    frame that arrives early from one front end can wait for an earlier one from another."""

    def __init__(self, meta: dict, settings: dict, device: str | None, ttl_s: float, reorder_wait_s: float,
                 warmup: bool):
        import ray

        from cluster.unit import gpu_device_spec
        from denoiser.device import Device, list_devices
        from denoiser.stabilize import make_denoiser

        self.meta = dict(meta)
        ctx = ray.get_runtime_context()
        self.restarted = bool(ctx.was_current_actor_reconstructed)
        self.incarnation = secrets.token_hex(8)  # new on every (re)start: a front end sees the restart
        # what the lost incarnation had (its ledger, see _record): which frames a replay must bring back
        self.lost = _ledger_get(meta["id"]) if self.restarted else None
        gpu_ids = ray.get_gpu_ids()
        if device is None and gpu_ids:
            device = gpu_device_spec(gpu_ids, list_devices())
        self.device = Device.select(device)
        w, h = int(meta["width"]), int(meta["height"])
        self.den = make_denoiser(w, h, meta["preset"], DenoiserSettings.from_dict(settings), self.device)
        if warmup:  # the first launch at a size is slow on PoCL: here, not on the session's first frame
            self.den.denoise(dummy_frame(w, h))
            self.den.reset()
        self.ttl_s, self.reorder_wait_s = float(ttl_s), float(reorder_wait_s)
        self.last_index: int | None = None
        self.expect: int | None = None if self.restarted else 0  # a restarted one waits for no lost frame
        self.frames = int(self.lost["frames"]) if self.lost else 0
        self.since_reset = 0
        self.resets = int(self.lost["resets"]) if self.lost else 0  # the cut count goes on across restarts
        self.busy = 0
        self.expired = False
        self.last_used = time.monotonic()
        self.crash_next = False
        self.cond = threading.Condition()
        threading.Thread(target=self._expire, name="svgf-session-ttl", daemon=True).start()

    # -- what front ends read --
    def info(self) -> dict:
        with self.cond:
            self.last_used = time.monotonic()
            return {**self.meta, "incarnation": self.incarnation, "restarted": self.restarted, "lost": self.lost,
                    "last_index": self.last_index, "expect": self.expect, "frames": self.frames,
                    "since_reset": self.since_reset, "resets": self.resets, "expired": self.expired,
                    "memory_bytes": int(self.den.memory_bytes()), "device": self.device.describe(),
                    "node": _node_id(), "pid": os.getpid()}

    def check_owner(self, owner: str) -> bool:
        return not self.expired and hmac.compare_digest(str(self.meta["owner"]), str(owner))

    # -- frames --
    def denoise(self, planes: dict, index: int, incarnation: str | None, replay: bool = False,
                variance: bool = False):
        """("ok", out, history length, memory, frames since the reset, resets), ("restarted", info) when
        `incarnation` is not this one's (the caller replays, then resends), ("out_of_order", last index)
        or ("gone",) once the TTL has ended the session. `replay`: a frame of the lost history brought
        back (no reorder wait, and the ledger keeps describing the lost history until the replay is done).
        `variance`: the reply ends with this frame's variance (read under the same lock: no other front
        end's frame in between)."""
        from denoiser.frame import Frame, GBuffer

        if incarnation is not None and incarnation != self.incarnation:
            return ("restarted", self.info())
        with self.cond:
            if self.expired:
                return ("gone",)
            self.busy += 1
            try:
                deadline = time.monotonic() + self.reorder_wait_s
                while not replay and self.expect is not None and index > self.expect:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        break
                    self.cond.wait(left)
                if self.last_index is not None and index <= self.last_index:
                    return ("out_of_order", self.last_index)
                if self.crash_next:  # fault injection (tests): a native crash in the middle of a frame
                    os._exit(70)
                gb = GBuffer(**{k: planes[k] for k in FIELDS if planes.get(k) is not None})
                out = self.den.denoise(Frame(planes["color"], gb, index=index))
                self.last_index, self.expect = index, index + 1
                self.since_reset += 1
                if not replay:
                    self.frames += 1
                    self.lost = None  # the replay is over: this history is the session's now
                    self._record()
                return ("ok", out, self.den.history_length(), int(self.den.memory_bytes()), self.since_reset,
                        self.resets, self.den.variance() if variance else None)
            finally:
                self.busy -= 1
                self.last_used = time.monotonic()
                self.cond.notify_all()

    def skip(self, index: int) -> None:
        """A front end gave up on frame `index` (a bad body, a client gone): later ones do not wait for it."""
        with self.cond:
            if self.expect is not None and index == self.expect:
                self.expect = index + 1
                self.cond.notify_all()

    def variance(self) -> np.ndarray:
        with self.cond:
            return self.den.variance()

    def reset(self) -> int:
        """Drop the history (a cut): the next frame may have any index. Returns the cut count."""
        with self.cond:
            self.den.reset()
            self.last_index, self.expect = None, None
            self.since_reset = 0
            self.resets += 1
            self.lost = None
            self._record()
            self.last_used = time.monotonic()
            self.cond.notify_all()
            return self.resets

    def inject_crash(self) -> None:
        """Tests and drills: the next frame kills this actor's process (as a segfault in OpenCL would)."""
        self.crash_next = True

    def _record(self) -> None:
        """The ledger (Ray's key-value store, outside this process): what a restart would lose."""
        _ledger_put(self.meta["id"], {"resets": self.resets, "since_reset": self.since_reset,
                                      "last_index": self.last_index, "frames": self.frames})

    def _expire(self) -> None:
        import ray

        period = min(max(self.ttl_s / 4, 0.05), 30.0)
        while True:
            time.sleep(period)
            with self.cond:
                idle = time.monotonic() - self.last_used
                if self.busy or idle <= self.ttl_s:
                    continue
                self.expired = True  # from here on every call is refused: no frame is cut off by the kill
            log.info("event=session_expired session=%s idle_s=%.1f", self.meta["id"][:8], idle)
            _ledger_del(self.meta["id"])
            ray.kill(ray.get_runtime_context().current_actor, no_restart=True)
            return


def _ledger_key(session_id: str) -> str:
    return f"{PREFIX}{session_id}"


def _ledger_put(session_id: str, value: dict) -> None:
    import json

    from ray.experimental.internal_kv import _internal_kv_put

    _internal_kv_put(_ledger_key(session_id), json.dumps(value), overwrite=True, namespace=NAMESPACE)


def _ledger_get(session_id: str) -> dict | None:
    import json

    from ray.experimental.internal_kv import _internal_kv_get

    raw = _internal_kv_get(_ledger_key(session_id), namespace=NAMESPACE)
    return json.loads(raw) if raw else None


def _ledger_del(session_id: str) -> None:
    from ray.experimental.internal_kv import _internal_kv_del

    try:
        _internal_kv_del(_ledger_key(session_id), namespace=NAMESPACE)
    except Exception:  # (the cluster is going away)
        pass


def _node_id() -> str:
    import ray

    return ray.get_runtime_context().get_node_id()


# --- the front end's side ---------------------------------------------------------------------------------
class RayEngine:
    """`server.engine.Engine`'s interface with every session in its own actor on a Ray cluster.

    `cluster`: "auto" (the running cluster), "local" (start one in this process), "ray://HOST:PORT" or
    "HOST:PORT". `replay_frames`: frames each session keeps here to rebuild a restarted actor's history
    (0: none; each costs the frame's decoded planes, up to 64 bytes a pixel). `deadline_s`: the longest
    one call may take before the actor is killed as stuck (Ray restarts it)."""

    def __init__(self, cluster: str = "auto", *, device: str | None = None, cpus_per_session: float = 1.0,
                 gpus_per_session: float = 0.0, replay_frames: int = 8, ttl_s: float = 300.0,
                 reorder_wait_s: float = 2.0, deadline_s: float = 60.0, warmup: bool = True):
        from cluster.runner import connect

        self.cluster = cluster
        self.ray = connect(cluster)
        self.spec, self.cpus, self.gpus = device, float(cpus_per_session), float(gpus_per_session)
        self.replay_frames, self.ttl_s = int(replay_frames), float(ttl_s)
        self.reorder_wait_s, self.deadline_s, self.warmup = float(reorder_wait_s), float(deadline_s), bool(warmup)
        self.restart_s = 5.0  # updated from how long a session's actor took to start
        self.device = _ClusterDevice()
        self._nodes = sum(1 for n in self.ray.nodes() if n.get("Alive"))
        from cluster.unit import thread_env

        env = thread_env(self.cpus) if not self.gpus else {"RAY_EXPERIMENTAL_NOSET_CUDA_VISIBLE_DEVICES": "1"}
        self._actor_cls = self.ray.remote(SessionActor)
        self._actor_opts = dict(namespace=NAMESPACE, lifetime="detached", max_restarts=-1, max_task_retries=0,
                                max_concurrency=8, num_cpus=self.cpus, num_gpus=self.gpus,
                                runtime_env={"env_vars": env} if env else None)
        self._task = self.ray.remote(_denoise_task).options(
            num_cpus=self.cpus, num_gpus=self.gpus, max_retries=0, runtime_env={"env_vars": env} if env else None)

    # -- Engine's interface --
    def describe(self) -> str:
        """(No cluster call: /readyz asks it on the event loop.)"""
        return (f"Ray cluster {self.cluster!r} ({self._nodes} nodes at start; a session is an actor with "
                f"{self.cpus:g} CPU, {self.gpus:g} GPU)")

    def status(self) -> tuple[bool, str]:
        if not self.ray.is_initialized():
            return False, "not connected to the Ray cluster"
        return True, ""

    def warm_up(self, settings: DenoiserSettings) -> None:
        """Nothing to compile here: each actor compiles (from the node's PoCL cache) when it starts."""

    def denoiser(self, width: int, height: int, settings: DenoiserSettings, preset: str = "realtime"):
        """A denoiser for /v1/denoise (one frame, no session): each frame is a Ray task."""
        return _TaskDenoiser(self, width, height, settings, preset)

    def session_denoiser(self, owner: str, width: int, height: int, settings: DenoiserSettings,
                         preset: str = "realtime") -> RayDenoiser:
        """A new session: its actor is started (and warmed up) on the cluster."""
        sid = secrets.token_urlsafe(24)
        meta = {"id": sid, "owner": owner, "width": int(width), "height": int(height), "preset": preset,
                "settings": settings.to_dict(), "created": time.time()}
        t0 = time.monotonic()
        actor = self._actor_cls.options(name=actor_name(sid), **self._actor_opts).remote(
            meta, settings.to_dict(), self.spec, self.ttl_s, self.reorder_wait_s, self.warmup)
        try:
            info = self._get(actor.info.remote(), "starting the session's actor", start=True)
        except WorkerLost as exc:  # still pending: Ray found no node with the resources free
            self._kill(actor)
            raise ApiError(503, "cluster_full", f"the session's actor did not start within {exc.timeout_s:g} s: "
                           f"no node may have {self.cpus:g} CPU and {self.gpus:g} GPU free for it (every session "
                           "holds them while it lives: SVGF_CLUSTER_CPUS, SVGF_CLUSTER_GPUS); retry later or end "
                           "idle sessions", {"Retry-After": "5"}) from None
        except self.ray.exceptions.RayActorError as exc:  # its __init__ failed: no such device, no OpenCL...
            self._kill(actor)
            raise RuntimeError(f"the session's actor could not start: {exc}") from None
        except BaseException:
            self._kill(actor)
            raise
        self.restart_s = max(1.0, time.monotonic() - t0)
        return RayDenoiser(self, actor, info, owned=True)

    def attach(self, session_id: str, owner: str) -> tuple[dict, RayDenoiser] | None:
        """(info, denoiser) of a live session made elsewhere (another front end, or before a restart of
        this one) if `owner` made it; None if there is no such session for this token."""
        try:
            actor = self.ray.get_actor(actor_name(session_id), namespace=NAMESPACE)
        except ValueError:
            return None
        try:
            if not self._get(actor.check_owner.remote(owner), "looking the session up"):
                return None
            info = self._get(actor.info.remote(), "looking the session up")
        except ApiError:
            return None
        except Exception as exc:
            ex = self.ray.exceptions
            down = (WorkerLost, ex.RayActorError, getattr(ex, "ActorUnavailableError", ex.RayActorError))
            if not isinstance(exc, down):
                raise
            try:  # ended for good (its name is free), or restarting (503, retry)
                self.ray.get_actor(actor_name(session_id), namespace=NAMESPACE)
            except ValueError:
                return None
            raise WorkerLost("the session's actor is restarting", self.restart_s, history_kept=True) from None
        return info, RayDenoiser(self, actor, info, owned=False)

    # -- calls --
    def _get(self, ref, what: str, start: bool = False):
        ray = self.ray
        ex = ray.exceptions
        timeout = self.deadline_s * (2 if start else 1)  # a start also opens the device and builds kernels
        try:
            return ray.get(ref, timeout=timeout)
        except ex.GetTimeoutError:
            err = WorkerLost(f"{what} took longer than {timeout:g} s", self.restart_s)
            err.timeout_s = timeout
            raise err from None
        except ex.RayTaskError as exc:  # raised inside the actor
            cause = exc.cause
            from denoiser.errors import is_device_failure

            if isinstance(cause, ApiError):
                raise cause from None
            if is_device_failure(cause):
                raise RemoteDeviceError(f"{type(cause).__name__}: {cause}") from None
            if isinstance(cause, ValueError):
                raise ValueError(str(cause)) from None
            raise RuntimeError(f"{type(cause).__name__} in the session's actor: {cause}") from None

    def _kill(self, actor) -> None:
        try:
            self.ray.kill(actor, no_restart=True)
        except Exception:  # (already gone)
            pass

    def close(self) -> None:
        """Nothing to stop: the sessions are the cluster's and outlive this front end."""


_TASK_DEVICE: dict = {}  # a task worker's device, opened by its first task (Ray reuses worker processes)


def _denoise_task(spec: str | None, width: int, height: int, settings: dict, preset: str, planes: dict, index: int):
    """One stateless frame on a node: (out, history length, variance)."""
    import ray

    from cluster.unit import gpu_device_spec
    from denoiser.device import Device, list_devices
    from denoiser.frame import Frame, GBuffer
    from denoiser.stabilize import make_denoiser

    gpu_ids = ray.get_gpu_ids()
    if spec is None and gpu_ids:
        spec = gpu_device_spec(gpu_ids, list_devices())
    dev = _TASK_DEVICE.get(spec)
    if dev is None:
        dev = _TASK_DEVICE[spec] = Device.select(spec)
    den = make_denoiser(width, height, preset, DenoiserSettings.from_dict(settings), dev)
    gb = GBuffer(**{k: planes[k] for k in FIELDS if planes.get(k) is not None})
    out = den.denoise(Frame(planes["color"], gb, index=index))
    return out, den.history_length(), den.variance()


class _TaskDenoiser:
    """/v1/denoise on the cluster: `denoise` runs one Ray task; the AOVs come back with the result."""

    def __init__(self, engine: RayEngine, width: int, height: int, settings: DenoiserSettings, preset: str):
        self._engine, self.width, self.height = engine, int(width), int(height)
        self._args = (engine.spec, self.width, self.height, settings.to_dict(), preset)
        self._hist = self._var = None

    def denoise(self, frame) -> np.ndarray:
        frame.validate(self.height, self.width)
        if getattr(frame, "reshade", None) is not None:
            raise InvalidArgument("reshade: re-shaded samples are not carried to the cluster's tasks "
                                  "(denoise in process with denoiser.Denoiser to use them)")
        planes = {"color": frame.color, **{k: getattr(frame.gbuffer, k) for k in FIELDS}}
        ref = self._engine._task.remote(*self._args, planes, int(frame.index))
        try:
            out, self._hist, self._var = self._engine._get(ref, "denoising a stateless frame")
        except Exception as exc:
            if isinstance(exc, WorkerLost):  # past the deadline: stop it (its CPUs go back to the cluster)
                self._engine.ray.cancel(ref, force=True)
            ex = self._engine.ray.exceptions
            system = tuple(getattr(ex, n) for n in ("WorkerCrashedError", "NodeDiedError", "ObjectLostError",
                                                    "OwnerDiedError", "RaySystemError") if hasattr(ex, n))
            if isinstance(exc, system):
                raise WorkerLost(f"the Ray worker was lost ({type(exc).__name__}): resend the frame", 1.0) from None
            raise
        return out

    def history_length(self) -> np.ndarray:
        return self._hist

    def variance(self) -> np.ndarray:
        return self._var

    def reset(self) -> None:
        pass

    def memory_bytes(self) -> int:
        return 0


class _ClusterDevice:
    info = None  # no one device: /v1/devices marks none as the selected one


class SessionGone(ApiError):
    def __init__(self, sid: str):
        super().__init__(404, "session_not_found", f"session {sid!r}: its actor has ended (deleted, or evicted "
                         "after its idle TTL)")


MAX_LOSSES = 3
"""Losses of a session's actor in a row (no frame done between) after which the frame is refused (500):
a frame that kills the OpenCL runtime every time must not loop through restarts forever."""


class RayDenoiser:
    """A session's actor seen from a front end: ``denoise``, ``reset``, ``history_length``, ``variance``,
    ``memory_bytes`` as the in-process `Denoiser`, plus the replay buffer and the recovery report
    (`recovery`: {"replayed": n, "complete": bool} after the first frame of a restarted actor).

    The buffer holds (index, planes, cut count) of the last frames this front end sent. After a
    restart the actor reports its lost incarnation's ledger (cut count, frames since the cut, last
    index): the buffered frames of that cut up to that index are replayed, and the history is the lost
    one exactly when they are all the frames since the cut (none came through another front end and
    the buffer held them all)."""

    warmed = True  # the actor ran its dummy frame already

    def __init__(self, engine: RayEngine, actor, info: dict, owned: bool):
        self._engine, self._actor = engine, actor
        self.session_id = info["id"]
        self.width, self.height = int(info["width"]), int(info["height"])
        self.info = info
        self.incarnation: str | None = info["incarnation"]
        self._memory = int(info["memory_bytes"])
        self._history: np.ndarray | None = None
        self._variance: np.ndarray | None = None
        self._buffer: collections.deque = collections.deque(maxlen=max(engine.replay_frames, 0))
        self._lost = False
        self._losses = 0  # losses in a row (see MAX_LOSSES)
        self.recovery: dict | None = None
        self._lock = threading.Lock()

    # -- Denoiser's interface --
    def denoise(self, frame, index: int | None = None, aovs: tuple[str, ...] = ()) -> np.ndarray:
        """Denoise `frame` as the session's frame `index` (default ``frame.index``): the actor orders by it.
        `aovs` naming ``variance``: it comes back with the frame (`variance()` then returns it)."""
        frame.validate(self.height, self.width)
        planes = {"color": frame.color, **{k: getattr(frame.gbuffer, k) for k in FIELDS}}
        index = int(frame.index if index is None else index)
        with self._lock:
            if self._lost:
                self._probe()
            want_var = "variance" in aovs
            reply = self._call(planes, index, variance=want_var)
            if reply[0] == "restarted":
                self._replay(reply[1])
                reply = self._call(planes, index, variance=want_var)
            if reply[0] == "out_of_order":
                raise ApiError(409, "frame_out_of_order", f"frame_index: {index} is not after this "
                               f"session's last frame {reply[1]}; send >= {reply[1] + 1}, or reset=true for a "
                               "new sequence")
            if reply[0] == "gone":
                raise SessionGone(self.session_id)
            if reply[0] != "ok":  # restarted once more between the replay and this frame
                self._lost = True
                raise WorkerLost("the session's actor restarted again while its history was replayed",
                                 self._engine.restart_s, history_kept=True)
            _, out, hist, self._memory, _since, cuts, self._variance = reply
            self._history = hist
            self._losses = 0
            if self._engine.replay_frames > 0:
                self._buffer.append((index, planes, cuts))
            return out

    def history_length(self) -> np.ndarray:
        if self._history is None:
            return np.zeros((self.height, self.width), np.float32)
        return self._history.copy()

    def variance(self) -> np.ndarray:
        """The last frame's variance: the one that came with it if asked for (see `denoise`), else read now."""
        if self._variance is not None:
            return self._variance
        return self._remote("variance", "reading the variance")

    def reset(self) -> None:
        """Drop the history. An actor that is down needs none: it restarts empty (nothing to replay)."""
        with self._lock:
            self._buffer.clear()
            self._history = self._variance = None
            try:
                self._engine._get(self._actor.reset.remote(), "resetting the session")
            except Exception as exc:
                if isinstance(exc, WorkerLost):  # stuck: restarted (empty, as a reset leaves it)
                    self._engine.ray.kill(self._actor, no_restart=False)
                elif not self._actor_lost(exc):
                    raise
                self._gone_or_restarting()
                self._lost = True

    def skip(self, index: int) -> None:
        """This front end gave up on frame `index` (bad body, client gone): the actor waits no more for it."""
        try:
            self._actor.skip.remote(int(index))
        except Exception:  # (the actor is down: a restarted one waits for nothing)
            pass

    def memory_bytes(self) -> int:
        return self._memory

    def close(self) -> None:
        """End the session's actor for good (DELETE): Ray does not restart it, its name is free."""
        self._engine._kill(self._actor)
        _ledger_del(self.session_id)

    def refresh(self) -> dict:
        """The actor's view of the session (another front end may have sent frames)."""
        self.info = self._remote("info", "reading the session")
        return self.info

    # -- internals --
    def _remote(self, method: str, what: str):
        try:
            return self._engine._get(getattr(self._actor, method).remote(), what)
        except Exception as exc:
            if self._actor_lost(exc):
                self._gone_or_restarting()
                raise WorkerLost(f"the session's actor is restarting ({what})", self._engine.restart_s,
                                 history_kept=True) from None
            raise

    def _call(self, planes: dict, index: int, replay: bool = False, variance: bool = False):
        ref = self._actor.denoise.remote(planes, index, self.incarnation, replay, variance)
        try:
            return self._engine._get(ref, f"denoising frame {index}")
        except Exception as exc:
            if isinstance(exc, WorkerLost):  # past the deadline: stuck; Ray restarts it, its history is replayed
                self._engine.ray.kill(self._actor, no_restart=False)
            if self._actor_lost(exc):
                self._lost = True
                self._gone_or_restarting()
                self._losses += 1
                if self._losses > MAX_LOSSES:
                    self._buffer.clear()
                    self._losses = 0
                    raise ApiError(500, "frame_kills_worker", f"frame {index}: the session's actor was lost "
                                   f"{MAX_LOSSES + 1} times in a row on it (last: {type(exc).__name__}); its "
                                   "history was dropped: send the next frame, or this one again (with "
                                   "reset=true)", {"X-History-Reset": "true"}) from None
                raise WorkerLost(f"the session's actor was lost while denoising frame {index} ({type(exc).__name__}"
                                 f"); Ray restarts it: resend the frame after Retry-After seconds (the last "
                                 f"{len(self._buffer)} frames are replayed first)", self._engine.restart_s,
                                 history_kept=True) from None
            raise

    def _actor_lost(self, exc: BaseException) -> bool:
        ex = self._engine.ray.exceptions
        lost = tuple(getattr(ex, n) for n in ("RayActorError", "ActorUnavailableError", "ActorDiedError")
                     if hasattr(ex, n))
        return isinstance(exc, lost) or (isinstance(exc, WorkerLost) and not getattr(exc, "history_kept", False))

    def _gone_or_restarting(self) -> None:
        """After a lost call: 404 if the actor has ended for good (its name is free), else go on (503)."""
        try:
            self._engine.ray.get_actor(actor_name(self.session_id), namespace=NAMESPACE)
        except ValueError:
            raise SessionGone(self.session_id) from None

    def _probe(self) -> None:
        """After a loss: the restarted actor's incarnation (503 again while it is still restarting)."""
        info = self._remote("info", "waiting for the session's actor")
        if info.get("expired"):
            raise SessionGone(self.session_id)
        if info["incarnation"] != self.incarnation:
            self._replay(info)
        self._lost = False

    def _replay(self, info: dict) -> None:
        """The actor restarted with an empty history: denoise again, in order, the buffered frames of the
        history it lost (its ledger: `info["lost"]`). The buffer is changed only once they all ran."""
        lost = info.get("lost")
        frames = list(self._buffer)
        if lost is None:  # no frame since its start: nothing was lost, unless frames are known here
            todo, complete = [], not frames
        else:
            mine = [e for e in frames if e[2] == lost["resets"] and lost["last_index"] is not None
                    and e[0] <= lost["last_index"]]
            n = int(lost["since_reset"])
            todo = mine[len(mine) - min(len(mine), n):] if n else []
            complete = len(todo) == n and (not todo or todo[-1][0] == lost["last_index"])
        self.incarnation = info["incarnation"]
        for index, planes, _cuts in todo:
            reply = self._call(planes, index, replay=True)
            if reply[0] != "ok":  # restarted again: the next attempt starts over from the same ledger
                self._lost = True
                raise WorkerLost("the session's actor restarted again while its history was replayed",
                                 self._engine.restart_s, history_kept=True)
        cuts = info["resets"]
        self._buffer = collections.deque([(i, p, cuts) for i, p, _ in todo], maxlen=self._buffer.maxlen)
        self._lost = False
        prev = self.recovery
        self.recovery = {"replayed": len(todo), "complete": complete and (prev is None or prev["complete"])}
        log.warning("event=session_actor_restarted session=%s replayed=%d complete=%s", self.session_id[:8],
                    len(todo), complete)


def retry_after(exc: WorkerLost) -> str:
    return str(max(1, math.ceil(exc.retry_after_s)))
