"""The per-frame peer: Intel Open Image Denoise (pyoidn, optional), used by the demo and the benchmarks.

OIDN runs on the CPU (its own threads), on colour + albedo + normal, HDR, with its default model for
auxiliaries that may be noisy (``aux="noisy"``; see `StabilizerSettings.oidn_aux`). It keeps no history. The
call itself is the library's (`denoiser.stabilize.oidn_denoise`, the quality preset's first step);
the baseline runs it at ``balanced`` quality unless asked otherwise.
"""

from __future__ import annotations

import importlib.util

import numpy as np

from denoiser.frame import Frame
from denoiser.stabilize import oidn_denoise as _oidn


def oidn_available() -> bool:
    return importlib.util.find_spec("pyoidn") is not None


def oidn_denoise(frame: Frame, quality: str = "balanced", aux: str = "noisy") -> np.ndarray:
    """OIDN's RT filter on one frame (colour, albedo, normal; HDR) -> (H,W,3) float32; `aux` is OIDN's
    auxiliary model, ``noisy`` (its default) or ``clean`` (cleanAux). Misses keep their input colour,
    as the SVGF pipeline does."""
    return _oidn(frame, quality, aux)
