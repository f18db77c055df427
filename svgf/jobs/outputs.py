"""What ``svgf denoise`` writes where: output modes, Blender view layers, per-layer paths (docs/outputs.md).

* ``rgb``: a new EXR of the denoised ``R G B`` (+ ``<aov>.Y``) with the source's data and display
  windows; the default for canonical and per-AOV input.
* ``layer``: a copy of the source EXR that gains ``<layer>.Denoised.R/G/B`` (Blender) or
  ``denoised.R/G/B`` (canonical or plain names); the default for Blender multilayer input.
* ``replace``: a copy of the source EXR whose colour channels hold the denoised colour (Blender:
  ``<layer>.Combined.R/G/B``, also when the noisy colour was read from ``Noisy Image``; canonical: ``R G B``;
  a ``--map color=...``: those channels).

In the copies every other channel, the alpha, every header attribute, both windows, the pixel types and
the compression (lossy ones become ZIP) are kept bit for bit (:mod:`denoiser.io.writer`).

View layers: a Blender multilayer EXR may hold several (``<ViewLayer>.<Pass>.<chan>``). Each one denoised
gets its own denoiser; in ``layer``/``replace`` mode all land in the one output per frame, in ``rgb`` mode
(with more than one layer) each layer's files go to a folder named after the layer beside the output
(``out/frame_0001.exr`` -> ``out/<layer>/frame_0001.exr``), as do the PNG previews of every mode.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

from denoiser.io.canonical import FrameFormatError
from denoiser.io.layout import BLENDER_PASSES, REQUIRED, plan_field, plan_frame, split_channel
from denoiser.io.writer import SourceChannel, source_channels
from svgf.jobs.sequence import SequenceError

OUTPUT_MODES = ("replace", "layer", "rgb")
COLOR_PASSES = BLENDER_PASSES["color"][0]  # Noisy Image, Combined, Image
CANONICAL_DENOISED = ("denoised.R", "denoised.G", "denoised.B")
"""The channels a ``layer`` output adds to a canonical (or plain ``R G B``) source."""


@dataclass(frozen=True)
class LayerTarget:
    """One colour to denoise in each frame: its view layer and the channels an output writes."""

    layer: str | None  # Blender view layer; None: a canonical or per-AOV source (one colour)
    read: tuple[str, ...]  # the colour channels the denoiser reads (names as read_exr gives them)
    replace: tuple[str, ...]  # what a replace-mode copy overwrites
    add: tuple[str, ...]  # what a layer-mode copy adds
    prefix: str  # before AOV channel names in a copy: "<layer>." or ""
    read_type: str  # pixel type of the colour read ("half", "float", "uint"): that of the added channels
    replace_type: str  # pixel type of the replaced channels (kept)
    blender: bool = False  # a view layer of a Blender multilayer file (its default output mode is layer)

    @property
    def label(self) -> str:
        return self.layer if self.layer else "(unnamed)"

    def aov_channel(self, aov: str) -> str:
        return f"{self.prefix}{aov}.Y"


def view_layers(names: Iterable[str]) -> list[str]:
    """The Blender view layers among channel names: every ``<layer>`` of a ``<layer>.<colour pass>.<chan>``
    (``Combined``, ``Noisy Image``, ``Image``), sorted; ``""`` for passes without a layer (``Combined.R``)."""
    found = set()
    for n in names:
        layer, pas, _ = split_channel(n)
        if pas in COLOR_PASSES:
            found.add(layer)
    return sorted(found)


def parse_layers(spec: str | Iterable[str] | None) -> list[str] | None:
    """``"all"`` or None -> None (every layer); ``"A,B"`` or ``["A", "B"]`` -> the names, in order, once."""
    if spec is None:
        return None
    if isinstance(spec, str):
        if spec.strip().lower() == "all":
            return None
        spec = spec.split(",")
    out: list[str] = []
    for s in spec:
        s = s.strip()
        if not s:
            raise SequenceError("layers: empty layer name (expected all or NAME[,NAME...])")
        if s not in out:
            out.append(s)
    return out


def _pass_of(name: str) -> str:
    return split_channel(name)[1]


def _channels(src: Path) -> dict[str, SourceChannel]:
    try:
        return source_channels(src)
    except FrameFormatError:
        raise
    except Exception as exc:  # the header parser names the file; anything else too
        raise FrameFormatError(f"{src}: not a readable EXR file ({exc})") from exc


def _owner(channel: str, layers: Iterable[str]) -> str | None:
    """The view layer (of `layers`) a channel name belongs to: the longest ``LAYER.`` it starts with."""
    name = channel.lstrip("-")
    hits = [x for x in layers if x and name.startswith(x + ".")]
    return max(hits, key=len) if hits else None


def mapping_for_layer(mapping: Mapping | None, layer: str | None, layers: Iterable[str]) -> dict:
    """The parsed ``--map`` as it applies to view layer `layer` when `layers` are denoised: a field whose
    channels all belong to another of those layers (``color=Props.Combined.R,...`` seen from layer
    ``ViewLayer``) is that layer's only, so it is left out here and this layer's own channels are found.
    Without it every layer would denoise the named layer's colour and write over each other's output."""
    mapping = dict(mapping or {})
    if not layer:
        return mapping
    layers = list(layers)
    out = {}
    for f, chans in mapping.items():
        if f != "layer" and chans:
            owners = {_owner(c, layers) for c in chans}
            if None not in owners and layer not in owners:
                continue
        out[f] = chans
    return out


def plan_targets(src: Path, mapping: Mapping | None, layers: str | Iterable[str] | None,
                 colour_file: bool = False) -> tuple[list[LayerTarget], list[str]]:
    """The colours to denoise in the EXR `src` (the first frame) and a line saying what was found.

    `mapping` is the parsed ``--map`` (its ``layer`` picks one view layer); `layers` is ``--layers``
    (None or ``all``: every view layer that has the passes the denoiser needs; names: those, each of which
    must have them). `colour_file`: `src` holds only the colour (``--color``), not a whole frame.
    SequenceError / FrameFormatError name the file and what was wrong."""
    mapping = dict(mapping or {})
    chans = _channels(src)
    names = set(chans)
    picked = mapping.pop("layer", None)
    wanted = parse_layers(layers)
    if picked is not None and layers is not None:
        raise SequenceError("layers: give --layers or --map layer=NAME, not both")
    if colour_file:
        if wanted:
            raise SequenceError(f"layers: {src} is a colour file (--color), not a Blender multilayer EXR")
        read = tuple(r.name for r in plan_field(names, "color", mapping.get("color"), source=str(src)))
        return [_target(None, read, chans, canonical=True)], []
    probe = plan_frame(names, {**mapping, **({"layer": picked} if picked else {})}, source=str(src),
                       required=("color",))
    if not probe.layout.startswith("blender"):
        if wanted:
            raise SequenceError(f"layers: {src} has no Blender view layers ({probe.layout} layout); "
                                "--layers is for Blender multilayer EXRs")
        return [_target(None, _names(probe), chans, canonical=True)], []
    found = view_layers(names)
    if picked is not None:
        wanted = [picked[0]]
    if wanted:
        unknown = [w for w in wanted if w not in found]
        if unknown:
            raise SequenceError(f"layers: {', '.join(map(repr, unknown))} not in {src} (view layers: "
                                f"{', '.join(map(repr, found)) or 'none'})")
    targets, skipped = [], []
    for lay in (wanted or found):
        own = {**mapping_for_layer(mapping, lay, wanted or found), "layer": (lay,)} if lay else mapping
        plan = plan_frame(names, own, source=str(src), required=())
        rebuilt = getattr(plan, "derived", {})  # e.g. a normal rebuilt from depth: the reader can
        missing = [f for f in REQUIRED if f not in plan.fields and f not in rebuilt]
        if missing:
            if wanted:  # asked for by name: the reader's full message
                plan_frame(names, own, source=str(src))
            skipped.append(f"{lay or '(unnamed)'}: no {', '.join(missing)}")
            continue
        targets.append(_target(lay or None, _names(plan), chans))
    if not targets:  # nothing to denoise: the reader's message for the best layer
        plan_frame(names, mapping, source=str(src))
    line = (f"{src}: view layers {', '.join(repr(x) for x in found)}; denoising "
            f"{', '.join(repr(t.layer or '') for t in targets)}")
    if skipped:
        line += f" (skipped {'; '.join(skipped)}: --layers NAME to see what is missing)"
    elif len(found) > len(targets):
        line += " (--layers all for every layer)"
    return targets, [line]


def _names(plan) -> tuple[str, ...]:
    return tuple(r.name for r in plan.fields["color"])


def _target(layer: str | None, read: tuple[str, ...], chans: Mapping[str, SourceChannel],
            canonical: bool = False) -> LayerTarget:
    replace = read
    if canonical:
        add, prefix = CANONICAL_DENOISED, ""
    else:
        own = split_channel(read[0])[0]  # the layer the colour channels are in ("" for none)
        prefix = f"{own}." if own else ""
        add = tuple(f"{prefix}Denoised.{c}" for c in "RGB")
        combined = tuple(f"{prefix}Combined.{c}" for c in "RGB")
        if _pass_of(read[0]) == "Noisy Image" and all(c in chans for c in combined):
            replace = combined  # Blender's denoiser was on: the comp reads Combined, so that is replaced
    return LayerTarget(layer, read, replace, add, prefix, chans[read[0]].pixel_type,
                       chans[replace[0]].pixel_type, blender=not canonical)


_UNSAFE = re.compile(r"[\\/\0]")


def layer_folder(layer: str) -> str:
    """A layer's name as a folder name: path separators (and NUL) become ``_``; ``.``/``..`` are quoted."""
    name = _UNSAFE.sub("_", layer) or "_"
    return f"_{name}" if name in (".", "..") else name


def per_layer_paths(paths: list[Path], targets: list[LayerTarget], suffix: str | None = None) -> dict:
    """layer -> its own file per frame: beside each path, in a folder named after the layer (one layer: the
    paths themselves). `suffix` replaces the file suffix (``.png`` for previews)."""
    out = {}
    folders = {}
    for t in targets:
        folder = layer_folder(t.layer or "_")
        if folder in folders:
            raise SequenceError(f"layers: {folders[folder]!r} and {t.layer!r} would share the folder {folder!r}")
        folders[folder] = t.layer
    for t in targets:
        if len(targets) == 1:
            files = list(paths)
        else:
            files = [p.parent / layer_folder(t.layer or "_") / p.name for p in paths]
        out[t.layer] = [f.with_suffix(suffix) if suffix else f for f in files]
    return out


def check_copy_source(src: Path, mode: str) -> None:
    """replace/layer copy the file the colour comes from: it must be an EXR."""
    if Path(src).suffix.lower() != ".exr":
        raise SequenceError(f"output_mode: {mode} writes a copy of the source EXR, but the colour comes from "
                            f"{src} (use --output-mode rgb)")


__all__ = ["OUTPUT_MODES", "CANONICAL_DENOISED", "LayerTarget", "view_layers", "parse_layers", "plan_targets",
           "layer_folder", "per_layer_paths", "check_copy_source"]
