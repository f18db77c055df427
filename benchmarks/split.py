"""Diffuse and specular apart, measured: one denoiser on the whole colour (the default) against two,
one per part of the tracer's specular split (`tracer.PathTracer.render_split`), summed, on the tracer's
sequences of a built dataset.

    python benchmarks/split.py                                  # bench-quick (svgf datasets build bench-quick)
    python benchmarks/split.py --extra clamp_k=1.0 --extra atrous_iterations=2   # specular-only settings

The diffuse denoiser gets ``color - specular`` (with the emission) demodulated by ``albedo -
specular_albedo``, the specular one the specular part demodulated by its albedo (metal F0, the glossy
coat's F0); each keeps its own history. No re-shaded samples on either side (the tracer re-shades the
whole colour, not its parts, so the comparison leaves them out of both). The noisy frames are rendered
again with the dataset's seed (the same 1-spp colour as its EXRs: checked) and scored against the
dataset's references after its warm-up: PSNR, PSNR on the pixels with a specular albedo, temporal error.
Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from quality import parse_extra  # noqa: E402
from reshade import check_rendered_again, dataset_arguments, tracer_dataset  # noqa: E402

from denoiser import Frame, GBuffer, metrics  # noqa: E402
from denoiser.device import Device  # noqa: E402
from denoiser.io import read_canonical  # noqa: E402
from denoiser.pipeline import Denoiser  # noqa: E402
from denoiser.settings import DenoiserSettings  # noqa: E402
from svgf.jobs.sequence import frame_path  # noqa: E402


def split_frames(frame, spec, spec_albedo):
    """(diffuse frame, specular frame) of one render_split result."""
    g = frame.gbuffer
    diffuse = GBuffer(normal=g.normal, depth=g.depth, albedo=np.maximum(g.albedo - spec_albedo, 0).astype(np.float32),
                      object_id=g.object_id, motion=g.motion, emission=g.emission)
    specular = GBuffer(normal=g.normal, depth=g.depth, albedo=spec_albedo, object_id=g.object_id, motion=g.motion)
    return (Frame(np.maximum(frame.color - spec, 0).astype(np.float32), diffuse, index=frame.index),
            Frame(spec, specular, index=frame.index))


def scores(outs, refs, spec_masks, warmup: int) -> dict:
    ps, te, se = [], [], []
    for i in range(warmup, len(outs)):
        m = metrics.frame_metrics(outs[i], refs[i], prev=(outs[i - 1], refs[i - 1]))
        ps.append(m["psnr"])
        te.append(m["temporal"])
        if spec_masks[i].any():
            a, b = metrics.tonemap(outs[i], 1.0), metrics.tonemap(refs[i], 1.0)
            se.append(float(np.mean((a[spec_masks[i]] - b[spec_masks[i]]) ** 2)))
    return {"psnr": float(np.mean(ps)), "temporal": float(np.mean(te)),
            "specular_psnr": float(10 * np.log10(1 / np.mean(se))) if se else None}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    dataset_arguments(ap, "One more split variant: DenoiserSettings of the specular denoiser over the defaults.")
    a = ap.parse_args(argv)
    man, root = tracer_dataset(a, "the split needs")
    from tracer import PathTracer, scenes

    dev, s0 = Device.resolve(a.device), DenoiserSettings()
    variants = {"split": {}, **{f"split, specular {e}": parse_extra(e) for e in a.extra}}
    rows = ["| scene | method | PSNR dB | specular pixels dB | temporal error |", "|---|---|---|---|---|"]
    for seq in man["sequences"]:
        w, h, fr, warmup = man["width"], man["height"], man["frames"], man.get("warmup", 4)
        pt = PathTracer(scenes.get(seq["scene"]), w, h, seed=seq["seed"], device=dev)
        data = [pt.render_split(f) for f in fr]
        check_rendered_again(root, seq, fr[-1], data[-1][0].color)
        refs = [read_canonical(root / frame_path(seq["reference"], f)).color for f in fr]
        masks = [sa.max(axis=-1) > 0 for _, _, sa in data]
        den = Denoiser(w, h, s0, dev)
        results = {"one denoiser": scores([den.denoise(f) for f, _, _ in data], refs, masks, warmup)}
        for name, kw in variants.items():
            dd, ds = Denoiser(w, h, s0, dev), Denoiser(w, h, s0.replace(**kw), dev)
            outs = []
            for d in data:
                fd, fs = split_frames(*d)
                outs.append(dd.denoise(fd) + ds.denoise(fs))
            results[name] = scores(outs, refs, masks, warmup)
        share = float(np.mean([sp.sum() / max(f.color.sum(), 1e-12) for f, sp, _ in data]))
        for name, r in results.items():
            sp = "-" if r["specular_psnr"] is None else f"{r['specular_psnr']:.2f}"
            rows.append(f"| {seq['scene']} ({100 * share:.1f}% specular) | {name} | {r['psnr']:.2f} | {sp} | "
                        f"{r['temporal']:.4f} |")
        print(rows[-len(results):][0].split("|")[1].strip(), "done", file=sys.stderr, flush=True)
    print(f"# One denoiser or two (diffuse + specular): {a.dataset}\n")
    print("\n".join(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
