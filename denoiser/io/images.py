"""Non-EXR images through OpenImageIO: PNG, JPEG, TIFF, BMP and Radiance .hdr, at their full precision.

    img = read_image("albedo_0001.png")         # Image: float32 pixels, the file's type and colour space
    a = read_aov_image("albedo_0001.png", "albedo")   # (H,W,3) linear float32, as the frame field wants it
    write_output("den/0001.tif", rgb)           # by extension: .tif/.tiff float32, .hdr RGBE, .png 16-bit
    write_output("den/0001.png", rgb, look=look)    # display-referred: the preview look (OCIO view or Reinhard)

Reading keeps the file's precision: 8- and 16-bit integers become floats in [0, 1] exactly (v / 255,
v / 65535), half and float TIFF and RGBE .hdr are read as floats. Whether the values are linear or encoded
is the file's ``oiio:ColorSpace`` (OpenImageIO reads it from the PNG's sRGB/gAMA chunks, the TIFF's
tags, ...): linear spaces are kept, sRGB is decoded with the sRGB curve, other encodings (gamma 2.2, 1.8)
through OpenImageIO's built-in OCIO config; a file that does not say is linear when it holds floats
(TIFF, .hdr) and sRGB when it holds integers (PNG, JPEG, BMP, 8/16-bit TIFF). Alpha is dropped, never
multiplied in. Normals in integer files (and in RGBE .hdr, which has no negative values) are stored as
``n * 0.5 + 0.5`` and decoded; in float TIFF they are read as they are.

OpenImageIO (the ``[cli]`` extra) is imported only when such a file is read or written: without it, a
FrameFormatError names ``pip install 'svgf-denoiser[cli]'``.

Outputs are written to ``<name>.part`` and renamed when complete; nothing is left on error.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from denoiser.io.canonical import FrameFormatError, part_path, remove_part

INPUT_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".hdr")
"""Per-AOV input files read by :func:`read_aov_image` (everything else is read as EXR)."""

OUTPUT_SUFFIXES = {".tif": "tiff", ".tiff": "tiff", ".hdr": "hdr", ".png": "png"}
"""Output suffixes :func:`write_output` writes, and OpenImageIO's format for each."""

INSTALL_HINT = "pip install 'svgf-denoiser[cli]'"

COLOUR_FIELDS = ("color", "albedo", "emission")
"""Fields whose image files hold colours (decoded to linear); ``normal`` is data (decoded n*0.5+0.5)."""

SIGNED_FIELDS = ("normal", "position", "motion")
"""Fields with negative values: only a float TIFF holds them as they are."""

LINEAR = "lin_rec709_scene"
SRGB = "srgb_rec709_scene"

PNG_MAX = 65535
"""16-bit PNG outputs: display values in [0, 1] are quantised to 0..PNG_MAX."""


@dataclass(frozen=True)
class Image:
    """An image as read: `pixels` (H,W,C) float32 (integer files scaled to [0, 1], not decoded), its
    stored type (``uint8``, ``uint16``, ``half``, ``float``...), its colour space as the file states it
    (``""`` when it does not) and whether the file holds floats."""

    pixels: np.ndarray
    stored: str
    colorspace: str
    is_float: bool

    @property
    def bits(self) -> int:
        return {"uint8": 8, "int8": 8, "uint16": 16, "int16": 16, "half": 16}.get(self.stored, 32)


def _oiio(path):
    try:
        import OpenImageIO as oiio
    except ImportError:
        raise FrameFormatError(f"{path}: reading and writing {Path(os.fspath(path)).suffix or 'non-EXR'} images "
                               f"needs OpenImageIO ({INSTALL_HINT})") from None
    return oiio


_CONFIG = None


def _config(oiio):
    """OpenImageIO's built-in OCIO config (not $OCIO's: the file's colour-space names are OpenImageIO's)."""
    global _CONFIG
    if _CONFIG is None:
        _CONFIG = oiio.ColorConfig("ocio://default")
    return _CONFIG


def read_image(path) -> Image:
    """The first subimage of a PNG/JPEG/TIFF/BMP/.hdr/... file, at its precision (see the module doc).

    FrameFormatError naming the file for a missing or unreadable file (or no OpenImageIO)."""
    path = Path(os.fspath(path))
    if not path.is_file():
        raise FrameFormatError(f"{path}: no such file")
    oiio = _oiio(path)
    cfg = oiio.ImageSpec()
    cfg.attribute("oiio:UnassociatedAlpha", 1)  # PNG alpha: keep the colour as stored, not multiplied
    inp = oiio.ImageInput.open(str(path), cfg)
    if inp is None:
        raise FrameFormatError(f"{path}: not a readable image ({oiio.geterror() or 'unknown format'})")
    try:
        spec = inp.spec()
        px = inp.read_image(0, 0, 0, spec.nchannels, "float")
        err = inp.geterror()
    finally:
        inp.close()
    if px is None or err:
        raise FrameFormatError(f"{path}: truncated or corrupt image ({err or 'no pixels'})")
    px = np.asarray(px, dtype=np.float32)
    if px.ndim == 2:
        px = px[..., None]
    stored = str(spec.format)
    is_float = stored in ("half", "float", "double")
    return Image(np.ascontiguousarray(px), stored, spec.get_string_attribute("oiio:ColorSpace", ""), is_float)


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """The sRGB curve's inverse (IEC 61966-2-1), elementwise."""
    x = np.asarray(x, dtype=np.float32)
    return np.where(x <= 0.04045, x / 12.92, ((np.maximum(x, 0.04045) + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_colorspace(img: Image) -> str:
    """How the image's colour values are encoded: ``linear``, ``srgb`` or another colour space's name
    (decoded by OpenImageIO). A file that does not say: linear for floats, sRGB for integers."""
    cs = img.colorspace
    if not cs:
        return "linear" if img.is_float else "srgb"
    import OpenImageIO as oiio

    cc = _config(oiio)
    if cc.equivalent(cs, LINEAR) or cc.isColorSpaceLinear(cs) or cc.isData(cs):
        return "linear"  # a linear space with other primaries (ACEScg) is denoised as it is
    if cc.equivalent(cs, SRGB):
        return "srgb"
    return cs


def to_linear(img: Image, path="image") -> np.ndarray:
    """The image's colour channels (RGB; grey repeated) as linear float32 (H,W,3)."""
    rgb = _rgb(img.pixels)
    space = linear_colorspace(img)
    if space == "linear":
        return rgb
    if space == "srgb":
        return srgb_to_linear(rgb)
    import OpenImageIO as oiio

    out = oiio.ImageBufAlgo.colorconvert(oiio.ImageBuf(rgb), space, LINEAR, colorconfig="ocio://default")
    if out.has_error:
        raise FrameFormatError(f"{path}: colour space {space!r} cannot be converted to linear "
                               f"({out.geterror()}); expected linear, sRGB or a space OpenImageIO knows")
    return np.ascontiguousarray(out.get_pixels(oiio.FLOAT)[..., :3], dtype=np.float32)


def _rgb(px: np.ndarray) -> np.ndarray:
    """The first three channels, or a grey (one channel, or grey + alpha) repeated."""
    if px.shape[-1] >= 3:
        return np.ascontiguousarray(px[..., :3], dtype=np.float32)
    return np.ascontiguousarray(np.repeat(px[..., :1], 3, axis=-1), dtype=np.float32)


def read_aov_image(path, field: str) -> np.ndarray:
    """One frame field from an image file: colours (color, albedo, emission) as linear (H,W,3) float32,
    normals unit length ((0,0,0) where the stored vector is near zero), and from float files also depth
    (H,W), position (H,W,3) and motion (H,W,2). FrameFormatError naming the file and what would be needed
    where the file cannot hold the field (an integer image has no scale for depth, RGBE no sign)."""
    img = read_image(path)
    fmt = f"{img.bits}-bit {'float' if img.is_float else 'integer'} image"
    rgbe = Path(os.fspath(path)).suffix.lower() == ".hdr"
    if field in COLOUR_FIELDS:
        return to_linear(img, path)
    if field == "normal":
        n = _rgb(img.pixels)
        if not img.is_float or rgbe:  # stored n * 0.5 + 0.5: integers and RGBE have no negative values
            n = n * 2.0 - 1.0
        length = np.linalg.norm(n, axis=-1, keepdims=True)
        return np.where(length > 0.5, n / np.maximum(length, 1e-6), 0.0).astype(np.float32)
    if not img.is_float or rgbe or field == "object_id":
        why = "no sign" if rgbe and field in SIGNED_FIELDS else "not exact" if field == "object_id" else "no scale"
        raise FrameFormatError(f"{path}: {field} cannot be read from a {fmt}{' (RGBE)' if rgbe else ''} ({why}); "
                               "use an EXR" + ("" if field == "object_id" else " or a float TIFF"))
    px = img.pixels
    need = {"depth": 1, "position": 3, "motion": 2}[field]
    if px.shape[-1] < need:
        raise FrameFormatError(f"{path}: {field} needs {need} channels, the image has {px.shape[-1]}")
    if field == "depth":
        return np.ascontiguousarray(px[..., 0], dtype=np.float32)
    return np.ascontiguousarray(px[..., :need], dtype=np.float32)


# --- outputs --------------------------------------------------------------------------------------------
def output_format(path) -> str | None:
    """OpenImageIO's format for an output path (``tiff``, ``hdr``, ``png``), None for EXR (or unknown)."""
    return OUTPUT_SUFFIXES.get(Path(os.fspath(path)).suffix.lower())


def display_values(rgb: np.ndarray, look=None) -> np.ndarray:
    """Linear (H,W,3) -> display values in [0, 1] through the preview look: an OCIO view
    (:class:`denoiser.io.preview.PreviewLook`), or None for Reinhard + sRGB."""
    from denoiser.io.preview import display_encode, tonemap

    v = tonemap(rgb) if look is None else display_encode(rgb, look)
    return np.clip(v, 0.0, 1.0).astype(np.float32)


def write_output(path, rgb: np.ndarray, look=None, compression: str = "zip") -> None:
    """Write the linear image `rgb` (H,W,3) as the suffix of `path` asks (via ``<path>.part``):

    * ``.tif``/``.tiff``: 32-bit float, linear (tagged ``lin_rec709_scene``), `compression` (zip, none...);
    * ``.hdr``: Radiance RGBE, linear (negative values become 0: RGBE has no sign);
    * ``.png``: 16-bit, display-referred through `look` (see :func:`display_values`), tagged sRGB.

    Non-finite values are written as 0. ValueError for another suffix; OSError naming `path` when
    OpenImageIO cannot write it."""
    path = Path(os.fspath(path))
    fmt = output_format(path)
    if fmt is None:
        raise ValueError(f"{path}: not an image output (expected one of {', '.join(OUTPUT_SUFFIXES)})")
    oiio = _oiio(path)
    x = np.nan_to_num(np.asarray(rgb, dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    if x.ndim != 3 or x.shape[-1] != 3:
        raise ValueError(f"{path}: expected an (H,W,3) image, got shape {x.shape}")
    h, w = x.shape[:2]
    if fmt == "png":
        pixels = np.round(display_values(x, look) * PNG_MAX).astype(np.uint16)
        spec = oiio.ImageSpec(w, h, 3, "uint16")
        spec.attribute("oiio:ColorSpace", SRGB)
    else:
        pixels = np.maximum(x, 0.0) if fmt == "hdr" else x
        spec = oiio.ImageSpec(w, h, 3, "float")
        spec.attribute("oiio:ColorSpace", LINEAR)
        if fmt == "tiff":
            spec.attribute("compression", compression)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = part_path(path)
    try:
        out = oiio.ImageOutput.create(fmt)  # by format name: the .part suffix says nothing
        if out is None:
            raise OSError(0, f"OpenImageIO cannot write {fmt} ({oiio.geterror()})", str(path))
        ok = out.open(str(tmp), spec) and out.write_image(np.ascontiguousarray(pixels))
        err = out.geterror()
        ok = out.close() and ok
        if not ok:
            raise OSError(0, err or oiio.geterror() or f"{fmt} encoding failed", str(path))
        os.replace(tmp, path)  # a reader never sees a half-written file
    except BaseException:
        remove_part(path)
        raise


__all__ = ["INPUT_SUFFIXES", "OUTPUT_SUFFIXES", "Image", "read_image", "read_aov_image", "to_linear",
           "linear_colorspace", "srgb_to_linear", "output_format", "display_values", "write_output"]
