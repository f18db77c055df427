"""Frame patterns, --frames ranges, output naming and the streaming loop (with a stand-in denoiser)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from datasets_gen.synthetic import scene
from denoiser.io import read_color, write_canonical
from denoiser.io.canonical import FrameFormatError
from svgf.jobs.args import parse_frames
from svgf.jobs.denoise import plan_denoise, run_denoise
from svgf.jobs.sequence import FramePattern, SequenceError, check_outputs, output_paths, resolve


def test_patterns():
    assert FramePattern("a/frame_####.exr").path(7).as_posix() == "a/frame_0007.exr"
    assert FramePattern("a/frame_%04d.exr").path(12345).as_posix() == "a/frame_12345.exr"
    assert FramePattern("f%d.exr").path(3).as_posix() == "f3.exr"
    assert not FramePattern("one.exr").is_sequence
    with pytest.raises(SequenceError, match="more than one"):
        FramePattern("a_##_##.exr")


def test_parse_frames():
    assert parse_frames("1-3") == [1, 2, 3]
    assert parse_frames("1-9:4") == [1, 5, 9]
    assert parse_frames("5,1-2,2") == [1, 2, 5]
    assert parse_frames(None) is None
    for bad in ("a-b", "5-1", "1-3:0"):
        with pytest.raises(SequenceError, match="^frames: "):
            parse_frames(bad)


def _seq(folder, idx, w=16, h=12):
    for i in idx:
        write_canonical(folder / f"frame_{i:04d}.exr", scene(w, h, i)[0])


def test_resolve_scan_gap_and_frames(tmp_path):
    _seq(tmp_path, [1, 2, 4])
    pat = str(tmp_path / "frame_####.exr")
    with pytest.raises(SequenceError, match=r"frame_0003\.exr: frame 3 is missing"):
        resolve({"frame": pat})
    items, missing = resolve({"frame": pat}, skip_missing=True)
    assert [i for i, _ in items] == [1, 2, 4] and missing[0].name == "frame_0003.exr"
    items, _ = resolve({"frame": str(tmp_path / "frame_%04d.exr")}, frames=[2, 4])
    assert [i for i, _ in items] == [2, 4]
    with pytest.raises(SequenceError, match="no files match"):
        resolve({"frame": str(tmp_path / "other_####.exr")})


def test_outputs_never_overwrite_inputs(tmp_path):
    _seq(tmp_path, [1, 2])
    items, _ = resolve({"frame": str(tmp_path / "frame_####.exr")})
    outs = output_paths(str(tmp_path), items)  # a folder: the input names are kept -> the inputs
    with pytest.raises(SequenceError, match="is an input file; refusing"):
        check_outputs(outs, [p for _, d in items for p in d.values()], force=True)
    outs = output_paths(str(tmp_path / "out" / "d_####.exr"), items)
    outs[0].parent.mkdir()
    outs[0].write_bytes(b"x")
    with pytest.raises(SequenceError, match="already exists .*--force"):
        check_outputs(outs, [], force=False)
    check_outputs(outs, [], force=True)
    with pytest.raises(SequenceError, match="names one file but there are 2 frames"):
        output_paths(str(tmp_path / "one.exr"), items)


class _Stub:
    """Stand-in denoiser: returns the colour halved, records calls; checks it runs on one thread."""

    def __init__(self, w, h):
        self.w, self.h, self.calls, self.resets = w, h, [], 0
        self.thread = threading.get_ident()

    def denoise(self, f):
        assert threading.get_ident() == self.thread
        self.calls.append(f.index)
        return f.color * 0.5

    def reset(self):
        self.resets += 1

    def variance(self):
        return np.ones((self.h, self.w), np.float32)

    def history_length(self):
        return np.full((self.h, self.w), len(self.calls), np.float32)


def test_run_denoise_streams_in_order_with_resets(tmp_path):
    _seq(tmp_path, range(1, 6))
    job = plan_denoise({"frame": str(tmp_path / "frame_####.exr")}, str(tmp_path / "o" / "d_####.exr"),
                       aovs="variance,history", reset_at="3", preview="png", half=False)
    made = []

    def make(w, h):
        made.append(_Stub(w, h))
        return made[-1]

    s = run_denoise(job, make)
    assert len(made) == 1 and made[0].calls == [1, 2, 3, 4, 5] and made[0].resets == 1 and s.resets == [3]
    assert s.frames == 5 and (s.width, s.height) == (16, 12) and "denoised 5 frames (16x12)" in s.line()
    np.testing.assert_allclose(read_color(tmp_path / "o" / "d_0002.exr"), scene(16, 12, 2)[0].color * 0.5)
    assert (tmp_path / "o" / "d_0005.png").is_file()


def test_run_denoise_resolution_change_and_truncated(tmp_path):
    _seq(tmp_path, [1, 2])
    write_canonical(tmp_path / "frame_0003.exr", scene(8, 8, 3)[0])
    job = plan_denoise({"frame": str(tmp_path / "frame_####.exr")}, str(tmp_path / "o"))
    with pytest.raises(SequenceError, match=r"frame_0003\.exr: resolution 8x8 differs from .* 16x12"):
        run_denoise(job, _Stub)
    assert (tmp_path / "o" / "frame_0002.exr").is_file()  # what was done stays
    data = (tmp_path / "frame_0002.exr").read_bytes()
    (tmp_path / "frame_0002.exr").write_bytes(data[: len(data) // 2])
    job = plan_denoise({"frame": str(tmp_path / "frame_####.exr")}, str(tmp_path / "o2"))
    with pytest.raises(FrameFormatError, match=r"frame_0002\.exr: truncated or corrupt"):
        run_denoise(job, _Stub)
    job = plan_denoise({"frame": str(tmp_path / "frame_####.exr")}, str(tmp_path / "o3"))
    with pytest.raises(FrameFormatError, match=r"frame_0002\.exr: truncated or corrupt"):
        run_denoise(job, _Stub, io_threads=3)  # frame 3 may be read first: the error still comes in order
    assert (tmp_path / "o3" / "frame_0001.exr").is_file()
    assert not (tmp_path / "o3" / "frame_0003.exr").exists()


@pytest.mark.parametrize("io_threads", [1, 3])
def test_reader_holds_at_most_io_threads_frames_ahead(tmp_path, monkeypatch, io_threads):
    _seq(tmp_path, range(1, 9))
    import svgf.jobs.denoise as seq

    state = {"read": 0, "done": 0, "max_ahead": 0}
    real = seq._read_item

    lock = threading.Lock()

    def counting(i, paths, mapping, log_key=None, *more):
        fr = real(i, paths, mapping, log_key, *more)
        with lock:
            state["read"] += 1
            state["max_ahead"] = max(state["max_ahead"], state["read"] - state["done"])
        return fr

    monkeypatch.setattr(seq, "_read_item", counting)

    class Slow(_Stub):
        def denoise(self, f):
            import time

            time.sleep(0.02)  # the reader would race ahead if it were not gated
            out = super().denoise(f)
            state["done"] += 1
            return out

    made = []

    def make(w, h):
        made.append(Slow(w, h))
        return made[-1]

    run_denoise(plan_denoise({"frame": str(tmp_path / "frame_####.exr")}, str(tmp_path / "o")), make,
                io_threads=io_threads)
    assert state["read"] == 8 and made[0].calls == list(range(1, 9))  # in order, even when read in parallel
    assert state["max_ahead"] <= 1 + io_threads  # the one being denoised + io_threads read ahead
    assert sorted(p.name for p in (tmp_path / "o").iterdir()) == [f"frame_{i:04d}.exr" for i in range(1, 9)]


def test_folder_input_infers_the_pattern(tmp_path):
    _seq(tmp_path, [1, 2, 3])
    items, _ = resolve({"frame": str(tmp_path)})
    assert [p["frame"].name for _, p in items] == ["frame_0001.exr", "frame_0002.exr", "frame_0003.exr"]
    write_canonical(tmp_path / "other_01.exr", scene(16, 12, 1)[0])
    with pytest.raises(SequenceError, match=r"several sequences .*frame_####\.exr \(3 files\)"):
        resolve({"frame": str(tmp_path)})


@pytest.mark.parametrize("io_threads", [1, 3])
def test_run_denoise_warns_once_when_every_frame_has_the_same_noise(tmp_path, caplog, io_threads):
    import logging

    fr = scene(48, 32, 1)[0]
    for i in range(1, 6):  # the same noisy frame five times: a renderer with a fixed seed, nothing moving
        write_canonical(tmp_path / f"frame_{i:04d}.exr", fr)
    with caplog.at_level(logging.WARNING, logger="svgf.io"):
        run_denoise(plan_denoise({"frame": str(tmp_path / "frame_####.exr")}, str(tmp_path / "o")), _Stub,
                    io_threads=io_threads)
    seed = [r.getMessage() for r in caplog.records if "same noise" in r.getMessage()]
    assert len(seed) == 1 and "Use Animated Seed" in seed[0]
    caplog.clear()
    (tmp_path / "moving").mkdir()
    _seq(tmp_path / "moving", range(1, 6))
    with caplog.at_level(logging.WARNING, logger="svgf.io"):
        run_denoise(plan_denoise({"frame": str(tmp_path / "moving" / "frame_####.exr")}, str(tmp_path / "o2")),
                    _Stub, io_threads=io_threads)
    assert not [r for r in caplog.records if "same noise" in r.getMessage()]  # a new seed each frame


def test_setup_includes_the_first_frames_kernel_build(tmp_path):
    """A denoiser whose first call is slow (kernels built on first launch): with the factory's warm-up
    that call is in the setup time and the fps is the steady state's; the warm-up's history is dropped."""
    _seq(tmp_path, range(1, 5))
    build_s = 1.0

    class Cold(_Stub):
        def denoise(self, f):
            if not self.calls:
                import time

                time.sleep(build_s)
            return super().denoise(f)

    made = []

    def make(w, h):
        made.append(Cold(w, h))
        return made[-1]

    make.warmup = True
    job = plan_denoise({"frame": str(tmp_path / "frame_####.exr")}, str(tmp_path / "o"), half=False)
    s = run_denoise(job, make)
    assert s.setup_s >= build_s and s.run_s < build_s and s.fps > s.frames / build_s
    assert made[0].calls == [1, 1, 2, 3, 4] and made[0].resets == 1  # warm-up, reset, then every frame
    assert "setup incl. kernel build and a warm-up frame" in s.line()
    np.testing.assert_allclose(read_color(tmp_path / "o" / "frame_0002.exr"), scene(16, 12, 2)[0].color * 0.5)
    made.clear()
    s = run_denoise(plan_denoise({"frame": str(tmp_path / "frame_####.exr")}, str(tmp_path / "p")), make,
                    warmup=False)
    assert made[0].calls == [1, 2, 3, 4] and s.setup_s < build_s <= s.run_s  # without: the build is in the fps


def test_warm_up_then_reset_gives_the_same_frames(tmp_path, impl):
    """The warm-up denoise is dropped with reset(): the outputs are those of a fresh denoiser."""
    from denoiser import Denoiser, ReferenceDenoiser

    _seq(tmp_path, range(1, 4))

    def make(w, h):
        return Denoiser(w, h, device=impl) if impl is not None else ReferenceDenoiser(w, h)

    for name, warm in (("warm", True), ("cold", False)):
        job = plan_denoise({"frame": str(tmp_path / "frame_####.exr")}, str(tmp_path / name), half=False,
                           aovs="history")
        run_denoise(job, make, warmup=warm)
    for i in (1, 3):
        a, b = (read_color(tmp_path / d / f"frame_{i:04d}.exr") for d in ("warm", "cold"))
        np.testing.assert_array_equal(a, b)


def test_half_outputs_are_converted_by_the_denoiser_and_equal_the_hosts_conversion(tmp_path, impl):
    """A half EXR output without previews: the denoiser returns the colour in half (on the device for
    OpenCL); the file holds exactly the float result rounded to half, clamped where it is beyond the range."""
    from denoiser import Denoiser, ReferenceDenoiser
    from denoiser.io import read_exr, read_frame
    from denoiser.io.canonical import HALF_MAX

    _seq(tmp_path, range(1, 4))
    hot = read_frame(tmp_path / "frame_0002.exr")
    hot.color[:, :8] *= 1e6  # beyond half's range after denoising too
    write_canonical(tmp_path / "frame_0002.exr", hot)
    asked = []

    class Recording:
        def __init__(self, w, h):
            self.den = Denoiser(w, h, device=impl) if impl is not None else ReferenceDenoiser(w, h)

        def denoise(self, frame, half=False):
            asked.append(half)
            return self.den.denoise(frame, half=half)

        def reset(self):
            self.den.reset()

    job = plan_denoise({"frame": str(tmp_path / "frame_####.exr")}, str(tmp_path / "o"))
    assert job.half_colour()
    s = run_denoise(job, Recording, warmup=False)
    assert asked == [True] * 3
    fresh = Denoiser(16, 12, device=impl) if impl is not None else ReferenceDenoiser(16, 12)
    beyond = 0
    for i in (1, 2, 3):
        want = fresh.denoise(read_frame(tmp_path / f"frame_{i:04d}.exr"))
        with np.errstate(over="ignore"):
            beyond += int(np.isinf(want.astype(np.float16)).sum())  # what rounds past the range: clamped
        want = np.clip(want, -HALF_MAX, HALF_MAX).astype(np.float16)
        ch = read_exr(tmp_path / "o" / f"frame_{i:04d}.exr")
        got = np.stack([ch[c] for c in "RGB"], -1)
        assert got.dtype == np.float16
        np.testing.assert_array_equal(got.view(np.uint16), want.view(np.uint16))
    assert s.clamped == beyond > 0
    # float outputs, or previews (made from the float colour), keep the float result
    for kw in ({"half": False}, {"preview": "png"}):
        asked.clear()
        job = plan_denoise({"frame": str(tmp_path / "frame_####.exr")}, str(tmp_path / f"o{len(kw)}{sorted(kw)[0]}"),
                           **kw)
        assert not job.half_colour()
        run_denoise(job, Recording, warmup=False)
        assert asked == [False] * 3


def test_a_unit_leaves_the_part_files_of_frames_it_does_not_write(tmp_path):
    """A cluster unit denoises warm-up frames it does not write: the .part another unit is writing for them
    stays (removing it failed that unit's rename); leftovers of its own frames are removed."""
    from denoiser.io.canonical import part_path

    _seq(tmp_path, range(1, 5))
    job = plan_denoise({"frame": str(tmp_path / "frame_####.exr")}, str(tmp_path / "o"), half=False)
    other, own = part_path(job.outputs[1]), part_path(job.outputs[3])  # frames 2 (another unit's) and 4
    for p in (other, own):
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"in progress")

    class Slow(_Stub):
        def denoise(self, frame):
            if frame.index == 4:
                own.write_bytes(b"left over")  # as if an earlier attempt had died mid-write
            return super().denoise(frame)

    run_denoise(job, Slow, write_only={3, 4})
    assert other.read_bytes() == b"in progress" and not own.exists()
    assert (tmp_path / "o" / "frame_0004.exr").is_file() and not (tmp_path / "o" / "frame_0002.exr").exists()
