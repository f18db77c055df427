"""Which EXR channels feed which `Frame` field: the canonical layout, Blender Cycles, or a user mapping.

A :class:`Plan` names, per field, the channels to read (each with a sign, so ``-Vector.Y`` is
possible). :func:`plan_frame` detects the layout from the channel names alone:

* **canonical** (docs/design.md §3.5): ``R G B``, ``N.X/Y/Z``, ``Z``, ``albedo.R/G/B``, ``motion.X/Y``, ``id``...
* **blender** (Cycles multilayer, 3.x to 5.x names): ``<ViewLayer>.<Pass>.<chan>``, split on the
  **last** dot twice, so layer names may hold dots. ``Noisy Image`` (Blender's denoiser on) or
  ``Combined`` -> color; albedo: see below; world ``Normal`` -> normal; ``Depth`` / ``Denoising Depth``
  -> depth (1e10 or 0 = miss); ``Position``; ``IndexOB`` /
  ``Object Index`` -> object_id (all 0: no pass indices were set, so no id); ``Vector.X/Y`` ->
  motion as ``(X, -Y)``: Cycles stores raster(prev) - raster(cur) with raster y up, ours is y down;
  ``Emit`` / ``Emission`` -> emission.

**Albedo on Blender input is specular-aware.** ``Denoising Albedo`` follows mirror and glass bounces:
at 1 spp it is the colour of whatever one sampled reflection hit, far from converged on a metal (median
0.04, p99 22 on a metal sphere), and demodulating by it leaves speckles. When the file has the Diffuse
Color pass (``DiffCol``) the albedo is ``clamp(DiffCol + GlossCol, 0, 1)`` (``GlossCol``, Glossy Color,
when present; DiffCol alone otherwise): first-hit surface colours with no bounce in them. Else
``Denoising Albedo``. Where the sum exceeds :data:`ALBEDO_SUM_LIMIT` on a pixel with some diffuse colour,
``Denoising Albedo`` is used there (DiffCol alone if the file has none): Blender 3.x writes GlossCol as
the specular *tint* (1.0 on every dielectric, measured on the 3.4 test renders) rather than a
reflectance (0.02-0.2 there in 5.0), so the clamped sum would be a white albedo everywhere; on a
dielectric Denoising Albedo does not follow mirror bounces and holds its specular part, which DiffCol
lacks (measured in docs/blender-input.md). A metal has DiffCol 0; with
GlossCol its albedo is its specular colour, without it the core pipeline demodulates by a grey of
``albedo_min_luminance`` where the albedo is tiny. ``Plan.describe()`` (the
mapping line) says which was used; ``--map albedo=Denoising Albedo.R,Denoising Albedo.G,Denoising
Albedo.B`` (or ``albedo=none``) overrides it.

**Missing normals are rebuilt** (:mod:`denoiser.io.reconstruct`): from ``Position`` (world space, as
good as the pass for the denoiser's tests) or, without it, from depth (view space, an approximation:
the normal test then fails under camera rotation). The plan names it (``normal <- rebuilt from ...``)
and :mod:`denoiser.io.checks` warns once per sequence.

A mapping (``{"normal": "N.X,N.Y,N.Z", "motion": "Vector.X,-Vector.Y", "object_id": "none",
"layer": "RenderLayer"}``, the CLI's ``--map``) overrides single fields; names are tried as given,
then under the chosen layer. Mapped channels are taken in our convention (prefix ``-`` to negate).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

from denoiser.frame import Frame, GBuffer
from denoiser.io.canonical import CANONICAL, FrameFormatError

log = logging.getLogger("svgf.io")

FIELDS = ("color", "albedo", "normal", "depth", "position", "object_id", "motion", "emission")
NCHANNELS = {"color": 3, "albedo": 3, "normal": 3, "depth": 1, "position": 3, "object_id": 1,
             "motion": 2, "emission": 3}
REQUIRED = ("color", "normal", "depth")

BLENDER_MISS_DEPTH = 1e10
"""Cycles writes this depth where the camera ray missed (any depth >= 1e9 reads as a miss)."""

# field -> Blender pass names, best first (3.x names and the 4.x/5.x renames), and channel letters.
BLENDER_PASSES = {
    "color": (("Noisy Image", "Combined", "Image"), ("RGB",)),
    "albedo": (("Denoising Albedo",), ("RGB",)),
    "normal": (("Normal",), ("XYZ", "RGB")),
    "depth": (("Depth", "Denoising Depth", "Z"), ("Z", "V", "X", "R", "Y")),
    "position": (("Position",), ("XYZ", "RGB")),
    "object_id": (("IndexOB", "Object Index"), ("X", "V", "R", "Y")),
    "motion": (("Vector",), ("XY",)),
    "emission": (("Emit", "Emission"), ("RGB",)),
}
BLENDER_SIGNS = {"motion": (1.0, -1.0)}  # raster y up (Cycles) -> y down (ours)

# specular-aware albedo: Diffuse Color + Glossy Color (first-hit surface colours, no bounce)
DIFFUSE_COLOR_PASSES = ("DiffCol", "Diffuse Color")
GLOSSY_COLOR_PASSES = ("GlossCol", "Glossy Color")

ALBEDO_SUM_LIMIT = 1.05
"""A DiffCol + GlossCol above this (any channel) is not a reflectance: there, Denoising Albedo (else
DiffCol) is the albedo (Blender 3.x's GlossCol is the specular tint, 1.0 on dielectrics; 5.x's is
Fresnel-weighted)."""

# where each field is switched on in Blender (View Layer Properties > Passes), for the error messages
BLENDER_UI = {
    "color": "Data > Combined",
    "albedo": "Light > Diffuse > Color and Glossy > Color (or Data > Denoising Data)",
    "normal": "Data > Normal",
    "depth": "Data > Z",
    "position": "Data > Position",
    "object_id": "Data > Indexes > Object Index",
    "motion": "Data > Vector (with Render Properties > Motion Blur off)",
    "emission": "Light > Other > Emission",
}

# channel letters of a lone AOV file (one field per file) when its names are neither canonical nor Blender
GENERIC_LETTERS = {3: ("RGB", "XYZ"), 2: ("XY", "RG", "UV"), 1: ("Z", "Y", "R", "V", "X", "A")}


@dataclass(frozen=True)
class ChannelRef:
    name: str
    sign: float = 1.0

    def __str__(self) -> str:
        return ("-" if self.sign < 0 else "") + self.name


@dataclass(frozen=True)
class Plan:
    """Channels per field (absent fields are not read) and where the plan came from."""

    layout: str  # "canonical", "blender", "aov" (one field per file) or any of these + "+map"
    fields: dict[str, tuple[ChannelRef, ...]]
    layer: str | None = None
    added: dict[str, tuple[ChannelRef, ...]] = field(default_factory=dict)
    """Channels summed into a field, then clamped to [0, 1]: ``{"albedo": GlossCol}`` (albedo = DiffCol +
    GlossCol)."""
    derived: dict[str, str] = field(default_factory=dict)
    """Fields the file lacks that are rebuilt from others: ``{"normal": "position"}`` (or ``"depth"``)."""
    other_layers: tuple[str, ...] = ()
    """Blender view layers that could have been read instead (none was named): not read."""
    instead: dict[str, tuple[ChannelRef, ...]] = field(default_factory=dict)
    """Channels read where a field's sum with `added` is no reflectance (over :data:`ALBEDO_SUM_LIMIT`):
    ``{"albedo": Denoising Albedo}``."""

    def describe(self) -> str:
        head = self.layout + (f" (layer {self.layer!r})" if self.layer else "")
        parts = []
        for name in FIELDS:
            refs = self.fields.get(name)
            if refs:
                text = ",".join(str(r) for r in refs)
                if self.added.get(name):
                    alt = self.instead.get(name)
                    alt = ",".join(str(r) for r in alt) if alt else "the first"
                    text = (f"clamp({text} + {','.join(str(r) for r in self.added[name])}, 0, 1), {alt} where "
                            f"the sum is over {ALBEDO_SUM_LIMIT}")
                parts.append(f"{name} <- {text}")
            elif name in self.derived:
                parts.append(f"{name} <- rebuilt from {self.derived[name]} ({DERIVED_SPACE[self.derived[name]]})")
        return f"{head}: " + "; ".join(parts)

    @property
    def albedo_source(self) -> str | None:
        """Which albedo is used, in words: ``"DiffCol + GlossCol"``, ``"Denoising Albedo"``, ... or None."""
        refs = self.fields.get("albedo")
        if not refs:
            return None
        names = [split_channel(refs[0].name)[1] or refs[0].name]
        names += [split_channel(r.name)[1] or r.name for r in self.added.get("albedo", ())[:1]]
        return " + ".join(names)


DERIVED_SPACE = {"position": "world space", "depth": "view space, approximate"}


def split_channel(name: str) -> tuple[str, str, str]:
    """``"My.Layer.Denoising Albedo.R"`` -> ``("My.Layer", "Denoising Albedo", "R")``: last dot, twice."""
    if "." not in name:
        return "", "", name
    rest, chan = name.rsplit(".", 1)
    if "." not in rest:
        return "", rest, chan
    layer, pas = rest.rsplit(".", 1)
    return layer, pas, chan


def _listing(names: Iterable[str]) -> str:
    return ", ".join(sorted(names))


def parse_mapping(spec: str | Mapping | Iterable[str] | None) -> dict[str, tuple[str, ...] | None]:
    """``"normal=N.X,N.Y,N.Z"`` (or several such strings, or a dict) -> ``{"normal": ("N.X", "N.Y", "N.Z")}``.

    ``field=none`` drops a field; the key ``layer`` picks a Blender view layer. ValueError if malformed.
    """
    if spec is None:
        return {}
    items: list[tuple[str, object]]
    if isinstance(spec, Mapping):
        items = list(spec.items())
    else:
        if isinstance(spec, str):
            spec = [spec]
        items = []
        for s in spec:
            for piece in _split_assignments(s):
                if "=" not in piece:
                    raise ValueError(f"--map: expected FIELD=CHANNEL[,CHANNEL...], got {piece!r}")
                k, v = piece.split("=", 1)
                items.append((k.strip(), v))
    out: dict[str, tuple[str, ...] | None] = {}
    for k, v in items:
        if k not in FIELDS and k != "layer":
            raise ValueError(f"--map: {k!r} is not a field (fields: {', '.join(FIELDS)}, or layer)")
        if v is None or (isinstance(v, str) and v.strip().lower() in ("none", "")):
            if k in REQUIRED:
                raise ValueError(f"--map: {k} is required and cannot be dropped")
            out[k] = None
            continue
        chans = tuple(c.strip() for c in (v.split(",") if isinstance(v, str) else v))
        if k == "layer":
            out[k] = (",".join(chans),)
            continue
        if len(chans) != NCHANNELS[k]:
            raise ValueError(f"--map: {k} needs {NCHANNELS[k]} channel(s), got {len(chans)}: "
                             f"{','.join(chans)}")
        out[k] = chans
    return out


def _split_assignments(s: str) -> list[str]:
    """``"normal=N.X,N.Y,N.Z;depth=Z"`` -> two assignments (``;`` separates; so does a new ``field=``)."""
    pieces: list[str] = []
    for chunk in s.split(";"):
        chunk = chunk.strip()
        if not chunk:
            continue
        # "normal=N.X,N.Y,N.Z,depth=Z": a comma followed by "<field>=" starts a new assignment
        cur: list[str] = []
        for tok in chunk.split(","):
            if "=" in tok and cur and tok.split("=", 1)[0].strip() in (*FIELDS, "layer"):
                pieces.append(",".join(cur))
                cur = []
            cur.append(tok)
        pieces.append(",".join(cur))
    return pieces


# --- detection --------------------------------------------------------------------------------------
def _canonical_fields(names: set[str]) -> dict[str, tuple[ChannelRef, ...]]:
    out = {}
    for f, chans in CANONICAL.items():
        if all(c in names for c in chans):
            out[f] = tuple(ChannelRef(c) for c in chans)
    return out


def _blender_index(names: Iterable[str]) -> dict[str, dict[str, dict[str, str]]]:
    """layer -> pass -> channel letter -> full channel name."""
    idx: dict[str, dict[str, dict[str, str]]] = {}
    for n in names:
        layer, pas, chan = split_channel(n)
        if pas:
            idx.setdefault(layer, {}).setdefault(pas, {})[chan] = n
    return idx


# a reference render wants Blender's final image, not the noisy one that its denoiser started from
FINAL_COLOR_PASSES = ("Combined", "Image", "Noisy Image")


def _blender_field(passes: dict[str, dict[str, str]], f: str,
                   final: bool = False) -> tuple[ChannelRef, ...] | None:
    pass_names, letter_sets = BLENDER_PASSES[f]
    if final and f == "color":
        pass_names = FINAL_COLOR_PASSES
    signs = BLENDER_SIGNS.get(f, (1.0,) * NCHANNELS[f])
    for p in pass_names:
        chans = passes.get(p)
        if not chans:
            continue
        if NCHANNELS[f] == 1 and len(chans) == 1:
            return (ChannelRef(next(iter(chans.values()))),)
        for letters in letter_sets:
            if all(c in chans for c in letters):
                return tuple(ChannelRef(chans[c], s) for c, s in zip(letters, signs, strict=True))
    return None


def _blender_fields(names: Iterable[str], layer: str | None, final: bool = False) -> tuple[str | None, dict]:
    idx = _blender_index(names)
    if layer is not None:
        if layer not in idx:
            layers = ", ".join(repr(k) for k in sorted(idx)) or "none"
            raise FrameFormatError(f"layer {layer!r} not found (layers: {layers})")
        candidates = [layer]
    else:
        candidates = sorted(idx)
    best, best_fields, best_score = None, {}, -1
    for lay in candidates:
        fl = {f: r for f in FIELDS if (r := _blender_field(idx[lay], f, final)) is not None}
        score = 10 * sum(f in fl for f in REQUIRED) + len(fl)
        if score > best_score:
            best, best_fields, best_score = lay, fl, score
    return best, best_fields


def readable_layers(names: Iterable[str]) -> list[str]:
    """The Blender view layers of a file that have a colour pass (each could be denoised)."""
    idx = _blender_index(names)
    return sorted(lay for lay in idx if lay and _blender_field(idx[lay], "color") is not None)


def _color_pass(passes: dict[str, dict[str, str]], names: tuple[str, ...]) -> tuple[ChannelRef, ...] | None:
    for p in names:
        chans = passes.get(p, {})
        if all(c in chans for c in "RGB"):
            return tuple(ChannelRef(chans[c]) for c in "RGB")
    return None


def _specular_albedo(names: Iterable[str], layer: str | None) -> tuple[tuple[ChannelRef, ...] | None,
                                                                    tuple[ChannelRef, ...] | None]:
    """(DiffCol channels, GlossCol channels) of `layer`, each None when absent."""
    passes = _blender_index(names).get(layer or "", {})
    diff = _color_pass(passes, DIFFUSE_COLOR_PASSES)
    return diff, (_color_pass(passes, GLOSSY_COLOR_PASSES) if diff else None)


def plan_frame(names: Iterable[str], mapping: Mapping | None = None, source: str = "",
               required: Iterable[str] = REQUIRED, final: bool = False, rebuild: bool = True) -> Plan:
    """Detect the layout of a file with these channel names and apply `mapping` (see module doc).

    `final`: colour from Blender's ``Combined`` even when ``Noisy Image`` exists (for references).
    `rebuild`: a missing normal is planned as rebuilt from position or depth (``Plan.derived``) when the
    file has either.

    FrameFormatError (naming `source`, listing the file's channels and, for Blender or single-layer files,
    what to enable in Blender) when a required field has no channels.
    """
    names = set(names)
    mapping = dict(mapping or {})
    layer = mapping.pop("layer", None)
    layer = layer[0] if layer else None
    canon = _canonical_fields(names)
    if layer is None and "color" in canon:
        layout, lay, fields = "canonical", None, canon
    else:
        try:
            lay, fields = _blender_fields(names, layer, final)
        except FrameFormatError as exc:
            raise FrameFormatError(f"{source}: {exc}; the file has: {_listing(names)}") from None
        layout = "blender"
        if not fields.get("color") and canon:
            layout, lay, fields = "canonical", None, canon
        if lay == "" and layout == "blender":
            lay = None
    fields = dict(fields)
    added: dict[str, tuple[ChannelRef, ...]] = {}
    instead: dict[str, tuple[ChannelRef, ...]] = {}
    if layout == "blender" and not final:
        diff, gloss = _specular_albedo(names, lay)
        if diff:
            if gloss:
                added["albedo"] = gloss
                if fields.get("albedo"):
                    instead["albedo"] = fields["albedo"]  # Denoising Albedo, where the sum is a tint
            fields["albedo"] = diff
    if mapping:
        layout += "+map"
        for f, chans in mapping.items():
            added.pop(f, None)
            instead.pop(f, None)
            if chans is None:
                fields.pop(f, None)
                continue
            fields[f] = tuple(_resolve(c, names, lay, source, f) for c in chans)
    derived: dict[str, str] = {}
    required = tuple(required)
    if rebuild and "normal" in required and "normal" not in fields and mapping.get("normal", ()) is not None:
        src = next((f for f in ("position", "depth") if f in fields), None)
        if src is not None:
            derived["normal"] = src
    missing = [f for f in required if f not in fields and f not in derived]
    if missing:
        raise FrameFormatError(_missing_message(source, missing, names, layout))
    others = ()
    if layout.startswith("blender") and layer is None and lay:
        others = tuple(x for x in readable_layers(names) if x != lay)
    return Plan(layout, fields, lay, added, derived, others, instead)


def _resolve(spec: str, names: set[str], layer: str | None, source: str, f: str) -> ChannelRef:
    sign = 1.0
    if spec.startswith("-"):
        sign, spec = -1.0, spec[1:]
    for cand in (spec, f"{layer}.{spec}" if layer else None):
        if cand and cand in names:
            return ChannelRef(cand, sign)
    raise FrameFormatError(f"{source}: --map {f}: no channel {spec!r}; the file has: {_listing(names)}")


def _missing_message(source: str, missing: list[str], names: set[str], layout: str) -> str:
    want = []
    for f in missing:
        canon = "/".join(CANONICAL[f])
        blender = " or ".join(f"<layer>.{p}.*" for p in BLENDER_PASSES[f][0])
        want.append(f"{f} ({canon}, or {blender})")
    hint = ""
    if "normal" in missing and any(split_channel(n)[1] == "Denoising Normal" for n in names):
        hint = (" (Denoising Normal is not used as it is not in world space; pass --map "
                "normal=Denoising Normal.X,Denoising Normal.Y,Denoising Normal.Z to use it anyway)")
    enable = "; ".join(BLENDER_UI[f] for f in missing)
    if "normal" in missing:
        enable += " (or Data > Position or Z: normals are then rebuilt from them)"
    if not any("." in n for n in names):
        hint += (f". This is a single-layer EXR ({_listing(names)} only): if it comes from Blender, set Output "
                 "Properties > Output > File Format to OpenEXR MultiLayer and enable, in View Layer Properties "
                 f"> Passes: {enable}")
    elif layout.startswith("blender"):
        hint += f". In Blender, enable View Layer Properties > Passes > {enable}"
    return f"{source}: missing {'; '.join(want)}{hint}; the file has: {_listing(names)}"


def plan_field(names: Iterable[str], f: str, mapping_chans: tuple[str, ...] | None = None,
               source: str = "") -> tuple[ChannelRef, ...]:
    """Channels of field `f` in a file that holds only that AOV (``--normal normal_####.exr``).

    Tried in order: the mapping, canonical names, Blender pass names, then generic letters
    (``R G B`` / ``X Y Z``; ``X Y`` for motion; one channel for depth and id). Motion read with
    generic letters is taken in our convention (pixels, previous - current, y down).
    """
    names = set(names)
    if mapping_chans:
        return tuple(_resolve(c, names, None, source, f) for c in mapping_chans)
    canon = CANONICAL[f]
    if all(c in names for c in canon):
        return tuple(ChannelRef(c) for c in canon)
    _, bl = _blender_fields(names, None)
    if f in bl:
        return bl[f]
    n = NCHANNELS[f]
    if n == 1 and len(names) == 1:
        return (ChannelRef(next(iter(names))),)
    for letters in GENERIC_LETTERS[n]:
        if all(c in names for c in letters):
            return tuple(ChannelRef(c) for c in letters)
    raise FrameFormatError(f"{source}: no channels for {f} (expected {'/'.join(canon)}, "
                           f"{' or '.join('/'.join(ls) for ls in GENERIC_LETTERS[n])}); "
                           f"the file has: {_listing(names)}")


# --- decoding ---------------------------------------------------------------------------------------
def extract(ch: Mapping[str, np.ndarray], fields: Mapping[str, tuple[ChannelRef, ...]],
            blender: bool = False, added: Mapping[str, tuple[ChannelRef, ...]] | None = None,
            instead: Mapping[str, tuple[ChannelRef, ...]] | None = None) -> dict[str, np.ndarray | None]:
    """Arrays per field from channels, in `Frame`'s dtypes; Blender conventions applied if `blender`.

    `added` channels are summed into their field, then clamped to [0, 1] (albedo = DiffCol + GlossCol; where
    that sum is over :data:`ALBEDO_SUM_LIMIT` and DiffCol is not 0, the `instead` channels, else DiffCol
    alone).
    Depth 0 or >= 1e9 is a miss (inf): Cycles writes 1e10 in Depth and 0 in Denoising Depth where the
    camera ray hit nothing, and neither is a bad value."""
    out: dict[str, np.ndarray | None] = {}
    for f, refs in fields.items():
        if f == "object_id":
            a = np.asarray(ch[refs[0].name])
            if a.dtype.kind == "f":
                a = np.rint(np.nan_to_num(np.abs(a), nan=0.0, posinf=0.0))
            a = a.astype(np.uint32)
            if blender and not a.any():
                a = None  # no pass indices set: every object reads 0, so no id test
            out[f] = a
            continue
        first = np.asarray(ch[refs[0].name])
        a = np.empty(first.shape + ((len(refs),) if len(refs) > 1 else ()), np.float32)
        for c, r in enumerate(refs):
            dst = a[..., c] if len(refs) > 1 else a
            if r.sign < 0:
                np.negative(ch[r.name], out=dst, casting="unsafe")
            else:
                np.copyto(dst, ch[r.name], casting="unsafe")
        if added and added.get(f):
            total = np.empty_like(a)
            for c, r in enumerate(added[f]):
                np.copyto(total[..., c], ch[r.name], casting="unsafe")
                if r.sign < 0:
                    np.negative(total[..., c], out=total[..., c])
            total += a
            tint = np.maximum(np.maximum(total[..., 0], total[..., 1]), total[..., 2]) > ALBEDO_SUM_LIMIT
            tint &= np.maximum(np.maximum(a[..., 0], a[..., 1]), a[..., 2]) > 0  # the sum is no reflectance
            if instead and instead.get(f) and tint.any():
                for c, r in enumerate(instead[f]):
                    np.copyto(a[..., c], ch[r.name], casting="unsafe", where=tint)
            if not tint.any():
                a = total
            elif not tint.all():
                a[~tint] = total[~tint]
            np.clip(a, 0.0, 1.0, out=a)
        if f == "depth":
            a[(a >= 1e9) | (a == 0)] = np.inf
        out[f] = a
    return out


def assemble(arrays: Mapping[str, np.ndarray | None], index: int = 0, source: str = "", reshade=None) -> Frame:
    """A validated `Frame` from field arrays (and re-shaded samples, `Reshade` or None); FrameFormatError
    naming `source` if they do not fit."""
    try:
        g = GBuffer(normal=arrays.get("normal"), depth=arrays.get("depth"), albedo=arrays.get("albedo"),
                    position=arrays.get("position"), object_id=arrays.get("object_id"),
                    motion=arrays.get("motion"), emission=arrays.get("emission"))
        return Frame(arrays.get("color"), g, index=int(index), reshade=reshade)
    except ValueError as exc:
        raise FrameFormatError(f"{source}: {exc}") from exc


_last_logged: dict[str, str] = {}
_log_lock = threading.Lock()


def log_plan(plan: Plan, source: str, key: str | None = None) -> None:
    """One INFO line naming which channels map to which field. With a `key` (one per sequence), a
    mapping that repeats the last one logged under that key goes to DEBUG instead."""
    text = plan.describe()
    first = True
    if key is not None:
        with _log_lock:
            first = _last_logged.get(key) != text
            _last_logged[key] = text
    log.log(logging.INFO if first else logging.DEBUG, "%s: %s", source, text)
