"""Tonemapped 8-bit previews of linear HDR images."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np


def tonemap(rgb: np.ndarray, exposure: float = 1.0) -> np.ndarray:
    """Linear HDR (H,W,3) -> sRGB-encoded [0,1] via Reinhard (x / (1 + x)) at `exposure`."""
    x = np.clip(np.nan_to_num(np.asarray(rgb, dtype=np.float32) * exposure, posinf=0.0), 0.0, None)
    x = x / (1.0 + x)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(np.float32)


def write_png(path, rgb: np.ndarray, exposure: float = 1.0) -> None:
    """Write a tonemapped PNG preview of the linear image `rgb` (via ``<path>.part``, renamed when complete)."""
    from PIL import Image

    from denoiser.io.canonical import part_path, remove_part

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    img = (np.clip(tonemap(rgb, exposure), 0, 1) * 255.0 + 0.5).astype(np.uint8)
    try:
        Image.fromarray(img).save(str(part_path(path)), format="PNG")
        os.replace(part_path(path), path)
    except BaseException:
        remove_part(path)
        raise
