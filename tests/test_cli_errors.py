"""`svgf denoise` when things go wrong around the denoiser: outputs that cannot be written (a file where
a folder should be, a full disk), `.part` leftovers, oversized or corrupt inputs, half-range outputs.
Every case is a clean error (exit 2, the path and what was expected), never a traceback."""

from __future__ import annotations

import errno
import logging
import os

import numpy as np
import OpenEXR
import pytest
from click.testing import CliRunner
from exr_craft import data_window_at, flip_bit, zip_bomb

import denoiser.io.canonical as canonical
from datasets_gen.synthetic import scene
from denoiser.io import encode, read_exr, write_canonical
from svgf.cli import cli

W, H = 16, 12


def run(*args, env=None):
    r = CliRunner().invoke(cli, [str(a) for a in args], env=env)
    return r.exit_code, r.output, r.exception


def assert_clean(code, text, exc, *needles):
    assert code == 2, text
    assert isinstance(exc, SystemExit), f"not a clean exit: {exc!r}"
    assert "Traceback" not in text
    for n in needles:
        assert n in text, text


def parts(folder):
    return sorted(p.name for p in folder.rglob("*.part"))


@pytest.fixture
def seq(tmp_path):
    d = tmp_path / "in"
    d.mkdir()
    for t in range(1, 4):
        write_canonical(d / f"frame_{t:04d}.exr", scene(W, H, t)[0])
    return d


# --- outputs that cannot be written ---------------------------------------------------------------------
def test_output_folder_that_is_a_file(seq, tmp_path):
    f = tmp_path / "afile"
    f.write_text("not a folder")
    code, text, exc = run("denoise", seq / "frame_####.exr", "-o", f, "--reference", "-q")
    assert_clean(code, text, exc, f"{f}: is a file, expected a folder", f"-o {f}")
    assert f.read_text() == "not a folder"


def test_output_pattern_under_a_file(seq, tmp_path):
    f = tmp_path / "afile"
    f.write_text("x")
    code, text, exc = run("denoise", seq / "frame_####.exr", "-o", f / "sub" / "den_####.exr", "--reference", "-q")
    assert_clean(code, text, exc, f"{f}: is a file, expected a folder")


def test_output_file_that_is_a_folder(seq, tmp_path):
    d = tmp_path / "out.exr"
    d.mkdir()
    code, text, exc = run("denoise", seq / "frame_0001.exr", "-o", d, "--reference", "-q", "--force")
    assert_clean(code, text, exc, f"{d}: is a folder, expected an output file path")


class _DiskFull:
    """OpenEXR.File whose writes stop half-way with ENOSPC (reads go to the real class)."""

    real = OpenEXR.File
    after = 0  # writes that succeed first

    def __new__(cls, *args, **kw):
        if args and isinstance(args[0], dict) and len(args) > 1:
            return super().__new__(cls)
        return cls.real(*args, **kw)

    def __init__(self, header, channels):
        self.inner = self.real(header, channels)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return self.inner.__exit__(*exc)

    def write(self, target):
        if _DiskFull.after > 0:
            _DiskFull.after -= 1
            return self.inner.write(target)
        with open(target, "wb") as fh:
            fh.write(b"\x76\x2f\x31\x01 half a file")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(target))


def _disk_full_bytes(path, data):
    """canonical._write_bytes whose writes stop half-way with ENOSPC (after `_DiskFull.after` good ones)."""
    if _DiskFull.after > 0:
        _DiskFull.after -= 1
        return _real_write_bytes(path, data)
    with open(path, "wb") as fh:
        fh.write(data[: len(data) // 2])
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))


_real_write_bytes = canonical._write_bytes


def _fail_writes(monkeypatch, writer: str, openexr_file=_DiskFull, write_bytes=_disk_full_bytes) -> None:
    """Make the output writes fail: the project's encoder (denoiser.io.encode) or OpenEXR's writer."""
    if writer == "openexr":
        monkeypatch.setattr(encode, "_deflate", None)  # as without isal: every write goes through OpenEXR
        monkeypatch.setattr(canonical.OpenEXR, "File", openexr_file)
    else:
        assert encode.fast_encoding("zip"), "isal is an install dependency"
        monkeypatch.setattr(canonical, "_write_bytes", write_bytes)


@pytest.mark.parametrize("writer", ["encode", "openexr"])
@pytest.mark.parametrize("after", [0, 1])
def test_disk_full_is_a_clean_error_and_leaves_no_part(seq, tmp_path, monkeypatch, after, writer):
    monkeypatch.setattr(_DiskFull, "after", after)
    _fail_writes(monkeypatch, writer)
    out = tmp_path / "out"
    code, text, exc = run("denoise", seq / "frame_####.exr", "-o", out, "--reference", "-q")
    failed = out / f"frame_{after + 1:04d}.exr"
    assert_clean(code, text, exc, f"{failed}: cannot be written (No space left on device)")
    assert parts(tmp_path) == []
    assert not failed.exists()
    assert sorted(p.name for p in out.iterdir()) == [f"frame_{t:04d}.exr" for t in range(1, after + 1)]


@pytest.mark.parametrize("writer", ["encode", "openexr"])
def test_write_image_removes_its_part_when_interrupted(tmp_path, monkeypatch, writer):
    from denoiser.io import write_image

    class Interrupted(_DiskFull):
        def write(self, target):
            with open(target, "wb") as fh:
                fh.write(b"partial")
            raise KeyboardInterrupt

    def interrupted(path, data):
        with open(path, "wb") as fh:
            fh.write(data[:10])
        raise KeyboardInterrupt

    _fail_writes(monkeypatch, writer, openexr_file=Interrupted, write_bytes=interrupted)
    with pytest.raises(KeyboardInterrupt):
        write_image(tmp_path / "o.exr", np.ones((4, 4, 3), np.float32))
    assert list(tmp_path.iterdir()) == []


def test_part_files_are_removed_after_an_input_error(seq, tmp_path):
    """A frame that fails to read stops the run; the outputs' leftovers (a stale .part from a killed run
    too) are gone, the frames written before it stay."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "frame_0003.exr.part").write_bytes(b"left by a crashed run")
    (out / "frame_0003.png.part").write_bytes(b"left by a crashed run")
    (seq / "frame_0003.exr").write_bytes((seq / "frame_0003.exr").read_bytes()[:400])
    code, text, exc = run("denoise", seq / "frame_####.exr", "-o", out, "--reference", "-q", "--preview", "png")
    assert_clean(code, text, exc, "frame_0003.exr: truncated or corrupt EXR file")
    assert parts(tmp_path) == []
    assert sorted(p.name for p in out.iterdir()) == ["frame_0001.exr", "frame_0001.png", "frame_0002.exr",
                                                    "frame_0002.png"]


def test_preview_write_failure_is_clean_and_leaves_no_part(seq, tmp_path, monkeypatch):
    from PIL import Image

    def full(self, fp, *a, **kw):
        with open(fp, "wb") as fh:
            fh.write(b"\x89PNG half")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(fp))

    monkeypatch.setattr(Image.Image, "save", full)
    out = tmp_path / "out"
    code, text, exc = run("denoise", seq / "frame_0001.exr", "-o", out, "--reference", "-q", "--preview", "png")
    assert_clean(code, text, exc, f"{out / 'frame_0001.png'}: cannot be written (No space left on device)")
    assert parts(tmp_path) == []


# --- inputs refused from their header -------------------------------------------------------------------
def test_zip_bomb_is_refused_with_the_flag_named(tmp_path):
    bomb = tmp_path / "bomb.exr"
    bomb.write_bytes(zip_bomb(1024, 1024, 40))  # 160 MiB decoded, ~150 KB on disk
    assert bomb.stat().st_size < 2**20
    code, text, exc = run("denoise", bomb, "-o", tmp_path / "o.exr", "--max-decoded-mb", "64", "-q")
    assert_clean(code, text, exc, f"{bomb}: decoding would take 160.00 MiB (40 float channels of 1024x1024)",
                 "over the limit of 64.00 MiB (--max-decoded-mb)")
    code, text, exc = run("denoise", bomb, "-o", tmp_path / "o.exr", "-q", env={"SVGF_MAX_DECODED_BYTES": "1e6"})
    assert_clean(code, text, exc, "over the limit of 976.56 KiB (SVGF_MAX_DECODED_BYTES)")
    assert parts(tmp_path) == [] and not (tmp_path / "o.exr").exists()


def test_max_decoded_mb_must_be_positive(tmp_path, capsys):
    from svgf.cli import main

    with pytest.raises(SystemExit) as ex:
        main(["denoise", str(tmp_path / "x.exr"), "-o", str(tmp_path / "o.exr"), "--max-decoded-mb", "0"])
    err = capsys.readouterr().err
    assert ex.value.code == 1 and "--max-decoded-mb" in err and "expected a size in MiB > 0, got 0" in err


def test_zip_bomb_over_the_default_limit(tmp_path, monkeypatch):
    calls = []
    real = OpenEXR.File

    def spy(*args, **kw):
        if args and not isinstance(args[0], (dict, list)) and not kw.get("header_only"):
            calls.append(args)
        return real(*args, **kw)

    monkeypatch.setattr(OpenEXR, "File", spy)
    bomb = tmp_path / "bomb.exr"
    bomb.write_bytes(zip_bomb(4096, 4096, 70))  # 4.38 GiB decoded
    code, text, exc = run("denoise", bomb, "-o", tmp_path / "o.exr", "-q")
    assert_clean(code, text, exc, "decoding would take 4.38 GiB", "over the limit of 4.00 GiB",
                 "pass --max-decoded-mb")
    assert calls == []  # no pixel was decoded


def test_flipped_data_window_bit_is_a_clean_error(seq, tmp_path):
    src = seq / "frame_0002.exr"
    data = src.read_bytes()
    src.write_bytes(flip_bit(data, data_window_at(data) + 12 + 2, 4))  # yMax bit 20
    code, text, exc = run("denoise", seq / "frame_####.exr", "-o", tmp_path / "out", "--reference", "-q")
    assert_clean(code, text, exc, f"{src}: truncated or corrupt EXR file", f"dataWindow {W}x{H + 2**20}",
                 "expected a data window that matches the pixel data")
    assert parts(tmp_path) == []


# --- half-range outputs ---------------------------------------------------------------------------------
def test_half_outputs_are_clamped_with_a_warning(tmp_path, caplog):
    fr = scene(W, H, 1)[0]
    hot = tmp_path / "hot_0001.exr"
    fr.color[:] = 2e5
    write_canonical(hot, fr)
    caplog.set_level(logging.WARNING, logger="svgf.sequence")
    code, text, _ = run("denoise", hot, "-o", tmp_path / "o.exr", "--reference")
    assert code == 0, text
    assert f"o.exr: {W * H * 3} values outside the half-float range clamped to ±65504" in caplog.text
    assert f"{W * H * 3} output values clamped to the half range" in text  # the summary line
    r = read_exr(tmp_path / "o.exr")["R"]
    assert np.isfinite(r).all() and r.max() == 65504
    caplog.clear()
    code, text, _ = run("denoise", hot, "-o", tmp_path / "f.exr", "--reference", "--float")
    assert code == 0 and "clamped to" not in caplog.text + text
    assert read_exr(tmp_path / "f.exr")["R"].max() > 1e5
