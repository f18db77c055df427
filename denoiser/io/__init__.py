"""Image and frame I/O: canonical EXR (DESIGN §3) read and write, PNG previews."""

from denoiser.io.canonical import (
    COMPRESSIONS,
    FrameFormatError,
    read_canonical,
    write_canonical,
    write_image,
)
from denoiser.io.preview import tonemap, write_png

__all__ = ["COMPRESSIONS", "FrameFormatError", "read_canonical", "write_canonical", "write_image",
           "tonemap", "write_png"]
