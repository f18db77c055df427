"""Frame-number patterns as Blender, Nuke, Houdini and printf write them, and frame lists with steps."""

from __future__ import annotations

import pytest

from svgf.jobs.args import parse_frames
from svgf.jobs.sequence import (
    MAX_FRAMES,
    FramePattern,
    SequenceError,
    frame_path,
    infer_pattern,
    output_paths,
    parse_frame_range,
    resolve,
    scan,
)


def _touch(folder, names):
    for n in names:
        (folder / n).write_bytes(b"")


@pytest.mark.parametrize("text, index, expect", [
    ("r/f_####.exr", 7, "r/f_0007.exr"),
    ("r/f_####.exr", 12345, "r/f_12345.exr"),   # wider than the padding: written as it is
    ("r/f_@@@.exr", 7, "r/f_007.exr"),
    ("r/#.exr", 7, "r/7.exr"),                  # Blender: one # is one digit, no padding
    ("r/#.exr", 120, "r/120.exr"),
    ("r/f_%04d.exr", 7, "r/f_0007.exr"),
    ("r/f_%d.exr", 7, "r/f_7.exr"),
    ("r/f_$F4.exr", 7, "r/f_0007.exr"),         # Houdini
    ("r/f_$F.exr", 7, "r/f_7.exr"),
    ("r/f_${F3}.exr", 7, "r/f_007.exr"),
    ("r/f.$F4.exr", 1001, "r/f.1001.exr"),
])
def test_pattern_forms(text, index, expect):
    assert FramePattern(text).is_sequence
    assert FramePattern(text).path(index).as_posix() == expect


def test_houdini_variables_that_are_not_the_frame_are_left_alone():
    assert not FramePattern("r/$FPS_shot.exr").is_sequence  # $FPS is not $F
    assert FramePattern("r/$FPS_$F4.exr").path(3).as_posix() == "r/$FPS_0003.exr"


@pytest.mark.parametrize("text, match", [
    ("r/f_##_##.exr", r"more than one frame-number placeholder \(##, ##\); expected one"),
    ("r/f_%04d_$F4.exr", r"more than one .*%04d, \$F4"),
    ("r_####/f.exr", "must be in the file name, not the folder"),
    ("r/f_%4d.exr", r"%4d pads with spaces; expected %04d"),
])
def test_bad_patterns_name_the_pattern_and_what_was_expected(text, match):
    with pytest.raises(SequenceError, match=match) as e:
        FramePattern(text)
    assert text in str(e.value)


def test_frame_path_needs_a_placeholder():
    with pytest.raises(SequenceError, match=r"color: 'one\.exr' has no frame-number placeholder .*####"):
        frame_path("one.exr", 3, field="color")


def test_scan_matches_only_numbers_written_with_the_padding(tmp_path):
    _touch(tmp_path, ["f_0001.exr", "f_0002.exr", "f_12345.exr", "f_001.exr", "f_3.exr"])
    assert sorted(scan(FramePattern(str(tmp_path / "f_####.exr")))) == [1, 2, 12345]
    assert sorted(scan(FramePattern(str(tmp_path / "f_###.exr")))) == [1, 12345]
    assert sorted(scan(FramePattern(str(tmp_path / "f_#.exr")))) == [3, 12345]
    assert sorted(scan(FramePattern(str(tmp_path / "f_$F4.exr")))) == [1, 2, 12345]
    assert sorted(scan(FramePattern(str(tmp_path / "f_%d.exr")))) == [3, 12345]


def test_hash_pattern_on_padded_files_says_which_padding_they_have(tmp_path):
    """`#.exr` on Blender's default 0001.exr names: no longer "frame 1 is missing", but the padding."""
    _touch(tmp_path, ["0001.exr", "0002.exr", "0003.exr"])
    with pytest.raises(SequenceError, match=r"#\.exr: no files match this pattern; 3 file\(s\) here have "
                                            r"4-digit zero-padded numbers \(0001\.exr\): use ####\.exr"):
        resolve({"frame": str(tmp_path / "#.exr")})
    with pytest.raises(SequenceError, match=r"1\.exr: frame 1 is missing .*; 3 file\(s\) here have 4-digit .*use ####"):
        resolve({"frame": str(tmp_path / "#.exr")}, frames=[1, 2])
    items, _ = resolve({"frame": str(tmp_path / "####.exr")})
    assert [i for i, _ in items] == [1, 2, 3]


def test_padded_pattern_on_unpadded_files_says_so(tmp_path):
    _touch(tmp_path, ["s_1.exr", "s_2.exr", "s_10.exr"])
    with pytest.raises(SequenceError, match=r"unpadded numbers \(s_1\.exr\): use s_#\.exr"):
        resolve({"frame": str(tmp_path / "s_####.exr")})
    items, _ = resolve({"frame": str(tmp_path / "s_#.exr")}, skip_missing=True)
    assert [i for i, _ in items] == [1, 2, 10]


def test_blender_unpadded_sequence_past_nine_is_one_sequence(tmp_path):
    _touch(tmp_path, [f"s_{i}.exr" for i in range(1, 13)])
    pat = infer_pattern(tmp_path)
    assert pat.endswith("s_#.exr")
    items, _ = resolve({"frame": str(tmp_path)})
    assert [i for i, _ in items] == list(range(1, 13))


def test_folder_with_two_paddings_is_two_sequences(tmp_path):
    _touch(tmp_path, ["s_01.exr", "s_02.exr", "s_0001.exr"])
    with pytest.raises(SequenceError, match=r"several sequences .*s_##\.exr \(2 files\), s_####\.exr \(1 files\)"):
        infer_pattern(tmp_path)


@pytest.mark.parametrize("spec, expect", [
    ("1-10x3", [1, 4, 7, 10]),
    ("1-100x25", [1, 26, 51, 76]),
    ("1-9:4", [1, 5, 9]),
    ("1-3,20,30-32", [1, 2, 3, 20, 30, 31, 32]),
    (" 5 , 1 - 2 ,2", [1, 2, 5]),
    ("-3--1", [-3, -2, -1]),
    ("1001-1005x2", [1001, 1003, 1005]),
    ("7", [7]),
])
def test_frame_ranges(spec, expect):
    assert parse_frame_range(spec) == expect
    assert parse_frames(spec) == expect  # the jobs' parser is this one


def test_frame_range_empty_is_none():
    assert parse_frame_range(None) is None and parse_frame_range("  ") is None


@pytest.mark.parametrize("spec, match", [
    ("1-10y2", r"'1-10y2' in '1-10y2' is not a frame list item; expected N, A-B or A-BxSTEP"),
    ("a-b", "'a-b' in 'a-b' is not a frame list item"),
    ("1-,3", r"'1-' in '1-,3' is not a frame list item"),
    ("10-1", r"'10-1' is an empty range \(expected A <= B"),
    ("1-10x0", r"'1-10x0' has step 0; expected a step of 1 or more"),
    ("1-10x-2", "'1-10x-2' has step -2"),
    ("1,,2", r"'' in '1,,2' is not"),
    (f"1-{MAX_FRAMES + 1}", f"'1-{MAX_FRAMES + 1}' names more than {MAX_FRAMES} frames"),
])
def test_bad_frame_ranges(spec, match):
    with pytest.raises(SequenceError, match="^frames: " + match):
        parse_frame_range(spec)


def test_frames_with_steps_pick_files(tmp_path):
    _touch(tmp_path, [f"f_{i:04d}.exr" for i in range(1, 11)])
    items, _ = resolve({"frame": str(tmp_path / "f_$F4.exr")}, frames=parse_frame_range("1-10x4"))
    assert [p["frame"].name for _, p in items] == ["f_0001.exr", "f_0005.exr", "f_0009.exr"]


def test_output_patterns_take_every_form(tmp_path):
    _touch(tmp_path, ["f_0001.exr", "f_0002.exr"])
    items, _ = resolve({"frame": str(tmp_path / "f_####.exr")})
    for out, names in (("o/d_$F4.exr", ["d_0001.exr", "d_0002.exr"]), ("o/d_#.exr", ["d_1.exr", "d_2.exr"]),
                       ("o/d_@@@.exr", ["d_001.exr", "d_002.exr"]), ("o/d_%02d.exr", ["d_01.exr", "d_02.exr"])):
        assert [p.name for p in output_paths(str(tmp_path / out), items)] == names


def test_at_signs_in_folders_and_existing_file_names_are_not_placeholders(tmp_path):
    """``me@corp/`` is a folder and ``beauty@2x.exr`` (an existing file) is one file, not a sequence."""
    folder = tmp_path / "me@corp"
    folder.mkdir()
    pat = FramePattern(str(folder / "frame_####.exr"))
    assert pat.path(7) == folder / "frame_0007.exr"
    single = folder / "beauty@2x.exr"
    single.write_bytes(b"")
    assert not FramePattern(str(single)).is_sequence
    assert FramePattern(str(single)).path(7) == single
    assert FramePattern(str(folder / "missing@.exr")).is_sequence  # no such file: @ is the placeholder
    with pytest.raises(SequenceError, match="must be in the file name"):
        FramePattern(str(tmp_path / "shot_####" / "f_####.exr"))
