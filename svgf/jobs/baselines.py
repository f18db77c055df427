"""The per-frame peer: Intel Open Image Denoise (pyoidn, optional), used by the demo and the benchmarks.

OIDN runs on the CPU (its own threads), on colour + albedo + normal, HDR. It keeps no history.
"""

from __future__ import annotations

import numpy as np

from denoiser.frame import Frame


def oidn_available() -> bool:
    try:
        import pyoidn  # noqa: F401
    except ImportError:
        return False
    return True


def oidn_denoise(frame: Frame, quality: str = "balanced") -> np.ndarray:
    """OIDN's RT filter on one frame (colour, albedo, normal; hdr, noise-free aux) -> (H,W,3) float32.

    Misses keep their input colour, as the SVGF pipeline does. Raises ImportError if pyoidn is
    not installed (``pip install pyoidn``, part of the ``dev`` extra)."""
    import pyoidn

    g = frame.gbuffer
    albedo = g.albedo if g.albedo is not None else None
    out = pyoidn.denoise(np.ascontiguousarray(frame.color), albedo, np.ascontiguousarray(g.normal), hdr=True,
                         clean_aux=True, quality=quality)
    out = np.asarray(out, dtype=np.float32)
    miss = g.miss_mask()
    out[miss] = frame.color[miss]
    return out
