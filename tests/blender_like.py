"""Blender-like multilayer EXRs for the output tests, written with the OpenEXR binding: several view layers
(one with a dot in its name), Cryptomatte channels with their ``cryptomatte/<hash>/...`` metadata, alpha,
half and float channels, camera matrices and a data window larger than the display window (overscan).

The frames come from `datasets_gen.synthetic.scene` (a box sliding over a textured floor), so the
denoiser has something real to work on; the second layer is the same frame darkened, so the two
layers' outputs differ."""

from __future__ import annotations

import json

import numpy as np
import OpenEXR

from datasets_gen.synthetic import scene

LAYERS = ("ViewLayer", "Back.Layer")
OVERSCAN = 2  # pixels of data window beyond the display window on every side
MANIFEST = {"Cube": "3f800000", "Floor": "40000000"}
HASH = "ab12cd3"


def crypto_header() -> dict:
    return {f"cryptomatte/{HASH}/name": "ViewLayer.CryptoObject", f"cryptomatte/{HASH}/hash": "MurmurHash3_32",
            f"cryptomatte/{HASH}/conversion": "uint32_to_float32",
            f"cryptomatte/{HASH}/manifest": json.dumps(MANIFEST)}


def layer_channels(layer: str, t: int, w: int, h: int, scale: float = 1.0, half: bool = False,
                   noisy_image: bool = False) -> dict[str, np.ndarray]:
    """One view layer's passes for frame `t` at data window size w x h (Cycles conventions)."""
    fr = scene(w, h, t, speed=1.0)[0]
    g = fr.gbuffer
    col = np.float16 if half else np.float32
    p = f"{layer}."
    ch: dict[str, np.ndarray] = {}
    rng = np.random.default_rng(t)
    color = (fr.color * scale).astype(np.float32)
    for i, c in enumerate("RGB"):
        ch[p + "Combined." + c] = color[..., i].astype(col)
        if noisy_image:  # Blender's denoiser on: Combined is its result, Noisy Image the raw render
            ch[p + "Noisy Image." + c] = color[..., i].astype(col)
            ch[p + "Combined." + c] = (color[..., i] * 0.5).astype(col)
        ch[p + "Denoising Albedo." + c] = g.albedo[..., i].astype(np.float16)
        ch[p + "DiffCol." + c] = g.albedo[..., i].astype(np.float16)
        ch[p + "Normal." + "XYZ"[i]] = g.normal[..., i].astype(np.float16)
    ch[p + "Combined.A"] = np.where(np.isinf(g.depth), 0.0, 1.0).astype(col)
    ch[p + "Depth.Z"] = np.where(np.isinf(g.depth), 1e10, g.depth).astype(np.float32)
    vx, vy = g.motion[..., 0], -g.motion[..., 1]  # Cycles: raster y up
    for c, a in zip("XYZW", (vx, vy, -vx, -vy), strict=True):
        ch[p + "Vector." + c] = a.astype(np.float32)
    ch[p + "IndexOB.X"] = np.zeros((h, w), np.float32)
    for k in range(2):  # Cryptomatte: id/coverage pairs, float32 hashes that must survive bit for bit
        for c in "RGBA":
            ch[f"{p}CryptoObject0{k}.{c}"] = rng.random((h, w), dtype=np.float32) * 1e-3
    return ch


def windows(w: int, h: int, overscan: int = OVERSCAN) -> dict:
    """Header windows of a display of w x h with `overscan` pixels of data window around it."""
    o = overscan
    return {"dataWindow": (np.array([-o, -o], np.int32), np.array([w - 1 + o, h - 1 + o], np.int32)),
            "displayWindow": (np.array([0, 0], np.int32), np.array([w - 1, h - 1], np.int32))}


def header(t: int, w: int, h: int, compression=OpenEXR.ZIP_COMPRESSION, overscan: int = OVERSCAN,
           tiled: bool = False) -> dict:
    hdr = {"compression": compression, "type": OpenEXR.tiledimage if tiled else OpenEXR.scanlineimage,
           "BlenderMultiChannel": "Blender V3.4.1", "Frame": str(t), "owner": "the artist",
           "Camera": "Camera", "Scene": "Scene", "RenderTime": "00:01.25", "Note": "svgf test",
           "worldToCamera": np.arange(16, dtype=np.float32).reshape(4, 4) / 7,
           "worldToNDC": np.arange(16, dtype=np.float32).reshape(4, 4) / 3,
           **crypto_header(), **windows(w, h, overscan)}
    if tiled:
        tiles = OpenEXR.TileDescription()
        tiles.xSize, tiles.ySize, tiles.mode = 16, 8, OpenEXR.ONE_LEVEL
        hdr["tiles"] = tiles
    return hdr


def write_blender_like(path, t: int, w: int, h: int, layers=LAYERS, compression=OpenEXR.ZIP_COMPRESSION,
                       overscan: int = OVERSCAN, tiled: bool = False, noisy_image: bool = False,
                       multipart: bool = False, drop: tuple[str, ...] = ()) -> None:
    """Frame `t` of a display w x h: the first layer float, the others half (Combined), every layer its
    own passes; `drop` removes passes (``"Back.Layer.Normal"``); `multipart`: one part per layer."""
    dw, dh = w + 2 * overscan, h + 2 * overscan
    per_layer = {}
    for j, lay in enumerate(layers):
        ch = layer_channels(lay, t, dw, dh, scale=1.0 / (1 + j), half=j > 0, noisy_image=noisy_image)
        per_layer[lay] = {k: v for k, v in ch.items() if not any(k.startswith(d + ".") for d in drop)}
    hdr = header(t, w, h, compression, overscan, tiled)
    if multipart:
        parts = [OpenEXR.Part({**hdr, "view": lay}, {k: np.ascontiguousarray(v) for k, v in ch.items()}, name=lay)
                 for lay, ch in per_layer.items()]
        OpenEXR.File(parts).write(str(path))
        return
    chans = {k: np.ascontiguousarray(v) for ch in per_layer.values() for k, v in ch.items()}
    with OpenEXR.File(hdr, chans) as f:
        f.write(str(path))


def write_sequence(folder, n: int, w: int, h: int, name: str = "shot", **kw) -> str:
    """Frames 1..n as ``<folder>/<name>.0001.exr`` ...; returns the pattern."""
    folder.mkdir(parents=True, exist_ok=True)
    for t in range(1, n + 1):
        write_blender_like(folder / f"{name}.{t:04d}.exr", t, w, h, **kw)
    return str(folder / f"{name}.####.exr")


def exr(path) -> tuple[list[dict], list[dict[str, np.ndarray]]]:
    """Every part's header and channels (native types) of an EXR."""
    f = OpenEXR.File(str(path), separate_channels=True)
    return ([dict(p.header) for p in f.parts],
            [{k: np.asarray(c.pixels) for k, c in p.channels.items()} for p in f.parts])


def same_header_value(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype == b.dtype and \
            a.tobytes() == b.tobytes()
    if isinstance(a, tuple) and isinstance(b, tuple) and len(a) == len(b):
        return all(same_header_value(x, y) for x, y in zip(a, b, strict=True))
    return repr(a) == repr(b)
