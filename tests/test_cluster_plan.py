"""The batch planner (cluster.plan): shots -> units, chunks with warm-up, cuts, resume. No Ray, no OpenCL:
the planner only looks at which files exist, so the frames here are empty files."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from cluster.plan import ALL, PlanError, load_manifest, parse_warmup, plan, shot


def touch_shot(root: Path, name: str, frames) -> str:
    (root / name).mkdir(parents=True, exist_ok=True)
    for i in frames:
        (root / name / f"f_{i:04d}.exr").write_bytes(b"")
    return str(root / name / "f_####.exr")


def spans(p):
    """[(first denoised, first written, last written, written count)] per unit."""
    return [(u.frames[0].index, u.written[0].index, u.written[-1].index, len(u.written)) for u in p.units]


def test_whole_shots_one_unit_each(tmp_path):
    a = shot(touch_shot(tmp_path, "a", range(1, 6)), str(tmp_path / "out/a_####.exr"), name="a")
    b = shot(touch_shot(tmp_path, "b", range(10, 13)), str(tmp_path / "out/b_####.exr"), name="b")
    p = plan([a, b])
    assert [u.id for u in p.units] == ["a:1-5", "b:10-12"]
    assert spans(p) == [(1, 1, 5, 5), (10, 10, 12, 3)]
    assert all(u.warmup == 0 for u in p.units)
    assert p.units[0].frames[2].inputs == {"frame": str(tmp_path / "a/f_0003.exr")}
    assert p.units[0].frames[2].output == str(tmp_path / "out/a_0003.exr")
    assert (p.frames_total, p.frames_done, p.frames_to_write, p.frames_to_denoise) == (8, 0, 8, 8)


def test_reset_cuts_split_a_shot_into_exact_units(tmp_path):
    s = shot(touch_shot(tmp_path, "a", range(1, 11)), str(tmp_path / "o_####.exr"), reset_at="1,5")
    assert spans(plan([s])) == [(1, 1, 4, 4), (5, 5, 10, 6)]


def test_chunks_with_warmup_frames(tmp_path):
    s = shot(touch_shot(tmp_path, "a", range(1, 11)), str(tmp_path / "o_####.exr"))
    p = plan([s], chunk=4, warmup=2)
    assert spans(p) == [(1, 1, 4, 4), (3, 5, 8, 4), (7, 9, 10, 2)]
    assert [u.warmup for u in p.units] == [0, 2, 2]
    assert [f.output is None for f in p.units[1].frames] == [True, True, False, False, False, False]
    assert p.frames_to_write == 10 and p.frames_to_denoise == 14


def test_warmup_all_starts_at_the_shot_start(tmp_path):
    s = shot(touch_shot(tmp_path, "a", range(1, 11)), str(tmp_path / "o_####.exr"))
    assert spans(plan([s], chunk=4, warmup=ALL)) == [(1, 1, 4, 4), (1, 5, 8, 4), (1, 9, 10, 2)]


def test_warmup_never_crosses_a_reset_cut(tmp_path):
    s = shot(touch_shot(tmp_path, "a", range(1, 11)), str(tmp_path / "o_####.exr"), reset_at=[6])
    assert spans(plan([s], chunk=4, warmup=8)) == [(1, 1, 4, 4), (1, 5, 5, 1), (6, 6, 9, 4), (6, 10, 10, 1)]
    assert spans(plan([s], chunk=4, warmup="all")) == spans(plan([s], chunk=4, warmup=8))


def test_frame_lists_and_steps(tmp_path):
    s = shot(touch_shot(tmp_path, "a", range(1, 11)), str(tmp_path / "o_####.exr"), frames="2-10:2")
    p = plan([s], chunk=2, warmup=1)
    assert spans(p) == [(2, 2, 4, 2), (4, 6, 8, 2), (8, 10, 10, 1)]


def test_resume_skips_existing_outputs_and_units(tmp_path):
    s = shot(touch_shot(tmp_path, "a", range(1, 13)), str(tmp_path / "out/o_####.exr"), name="a")
    (tmp_path / "out").mkdir()
    for i in [1, 2, 3, 4, 5, 7, 8, 11, 12]:  # done; 6, 9, 10 missing
        (tmp_path / f"out/o_{i:04d}.exr").write_bytes(b"x")
    (tmp_path / "out/o_0006.exr.part").write_bytes(b"")  # a leftover .part is not an output
    p = plan([s], chunk=4, warmup=2)
    # chunk 1-4: done, not scheduled; 5-8: from 3 up to 6 (the last missing), writes 6 only;
    # 9-12: from 7 up to 10, writes 9 and 10
    assert spans(p) == [(3, 6, 6, 1), (7, 9, 10, 2)]
    assert [u.id for u in p.units] == ["a:5-8", "a:9-12"]
    assert [f.index for f in p.units[0].frames] == [3, 4, 5, 6]
    assert (p.frames_total, p.frames_done, p.frames_to_write) == (12, 9, 3)
    # an unchunked shot resumes from its start (the history must be rebuilt), writing only the missing
    whole = plan([s])
    assert spans(whole) == [(1, 6, 10, 3)] and len(whole.units[0].frames) == 10
    assert spans(plan([s], force=True)) == [(1, 1, 12, 12)]
    for i in (6, 9, 10):
        (tmp_path / f"out/o_{i:04d}.exr").write_bytes(b"x")
    assert plan([s], chunk=4).units == []


def test_manifest_relative_paths_and_options(tmp_path):
    touch_shot(tmp_path, "sh010", range(1, 5))
    touch_shot(tmp_path, "sh020", range(1, 3))
    (tmp_path / "batch.json").write_text(json.dumps({"shots": [
        {"name": "sh010", "input": "sh010/f_####.exr", "output": "den/sh010_####.exr", "frames": "1-4",
         "reset_at": [3], "aovs": ["variance"], "float": True, "compression": "piz"},
        {"input": "sh020/f_####.exr", "output": "den/sh020_####.exr"},
    ]}))
    shots = load_manifest(tmp_path / "batch.json")
    assert [s.name for s in shots] == ["sh010", "shot2"]
    s = shots[0]
    assert s.inputs == {"frame": str(tmp_path / "sh010/f_####.exr")} and s.frames == (1, 2, 3, 4)
    assert s.reset_at == {3} and s.aovs == ("variance",) and not s.half and s.compression == "piz"
    p = plan(shots)
    assert [u.id for u in p.units] == ["sh010:1-2", "sh010:3-4", "shot2:1-2"]
    assert p.units[0].half is False and p.units[2].half is True


def test_manifest_per_field_inputs(tmp_path):
    touch_shot(tmp_path, "color", range(1, 3))
    touch_shot(tmp_path, "normal", range(1, 3))
    (tmp_path / "m.json").write_text(json.dumps([
        {"inputs": {"color": "color/f_####.exr", "normal": "normal/f_####.exr"}, "output": "o/f_####.exr"}]))
    u = plan(load_manifest(tmp_path / "m.json")).units[0]
    assert set(u.frames[0].inputs) == {"color", "normal"}


@pytest.mark.parametrize("entry, message", [
    ({"output": "o_####.exr"}, "m.json: shot1: input: missing"),
    ({"input": "a/f_####.exr"}, "output: missing"),
    ({"input": "a/f_####.exr", "output": "o_####.exr", "frame": "1-3"}, "unknown field 'frame'"),
    ({"input": "a/f_####.exr", "output": "o_####.exr", "frames": "1-9"}, "frame 5 is missing"),
    ({"input": "a/f_####.exr", "output": "o_####.exr", "frames": "4-1"}, "frames: '4-1' is an empty range"),
    ({"input": "a/f_####.exr", "output": "a/f_####.exr"}, "is an input file"),
    ({"input": "a/f_####.exr", "output": "o_####.exr", "frames": 3}, "frames: expected"),
])
def test_manifest_errors_name_the_shot_and_field(tmp_path, entry, message):
    touch_shot(tmp_path, "a", range(1, 5))
    (tmp_path / "m.json").write_text(json.dumps([entry]))
    with pytest.raises(PlanError, match=message):
        plan(load_manifest(tmp_path / "m.json"))


def test_manifest_level_errors(tmp_path):
    touch_shot(tmp_path, "a", range(1, 3))
    m = tmp_path / "m.json"
    for data, message in [("{", "not valid JSON"), ("[]", "non-empty list of shots"),
                          ('[{"name": "x", "input": "a/f_####.exr", "output": "o_####.exr"},'
                           ' {"name": "x", "input": "a/f_####.exr", "output": "p_####.exr"}]', "two shots"),
                          ('[{"input": "a/f_####.exr", "output": "o_####.exr"},'
                           ' {"input": "a/f_####.exr", "output": "o_####.exr"}]', "shot1 writes this file too")]:
        m.write_text(data)
        with pytest.raises(PlanError, match=message):
            plan(load_manifest(m))
    with pytest.raises(PlanError, match="cannot be read"):
        load_manifest(tmp_path / "none.json")


@pytest.mark.parametrize("value, expected", [(None, 0), (0, 0), (8, 8), ("8", 8), ("all", ALL), ("ALL", ALL)])
def test_parse_warmup(value, expected):
    assert parse_warmup(value) == expected


@pytest.mark.parametrize("value", [-1, "x", "-2", 1.5, True])
def test_parse_warmup_rejects(value):
    with pytest.raises(PlanError, match="warmup"):
        parse_warmup(value)


def test_bad_chunk(tmp_path):
    s = shot(touch_shot(tmp_path, "a", range(1, 3)), str(tmp_path / "o_####.exr"))
    with pytest.raises(PlanError, match="chunk"):
        plan([s], chunk=-1)


def test_describe_lists_units_and_total(tmp_path):
    s = shot(touch_shot(tmp_path, "a", range(1, 11)), str(tmp_path / "o_####.exr"), name="a")
    lines = plan([s], chunk=5, warmup=2).describe()
    assert lines[1] == "a:6-10: denoise 7 frames (4-10), write 5, warm-up 2"
    assert lines[-1].startswith("2 units over 1 shots: write 10 of 10 frames (0 done already)")


def test_the_planner_needs_no_engine():
    """Planning imports neither OpenCL nor Ray (a head node without either can plan)."""
    import subprocess

    code = ("import sys, cluster.plan; bad = [m for m in ('pyopencl', 'ray', 'denoiser.device') if m in sys.modules]; "
            "print(bad); sys.exit(bool(bad))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
