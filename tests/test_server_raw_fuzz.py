"""Fuzzing the raw frame body (``application/x-svgf-frame``) on its own, with many cases, where the
schema fuzzer (test_server_fuzz) sends only a handful.

Bodies are real encoded frames (random sizes, half or float32, optional planes, NaN/inf samples) put
through one mutation each. Where the mutation's outcome is known without decoding (truncated, extended,
a bad magic/version/flags, changed padding or sample bytes), the answer must be that outcome; for
mutations of the JSON header (any key set to any JSON value, planes dropped, repeated or added, a wrong
header length) every answer must be a clean 400/422 naming the body, or a 200. Run against the decoder
alone (many cases) and through the app's routes (stateless and a session, whose history must be the
same as a session that never saw the bad bodies)."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_server_support import FakeEngine, make_frame

from denoiser.frame import Frame, GBuffer
from server import rawframe
from server.app import create_app
from server.codec import decode_raw
from server.config import ServerConfig
from server.errors import ApiError

MAX = 24
"""The app's max_width and max_height."""
RAW = {"Content-Type": rawframe.MEDIA_TYPE}
OPTIONAL = ("albedo", "position", "motion", "object_id", "emission")


@st.composite
def frames(draw, w=None, h=None) -> Frame:
    w = w or draw(st.integers(1, 12))
    h = h or draw(st.integers(1, 12))
    f = make_frame(w, h, draw(st.integers(0, 1000)), draw(st.integers(0, 3)))
    g = f.gbuffer
    rng = np.random.default_rng(draw(st.integers(0, 1000)))
    c = f.color.copy()
    for _ in range(draw(st.integers(0, 3))):
        c[draw(st.integers(0, h - 1)), draw(st.integers(0, w - 1)), draw(st.integers(0, 2))] = draw(
            st.sampled_from([np.nan, np.inf, -np.inf, -5.0, 1e30]))
    keep = draw(st.sets(st.sampled_from(OPTIONAL)))
    extra = {"albedo": g.albedo, "motion": g.motion, "object_id": g.object_id,
             "position": rng.uniform(-5, 5, (h, w, 3)).astype(np.float32),
             "emission": rng.uniform(0, 2, (h, w, 3)).astype(np.float32)}
    return Frame(c, GBuffer(normal=g.normal, depth=g.depth, **{k: extra[k] for k in keep}), index=f.index)


def _split(body: bytes) -> tuple[bytes, dict, int]:
    """(prefix, header, start of data) of an encoded body."""
    hlen = struct.unpack_from("<I", body, 8)[0]
    header = json.loads(body[12:12 + hlen])
    return body[:12], header, -(-(12 + hlen) // rawframe.ALIGN) * rawframe.ALIGN


def _rebuild(header: dict | bytes, data: bytes, fix_len: bool = True, hlen_delta: int = 0) -> bytes:
    """A body with `header` (a dict, or raw header bytes) and the data section `data`, padded as writers do."""
    text = header if isinstance(header, bytes) else json.dumps(header).encode()
    start = -(-(12 + len(text)) // rawframe.ALIGN) * rawframe.ALIGN
    prefix = rawframe.PREFIX.pack(rawframe.MAGIC, rawframe.VERSION, 0, len(text) + hlen_delta if fix_len else 0)
    return prefix + text + bytes(start - 12 - len(text)) + data


HUGE = st.sampled_from([2**62, 2**62 + 1, 2**63, -2**63, 10**4299 - 2, -10**4299])
"""Integers past the header's bound, up to Python's digit limit for printing (4300 digits)."""
JSON_VALUES = st.one_of(st.none(), st.booleans(), st.integers(-2**40, 2**40), st.sampled_from([0, 1, 3, 4, 5, 64]),
                        HUGE,
                        st.floats(allow_nan=False), st.text(max_size=8),
                        st.sampled_from(["half", "float32", "uint32", "color", "depth", "float64"]),
                        st.lists(st.integers(0, 4), max_size=3), st.dictionaries(st.text(max_size=4),
                                                                                 st.integers(), max_size=2))


@st.composite
def mutated(draw) -> tuple[bytes, str, bytes]:
    """(body, mutation, the unmutated body). Mutations: see the module docstring."""
    frame = draw(frames())
    dtype = draw(st.sampled_from(["half", "float32"]))
    body = rawframe.encode_frame(frame, dtype)
    prefix, header, start = _split(body)
    data = body[start:]
    kind = draw(st.sampled_from(["truncate", "extend", "magic", "version", "flags", "padding", "samples",
                                 "header_value", "plane_value", "drop_plane", "repeat_plane", "add_plane",
                                 "header_len", "header_bytes", "deep", "garbage"]))
    out = bytearray(body)
    if kind == "truncate":
        out = out[:draw(st.integers(0, len(body) - 1))]
    elif kind == "extend":
        out += draw(st.binary(min_size=1, max_size=80))
    elif kind == "magic":
        i = draw(st.integers(0, 3))
        out[i] = draw(st.integers(0, 255).filter(lambda b: b != rawframe.MAGIC[i]))
    elif kind == "version":
        struct.pack_into("<H", out, 4, draw(st.integers(0, 65535).filter(lambda v: v != rawframe.VERSION)))
    elif kind == "flags":
        struct.pack_into("<H", out, 6, draw(st.integers(1, 65535)))
    elif kind == "padding":
        hlen = struct.unpack_from("<I", body, 8)[0]
        pad = range(12 + hlen, start)
        if pad:
            for i in draw(st.lists(st.sampled_from(pad), min_size=1, max_size=8)):
                out[i] = draw(st.integers(0, 255))
    elif kind == "samples":
        for _ in range(draw(st.integers(1, 16))):
            out[draw(st.integers(start, len(body) - 1))] = draw(st.integers(0, 255))
    elif kind == "header_value":
        header[draw(st.sampled_from(["width", "height", "planes", "extra"]))] = draw(JSON_VALUES)
        out = _rebuild(header, data)
    elif kind == "plane_value":
        p = draw(st.sampled_from(header["planes"]))
        p[draw(st.sampled_from(["name", "dtype", "channels", "offset", "extra"]))] = draw(JSON_VALUES)
        out = _rebuild(header, data)
    elif kind == "drop_plane":
        del header["planes"][draw(st.integers(0, len(header["planes"]) - 1))]
        out = _rebuild(header, data)
    elif kind == "repeat_plane":
        header["planes"].append(dict(draw(st.sampled_from(header["planes"]))))
        out = _rebuild(header, data)
    elif kind == "add_plane":
        header["planes"].append({"name": draw(st.sampled_from(["color", "variance", "albedo", "x"])),
                                 "dtype": draw(st.sampled_from(list(rawframe.DTYPES))),
                                 "channels": draw(st.integers(0, 5)), "offset": draw(st.integers(-8, 4096))})
        out = _rebuild(header, data)
    elif kind == "header_len":
        out = _rebuild(header, data, hlen_delta=draw(st.integers(-40, 40).filter(bool)))
    elif kind == "header_bytes":
        text = bytearray(json.dumps(header).encode())
        for _ in range(draw(st.integers(1, 4))):
            text[draw(st.integers(0, len(text) - 1))] = draw(st.integers(0, 255))
        out = _rebuild(bytes(text), data)
    elif kind == "deep":  # a value nested past (or just within) what the JSON parser recurses into
        d = draw(st.sampled_from([50, 900, 5000]))
        key = draw(st.sampled_from(["width", "planes"]))
        value = ("[" * d + "]" * d) if draw(st.booleans()) else ('{"a":' * d + "1" + "}" * d)
        rest = {k: v for k, v in header.items() if k != key}
        text = json.dumps(rest)[:-1] + f', "{key}": {value}}}'
        out = _rebuild(text.encode(), data)
    else:  # garbage after a valid magic
        out = bytearray(rawframe.MAGIC + draw(st.binary(max_size=300)))
    return bytes(out), kind, body


ALWAYS_400 = ("truncate", "extend", "magic", "version", "flags", "deep", "garbage")
"""Mutations that always make an unparsable body (garbage: a prefix with a random header length)."""
UNCHANGED = ("padding",)
"""Mutations that must not change the decoded frame."""
STILL_VALID = ("samples",)
"""Mutations after which the body still decodes (other values, the same planes)."""


def _decode(body: bytes):
    return decode_raw(body, 0, max_size=(MAX, MAX))


@given(mutated())
@settings(max_examples=600, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
def test_the_decoder_answers_every_mutation_cleanly(case):
    body, kind, original = case
    want = _decode(original)
    try:
        got = _decode(body)
    except ApiError as exc:
        assert exc.status in (400, 422), (kind, exc.status, exc.detail)
        assert exc.detail.startswith("body: ") and len(exc.detail) > 12, (kind, exc.detail)
        assert kind not in UNCHANGED + STILL_VALID, (kind, exc.detail)
        if kind in ALWAYS_400:
            assert exc.status == 400 and exc.error == "invalid_raw_frame", (kind, exc.status, exc.detail)
        return
    assert kind not in ALWAYS_400, (kind, "decoded")
    assert 1 <= got.width <= MAX and 1 <= got.height <= MAX
    assert got.color.shape == (got.height, got.width, 3) and got.color.dtype == np.float32
    assert np.isfinite(got.color).all()  # non-finite samples are replaced, never passed on
    if kind in UNCHANGED + STILL_VALID:
        assert (got.width, got.height) == (want.width, want.height)
        for name in ("normal", "depth", *OPTIONAL):
            assert (getattr(got.gbuffer, name) is None) == (getattr(want.gbuffer, name) is None), name
    if kind in UNCHANGED:
        np.testing.assert_array_equal(got.color, want.color)
        np.testing.assert_array_equal(got.gbuffer.depth, want.gbuffer.depth)


def test_the_mutations_reach_every_outcome():
    """The generator is not degenerate: each mutation kind occurs, and header edits give 200s, 400s
    and 422s (so the decoder's checks past the JSON parse are exercised)."""
    seen: dict[str, set] = {}

    @given(mutated())
    @settings(max_examples=600, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
    def collect(case):
        body, kind, _ = case
        try:
            _decode(body)
            outcome = 200
        except ApiError as exc:
            outcome = exc.status
        seen.setdefault(kind, set()).add(outcome)

    collect()
    assert len(seen) == 16, sorted(seen)
    header_edits = set().union(*(seen[k] for k in ("header_value", "plane_value", "drop_plane", "repeat_plane",
                                                   "add_plane")))
    assert header_edits == {200, 400, 422}, seen


@pytest.fixture(scope="module")
def app_client():
    cfg = ServerConfig(warmup=False, max_width=MAX, max_height=MAX, max_sessions=4, max_body_bytes=256 * 1024)
    with TestClient(create_app(cfg, engine=FakeEngine())) as c:
        yield c


@given(mutated())
@settings(max_examples=250, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
def test_the_stateless_route_answers_what_the_decoder_says(app_client, case):
    """Every mutated body through /v1/denoise: never a 5xx; a 4xx is the JSON error shape with the
    decoder's status and kind; a body that decodes is denoised (200, a raw answer of its size)."""
    body, kind, _ = case
    try:
        f = _decode(body)
        want = (200, None)
    except ApiError as exc:
        want = (exc.status, exc.error)
    r = app_client.post("/v1/denoise", content=body, headers={**RAW, "Accept": rawframe.MEDIA_TYPE})
    assert r.status_code < 500, (kind, r.status_code, r.text)
    if want[0] == 200:
        assert r.status_code == 200, (kind, r.status_code, r.text)
        rgb, _ = rawframe.decode_image(r.content)
        assert rgb.shape == (f.height, f.width, 3)
    elif not body:  # (refused before the decoder)
        assert (r.status_code, r.json()["error"]) == (400, "empty_body"), r.text
        assert "raw frame" in r.json()["detail"], r.text
    else:
        assert (r.status_code, r.json()["error"]) == want, (kind, r.text)
        assert r.json()["detail"].startswith("body: ")


@given(st.lists(mutated(), min_size=1, max_size=4), frames(w=9, h=7), frames(w=9, h=7))
@settings(max_examples=30, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
def test_bad_bodies_leave_a_sessions_history_alone(app_client, bad, first, second):
    """A session fed frame 1, then mutated bodies that fail, then frame 2 answers frame 2 exactly as a
    session that never saw the bad bodies."""
    bodies = []
    for body, _, _ in bad:
        try:
            f = _decode(body)
        except ApiError:
            bodies.append(body)
            continue
        if (f.width, f.height) != (9, 7):
            bodies.append(body)  # decodes, but the session answers 422 resolution_mismatch
    answers = []
    for feed in ([], bodies):
        sid = app_client.post("/v1/sessions", json={"width": 9, "height": 7}).json()["id"]
        url = f"/v1/sessions/{sid}/frames"
        hdr = {**RAW, "Accept": rawframe.MEDIA_TYPE}
        assert app_client.post(url, content=rawframe.encode_frame(first), headers=hdr).status_code == 200
        for body in feed:
            r = app_client.post(url, content=body, headers=hdr)
            assert 400 <= r.status_code < 500, r.text
        r = app_client.post(url, content=rawframe.encode_frame(second), headers=hdr)
        assert r.status_code == 200, r.text
        answers.append(rawframe.decode_image(r.content)[0])
        app_client.delete(f"/v1/sessions/{sid}")
    np.testing.assert_array_equal(answers[0], answers[1])
