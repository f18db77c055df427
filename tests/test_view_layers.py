"""`svgf denoise --layers all|NAME,...`: every Blender view layer in one run, each with its own history;
what was found and what is denoised is said, never picked silently."""

from __future__ import annotations

import numpy as np
import pytest
from blender_like import LAYERS, exr, write_sequence
from click.testing import CliRunner

from denoiser.io import read_exr
from svgf.cli import cli
from svgf.jobs.outputs import layer_folder, parse_layers, view_layers
from svgf.jobs.sequence import SequenceError

W, H, N = 20, 12, 3


def run(*args):
    r = CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)
    return r.exit_code, r.stdout, r.stderr


@pytest.fixture(scope="module")
def shot(tmp_path_factory):
    return write_sequence(tmp_path_factory.mktemp("two") / "in", N, W, H)


def test_view_layers_from_channel_names():
    names = ["ViewLayer.Combined.R", "My.Layer.v2.Noisy Image.G", "Back.Depth.Z", "Combined.A", "R", "N.X",
             "Other.Image.B"]
    assert view_layers(names) == ["", "My.Layer.v2", "Other", "ViewLayer"]  # Back has no colour pass
    assert parse_layers("all") is None and parse_layers(None) is None
    assert parse_layers(" A ,B,A") == ["A", "B"]
    with pytest.raises(SequenceError, match="empty layer name"):
        parse_layers("A,,B")
    assert layer_folder("a/b") == "a_b" and layer_folder("..") == "_.." and layer_folder("Back.Layer") == "Back.Layer"


def test_every_layer_by_default_each_with_its_own_history(shot, tmp_path):
    code, out, err = run("denoise", shot, "-o", tmp_path / "both", "--reference", "--float", "--aov", "history")
    assert code == 0, err
    assert "view layers 'Back.Layer', 'ViewLayer'; denoising 'Back.Layer', 'ViewLayer'" in err
    assert f"denoised {N} frames ({W + 4}x{H + 4}) x 2 layers" in out
    for lay in LAYERS:  # the same as a run of that layer alone: no history shared between layers
        code, _, err = run("denoise", shot, "-o", tmp_path / lay, "--reference", "--float", "--layers", lay,
                           "--aov", "history")
        assert code == 0, err
        assert f"denoising {lay!r}" in err and "--layers all for every layer" in err
        both, alone = read_exr(tmp_path / "both" / "shot.0003.exr"), read_exr(tmp_path / lay / "shot.0003.exr")
        for c in ("Denoised.R", "Denoised.G", "Denoised.B", "history.Y"):
            np.testing.assert_array_equal(both[f"{lay}.{c}"], alone[f"{lay}.{c}"])
        assert f"{[x for x in LAYERS if x != lay][0]}.Denoised.R" not in alone
        assert alone[f"{lay}.history.Y"].max() >= 2  # the history ran over the frames
    a, b = (read_exr(tmp_path / "both" / "shot.0003.exr")[f"{lay}.Denoised.R"].astype(np.float32) for lay in LAYERS)
    assert np.abs(a - b).mean() > 1e-3  # two different layers, two different outputs


def test_rgb_mode_writes_one_folder_per_layer(shot, tmp_path):
    code, out, err = run("denoise", shot, "-o", tmp_path / "o" / "den_####.exr", "--reference", "--output-mode",
                         "rgb", "--preview", "png")
    assert code == 0, err
    for lay in LAYERS:
        ch = read_exr(tmp_path / "o" / lay / "den_0002.exr")
        assert set(ch) == {"R", "G", "B"}
        assert (tmp_path / "o" / lay / "den_0002.png").is_file()
    assert sorted(p.name for p in (tmp_path / "o").iterdir()) == sorted(LAYERS)


def test_previews_of_several_layers_in_layer_mode(shot, tmp_path):
    code, _, err = run("denoise", shot, "-o", tmp_path / "o", "--reference", "--preview", "png")
    assert code == 0, err
    assert (tmp_path / "o" / "shot.0001.exr").is_file()
    assert all((tmp_path / "o" / lay / "shot.0001.png").is_file() for lay in LAYERS)


def test_a_layer_without_the_needed_passes_is_skipped_and_said(tmp_path):
    pat = write_sequence(tmp_path / "in", 2, W, H, drop=("Back.Layer.Normal", "Back.Layer.Depth"))
    code, out, err = run("denoise", pat, "-o", tmp_path / "o", "--reference")
    assert code == 0, err
    assert "denoising 'ViewLayer' (skipped Back.Layer: no normal, depth" in err
    (_,), (ch,) = exr(tmp_path / "o" / "shot.0002.exr")
    assert "ViewLayer.Denoised.R" in ch and "Back.Layer.Denoised.R" not in ch
    code, out, err = run("denoise", pat, "-o", tmp_path / "p", "--reference", "--layers", "Back.Layer")
    assert code == 2 and "missing normal" in err and "Back.Layer.Combined.R" in err


def test_layer_errors_name_what_is_there(shot, tmp_path):
    code, _, err = run("denoise", shot, "-o", tmp_path / "o", "--reference", "--layers", "ViewLayer,Nope")
    assert code == 2 and "--layers: 'Nope' not in" in err and "view layers: 'Back.Layer', 'ViewLayer'" in err
    code, _, err = run("denoise", shot, "-o", tmp_path / "o", "--reference", "--layers", "ViewLayer",
                       "--map", "layer=Back.Layer")
    assert code == 2 and "give --layers or --map layer=NAME, not both" in err
    code, _, err = run("denoise", shot, "-o", tmp_path / "o", "--reference", "--map", "layer=Back.Layer",
                       "--output-mode", "rgb")
    assert code == 0, err
    assert "denoising 'Back.Layer'" in err and set(read_exr(tmp_path / "o" / "shot.0001.exr")) == {"R", "G", "B"}


def test_layers_on_canonical_input_is_an_error(tmp_path):
    from datasets_gen.synthetic import scene
    from denoiser.io import write_canonical

    write_canonical(tmp_path / "f_0001.exr", scene(W, H, 1)[0])
    code, _, err = run("denoise", tmp_path / "f_0001.exr", "-o", tmp_path / "o.exr", "--reference", "--layers", "A")
    assert code == 2 and "has no Blender view layers (canonical layout)" in err
    code, out, err = run("denoise", tmp_path / "f_0001.exr", "-o", tmp_path / "o.exr", "--reference")
    assert code == 0 and "view layers" not in err  # nothing to say about layers


def test_a_multilayer_file_is_decoded_once_for_all_its_layers(shot, tmp_path, monkeypatch):
    import denoiser.io.reader as reader
    import svgf.jobs.denoise as jobs

    decoded = []

    def counting(fn):
        def wrapped(src, *a, **kw):
            decoded.append(str(src))
            return fn(src, *a, **kw)
        return wrapped

    monkeypatch.setattr(reader, "read_exr", counting(reader.read_exr))
    monkeypatch.setattr(jobs, "read_exr", counting(jobs.read_exr))
    code, out, err = run("denoise", shot, "-o", tmp_path / "o", "--reference")
    assert code == 0, err
    assert "x 2 layers" in out
    assert len(decoded) == N and len(set(decoded)) == N  # once per frame, not once per layer


def test_a_mapping_qualified_with_one_layer_is_that_layers_only(shot, tmp_path):
    """--map color=ViewLayer.Combined... with every layer: the other layer keeps its own colour (it used to
    denoise ViewLayer's colour too and write its output over ViewLayer's)."""
    lay, other = "ViewLayer", "Back.Layer"
    colour = ",".join(f"{lay}.Combined.{c}" for c in "RGB")
    code, _, err = run("denoise", shot, "-o", tmp_path / "both", "--reference", "--float", "--map", f"color={colour}")
    assert code == 0, err
    both = read_exr(tmp_path / "both" / "shot.0003.exr")
    for name in (lay, other):
        code, _, err = run("denoise", shot, "-o", tmp_path / name, "--reference", "--float", "--layers", name)
        assert code == 0, err
        alone = read_exr(tmp_path / name / "shot.0003.exr")
        np.testing.assert_array_equal(both[f"{name}.Denoised.R"], alone[f"{name}.Denoised.R"])
