"""Run a batch's units: in this process one after the other (``local``), or as Ray tasks over a cluster.

``run_batch(plan, "local")`` needs no Ray; ``"auto"`` connects to the running cluster (``ray start
--head`` on this machine, or ``RAY_ADDRESS``), ``"ray://HOST:PORT"`` through the Ray client and
``"HOST:PORT"`` to a cluster's GCS; a Ray connection already made in this process is used as it is.
Ray is imported here only, when a cluster is asked for (``pip install 'svgf-denoiser[cluster]'``).

Each unit is one task asking for ``cpus_per_unit`` CPUs and ``gpus_per_unit`` GPUs (fractions allowed).
On a CPU node the OpenCL runtime's threads are capped at the unit's CPUs; on a GPU node the GPU id Ray
assigned picks the OpenCL GPU device (Ray is told not to narrow ``CUDA_VISIBLE_DEVICES``, so the ids
and the OpenCL device list agree). A unit whose worker died (process killed, node lost) or that failed
with an I/O error is submitted again, up to ``retries`` times; bad input fails the unit at once. The
driver keeps one progress bar (frames written), writes each unit's log (``<log_dir>/<shot>_<a>-<b>.log``,
every attempt appended) and returns a `BatchSummary`.
"""

from __future__ import annotations

import logging
import os
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from cluster.plan import Plan, Unit
from cluster.unit import UnitResult, run_unit, thread_env

log = logging.getLogger("svgf.cluster")

MODES = ("local", "auto")


class BatchError(RuntimeError):
    """Units that failed after their retries; `summary` holds what was done."""

    def __init__(self, message: str, summary: BatchSummary):
        super().__init__(message)
        self.summary = summary


@dataclass
class BatchSummary:
    mode: str
    units: int = 0  # scheduled
    done: int = 0
    frames_written: int = 0
    frames_denoised: int = 0  # warm-up included
    frames_skipped: int = 0  # outputs that existed already
    retries: int = 0
    failed: list[tuple[str, str]] = field(default_factory=list)
    wall_s: float = 0.0
    results: list[UnitResult] = field(default_factory=list)

    @property
    def unit_s(self) -> float:
        """Time the units spent inside their tasks (summed over units)."""
        return sum(r.wall_s for r in self.results)

    @property
    def hosts(self) -> set[str]:
        return {r.host for r in self.results}

    @property
    def nodes(self) -> set[str]:
        return {r.node or r.host for r in self.results}

    @property
    def processes(self) -> set[tuple[str, int]]:
        return {(r.host, r.pid) for r in self.results}

    def line(self) -> str:
        fps = self.frames_written / self.wall_s if self.wall_s > 0 else 0.0
        tail = f", {len(self.failed)} failed" if self.failed else ""
        return (f"batch ({self.mode}): {self.done}/{self.units} units, {self.frames_written} frames written "
                f"({self.frames_denoised} denoised with warm-up, {self.frames_skipped} done already), "
                f"{self.retries} retries{tail} in {self.wall_s:.2f} s ({fps:.2f} frames/s) on "
                f"{len(self.processes)} processes, {len(self.nodes)} nodes")


def log_path(log_dir: str | os.PathLike, unit: Unit) -> Path:
    safe = unit.id.replace(":", "_").replace(os.sep, "_")
    return Path(log_dir) / f"{safe}.log"


def run_batch(plan: Plan, cluster: str = "local", *, settings=None, device: str | None = None,
              reference: bool = False, preset: str = "realtime", cpus_per_unit: float = 1,
              gpus_per_unit: float = 0, retries: int = 2, log_dir: str | os.PathLike | None = None,
              progress: bool = False,
              on_unit: Callable[[UnitResult], None] | None = None,
              unit_fn: Callable[..., UnitResult] = run_unit) -> BatchSummary:
    """Run `plan`'s units (see the module docstring). BatchError if any unit failed after its retries.

    `unit_fn(unit, settings=, device=, reference=, cpus=, gpu_ids=)` runs one unit (default `run_unit`;
    `cluster.unit.run_render_unit` for `RenderUnit`s); a `preset` other than realtime is passed to it too."""
    if retries < 0:
        raise ValueError(f"retries: expected >= 0, got {retries}")
    if cpus_per_unit < 0 or gpus_per_unit < 0:
        raise ValueError("cpus_per_unit / gpus_per_unit: expected >= 0")
    summ = BatchSummary(cluster, units=len(plan.units), frames_skipped=plan.frames_done)
    if log_dir is not None:
        Path(log_dir).mkdir(parents=True, exist_ok=True)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=plan.frames_to_write, unit="frame", desc="batch", dynamic_ncols=True, leave=False)

    def note(unit: Unit, attempt: int, lines: list[str]) -> None:
        if log_dir is None:
            return
        with open(log_path(log_dir, unit), "a") as fh:
            fh.write(f"--- attempt {attempt + 1} ---\n" + "".join(line.rstrip("\n") + "\n" for line in lines))

    def finished(unit: Unit, attempt: int, res: UnitResult) -> None:
        note(unit, attempt, res.log)
        summ.results.append(res)
        summ.done += 1
        summ.frames_written += res.written
        summ.frames_denoised += res.frames
        if bar is not None:
            bar.update(res.written)
        if on_unit is not None:
            on_unit(res)

    def failed(unit: Unit, attempt: int, exc: BaseException, retryable: bool) -> bool:
        """Log the failure; True if the unit is to be tried again."""
        text = "".join(traceback.format_exception_only(type(exc), exc)).strip()
        again = retryable and attempt < retries
        note(unit, attempt, [f"failed: {text}", "retrying" if again else "giving up"])
        log.warning("%s: attempt %d failed (%s)%s", unit.id, attempt + 1, text.splitlines()[-1] if text else "",
                    ", retrying" if again else "")
        if again:
            summ.retries += 1
            if bar is not None:
                bar.set_postfix(retries=summ.retries)
        else:
            summ.failed.append((unit.id, text.splitlines()[-1] if text else type(exc).__name__))
        return again

    kw = {"settings": settings, "device": device, "reference": reference}
    if preset != "realtime":
        kw["preset"] = preset
    t0 = time.perf_counter()
    try:
        if cluster == "local":
            for unit in plan.units:
                attempt = 0
                while True:
                    try:
                        res = unit_fn(unit, cpus=None, gpu_ids=(), **kw)
                    except OSError as exc:
                        if failed(unit, attempt, exc, True):
                            attempt += 1
                            continue
                    except Exception as exc:  # bad input, device errors: not worth a retry
                        failed(unit, attempt, exc, False)
                    else:
                        finished(unit, attempt, res)
                    break
        else:
            _run_ray(plan, cluster, kw, cpus_per_unit, gpus_per_unit, unit_fn, finished, failed)
    finally:
        if bar is not None:
            bar.close()
        summ.wall_s = time.perf_counter() - t0
    if summ.failed:
        names = ", ".join(u for u, _ in summ.failed[:5]) + (" ..." if len(summ.failed) > 5 else "")
        raise BatchError(f"{len(summ.failed)} of {summ.units} units failed ({names}): {summ.failed[0][1]}", summ)
    return summ


# --- Ray --------------------------------------------------------------------------------------------------
def _import_ray():
    try:
        import ray
    except ModuleNotFoundError as exc:
        if exc.name != "ray":
            raise
        raise RuntimeError("cluster: running on a cluster needs Ray, which the core install leaves out: "
                           "pip install 'svgf-denoiser[cluster]'") from None
    return ray


def connect(cluster: str):
    """Connect this process to the Ray cluster `cluster` ("auto", "ray://HOST:PORT", "HOST:PORT") unless
    it is connected already; the `ray` module."""
    ray = _import_ray()
    if not ray.is_initialized():
        try:
            ray.init(address=cluster, logging_level=logging.WARNING, log_to_driver=False)
        except ConnectionError as exc:
            raise RuntimeError(f"cluster: no Ray cluster at {cluster!r} ({exc}); start one with "
                               "'ray start --head' or give --cluster ray://HOST:PORT") from exc
    return ray


def _task(unit_fn, unit: Unit, kw: dict, cpus) -> UnitResult:
    """The body of one Ray task: the unit with the CPUs and GPU ids Ray gave it."""
    import ray

    res = unit_fn(unit, cpus=cpus, gpu_ids=tuple(ray.get_gpu_ids()), **kw)
    res.node = ray.get_runtime_context().get_node_id()
    return res


def _retryable(ray, exc: BaseException) -> bool:
    """Worker or node death, a lost result, or an I/O error inside the task."""
    ex = ray.exceptions
    if isinstance(exc, ex.RayTaskError):
        return isinstance(exc.cause, OSError)
    system = tuple(getattr(ex, n) for n in ("WorkerCrashedError", "NodeDiedError", "LocalRayletDiedError",
                                            "ObjectLostError", "OwnerDiedError", "RaySystemError")
                   if hasattr(ex, n))
    return isinstance(exc, system)


def _run_ray(plan: Plan, cluster: str, kw: dict, cpus: float, gpus: float, unit_fn, finished, failed) -> None:
    ray = connect(cluster)
    env = thread_env(cpus) if not gpus else {"RAY_EXPERIMENTAL_NOSET_CUDA_VISIBLE_DEVICES": "1"}
    remote = ray.remote(_task).options(num_cpus=cpus, num_gpus=gpus, max_retries=0,
                                       runtime_env={"env_vars": env} if env else None)
    fn_ref = ray.put(unit_fn)
    kw_ref = ray.put(kw)
    pending = {}
    for unit in plan.units:
        pending[remote.remote(fn_ref, unit, kw_ref, cpus)] = (unit, 0)
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        ref = ready[0]
        unit, attempt = pending.pop(ref)
        try:
            res = ray.get(ref)
        except Exception as exc:
            if failed(unit, attempt, exc, _retryable(ray, exc)):
                pending[remote.remote(fn_ref, unit, kw_ref, cpus)] = (unit, attempt + 1)
            continue
        finished(unit, attempt, res)


__all__ = ["MODES", "BatchError", "BatchSummary", "run_batch", "connect", "log_path"]
