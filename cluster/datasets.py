"""``svgf datasets build --cluster``: the missing frames of a dataset's sequences as render units.

`datasets_gen.build.build` hands the frames it would render (a job per sequence: scene, seeds, spp,
size, frames and the noisy / reference path of each) to a ``render_elsewhere`` callback; these turn
them into `RenderUnit`s (chunks of a sequence's frames) and turn the units' results back into what
the build records in its manifest (the device, the tracer, per-frame timings and motion).
"""

from __future__ import annotations

from collections.abc import Iterable

from cluster.plan import RENDER_CHUNK, PlanError, RenderUnit, UnitFrame


def dataset_units(jobs: Iterable[dict], chunk: int | None = None) -> list[RenderUnit]:
    """Units of `chunk` frames (default `RENDER_CHUNK`) of each job's sequence; the unit's shot is the
    scene. The reference is traced with ``tracer.reference_seed(seed)`` as the local build does."""
    if chunk is not None and (isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1):
        raise PlanError(f"chunk: expected a number of frames >= 1, got {chunk!r}")
    step = chunk or RENDER_CHUNK
    units = []
    for j in jobs:
        frames, noisy, ref = list(j["frames"]), list(j["noisy"]), list(j["reference"])
        if not (len(frames) == len(noisy) == len(ref)):
            raise PlanError(f"{j['scene']}: frames, noisy and reference paths differ in number")
        for a in range(0, len(frames), step):
            b = min(a + step, len(frames))
            units.append(RenderUnit(j["scene"], j["scene"],
                                    tuple(UnitFrame(frames[k], {}, noisy[k]) for k in range(a, b)),
                                    (int(j["width"]), int(j["height"])), int(j["spp"]), int(j["reference_spp"]),
                                    tuple(ref[a:b]), int(j["seed"])))
    return units


def collect(units: list[RenderUnit], results) -> dict:
    """The answer `build` expects from ``render_elsewhere``, from the units and their `UnitResult`s."""
    scene_of = {u.id: u.scene for u in units}
    seqs: dict[str, dict] = {}
    devices = []
    for r in results:
        s = seqs.setdefault(scene_of[r.unit], {"tracer": r.tracer, "per_frame": {}})
        s["per_frame"].update(r.stats)
        if r.device not in devices:
            devices.append(r.device)
    return {"device": "; ".join(devices), "sequences": seqs}


__all__ = ["dataset_units", "collect"]
