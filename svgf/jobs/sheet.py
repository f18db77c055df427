"""Contact sheets: one row per frame, columns such as noisy | denoised | reference | FLIP heatmap.

Tiles wider than `MAX_TILE_W` are made smaller on the linear HDR image, before tonemapping: each tile
pixel is the area-weighted mean of the radiance it covers (:func:`downscale`), then tonemapped. Averaging
after tonemapping (uint8 tiles resized) would darken every high-contrast detail: the tonemap of a mean is
not the mean of tonemapped values. Tiles given as uint8 (heatmaps) are resized in the sheet.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from denoiser.io.canonical import part_path, remove_part
from denoiser.io.preview import tonemap

LABEL_H = 14
MAX_TILE_W = 480  # tiles wider than this are downscaled so a sheet of a 4K sequence stays viewable


def tile_size(w: int, h: int, max_w: int = MAX_TILE_W) -> tuple[int, int]:
    """(width, height) of a w x h image's tile: at most `max_w` wide, aspect kept."""
    scale = min(1.0, max_w / w)
    return max(1, round(w * scale)), max(1, round(h * scale))


def _area_weights(n: int, m: int) -> np.ndarray:
    """(m, n) matrix: output sample i averages input samples over [i * n/m, (i+1) * n/m), by overlap."""
    edges = np.arange(m + 1) * (n / m)
    lo, hi = edges[:-1, None], edges[1:, None]
    px = np.arange(n)[None, :]
    overlap = np.clip(np.minimum(hi, px + 1) - np.maximum(lo, px), 0.0, None)
    return overlap / overlap.sum(axis=1, keepdims=True)


def downscale(img: np.ndarray, width: int, height: int) -> np.ndarray:
    """An (H,W,C) float image box-filtered (area-averaged) to (height, width, C): each output pixel is
    the mean of the input area it covers (partial pixels weighted by their overlap); no upscaling."""
    img = np.asarray(img, dtype=np.float32)
    h, w = img.shape[:2]
    if (width, height) == (w, h):
        return img
    if width > w or height > h:
        raise ValueError(f"downscale: {w}x{h} -> {width}x{height} would upscale")
    wy = _area_weights(h, height).astype(np.float32)
    wx = _area_weights(w, width).astype(np.float32)
    return np.einsum("yh,hwc,xw->yxc", wy, img, wx, optimize=True).astype(np.float32)


def tile(img: np.ndarray, ldr: bool = False, exposure: float = 1.0, max_w: int = MAX_TILE_W) -> np.ndarray:
    """(h,w,3) uint8 of a linear HDR image (downscaled to at most `max_w` wide on the linear values, then
    tonemapped) or of an LDR image in [0,1] (`ldr`: downscaled on those values)."""
    x = np.nan_to_num(np.asarray(img, dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    if not ldr:
        x = np.clip(x * exposure, 0.0, None)  # what tonemap sees, so the mean is of what it would map
    h, w = x.shape[:2]
    x = downscale(x, *tile_size(w, h, max_w))
    x = np.clip(x, 0, 1) if ldr else tonemap(x)
    return (np.clip(x, 0, 1) * 255.0 + 0.5).astype(np.uint8)


def write_sheet(path, rows: list[tuple[str, list[np.ndarray]]], columns: list[str]) -> None:
    """Write a PNG grid (via ``<path>.part``). `rows` = [(row label, [uint8 tile per column])];
    `columns` = column labels.

    Every tile is shown at the size of the first one (made by :func:`tile`: already at most
    `MAX_TILE_W` wide); a tile of another size (a full-size heatmap) is resized to it."""
    from PIL import Image, ImageDraw

    if not rows:
        raise ValueError("write_sheet: no rows")
    h, w = rows[0][1][0].shape[:2]
    tw, th = tile_size(w, h)
    sheet = Image.new("RGB", (tw * len(columns), LABEL_H + (th + LABEL_H) * len(rows)), (24, 24, 24))
    draw = ImageDraw.Draw(sheet)
    for c, name in enumerate(columns):
        draw.text((c * tw + 3, 1), name, fill=(230, 230, 230))
    for r, (label, tiles) in enumerate(rows):
        y = LABEL_H + r * (th + LABEL_H)
        draw.text((3, y + 1), label, fill=(230, 230, 230))
        for c, t in enumerate(tiles):
            im = Image.fromarray(t)
            if im.size != (tw, th):
                im = im.resize((tw, th), Image.BOX)
            sheet.paste(im, (c * tw, y + LABEL_H))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        sheet.save(str(part_path(path)), format="PNG")
        os.replace(part_path(path), path)  # never a half-written sheet
    except BaseException:
        remove_part(path)
        raise
