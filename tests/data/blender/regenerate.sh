#!/bin/bash
# regenerates tests/data/blender (see its README)
set -e
D=${1:-tests/data/blender}
S=datasets_gen/blender_scene.py
B34="${SVGF_BLENDER:-blender} -b --factory-startup --python $S --"
B50="${SVGF_BPY_PYTHON:?set SVGF_BPY_PYTHON to a Python that has the bpy 5.x module} $S"
$B34 --out $D/b34_pan --frames 1-4 --transparent
$B50 --out $D/b50_pan --frames 1-4 --transparent
$B34 --out $D/b34_still_static_seed --frames 1-2 --transparent --still-camera --static-seed
$B34 --out $D/b34_still_animated_seed --frames 1-2 --transparent --still-camera
$B50 --out $D/b50_motion_blur --frames 2-2 --transparent --motion-blur
$B34 --out $D/b34_motion_blur --frames 2-2 --transparent --motion-blur
$B50 --out $D/b50_no_pass_index --frames 1-1 --transparent --no-pass-index
$B34 --out $D/b34_two_layers --frames 1-1 --transparent --two-layers
$B34 --out $D/b34_plain --frames 1-1 --transparent --plain-exr
$B50 --out $D/b50_plain --frames 1-1 --transparent --plain-exr
