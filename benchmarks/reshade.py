"""Anti-lag with and without the renderer's help: the temporal gradient from block means alone
(`antilag_reshade` off) against the same with re-shaded samples (A-SVGF's true gradients,
`tracer.PathTracer.render(reshade_block=...)`), and no gradient at all, on the tracer's sequences of a
built dataset (their moving lights and objects).

    python benchmarks/reshade.py                     # bench-quick, build it first: svgf datasets build bench-quick
    python benchmarks/reshade.py --dataset bench-small --extra antilag_reshade_radius=2

The noisy frames are rendered again with the dataset's seed (the same 1-spp frames as its EXRs: checked),
now with their re-shaded samples; the dataset's references score them. Per scene and variant: PSNR,
temporal error and mean brightness against the reference after the dataset's warm-up frames, and PSNR on
the pixels whose lighting changed (`benchmarks/quality.py`'s changed-lighting class). Prints a Markdown
table; --out writes it and a JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from quality import LIGHT_CHANGE_FRAMES, frame_classes, parse_extra  # noqa: E402

from datasets_gen import dataset_dir, get, load_manifest  # noqa: E402
from denoiser import metrics  # noqa: E402
from denoiser.device import Device  # noqa: E402
from denoiser.io import read_canonical  # noqa: E402
from denoiser.pipeline import Denoiser  # noqa: E402
from denoiser.settings import DenoiserSettings  # noqa: E402
from svgf.jobs.sequence import frame_path  # noqa: E402


def variants(extra: list[str]) -> dict[str, dict]:
    out = {"no gradient": {"antilag": False}, "block means": {"antilag_reshade": False},
           "block means + re-shaded (default)": {}}
    for spec in extra:
        out[f"re-shaded, {spec}"] = parse_extra(spec)
    return out


def dataset_arguments(ap: argparse.ArgumentParser, extra_help: str) -> None:
    """The options of the benchmarks that render a tracer dataset's frames again (this one, split.py)."""
    ap.add_argument("--dataset", default="bench-quick")
    ap.add_argument("--root", default=None, help="Datasets folder [SVGF_DATASETS or ./datasets].")
    ap.add_argument("--device", default=None)
    ap.add_argument("--extra", action="append", default=[], metavar="FIELD=VALUE[,..]", help=extra_help)


def tracer_dataset(a, needs: str) -> tuple[dict, Path]:
    """(manifest, folder) of the built tracer dataset `a.dataset`; SystemExit naming the fix otherwise."""
    man = load_manifest(a.dataset, a.root)
    if man is None:
        raise SystemExit(f"{a.dataset}: not built (svgf datasets build {a.dataset})")
    if get(a.dataset).renderer != "tracer":
        raise SystemExit(f"{a.dataset}: not rendered by our tracer; {needs} it")
    return man, dataset_dir(a.dataset, a.root)


def check_rendered_again(root: Path, seq: dict, frame_index: int, color: np.ndarray) -> None:
    """SystemExit unless `color`, frame `frame_index` rendered again, is the dataset's noisy frame."""
    stored = read_canonical(root / frame_path(seq["noisy"], frame_index)).color
    if np.abs(stored - color).max() > 1e-3 * max(1.0, float(stored.max())):
        raise SystemExit(f"{seq['scene']}: the frames rendered again differ from the dataset's (another tracer "
                         "version?): build the dataset again")


def _class_psnr(out, ref, mask) -> tuple[float, int]:
    if mask is None or not mask.any():
        return 0.0, 0
    a, b = metrics.tonemap(out, 1.0), metrics.tonemap(ref, 1.0)
    return float(np.mean((a[mask] - b[mask]) ** 2)), int(mask.sum())


def score_scene(root: Path, man: dict, seq: dict, device, kinds: dict[str, dict], echo=print) -> dict:
    from tracer import PathTracer, scenes

    w, h, fr = man["width"], man["height"], man["frames"]
    warmup = man.get("warmup", 4)
    s0 = DenoiserSettings()
    pt = PathTracer(scenes.get(seq["scene"]), w, h, seed=seq["seed"], device=device)
    frames = [pt.render(f, reshade_block=s0.antilag_block) for f in fr]
    check_rendered_again(root, seq, fr[-1], frames[-1].color)
    ref_frames = [read_canonical(root / frame_path(seq["reference"], f)) for f in fr]
    refs = [r.color for r in ref_frames]
    changed, past = [], []  # the changed-lighting class, as benchmarks/quality.py defines it
    for frame, rf in zip(frames, ref_frames, strict=True):
        changed.append(frame_classes(frame, rf, past).get("changed_lighting"))
        past = [(rf.color, rf.gbuffer, frame.gbuffer.motion), *past][:LIGHT_CHANGE_FRAMES]
    res = {}
    for name, kw in kinds.items():
        den = Denoiser(w, h, s0.replace(**kw), device)
        outs = [den.denoise(f) for f in frames]
        ps, te, br, cl_err, cl_n = [], [], [], 0.0, 0
        for i in range(warmup, len(fr)):
            m = metrics.frame_metrics(outs[i], refs[i], prev=(outs[i - 1], refs[i - 1]))
            ps.append(m["psnr"])
            te.append(m["temporal"])
            br.append(float(outs[i].mean() / max(refs[i].mean(), 1e-12)))
            e, n = _class_psnr(outs[i], refs[i], changed[i])
            cl_err += e * n
            cl_n += n
        res[name] = {"psnr": float(np.mean(ps)), "temporal": float(np.mean(te)), "brightness": float(np.mean(br)),
                     "changed_lighting_psnr": (float(10 * np.log10(1.0 / (cl_err / cl_n))) if cl_n else None),
                     "changed_lighting_pixels": cl_n}
        r = res[name]
        echo(f"  {seq['scene']:16s} {name:36s} {r['psnr']:6.2f} dB  T {r['temporal']:.4f}  "
             f"brightness {r['brightness']:.3f}")
    return res


def markdown(dataset: str, result: dict) -> str:
    lines = [f"# Anti-lag with re-shaded samples: {dataset}", "",
             "| scene | variant | PSNR dB | changed lighting dB | temporal error | brightness |",
             "|---|---|---|---|---|---|"]
    for scene, rows in result.items():
        for name, r in rows.items():
            cl = "-" if r["changed_lighting_psnr"] is None else f"{r['changed_lighting_psnr']:.2f}"
            lines.append(f"| {scene} | {name} | {r['psnr']:.2f} | {cl} | {r['temporal']:.4f} | {r['brightness']:.3f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    dataset_arguments(ap, "One more variant (DenoiserSettings fields over the defaults).")
    ap.add_argument("--out", default=None, help="Folder for reshade_<dataset>.md and .json.")
    a = ap.parse_args(argv)
    man, root = tracer_dataset(a, "re-shaded samples need")
    dev = Device.resolve(a.device)
    kinds = variants(a.extra)
    if any("antilag_block" in kw for kw in kinds.values()):
        raise SystemExit("--extra antilag_block: the frames are rendered with one sample per "
                         f"{DenoiserSettings().antilag_block}x{DenoiserSettings().antilag_block} block (the default "
                         "antilag_block); another block size needs frames rendered for it")
    result = {seq["scene"]: score_scene(root, man, seq, dev, kinds) for seq in man["sequences"]}
    md = markdown(a.dataset, result)
    print(md)
    if a.out:
        out = Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / f"reshade_{a.dataset}.md").write_text(md)
        (out / f"reshade_{a.dataset}.json").write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
