"""Schemathesis against the app's own OpenAPI schema: a bounded number of generated requests per
operation, none may get a 5xx. EXR and raw (application/x-svgf-frame) bodies are a mix of real frames
(random small resolutions, NaN/inf/negative values, half or float planes), random bytes and truncated
frames; the real OpenCL engine is used when there is one."""

from __future__ import annotations

import numpy as np
import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from schemathesis.checks import not_a_server_error
from test_server_support import FakeEngine, exr_bytes, have_opencl_pipeline, make_frame

from denoiser.frame import Frame
from server import rawframe
from server.app import create_app
from server.config import ServerConfig

MAX_EXAMPLES = 25


@st.composite
def _frames(draw) -> Frame:
    w, h = draw(st.integers(1, 12)), draw(st.integers(1, 12))
    f = make_frame(w, h, draw(st.integers(0, 1000)), draw(st.integers(0, 3)))
    c = f.color.copy()
    bad = draw(st.sampled_from([None, np.nan, np.inf, -5.0, 1e30]))
    if bad is not None:
        c[draw(st.integers(0, h - 1)), draw(st.integers(0, w - 1))] = bad
    return Frame(c, f.gbuffer, index=f.index)


_exr_frames = _frames().map(exr_bytes)
_raw_frames = st.builds(rawframe.encode_frame, _frames(), st.sampled_from(["half", "float32"]))
_BODIES = st.one_of(
    _exr_frames, st.binary(max_size=256), _exr_frames.map(lambda b: b[: len(b) // 2])
)  # truncated files
_RAW_BODIES = st.one_of(
    _raw_frames, st.binary(max_size=256).map(lambda b: b"SVGF" + b), _raw_frames.map(lambda b: b[: len(b) // 2])
)
schemathesis.openapi.media_type("image/x-exr", _BODIES, aliases=["image/aces"])
schemathesis.openapi.media_type(rawframe.MEDIA_TYPE, _RAW_BODIES)

_engine = None if have_opencl_pipeline() is None else FakeEngine()  # None: the real OpenCL engine
APP = create_app(
    ServerConfig(
        max_width=24,
        max_height=24,
        max_sessions=4,
        session_ttl_s=2.0,
        max_body_bytes=256 * 1024,
        warmup=False,
    ),
    engine=_engine,
)
schema = schemathesis.openapi.from_asgi("/openapi.json", APP)


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
@schema.parametrize()
@settings(max_examples=MAX_EXAMPLES, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
def test_no_server_errors(case):
    SENT[case.media_type] = SENT.get(case.media_type, 0) + 1
    case.call_and_validate(checks=[not_a_server_error])


SENT: dict[str | None, int] = {}
"""Requests sent by test_no_server_errors, by body media type."""


def test_fuzzing_reached_the_denoiser():
    """The generated EXR bodies are real frames often enough that denoising itself was fuzzed, and raw
    bodies were sent too. (How many raw bodies reach the raw decoder depends on timing: a session
    whose TTL ran out answers session_not_found before its body is read.)"""
    text = APP.state.metrics.render(0, 0)
    print(next(line for line in text.splitlines() if "frames_total{endpoint=\"stateless" in line), SENT)
    assert 'svgf_frames_total{endpoint="stateless"} 0' not in text, text
    assert SENT.get(rawframe.MEDIA_TYPE, 0) >= 1, SENT  # raw bodies were generated too (4 of ~1000 here;
    # test_server_raw_fuzz fuzzes them with many cases)
