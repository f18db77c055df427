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


def _area_axis(x: np.ndarray, m: int, axis: int) -> np.ndarray:
    """`x` averaged along `axis` from n to m samples: output i is the mean of the input over
    [i * n/m, (i+1) * n/m), each input sample weighted by its overlap (at most ceil(n/m) + 1 of them)."""
    n = x.shape[axis]
    if m == n:
        return x
    step = n / m
    lo = np.arange(m) * step
    hi = lo + step
    first = np.floor(lo).astype(np.int64)
    shape = [1] * x.ndim
    shape[axis] = m
    out = np.zeros(x.shape[:axis] + (m,) + x.shape[axis + 1:], np.float32)
    for j in range(int(np.ceil(step)) + 1):
        idx = first + j
        w = np.clip(np.minimum(hi, idx + 1) - np.maximum(lo, idx), 0.0, None)
        w[idx >= n] = 0.0
        if not w.any():
            continue
        out += np.take(x, np.minimum(idx, n - 1), axis=axis) * (w / step).astype(np.float32).reshape(shape)
    return out


def downscale(img: np.ndarray, width: int, height: int) -> np.ndarray:
    """An (H,W,C) float image box-filtered (area-averaged) to (height, width, C): each output pixel is
    the mean of the input area it covers (partial pixels weighted by their overlap); no upscaling."""
    img = np.asarray(img, dtype=np.float32)
    h, w = img.shape[:2]
    if width > w or height > h:
        raise ValueError(f"downscale: {w}x{h} -> {width}x{height} would upscale")
    return _area_axis(_area_axis(img, height, 0), width, 1)


def tile(img: np.ndarray, ldr: bool = False, exposure: float = 1.0, max_w: int = MAX_TILE_W) -> np.ndarray:
    """(h,w,3) uint8 of a linear HDR image (downscaled to at most `max_w` wide on the linear values, then
    tonemapped) or of an LDR image in [0,1] (`ldr`: downscaled on those values)."""
    h, w = img.shape[:2]
    size = tile_size(w, h, max_w)
    if ldr:
        x = downscale(np.clip(np.nan_to_num(np.asarray(img, dtype=np.float32)), 0, 1), *size)
    elif size == (w, h):
        x = tonemap(img, exposure)
    else:  # what tonemap would see per pixel (NaN, inf and negative values as 0), averaged, then mapped
        x = np.asarray(img, dtype=np.float32) * np.float32(exposure)
        x[~(x < np.inf)] = 0.0
        np.maximum(x, 0.0, out=x)
        x = tonemap(downscale(x, *size))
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
