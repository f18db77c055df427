"""Contact sheets: one row per frame, columns such as noisy | denoised | reference | FLIP heatmap."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from denoiser.io.preview import tonemap

LABEL_H = 14
MAX_TILE_W = 480  # tiles wider than this are downscaled so a sheet of a 4K sequence stays viewable


def tile(img: np.ndarray, ldr: bool = False, exposure: float = 1.0) -> np.ndarray:
    """(H,W,3) uint8 of a linear HDR image (tonemapped) or of an LDR image in [0,1] (`ldr`)."""
    x = np.clip(img, 0, 1) if ldr else tonemap(img, exposure)
    return (np.clip(x, 0, 1) * 255.0 + 0.5).astype(np.uint8)


def write_sheet(path, rows: list[tuple[str, list[np.ndarray]]], columns: list[str]) -> None:
    """Write a PNG grid. `rows` = [(row label, [uint8 tile per column])]; `columns` = column labels."""
    from PIL import Image, ImageDraw

    if not rows:
        raise ValueError("write_sheet: no rows")
    h, w = rows[0][1][0].shape[:2]
    scale = min(1.0, MAX_TILE_W / w)
    tw, th = max(1, round(w * scale)), max(1, round(h * scale))
    sheet = Image.new("RGB", (tw * len(columns), LABEL_H + (th + LABEL_H) * len(rows)), (24, 24, 24))
    draw = ImageDraw.Draw(sheet)
    for c, name in enumerate(columns):
        draw.text((c * tw + 3, 1), name, fill=(230, 230, 230))
    for r, (label, tiles) in enumerate(rows):
        y = LABEL_H + r * (th + LABEL_H)
        draw.text((3, y + 1), label, fill=(230, 230, 230))
        for c, t in enumerate(tiles):
            im = Image.fromarray(t)
            if (tw, th) != (w, h):
                im = im.resize((tw, th), Image.BILINEAR)
            sheet.paste(im, (c * tw, y + LABEL_H))
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    sheet.save(str(path))
