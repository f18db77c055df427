"""8-bit previews of linear HDR images: Reinhard + sRGB, or an OCIO view (Blender's Filmic/AgX...).

    write_png("out/0001.png", rgb)                                  # Reinhard (x / (1 + x)), sRGB encoded
    look = resolve_look(blender=True)                               # Blender's config.ocio, AgX or Filmic
    look = resolve_look("/path/config.ocio", view="Filmic")         # a config and view named
    write_png("out/0001.png", rgb, look=look)

OCIO transforms go through OpenImageIO (``ImageBufAlgo.ociodisplay``, from the config's ``scene_linear``
role to the view of its default display); OpenImageIO is imported only when a look is used.
"""

from __future__ import annotations

import glob
import importlib.util
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

log = logging.getLogger("svgf.io")

BLENDER_VIEWS = ("AgX", "Filmic")
"""The view Blender's new scenes use (4.x and later: AgX; 2.80-3.6: Filmic), tried in this order."""

_BLENDER_CONFIGS = ("/usr/share/blender/*/datafiles/colormanagement/config.ocio",
                    "/usr/lib/blender/*/datafiles/colormanagement/config.ocio",
                    "/opt/blender*/*/datafiles/colormanagement/config.ocio",
                    "/Applications/Blender.app/Contents/Resources/*/datafiles/colormanagement/config.ocio")


@dataclass(frozen=True)
class PreviewLook:
    """An OCIO display transform: `config` (a config.ocio), its `display` and `view`."""

    config: str
    display: str
    view: str

    def describe(self) -> str:
        return f"OCIO {self.display} / {self.view} ({self.config})"


def tonemap(rgb: np.ndarray, exposure: float = 1.0) -> np.ndarray:
    """Linear HDR (H,W,3) -> sRGB-encoded [0,1] via Reinhard (x / (1 + x)) at `exposure`."""
    x = np.clip(np.nan_to_num(np.asarray(rgb, dtype=np.float32) * exposure, posinf=0.0), 0.0, None)
    x = x / (1.0 + x)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(np.float32)


def blender_ocio_config() -> Path | None:
    """Blender's config.ocio if Blender is installed here (system folders, or the ``bpy`` package),
    the newest version first; None otherwise."""
    found = [p for pattern in _BLENDER_CONFIGS for p in glob.glob(pattern)]
    spec = importlib.util.find_spec("bpy") if importlib.util.find_spec is not None else None
    if spec is not None and spec.submodule_search_locations:
        for loc in spec.submodule_search_locations:
            found += glob.glob(os.path.join(loc, "*", "datafiles", "colormanagement", "config.ocio"))

    def version(p: str) -> tuple:
        parts = Path(p).parts
        v = parts[-4] if len(parts) >= 4 else ""
        return tuple(int(x) if x.isdigit() else 0 for x in v.split("."))

    return Path(max(found, key=version)) if found else None


def resolve_look(config: str | os.PathLike | None = None, view: str | None = None,
                 blender: bool = False) -> PreviewLook | None:
    """The OCIO look of previews: `config` if named, else (with `blender`) Blender's config when one is
    found; its default display and `view` (default: AgX, else Filmic, else the display's default).
    None when there is no config (previews are then Reinhard + sRGB); ValueError naming what was wrong
    (a config that cannot be read, a view the config does not have, a view without a config)."""
    found = config is None and blender
    if found:
        config = blender_ocio_config()
    if config is None:
        if view is not None:
            raise ValueError(f"view: {view!r} needs an OCIO config (pass --ocio-config PATH: Blender's is "
                             "<blender>/<version>/datafiles/colormanagement/config.ocio)")
        return None
    named, config = not found, os.fspath(config)
    if not os.path.isfile(config):
        raise ValueError(f"ocio_config: {config}: no such file (expected an OCIO config.ocio)")
    try:
        import OpenImageIO as oiio
    except ImportError:
        if not named:
            return None  # Blender's config found, but no OpenImageIO to apply it: the default previews
        raise ValueError("ocio_config: OCIO previews need OpenImageIO (pip install 'svgf-denoiser[cli]')") from None

    cc = oiio.ColorConfig(config)
    err = cc.geterror()
    display = cc.getDefaultDisplayName() if not err else ""
    if err or not display:
        if not named:  # a config found on its own (Blender's) that this OpenImageIO cannot use: the default
            log.warning("previews: %s: not usable by this OpenImageIO (%s); Reinhard + sRGB instead", config,
                        err or "no display")
            return None
        raise ValueError(f"ocio_config: {config}: not a usable OCIO config ({err or 'no display'})")
    views = list(cc.getViewNames(display))
    if view is None:
        view = next((v for v in BLENDER_VIEWS if v in views), cc.getDefaultViewName(display))
    elif view not in views:
        raise ValueError(f"view: {view!r} is not a view of display {display!r} in {config} (views: "
                         f"{', '.join(views)})")
    return PreviewLook(config, display, view)


def display_encode(rgb: np.ndarray, look: PreviewLook, exposure: float = 1.0) -> np.ndarray:
    """Linear (H,W,3) -> the look's display values in [0,1] (float32)."""
    import OpenImageIO as oiio

    x = np.nan_to_num(np.asarray(rgb, dtype=np.float32) * exposure, nan=0.0, posinf=0.0, neginf=0.0)
    src = oiio.ImageBuf(np.ascontiguousarray(x))
    out = oiio.ImageBufAlgo.ociodisplay(src, look.display, look.view, "scene_linear", colorconfig=look.config)
    if out.has_error:
        raise ValueError(f"OCIO {look.display}/{look.view}: {out.geterror()}")
    return np.clip(out.get_pixels(oiio.FLOAT)[..., :3], 0.0, 1.0)


def write_png(path, rgb: np.ndarray, exposure: float = 1.0, look: PreviewLook | None = None) -> None:
    """Write an 8-bit PNG preview of the linear image `rgb`: Reinhard + sRGB, or `look`'s OCIO view
    (via ``<path>.part``, renamed when complete)."""
    from PIL import Image

    from denoiser.io.canonical import part_path, remove_part

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    values = tonemap(rgb, exposure) if look is None else display_encode(rgb, look, exposure)
    img = (np.clip(values, 0, 1) * 255.0 + 0.5).astype(np.uint8)
    try:
        Image.fromarray(img).save(str(part_path(path)), format="PNG")
        os.replace(part_path(path), path)
    except BaseException:
        remove_part(path)
        raise
