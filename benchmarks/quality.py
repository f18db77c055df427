"""The quality scoreboard: every method and ablation on every sequence of a dataset, scored with the
`svgf compare` metrics (`denoiser.metrics.frame_metrics`) after the dataset's warm-up frames.

Methods: the noisy input; temporal accumulation only; à-trous spatial only; SVGF with the current
`DenoiserSettings` defaults; SVGF ablations (outlier removal off, history clamping flipped, no
demodulation, albedo accumulation and the temporal gradient flipped, the other à-trous iteration
count of 4/5, the other feedback taps of -1/0/1); Intel OIDN per frame (pyoidn, quality high,
albedo + normal), when installed.

    python benchmarks/quality.py                          # bench-small, build it first: svgf datasets build bench-small
    python benchmarks/quality.py --dataset ci-tiny --root /tmp/ds --out /tmp/q
    python benchmarks/quality.py --extra clamp_k=2.5 --extra clamp_k=4 --no-oidn   # more SVGF variants

Writes to --out (default benchmarks/results/): ``quality_<dataset>.md`` (the tables printed),
``quality_<dataset>.json`` (every number, per frame too) and ``quality_<dataset>_<scene>.png``
(noisy | temporal only | spatial only | SVGF | OIDN | reference | SVGF's FLIP map),
``quality_<dataset>_curves.png`` (PSNR, FLIP, temporal error per frame) and ``quality_<dataset>_classes.png``
(PSNR by pixel class and by object), `svgf.jobs.plots.scoreboard_plots`; ``--plots-from JSON`` redraws
them from an earlier run's JSON without scoring anything.

FLIP (HDR) costs ~1.5 CPU-seconds per 320x180 frame (ten exposures), so it is computed on every
``--flip-every``-th scored frame (and the last); PSNR, SSIM, relMSE and temporal error on all of them.
SVGF vs OIDN is also broken down per frame and by pixel class (history < 4 frames, i.e. recently
disoccluded, vs the rest) and by scene object, to say where SVGF loses and why.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np

from datasets_gen import dataset_dir, get, load_manifest
from denoiser import metrics
from denoiser.device import Device
from denoiser.io import read_canonical, tonemap
from denoiser.pipeline import Denoiser
from denoiser.settings import DenoiserSettings
from denoiser.stabilize import Stabilizer
from svgf.jobs.baselines import oidn_available, oidn_denoise
from svgf.jobs.compare import METRICS, finite_mean, to_json
from svgf.jobs.sequence import frame_path
from svgf.jobs.sheet import tile, write_sheet

FRESH_HISTORY = 4  # pixels with fewer frames of history than this count as "recently disoccluded"
SHEET_METHODS = ("noisy", "temporal only", "spatial only", "svgf", "oidn")


EXTRA: list[str] = []  # --extra FIELD=VALUE[,FIELD=VALUE]: more SVGF variants, e.g. clamp_k=2.5


def parse_extra(spec: str) -> dict:
    """``"clamp_k=2.5,atrous_iterations=5"`` -> changes to the default settings (typed like the field)."""
    d = DenoiserSettings()
    out = {}
    for part in spec.split(","):
        k, _, v = part.partition("=")
        k = k.strip().replace("-", "_")
        if not hasattr(d, k):
            raise ValueError(f"--extra {spec!r}: {k!r} is not a DenoiserSettings field")
        cur = getattr(d, k)
        out[k] = v.strip().lower() in ("1", "true", "on", "yes") if isinstance(cur, bool) else type(cur)(v)
    d.replace(**out)  # validates ranges
    return out


def methods(oidn: bool = True) -> list[tuple[str, DenoiserSettings | str]]:
    """(label, settings or "noisy"/"oidn"). Ablation labels follow the current defaults."""
    d = DenoiserSettings()
    out: list[tuple[str, DenoiserSettings | str]] = [
        ("noisy", "noisy"),
        ("temporal only", DenoiserSettings.temporal_only()),
        ("spatial only", DenoiserSettings.spatial_only()),
        ("svgf", d),
        ("svgf, outlier removal off" if d.outlier_removal else "svgf, outlier removal on",
         d.replace(outlier_removal=not d.outlier_removal)),
        ("svgf, history clamping off" if d.clamp_history else "svgf, history clamping on",
         d.replace(clamp_history=not d.clamp_history)),
        ("svgf, no demodulation" if d.demodulate else "svgf, demodulation on", d.replace(demodulate=not d.demodulate)),
        ("svgf, albedo accumulation off" if d.albedo_accumulate else "svgf, albedo accumulation on",
         d.replace(albedo_accumulate=not d.albedo_accumulate)),
        ("svgf, temporal gradient off" if d.antilag else "svgf, temporal gradient on",
         d.replace(antilag=not d.antilag)),
    ]
    other_iter = 4 if d.atrous_iterations != 4 else 5
    out.append((f"svgf, {other_iter} iterations", d.replace(atrous_iterations=other_iter)))
    for tap in (-1, 0, 1):
        if tap != d.feedback_tap:
            out.append((f"svgf, feedback tap {tap}", d.replace(feedback_tap=tap)))
    for spec in EXTRA:
        out.append((f"svgf, {spec}", d.replace(**parse_extra(spec))))
    if oidn:  # the quality preset stabilises OIDN's own frames (computed once, just before it)
        out += [("oidn", "oidn"), ("quality preset", "quality")]
    return out


def _tm_sqerr(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-pixel squared error of the tonemapped images (the error PSNR averages)."""
    return np.mean((tonemap(a) - tonemap(b)) ** 2, axis=-1)


def _psnr_of(mse: float) -> float | None:
    if mse is None or not np.isfinite(mse):
        return None
    return float("inf") if mse == 0 else float(-10.0 * np.log10(mse))


def score_sequence(ds_root: Path, manifest: dict, seq: dict, device, flip_every: int = 4, oidn: bool = True,
                   sheet: Path | None = None, echo=print) -> dict:
    """Run every method over one sequence of a built dataset; returns means, per-frame rows, analysis."""
    from tracer import scenes as scene_lib

    w, h = manifest["width"], manifest["height"]
    frames = [f for f in manifest["frames"]
              if (ds_root / frame_path(seq["noisy"], f)).exists()
              and (ds_root / frame_path(seq["reference"], f)).exists()]
    warmup = manifest.get("warmup", 4)
    if len(frames) <= warmup:
        raise ValueError(f"{seq['scene']}: only {len(frames)} frames rendered, need more than the {warmup} warm-up")
    scored = frames[warmup:]
    flip_frames = set(scored[::max(1, flip_every)]) | {scored[-1]}
    sheet_frames = {scored[0], scored[len(scored) // 2], scored[-1]}
    flip_frames |= sheet_frames
    ms = methods(oidn)
    dens = {name: Denoiser(w, h, s, device) for name, s in ms if isinstance(s, DenoiserSettings)}
    stabs = {name: Stabilizer(w, h, device=device) for name, s in ms if s == "quality"}
    rows: dict[str, list[dict]] = {name: [] for name, _ in ms}
    secs: dict[str, float] = {name: 0.0 for name, _ in ms}
    prev: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    sheet_rows = []
    try:
        obj_names = {i + 1: (o.name, o.material.kind) for i, o in enumerate(scene_lib.get(seq["scene"]).objects)}
    except KeyError:
        obj_names = {}
    region = {m: {"fresh": [], "history": []} for m, _ in ms}
    static_from = _static_from(seq["scene"])  # frames from here on repeat the last key: a still image
    ref_flicker = []  # mean |tm(r_t) - tm(r_t-1)| on still frames: the temporal error of a perfect output
    per_object: dict[str, dict[int, list[float]]] = {m: {} for m, _ in ms}
    fresh_share = []
    t_seq = time.perf_counter()
    for k, f in enumerate(frames):
        frame = read_canonical(ds_root / frame_path(seq["noisy"], f), index=f)
        ref = read_canonical(ds_root / frame_path(seq["reference"], f), index=f).color
        outs: dict[str, np.ndarray] = {}
        for name, s in ms:
            t0 = time.perf_counter()
            if s == "noisy":
                outs[name] = frame.color
            elif s == "oidn":
                outs[name] = oidn_denoise(frame, quality="high")
            elif s == "quality":
                outs[name] = stabs[name].step(frame, outs["oidn"])
            else:
                outs[name] = dens[name].denoise(frame)
            if k >= warmup:
                secs[name] += time.perf_counter() - t0
        hist = dens["svgf"].history_length()
        if k >= warmup:
            want_flip = f in flip_frames
            flip_maps = {}
            for name, _ in ms:
                m = metrics.frame_metrics(outs[name], ref, prev.get(name), heatmap=want_flip and name == "svgf") \
                    if want_flip else _metrics_no_flip(outs[name], ref, prev.get(name))
                if "flip_map" in m:
                    flip_maps[name] = m.pop("flip_map")
                rows[name].append({"frame": f, **m})
            hit = ~frame.gbuffer.miss_mask()
            fresh = hit & (hist < FRESH_HISTORY)
            fresh_share.append(float(fresh.sum() / max(1, hit.sum())))
            ids = frame.gbuffer.object_id
            for name in outs:
                err = _tm_sqerr(outs[name], ref)
                for key, mask in (("fresh", fresh), ("history", hit & ~fresh)):
                    region[name][key].append((float(err[mask].sum()), int(mask.sum())))
                if ids is not None:
                    for oid in np.unique(ids[hit]):
                        msk = ids == oid
                        per_object[name].setdefault(int(oid), []).append((float(err[msk].sum()), int(msk.sum())))
            if sheet is not None and f in sheet_frames:
                cols = [tile(outs[n]) for n in SHEET_METHODS if n in outs] + [tile(ref)]
                if "svgf" in flip_maps:
                    cols.append(tile(flip_maps["svgf"], ldr=True))
                r = rows["svgf"][-1]
                sheet_rows.append((f"{seq['scene']} frame {f}: SVGF PSNR {r['psnr']:.2f} dB, FLIP {r['flip']:.4f}",
                                   cols))
        if k >= warmup and static_from is not None and f > static_from and "noisy" in prev:
            ref_flicker.append(float(np.mean(np.abs(tonemap(ref) - tonemap(prev["noisy"][1])))))
        for name in outs:
            prev[name] = (outs[name], ref)
        echo(f"  {seq['scene']} frame {f} ({k + 1}/{len(frames)}){' [warm-up]' if k < warmup else ''}: "
             f"{time.perf_counter() - t_seq:.0f} s")
    if sheet is not None and sheet_rows:
        write_sheet(sheet, sheet_rows, [n for n in SHEET_METHODS if n in rows] + ["reference", "SVGF FLIP"])
    n_scored = len(scored)
    mean = {name: {**{mt: finite_mean([r[mt] for r in rs]) for mt in METRICS},
                   "ms_per_frame": None if name == "noisy" else secs[name] / n_scored * 1000}
            for name, rs in rows.items()}

    def pooled(pairs):
        s, n = sum(p[0] for p in pairs), sum(p[1] for p in pairs)
        return _psnr_of(s / n) if n else None

    still = [f for f in scored if static_from is not None and f > static_from]
    analysis = {"fresh_pixel_share": float(np.mean(fresh_share)) if fresh_share else None,
                "still_frames": still,
                "reference_flicker_still": float(np.mean(ref_flicker)) if ref_flicker else None,
                "temporal_still": {n: finite_mean([r["temporal"] for r in rs if r["frame"] in still])
                                   for n, rs in rows.items()} if still else {},
                "temporal_moving": {n: finite_mean([r["temporal"] for r in rs if r["frame"] not in still])
                                    for n, rs in rows.items()},
                "psnr_by_region": {m: {k: pooled(v) for k, v in reg.items()} for m, reg in region.items()
                                   if reg["history"]},
                "psnr_by_object": {}}
    if rows.get("oidn"):
        sv, oi = rows["svgf"], rows["oidn"]
        analysis["frames_oidn_better_psnr"] = [a["frame"] for a, b in zip(sv, oi, strict=True) if b["psnr"] > a["psnr"]]
        analysis["frames_oidn_better_flip"] = [a["frame"] for a, b in zip(sv, oi, strict=True)
                                               if a["flip"] is not None and b["flip"] < a["flip"]]
    for oid in sorted(per_object["svgf"]):
        name, kind = obj_names.get(oid, (f"id {oid}", "?"))
        analysis["psnr_by_object"][name] = {
            "material": kind, **{m: pooled(per_object[m][oid]) for m in per_object},
            "pixel_share": sum(p[1] for p in per_object["svgf"][oid]) / (n_scored * w * h)}
    return {"scene": seq["scene"], "reference_spp": seq["reference_spp"], "frames": frames, "scored": scored,
            "flip_frames": sorted(flip_frames), "mean": mean, "per_frame": rows, "analysis": analysis,
            "mean_motion_px": seq.get("mean_motion_px"), "sheet": str(sheet) if sheet and sheet_rows else None}


def _static_from(scene: str) -> int | None:
    """The last animation key of a built-in scene (camera and objects): later frames are the same image."""
    from tracer import scenes as scene_lib

    try:
        sc = scene_lib.get(scene)
    except KeyError:
        return None
    keys = list(sc.camera) + [k for o in sc.objects for k in (o.keys or {})]
    return max(keys) if keys else None


def _metrics_no_flip(test, ref, prev) -> dict:
    tt, tr = tonemap(test), tonemap(ref)
    temporal = None
    if prev is not None:
        temporal = metrics.temporal_error(tt, tonemap(prev[0]), tr, tonemap(prev[1]))
    return {"psnr": metrics.psnr(tt, tr), "ssim": metrics.ssim(tt, tr), "flip": None,
            "relmse": metrics.relmse(test, ref), "temporal": temporal, "brightness": metrics.brightness(test, ref)}


def _f(v, nd=2):
    if v is None:
        return "-"
    return "inf" if np.isinf(v) else f"{v:.{nd}f}"


def targets(res: dict) -> list[str]:
    """The issue's targets: SVGF beats temporal-only and spatial-only on PSNR and FLIP; temporal <= 0.5x OIDN's."""
    m = res["mean"]
    s = m.get("svgf")
    out = []
    for base in ("temporal only", "spatial only"):
        if base not in m or "svgf" not in m:
            continue
        ok = s["psnr"] > m[base]["psnr"] and s["flip"] < m[base]["flip"]
        out.append(f"SVGF beats {base} on PSNR and FLIP: {'yes' if ok else 'NO'} "
                   f"({_f(s['psnr'])} vs {_f(m[base]['psnr'])} dB, {_f(s['flip'], 4)} vs {_f(m[base]['flip'], 4)})")
    if s and "oidn" in m and m["oidn"]["temporal"]:
        r = s["temporal"] / m["oidn"]["temporal"]
        out.append(f"SVGF temporal error <= 0.5x OIDN's: {'yes' if r <= 0.5 else 'NO'} ({r:.2f}x: "
                   f"{_f(s['temporal'], 4)} vs {_f(m['oidn']['temporal'], 4)})")
    return out


def markdown(result: dict) -> str:
    seqs = result["sequences"]
    names = list(seqs[0]["mean"]) if seqs else []
    lines = [f"Dataset `{result['dataset']}` ({result['width']}x{result['height']}, 1 spp; means over frames after "
             f"{result['warmup']} warm-up frames; FLIP on every {result['flip_every']}th scored frame and the last). "
             f"PSNR dB (tonemapped) / FLIP (HDR) / temporal error (tonemapped).", ""]
    head = "| method | " + " | ".join(f"{s['scene']} ({s['reference_spp']} spp ref) PSNR | FLIP | temporal"
                                      for s in seqs) + " |"
    lines += [head, "|---" * (1 + 3 * len(seqs)) + "|"]
    for n in names:
        cells = []
        for s in seqs:
            m = s["mean"][n]
            cells += [_f(m["psnr"]), _f(m["flip"], 4), _f(m["temporal"], 4)]
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    for s in seqs:
        lines += ["", f"### {s['scene']}: {len(s['scored'])} scored frames ({s['scored'][0]}-{s['scored'][-1]}), "
                      f"reference {s['reference_spp']} spp, mean motion {_f(s['mean_motion_px'])} px/frame", "",
                  "| method | PSNR dB | SSIM | FLIP | relMSE | temporal err | brightness | ms/frame |",
                  "|---|---|---|---|---|---|---|---|"]
        for n, m in s["mean"].items():
            lines.append(f"| {n} | {_f(m['psnr'])} | {_f(m['ssim'], 4)} | {_f(m['flip'], 4)} | {_f(m['relmse'], 4)} "
                         f"| {_f(m['temporal'], 4)} | {_f(m.get('brightness'), 3)} | {_f(m['ms_per_frame'], 1)} |")
        lines.append("")
        lines += [f"- {t}" for t in targets(s)]
        a = s["analysis"]
        if a.get("still_frames"):
            ts, tm_ = a["temporal_still"], a["temporal_moving"]
            still = f"{a['still_frames'][0]}-{a['still_frames'][-1]}"
            lines.append(f"- temporal error, moving frames / still frames {still} (the animation has ended): "
                         + "; ".join(
                             f"{n} {_f(tm_[n], 4)} / {_f(ts[n], 4)}" for n in ("noisy", "svgf", "oidn") if n in ts)
                         + f". A perfect output would score {_f(a['reference_flicker_still'], 4)} on the still frames: "
                           "the reference's own frame-to-frame noise")
        if "frames_oidn_better_psnr" in a:
            lines.append(f"- frames where OIDN beats SVGF: PSNR {len(a['frames_oidn_better_psnr'])}/{len(s['scored'])} "
                         f"{a['frames_oidn_better_psnr']}, FLIP {len(a['frames_oidn_better_flip'])}/"
                         f"{len(s['flip_frames'])} {a['frames_oidn_better_flip']}")
            reg = a["psnr_by_region"]
            lines.append(f"- pixels with < {FRESH_HISTORY} frames of SVGF history (disoccluded): "
                         f"{100 * a['fresh_pixel_share']:.1f}% of hits; PSNR there SVGF {_f(reg['svgf']['fresh'])} "
                         f"vs OIDN {_f(reg['oidn']['fresh'])} dB; elsewhere {_f(reg['svgf']['history'])} vs "
                         f"{_f(reg['oidn']['history'])} dB")
            cols = [c for c in ("noisy", "temporal only", "spatial only", "svgf", "svgf, history clamping on",
                                "svgf, history clamping off", "svgf, 4 iterations", "svgf, 5 iterations", "oidn")
                    if c in s["mean"]]
            lines += ["", "PSNR dB by object (hit pixels of that object id, pooled over the scored frames):", "",
                      "| object (material, share) | " + " | ".join(cols) + " |", "|---" * (1 + len(cols)) + "|"]
            for k, v in a["psnr_by_object"].items():
                lines.append(f"| {k} ({v['material']}, {100 * v['pixel_share']:.0f}%) | "
                             + " | ".join(_f(v.get(c)) for c in cols) + " |")
            lines.append("")
            worse = [(k, v) for k, v in a["psnr_by_object"].items()
                     if v["svgf"] is not None and v["oidn"] is not None and v["oidn"] > v["svgf"]]
            if worse:
                lines.append("- objects where OIDN beats SVGF (PSNR dB, SVGF vs OIDN, share of the image): "
                             + "; ".join(
                    f"{k} ({v['material']}) {_f(v['svgf'])} vs {_f(v['oidn'])}, {100 * v['pixel_share']:.0f}%"
                    for k, v in worse))
    return "\n".join(lines)


def _git_describe() -> str | None:
    """The commit the numbers were measured at (``+dirty`` with uncommitted changes), if in a git checkout."""
    import subprocess

    here = Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=here, capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return head + ("+dirty" if dirty else "")


def run(dataset: str = "bench-small", root=None, out="benchmarks/results", scenes=None, device=None,
        flip_every: int = 4, oidn: bool | None = None, sheets: bool = True, echo=print) -> dict:
    ds = get(dataset)
    ds_root = dataset_dir(dataset, root)
    manifest = load_manifest(dataset, root)
    if manifest is None:
        raise FileNotFoundError(f"{ds_root}/manifest.json: dataset not built (svgf datasets build {dataset})")
    use_oidn = oidn_available() if oidn is None else oidn
    if not use_oidn:
        echo("OIDN column skipped (pyoidn not installed, or --no-oidn)")
    dev = device if isinstance(device, Device) else Device.select(device)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    result = {"benchmark": "quality", "dataset": dataset, "width": manifest["width"], "height": manifest["height"],
              "warmup": manifest.get("warmup", ds.warmup), "flip_every": flip_every, "device": dev.describe(),
              "host": platform.node(), "time": time.strftime("%Y-%m-%dT%H:%M:%S"), "git": _git_describe(),
              "settings_default": DenoiserSettings().to_dict(),
              "methods": {n: (s.to_dict() if isinstance(s, DenoiserSettings) else s) for n, s in methods(use_oidn)},
              "sequences": []}
    for seq in manifest["sequences"]:
        if scenes and seq["scene"] not in scenes:
            continue
        if not seq.get("frames_done"):
            echo(f"{seq['scene']}: not rendered yet, skipped")
            continue
        echo(f"{dataset}/{seq['scene']}: {seq['frames_done']}/{len(manifest['frames'])} frames")
        sheet = out / f"quality_{dataset}_{seq['scene']}.png" if sheets else None
        result["sequences"].append(score_sequence(ds_root, manifest, seq, dev, flip_every=flip_every,
                                                  oidn=use_oidn, sheet=sheet, echo=echo))
    if not result["sequences"]:
        raise ValueError(f"{dataset}: no rendered sequence to score")
    md = markdown(result)
    (out / f"quality_{dataset}.md").write_text(md + "\n")
    (out / f"quality_{dataset}.json").write_text(to_json(result) + "\n")
    write_plots(result, out, dataset, echo)
    return result


def write_plots(result: dict, out, dataset: str, echo=print) -> list[str]:
    """``quality_<dataset>_curves.png`` (per-frame PSNR, FLIP, temporal error) and ``_classes.png`` (PSNR by
    pixel class and object) beside the Markdown table; skipped, saying so, without matplotlib."""
    try:
        from svgf.jobs.plots import scoreboard_plots
    except ImportError as exc:  # pragma: no cover
        echo(f"plots skipped ({exc})")
        return []
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        echo("plots skipped (pip install matplotlib, or the [cli] extra)")
        return []
    return list(scoreboard_plots(result, out, f"quality_{dataset}"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", default="bench-small")
    ap.add_argument("--root", default=None, help="Datasets folder [SVGF_DATASETS or ./datasets].")
    ap.add_argument("--out", default="benchmarks/results")
    ap.add_argument("--scenes", default=None, help="Comma-separated subset of the dataset's scenes.")
    ap.add_argument("--device", default=None)
    ap.add_argument("--flip-every", type=int, default=4, help="FLIP on every Nth scored frame (and the last).")
    ap.add_argument("--extra", action="append", default=[], metavar="FIELD=VALUE[,..]",
                    help="Another SVGF variant to score (repeatable), e.g. --extra clamp_k=2.5")
    ap.add_argument("--no-oidn", action="store_true")
    ap.add_argument("--no-sheets", action="store_true")
    ap.add_argument("-q", "--quiet", action="store_true", help="Only the final tables.")
    ap.add_argument("--plots-from", default=None, metavar="JSON", help="Only redraw the plots of an earlier "
                    "run's quality_<dataset>.json into --out.")
    a = ap.parse_args(argv)
    if a.plots_from:
        import json

        res = json.loads(Path(a.plots_from).read_text())
        for p in write_plots(res, Path(a.out), res["dataset"]):
            print(f"wrote {p}")
        return 0
    log = (lambda s: None) if a.quiet else (lambda s: print(s, file=sys.stderr, flush=True))
    try:
        for spec in a.extra:
            parse_extra(spec)
        EXTRA[:] = a.extra
        res = run(a.dataset, a.root, a.out, a.scenes.split(",") if a.scenes else None, a.device, a.flip_every,
                  False if a.no_oidn else None, not a.no_sheets, echo=log)
    except (FileNotFoundError, ValueError, KeyError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(markdown(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
