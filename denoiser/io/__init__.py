"""Image and frame I/O: canonical EXR (docs/design.md §3.5) read and write, Blender Cycles multilayer and
per-AOV file sets (auto-detected, :mod:`denoiser.io.layout`), PNG previews. Headers are checked
(and the decoded size held to a budget, :mod:`denoiser.io.header`) before any pixel is decoded."""

from denoiser.io.canonical import (
    COMPRESSIONS,
    FrameFormatError,
    read_canonical,
    write_canonical,
    write_image,
)
from denoiser.io.exr import read_exr
from denoiser.io.header import MAX_DECODED_BYTES, DecodeBudgetError, ExrHeader, check_decode_budget, read_header
from denoiser.io.layout import Plan, parse_mapping, plan_frame
from denoiser.io.preview import tonemap, write_png
from denoiser.io.reader import read_aov_frame, read_color, read_frame

__all__ = ["COMPRESSIONS", "FrameFormatError", "read_canonical", "write_canonical", "write_image",
           "tonemap", "write_png", "read_exr", "read_frame", "read_color", "read_aov_frame", "Plan",
           "parse_mapping", "plan_frame", "MAX_DECODED_BYTES", "DecodeBudgetError", "ExrHeader",
           "check_decode_budget", "read_header"]
