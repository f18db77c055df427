"""Generate ``docs/settings.md``: one Markdown table per group of `DenoiserSettings` fields.

    python -m denoiser.settings_doc            # rewrite docs/settings.md
    python -m denoiser.settings_doc --check    # exit 1 if docs/settings.md is stale
    python -m denoiser.settings_doc OUT.md     # write elsewhere

Names, defaults, ranges and descriptions come from :meth:`DenoiserSettings.describe_fields`, types
from the dataclass fields. The group of each field is :data:`GROUPS` below: a new field must be added
there (rendering raises ``ValueError`` naming it, and the docs test fails) so that it lands in the
right table.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import fields
from pathlib import Path
from typing import NamedTuple

from denoiser.settings import DenoiserSettings

DEFAULT_PATH = Path(__file__).resolve().parents[1] / "docs" / "settings.md"
REGENERATE = "python -m denoiser.settings_doc"

# group key -> (title, one-line introduction), in the order the tables appear
GROUP_TITLES: dict[str, tuple[str, str]] = {
    "modes": ("Modes", "Switches for whole stages of the pipeline."),
    "demodulation": ("Demodulation", "Dividing the albedo out before filtering and multiplying it back after."),
    "outlier": ("Outlier removal", "Clamping fireflies to their neighbourhood before they enter the history."),
    "reprojection": ("Back projection", "The tests a previous-frame history tap must pass to be reused."),
    "temporal": ("Temporal accumulation", "Blending the reprojected history with the current frame."),
    "antilag": ("Temporal gradient (anti-lag)", "Detecting where the signal changed, per block, and letting the "
                "history follow there."),
    "clamping": ("History clamping", "Pulling the reprojected colour history toward the current frame."),
    "variance": ("Variance", "The per-pixel luminance variance that steers the luminance edge-stopping weight."),
    "atrous": ("À-trous wavelet filter", "Iterations, feedback, the three edge-stopping weights and the energy "
               "correction after it."),
}

GROUPS: dict[str, str] = {
    "temporal": "modes",
    "spatial": "modes",
    "demodulate": "modes",
    "outlier_removal": "modes",
    "clamp_history": "modes",
    "albedo_accumulate": "modes",
    "albedo_epsilon": "demodulation",
    "alpha_albedo": "demodulation",
    "albedo_max_rel_std": "demodulation",
    "albedo_fade": "demodulation",
    "albedo_min_luminance": "demodulation",
    "outlier_radius": "outlier",
    "outlier_k": "outlier",
    "reproj_depth_tolerance": "reprojection",
    "reproj_depth_relative": "reprojection",
    "reproj_normal_cos": "reprojection",
    "reproj_min_weight": "reprojection",
    "alpha": "temporal",
    "alpha_moments": "temporal",
    "history_cap": "temporal",
    "antilag": "modes",
    "antilag_block": "antilag",
    "antilag_noise_k": "antilag",
    "antilag_gain": "antilag",
    "antilag_relight": "antilag",
    "antilag_relight_strength": "antilag",
    "antilag_relight_adaptive": "antilag",
    "antilag_relight_memory": "antilag",
    "antilag_relight_max": "antilag",
    "antilag_reshade": "antilag",
    "antilag_reshade_radius": "antilag",
    "antilag_reshade_gate": "antilag",
    "clamp_gated": "clamping",
    "clamp_radius": "clamping",
    "clamp_k": "clamping",
    "clamp_history_sigma": "clamping",
    "clamp_history_min": "clamping",
    "variance_min_history": "variance",
    "variance_radius": "variance",
    "atrous_iterations": "atrous",
    "feedback_tap": "atrous",
    "sigma_depth": "atrous",
    "sigma_normal": "atrous",
    "sigma_luminance": "atrous",
    "sigma_luminance_young": "atrous",
    "eps_depth": "atrous",
    "eps_luminance": "atrous",
    "energy_block": "atrous",
    "energy_max": "atrous",
}
"""Field name -> group key of :data:`GROUP_TITLES`."""


class Row(NamedTuple):
    name: str
    type: str
    default: object
    range: tuple | None
    doc: str


def rows() -> list[Row]:
    """One row per `DenoiserSettings` field, in declaration order."""
    types = {f.name: f.type if isinstance(f.type, str) else f.type.__name__ for f in fields(DenoiserSettings)}
    return [Row(name, types.get(name, ""), default, rng, doc)
            for name, default, rng, doc in DenoiserSettings.describe_fields()]


def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    return repr(v)


def _cell(text: str) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def render(items: list[Row] | None = None) -> str:
    """The text of ``docs/settings.md``. ValueError naming every field without a group in :data:`GROUPS`."""
    items = rows() if items is None else items
    ungrouped = [r.name for r in items if r.name not in GROUPS]
    if ungrouped:
        raise ValueError(f"{', '.join(ungrouped)}: no group in denoiser.settings_doc.GROUPS; add each field "
                         f"there (groups: {', '.join(GROUP_TITLES)})")
    lines = [
        "# Denoiser settings",
        "",
        f"<!-- Generated by `{REGENERATE}` from `DenoiserSettings`: do not edit by hand. -->",
        "",
        "Every tuning constant of the denoiser is a field of `denoiser.DenoiserSettings`, a frozen dataclass.",
        "Construction checks each value against its range `[lo; hi]` and raises `InvalidArgument` (a",
        "`ValueError`) naming the field; `settings.replace(name=value)` returns a validated copy.",
        "`sigma_normal` is a kernel build constant: changing it builds another program. The pipeline and",
        "the formulas these fields enter are described in [design.md](design.md).",
        "",
    ]
    for key, (title, intro) in GROUP_TITLES.items():
        group = [r for r in items if GROUPS[r.name] == key]
        if not group:
            continue
        lines += [f"## {title}", "", intro, "", "| type | name | default | range | description |",
                  "|---|---|---|---|---|"]
        for r in group:
            rng = f"[{_value(r.range[0])}; {_value(r.range[1])}]" if r.range else "true / false"
            lines.append(f"| {r.type} | `{r.name}` | {_value(r.default)} | {rng} | {_cell(r.doc)} |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m denoiser.settings_doc", description=__doc__.splitlines()[0])
    ap.add_argument("path", nargs="?", type=Path, default=DEFAULT_PATH, help="output file (default: docs/settings.md)")
    ap.add_argument("--check", action="store_true", help="exit 1 if the file differs from what would be written")
    args = ap.parse_args(argv)
    text = render()
    if args.check:
        current = args.path.read_text(encoding="utf-8") if args.path.is_file() else None
        if current != text:
            print(f"{args.path} is stale: run `{REGENERATE}`", file=sys.stderr)
            return 1
        return 0
    args.path.parent.mkdir(parents=True, exist_ok=True)
    args.path.write_text(text, encoding="utf-8", newline="\n")
    print(f"wrote {args.path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
