"""OpenCL 1-spp path tracer producing `denoiser.Frame`s: noisy colour + noise-free G-buffer + motion.

    from tracer import PathTracer, scenes
    pt = PathTracer(scenes.get("room"), 640, 360)
    frame = pt.render(1)          # spp=1; render(1, spp=256) for a reference

Scenes are code (`tracer.scenes`). A reference render of a sequence seeded `seed` uses
``reference_seed(seed)``, so its noise is independent of the noisy input's (``svgf render``, the
datasets and the demo all render references so).
"""

from tracer import scenes
from tracer.scene import CameraKey, Material, Mesh, Object, Scene, Sky, Transform

REFERENCE_SEED_XOR = 0x5EED5EED

__all__ = ["PathTracer", "REFERENCE_SEED_XOR", "reference_seed", "scenes", "CameraKey", "Material", "Mesh",
           "Object", "Scene", "Sky", "Transform"]


def reference_seed(seed: int) -> int:
    """The tracer seed of the references of a sequence rendered with `seed`."""
    return int(seed) ^ REFERENCE_SEED_XOR


def __getattr__(name):  # pyopencl is imported only when rendering
    if name == "PathTracer":
        from tracer.pathtracer import PathTracer

        return PathTracer
    raise AttributeError(name)
