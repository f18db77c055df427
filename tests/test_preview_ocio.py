"""PNG previews through an OCIO view (OpenImageIO): a named config and view, Blender's config found
where Blender is installed (AgX, else Filmic), Reinhard + sRGB without a config; errors name the views."""

from __future__ import annotations

import numpy as np
import pytest
from blender_like import write_sequence
from click.testing import CliRunner
from PIL import Image

from denoiser.io import preview
from denoiser.io.preview import resolve_look, write_png
from svgf.cli import cli

pytest.importorskip("OpenImageIO")

CONFIG = """ocio_profile_version: 2
roles:
  default: linear
  scene_linear: linear
displays:
  sRGB:
    - !<View> {name: Standard, colorspace: srgb_display}
    - !<View> {name: Half, colorspace: half_display}
    - !<View> {name: AgX, colorspace: quarter_display}
colorspaces:
  - !<ColorSpace>
    name: linear
  - !<ColorSpace>
    name: srgb_display
    from_scene_reference: !<ExponentWithLinearTransform> {gamma: 2.4, offset: 0.055, direction: inverse}
  - !<ColorSpace>
    name: half_display
    from_scene_reference: !<MatrixTransform> {matrix: [0.5, 0, 0, 0, 0, 0.5, 0, 0, 0, 0, 0.5, 0, 0, 0, 0, 1]}
  - !<ColorSpace>
    name: quarter_display
    from_scene_reference: !<MatrixTransform> {matrix: [0.25, 0, 0, 0, 0, 0.25, 0, 0, 0, 0, 0.25, 0, 0, 0, 0, 1]}
"""


@pytest.fixture
def config(tmp_path):
    p = tmp_path / "config.ocio"
    p.write_text(CONFIG)
    return p


def png(path) -> np.ndarray:
    return np.asarray(Image.open(path)).astype(np.float32)


def test_views_of_a_named_config(config, tmp_path):
    rgb = np.full((4, 6, 3), 0.6, np.float32)
    rgb[0, 0] = (0.18, 0.18, 0.18)
    write_png(tmp_path / "half.png", rgb, look=resolve_look(config, "Half"))
    write_png(tmp_path / "std.png", rgb, look=resolve_look(config, "Standard"))
    write_png(tmp_path / "reinhard.png", rgb)
    assert np.abs(png(tmp_path / "half.png")[1:, 1:] - 0.3 * 255).max() <= 1  # Standard would be 203
    srgb = 1.055 * 0.18 ** (1 / 2.4) - 0.055
    assert abs(png(tmp_path / "std.png")[0, 0, 0] - srgb * 255) <= 1
    assert png(tmp_path / "reinhard.png")[0, 0, 0] != png(tmp_path / "std.png")[0, 0, 0]
    assert resolve_look(config).view == "AgX"  # Blender's view first, when the config has it
    with pytest.raises(ValueError, match="'Nope' is not a view of display 'sRGB'.*views: Standard, Half, AgX"):
        resolve_look(config, "Nope")
    with pytest.raises(ValueError, match="needs an OCIO config"):
        resolve_look(None, "Half")
    with pytest.raises(ValueError, match="no such file"):
        resolve_look(tmp_path / "missing.ocio")
    assert resolve_look() is None


def test_blender_config_is_found_newest_first(config, tmp_path, monkeypatch):
    for ver in ("4.2", "5.0", "3.4"):
        d = tmp_path / "blender" / ver / "datafiles" / "colormanagement"
        d.mkdir(parents=True)
        (d / "config.ocio").write_text(CONFIG)
    pattern = str(tmp_path / "blender" / "*" / "datafiles" / "colormanagement" / "config.ocio")
    monkeypatch.setattr(preview, "_BLENDER_CONFIGS", (pattern,))
    found = preview.blender_ocio_config()
    assert found is not None and found.parts[-4] == "5.0"
    look = resolve_look(blender=True)
    assert look.view == "AgX" and look.config == str(found)
    assert resolve_look(blender=False) is None  # canonical input: no Blender view unless named


def test_cli_previews_through_the_named_view(config, tmp_path):
    shot = write_sequence(tmp_path / "in", 2, 16, 12, layers=("ViewLayer",))
    r = CliRunner().invoke(cli, ["denoise", shot, "-o", str(tmp_path / "o"), "--reference", "--float",
                                 "--output-mode", "rgb", "--preview", "png", "--ocio-config", str(config),
                                 "--view", "Half"], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    assert f"previews: OCIO sRGB / Half ({config})" in r.stderr
    from denoiser.io import read_color

    want = np.clip(read_color(tmp_path / "o" / "shot.0002.exr") * 0.5, 0, 1) * 255
    assert np.abs(png(tmp_path / "o" / "shot.0002.png") - want).max() <= 1
    r = CliRunner().invoke(cli, ["denoise", shot, "-o", str(tmp_path / "p"), "--reference", "--preview", "png",
                                 "--ocio-config", str(config), "--view", "Filmic"], catch_exceptions=False)
    assert r.exit_code == 2 and "--view: 'Filmic' is not a view" in r.output
    r = CliRunner().invoke(cli, ["denoise", shot, "-o", str(tmp_path / "q"), "--reference", "--view", "Half"],
                           catch_exceptions=False)
    assert r.exit_code == 2 and "previews are off (add --preview png)" in r.output
