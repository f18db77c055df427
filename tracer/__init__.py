"""OpenCL 1-spp path tracer producing `denoiser.Frame`s: noisy colour + noise-free G-buffer + motion.

    from tracer import PathTracer, scenes
    pt = PathTracer(scenes.get("room"), 640, 360)
    frame = pt.render(1)          # spp=1; render(1, spp=256) for a reference

Scenes are code (`tracer.scenes`); `render_sequence` writes canonical EXR sequences (``svgf render``).
"""

from tracer import scenes
from tracer.scene import CameraKey, Material, Mesh, Object, Scene, Sky, Transform

__all__ = ["PathTracer", "render_sequence", "scenes", "CameraKey", "Material", "Mesh", "Object", "Scene",
           "Sky", "Transform"]


def __getattr__(name):  # pyopencl is imported only when rendering
    if name == "PathTracer":
        from tracer.pathtracer import PathTracer

        return PathTracer
    if name == "render_sequence":
        from tracer.sequence import render_sequence

        return render_sequence
    raise AttributeError(name)
