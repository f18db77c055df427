"""SVGF temporal-spatial denoiser for 1-spp path-traced sequences (OpenCL, with a numpy twin).

    from denoiser import Denoiser, DenoiserSettings, Frame, GBuffer
    den = Denoiser(width, height)            # device: SVGF_DEVICE, else GPU, else best CPU
    clean = den.denoise(Frame(color, GBuffer(normal=n, depth=z, albedo=a, motion=mv)))
"""

from denoiser.device import Device, list_devices
from denoiser.errors import DenoiserError, DeviceError, InvalidArgument
from denoiser.frame import MISS_DEPTH, Frame, GBuffer
from denoiser.settings import DenoiserSettings

__all__ = ["Device", "list_devices", "Frame", "GBuffer", "MISS_DEPTH", "DenoiserSettings",
           "Denoiser", "ReferenceDenoiser", "denoise_sequence", "DenoiserError", "DeviceError", "InvalidArgument"]


def __getattr__(name):  # the pipeline modules import pyopencl kernels lazily
    if name in ("Denoiser", "denoise_sequence"):
        from denoiser import pipeline

        return getattr(pipeline, name)
    if name == "ReferenceDenoiser":
        from denoiser.reference import ReferenceDenoiser

        return ReferenceDenoiser
    raise AttributeError(name)
