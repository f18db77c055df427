"""The raw frame body (``application/x-svgf-frame``, `server.rawframe`) and the client's choice of answer:
round trips of requests and responses (half and float, with and without AOVs) through the app and the
worker process, malformed headers (4xx naming the fault, the session's history untouched), the EXR
compressions and gzip, and the OpenAPI schema."""

from __future__ import annotations

import gzip
import json
import struct
import subprocess
import sys
import threading
import zlib

import numpy as np
import pytest
from fastapi.testclient import TestClient
from test_server_support import FakeEngine, have_opencl_pipeline, make_frame, read_rgb, rgb_of

from denoiser.frame import Frame, GBuffer
from denoiser.io import COMPRESSIONS
from server import rawframe
from server.app import create_app
from server.codec import response_format
from server.config import ServerConfig
from tests.test_server_support import exr_bytes, serve_fake

W, H = 20, 12
RAW = {"Content-Type": rawframe.MEDIA_TYPE}
EXR = {"Content-Type": "image/x-exr"}
GBUF = ("normal", "depth", "albedo", "position", "motion", "object_id", "emission")


def full_frame(w=W, h=H, seed=0, index=0) -> Frame:
    """make_frame plus position and emission: every field the EXR path accepts."""
    f = make_frame(w, h, seed, index)
    rng = np.random.default_rng(seed + 7)
    g = f.gbuffer
    return Frame(f.color, GBuffer(normal=g.normal, depth=g.depth, albedo=g.albedo, motion=g.motion,
                                  object_id=g.object_id, position=rng.uniform(-5, 5, (h, w, 3)).astype(np.float32),
                                  emission=rng.uniform(0, 2, (h, w, 3)).astype(np.float32)), index=index)


def minimal_frame(w=W, h=H, seed=0, index=0) -> Frame:
    f = make_frame(w, h, seed, index)
    return Frame(f.color, GBuffer(normal=f.gbuffer.normal, depth=f.gbuffer.depth), index=index)


class Recorder(FakeEngine):
    """The numpy engine, keeping every Frame its denoisers were given."""

    def __init__(self):
        super().__init__()
        self.frames: list[Frame] = []

    def denoiser(self, width, height, settings, preset="realtime"):
        den = super().denoiser(width, height, settings, preset)
        real = den.denoise

        def denoise(frame):
            self.frames.append(frame)
            return real(frame)

        den.denoise = denoise
        return den


@pytest.fixture
def rec():
    return Recorder()


@pytest.fixture
def client(rec):
    with TestClient(create_app(ServerConfig(warmup=False, max_width=64, max_height=64), engine=rec)) as c:
        yield c


def _session(c, w=W, h=H) -> str:
    r = c.post("/v1/sessions", json={"width": w, "height": h})
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _err(r, status, kind, *words):
    assert r.status_code == status, r.text
    body = r.json()
    assert body["error"] == kind, body
    for w in words:
        assert w in body["detail"], (w, body["detail"])
    return body["detail"]


def _fields(f: Frame) -> dict[str, np.ndarray]:
    return {"color": f.color, **{k: getattr(f.gbuffer, k) for k in GBUF if getattr(f.gbuffer, k) is not None}}


# --- the format itself --------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", ["float32", "half"])
@pytest.mark.parametrize("make", [full_frame, minimal_frame])
def test_request_body_round_trips(dtype, make):
    f = make(seed=3)
    got = rawframe.decode_frame(rawframe.encode_frame(f, dtype), index=5)
    assert got.index == 5
    want, have = _fields(f), _fields(got)
    assert set(have) == set(want)
    for k, a in want.items():
        assert have[k].dtype == a.dtype and have[k].shape == a.shape, k
        expect = a if dtype == "float32" or k == "object_id" else a.astype(np.float16).astype(np.float32)
        np.testing.assert_array_equal(have[k], expect, err_msg=k)


def test_layout_is_as_documented():
    """Magic, version, flags, header length, data at a multiple of 64, planes at their offsets, little-endian."""
    f = minimal_frame(5, 3)
    body = rawframe.encode_frame(f, {"color": "half", "normal": "float32", "depth": "float32"})
    magic, version, flags, hlen = struct.unpack_from("<4sHHI", body)
    assert (magic, version, flags) == (b"SVGF", 1, 0)
    header = json.loads(body[12:12 + hlen])
    start = -(-(12 + hlen) // 64) * 64
    assert header["width"] == 5 and header["height"] == 3
    by_name = {p["name"]: p for p in header["planes"]}
    color = np.frombuffer(body, "<f2", 5 * 3 * 3, start + by_name["color"]["offset"]).reshape(3, 5, 3)
    np.testing.assert_array_equal(color, f.color.astype(np.float16))
    depth = np.frombuffer(body, "<f4", 15, start + by_name["depth"]["offset"]).reshape(3, 5)
    np.testing.assert_array_equal(depth, f.gbuffer.depth)
    assert all(p["offset"] % 64 == 0 for p in header["planes"])
    assert len(body) == start + max(p["offset"] + 15 * p["channels"] * (2 if p["dtype"] == "half" else 4)
                                    for p in header["planes"])


def test_half_depth_past_65504_is_a_miss_and_float_keeps_it():
    f = minimal_frame(4, 2)
    d = f.gbuffer.depth.copy()
    d[0, 0] = 1e6
    f = Frame(f.color, GBuffer(normal=f.gbuffer.normal, depth=d))
    assert np.isinf(rawframe.decode_frame(rawframe.encode_frame(f, "half")).gbuffer.depth[0, 0])
    assert rawframe.decode_frame(rawframe.encode_frame(f, "float32")).gbuffer.depth[0, 0] == 1e6


@pytest.mark.parametrize("half", [True, False])
def test_response_body_round_trips_with_and_without_aovs(half):
    rng = np.random.default_rng(1)
    rgb = rng.uniform(0, 3, (H, W, 3)).astype(np.float32)
    rgb[0, 0] = [1e6, np.nan, -1e6]
    aovs = {"variance": rng.uniform(0, 1, (H, W)).astype(np.float32), "history": np.full((H, W), 7, np.float32)}
    for extra in ({}, aovs):
        stats: dict = {}
        got, got_aovs = rawframe.decode_image(rawframe.encode_image(rgb, extra, half=half, stats=stats))
        assert set(got_aovs) == set(extra)
        if half:
            assert stats["clamped"] == 3
            np.testing.assert_array_equal(got[0, 0], [65504, 0, -65504])
            np.testing.assert_array_equal(got[1:], rgb[1:].astype(np.float16).astype(np.float32))
        else:
            assert stats["clamped"] == 0
            np.testing.assert_array_equal(got, rgb)
        for k, a in extra.items():
            np.testing.assert_array_equal(got_aovs[k], a.astype(np.float16).astype(np.float32) if half else a)


def test_the_client_module_imports_without_fastapi():
    code = ("import sys; import server.rawframe as r; "
            "assert 'fastapi' not in sys.modules and 'OpenEXR' not in sys.modules, sorted(sys.modules); print(r.MAGIC)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "SVGF" in out.stdout, out.stderr


# --- through the app ------------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", ["float32", "half"])
@pytest.mark.parametrize("make", [full_frame, minimal_frame])
def test_raw_request_reaches_the_denoiser_as_sent(client, rec, dtype, make):
    sid = _session(client)
    f = make(seed=2)
    r = client.post(f"/v1/sessions/{sid}/frames", content=rawframe.encode_frame(f, dtype), headers=RAW)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "image/x-exr"  # EXR stays the default answer
    got = rec.frames[-1]
    want = rawframe.decode_frame(rawframe.encode_frame(f, dtype))  # what the wire holds (half rounding)
    for k, a in _fields(want).items():
        np.testing.assert_array_equal(_fields(got)[k], a, err_msg=k)
    assert set(_fields(got)) == set(_fields(f))


def test_raw_and_exr_requests_give_the_same_answer(client):
    a, b = _session(client), _session(client)
    for t in range(3):
        f = full_frame(seed=1, index=t)
        ra = client.post(f"/v1/sessions/{a}/frames?float=true", content=exr_bytes(f), headers=EXR)
        rb = client.post(f"/v1/sessions/{b}/frames?float=true", content=rawframe.encode_frame(f), headers=RAW)
        assert ra.status_code == rb.status_code == 200
        np.testing.assert_array_equal(rgb_of(ra.content), rgb_of(rb.content))


@pytest.mark.parametrize("as_float", [False, True])
@pytest.mark.parametrize("aov", [None, "variance,history", "history"])
def test_raw_response_equals_the_exr_response(client, as_float, aov):
    a, b = _session(client), _session(client)
    q = {"float": str(as_float).lower(), **({"aov": aov} if aov else {})}
    for t in range(2):
        body = exr_bytes(full_frame(seed=4, index=t))
        re_ = client.post(f"/v1/sessions/{a}/frames", params=q, content=body, headers=EXR)
        rr = client.post(f"/v1/sessions/{b}/frames", params=q, content=body,
                         headers={**EXR, "Accept": rawframe.MEDIA_TYPE})
        assert re_.status_code == rr.status_code == 200, rr.text
        assert rr.headers["content-type"] == rawframe.MEDIA_TYPE
        assert rr.headers["x-history-mean"] == re_.headers["x-history-mean"]
        rgb, aovs = rawframe.decode_image(rr.content)
        np.testing.assert_array_equal(rgb, rgb_of(re_.content))
        ch = read_rgb(re_.content)
        assert set(aovs) == {k[:-2] for k in ch if k.endswith(".Y")}
        for k, v in aovs.items():
            np.testing.assert_array_equal(v, ch[f"{k}.Y"].astype(np.float32))
        want = "float32" if as_float else "half"
        assert all(p["dtype"] == want for p in _header(rr.content)["planes"])


def test_stateless_route_takes_and_answers_raw(client):
    f = full_frame(seed=5)
    r = client.post("/v1/denoise?aov=variance", content=rawframe.encode_frame(f, "half"),
                    headers={**RAW, "Accept": rawframe.MEDIA_TYPE})
    assert r.status_code == 200, r.text
    rgb, aovs = rawframe.decode_image(r.content)
    np.testing.assert_array_equal(rgb, f.color.astype(np.float16).astype(np.float32))  # one frame: no history
    assert set(aovs) == {"variance"}


def test_octet_stream_is_sniffed_by_its_magic(client, rec):
    sid = _session(client)
    f = minimal_frame(seed=6)
    for body in (rawframe.encode_frame(f), exr_bytes(f)):
        r = client.post(f"/v1/sessions/{sid}/frames", content=body,
                        headers={"Content-Type": "application/octet-stream"})
        assert r.status_code == 200, r.text
        np.testing.assert_array_equal(rec.frames[-1].gbuffer.depth, f.gbuffer.depth)


def test_declared_raw_with_an_exr_body_says_so(client):
    sid = _session(client)
    _err(client.post(f"/v1/sessions/{sid}/frames", content=exr_bytes(minimal_frame()), headers=RAW),
         400, "invalid_raw_frame", "magic", "53 56 47 46")


# --- malformed bodies ------------------------------------------------------------------------------------
def _header(body: bytes) -> dict:
    return json.loads(body[12:12 + struct.unpack_from("<I", body, 8)[0]])


def _rebuild(body: bytes, edit) -> bytes:
    """`body` with its JSON header changed by `edit(header)` (the data moved to the new aligned start)."""
    hlen = struct.unpack_from("<I", body, 8)[0]
    start = -(-(12 + hlen) // 64) * 64
    header = json.loads(body[12:12 + hlen])
    text = edit(header)
    new = (text if isinstance(text, bytes) else json.dumps(header).encode())
    nstart = -(-(12 + len(new)) // 64) * 64
    return body[:8] + struct.pack("<I", len(new)) + new + bytes(nstart - 12 - len(new)) + body[start:]


def _set(path, value):
    def edit(h):
        obj = h
        for k in path[:-1]:
            obj = obj[k]
        obj[path[-1]] = value
    return edit


GOOD = rawframe.encode_frame(full_frame(), "float32")
_ORDER = [p["name"] for p in json.loads(GOOD[12:12 + struct.unpack_from("<I", GOOD, 8)[0]])["planes"]]
_COLOR, _NORMAL, _DEPTH, _IDS = (_ORDER.index(k) for k in ("color", "normal", "depth", "object_id"))
BAD_BODIES = {
    "empty-ish": (GOOD[:7], 400, "invalid_raw_frame", ["7 bytes", "prefix"]),
    "wrong magic": (b"SVGX" + GOOD[4:], 400, "invalid_raw_frame", ["magic", "53 56 47 46"]),
    "version 2": (GOOD[:4] + struct.pack("<H", 2) + GOOD[6:], 400, "invalid_raw_frame", ["version 2", "version 1"]),
    "flags": (GOOD[:6] + struct.pack("<H", 1) + GOOD[8:], 400, "invalid_raw_frame", ["flags", "expected 0"]),
    "header past the end": (GOOD[:8] + struct.pack("<I", len(GOOD)) + GOOD[12:], 400, "invalid_raw_frame",
                            ["header_len", "truncated"]),
    "huge header_len": (GOOD[:8] + struct.pack("<I", 2**31) + GOOD[12:], 400, "invalid_raw_frame", ["header_len"]),
    "truncated data": (GOOD[:-10], 400, "invalid_raw_frame", ["truncated"]),
    "trailing bytes": (GOOD + b"\0" * 4, 400, "invalid_raw_frame", ["no bytes after the last plane"]),
    "not json": (_rebuild(GOOD, lambda h: b"{width: 3"), 400, "invalid_raw_frame", ["not UTF-8 JSON"]),
    "json list": (_rebuild(GOOD, lambda h: b"[1, 2]"), 400, "invalid_raw_frame", ["list", "object"]),
    "NaN width": (_rebuild(GOOD, lambda h: json.dumps({**h, "width": float("nan")}).encode()), 400,
                  "invalid_raw_frame", ["NaN"]),
    "Infinity height": (_rebuild(GOOD, lambda h: json.dumps({**h, "height": float("inf")}).encode()), 400,
                        "invalid_raw_frame", ["Infinity"]),
    "float width": (_rebuild(GOOD, _set(["width"], 20.0)), 400, "invalid_raw_frame", ["width", "integer"]),
    "string height": (_rebuild(GOOD, _set(["height"], "12")), 400, "invalid_raw_frame", ["height", "integer"]),
    "zero width": (_rebuild(GOOD, _set(["width"], 0)), 400, "invalid_raw_frame", [">= 1"]),
    "unknown key": (_rebuild(GOOD, _set(["colour_space"], "srgb")), 400, "invalid_raw_frame", ["colour_space"]),
    "no planes": (_rebuild(GOOD, _set(["planes"], [])), 400, "invalid_raw_frame", ["planes", "non-empty"]),
    "unknown dtype": (_rebuild(GOOD, _set(["planes", _COLOR, "dtype"], "float64")), 400, "invalid_raw_frame",
                      ["float64", "half, float32, uint32"]),
    "misaligned": (_rebuild(GOOD, _set(["planes", _COLOR, "offset"], 2)), 400, "invalid_raw_frame",
                   ["offset", "multiple of 4"]),
    "negative offset": (_rebuild(GOOD, _set(["planes", _COLOR, "offset"], -64)), 400, "invalid_raw_frame",
                        ["offset"]),
    "overlap": (_rebuild(GOOD, _set(["planes", _NORMAL, "offset"], 64)), 400, "invalid_raw_frame", ["overlap"]),
    "lengths do not add up": (_rebuild(GOOD, _set(["width"], 19)), 400, "invalid_raw_frame", ["end at byte"]),
    "too wide": (_rebuild(GOOD, _set(["width"], 10**12)), 422, "frame_too_large", ["max_width=64"]),
    "unknown plane": (_rebuild(GOOD, _set(["planes", _COLOR, "name"], "beauty")), 422, "invalid_frame",
                      ["beauty", "color, normal, depth"]),
    "wrong channels": (_rebuild(GOOD, _set(["planes", _DEPTH, "channels"], 3)), 400, "invalid_raw_frame", ["depth"]),
    "duplicate": (_rebuild(GOOD, _set(["planes", _NORMAL, "name"], "color")), 422, "invalid_frame", ["color", "once"]),
    "float ids": (_rebuild(GOOD, _set(["planes", _IDS, "dtype"], "float32")), 422, "invalid_frame",
                  ["object_id", "uint32"]),
}


def test_bad_bodies_cover_what_they_claim():
    """Each crafted body differs from GOOD in the one way its name says (GOOD itself is accepted)."""
    assert sorted(_ORDER) == sorted(["color", *GBUF])
    assert rawframe.decode_frame(GOOD).width == W
    for name, (body, *_) in BAD_BODIES.items():
        assert body != GOOD, name


@pytest.mark.parametrize("name", sorted(BAD_BODIES))
def test_bad_raw_bodies_get_4xx_and_leave_history_alone(client, rec, name):
    body, status, kind, words = BAD_BODIES[name]
    sid = _session(client)
    f0, f1 = full_frame(index=0), full_frame(index=1, seed=9)
    assert client.post(f"/v1/sessions/{sid}/frames?frame_index=0", content=rawframe.encode_frame(f0),
                       headers=RAW).status_code == 200
    seen = len(rec.frames)
    _err(client.post(f"/v1/sessions/{sid}/frames?frame_index=1", content=body, headers=RAW), status, kind, *words)
    assert len(rec.frames) == seen  # never reached the denoiser
    info = client.get(f"/v1/sessions/{sid}").json()
    assert info["frames"] == 1 and info["last_index"] == 0 and info["resets"] == 0
    r = client.post(f"/v1/sessions/{sid}/frames?frame_index=1", content=rawframe.encode_frame(f1), headers=RAW)
    assert r.status_code == 200 and r.headers["x-history-mean"] == "2.000"


def test_wrong_channel_count_is_named(client):
    # planes start at multiples of 64: a 1-channel albedo leaves a gap (allowed), the lengths still add up
    body = _rebuild(GOOD, _set(["planes", _ORDER.index("albedo"), "channels"], 1))
    _err(client.post("/v1/denoise", content=body, headers=RAW), 422, "invalid_frame", "albedo", "expected 3")


def test_missing_plane_resolution_and_budget(client):
    no_depth = rawframe.encode_planes(W, H, {"color": np.zeros((H, W, 3), np.float32),
                                             "normal": np.zeros((H, W, 3), np.float32)})
    _err(client.post("/v1/denoise", content=no_depth, headers=RAW), 422, "invalid_frame", "missing", "depth")
    sid = _session(client)
    _err(client.post(f"/v1/sessions/{sid}/frames", content=rawframe.encode_frame(full_frame(16, 8)), headers=RAW),
         422, "resolution_mismatch", "16x8", f"{W}x{H}")
    with TestClient(create_app(ServerConfig(warmup=False, max_decoded_bytes=W * H * 4 * 8), engine=FakeEngine())) as c:
        _err(c.post("/v1/denoise", content=GOOD, headers=RAW), 422, "frame_too_large", "max_decoded_bytes")
        r = c.post("/v1/denoise", content=rawframe.encode_frame(minimal_frame()), headers=RAW)  # 7 channels fit
        assert r.status_code == 200, r.text


def test_header_is_checked_before_the_data_is_read():
    """A header that claims a huge frame is refused from the header alone, whatever follows."""
    body = _rebuild(GOOD, _set(["width"], 4096))
    body = body[:struct.unpack_from("<I", body, 8)[0] + 100]  # the header and a few bytes of data
    with pytest.raises(rawframe.RawFormatError) as e:
        rawframe.decode_planes(body, max_size=(4096, 4096), max_decoded_bytes=10**6)
    assert e.value.status == 422 and "max_decoded_bytes" in str(e.value)


# --- the answer the client chose --------------------------------------------------------------------------
@pytest.mark.parametrize("accept,want", [
    (None, "exr"), ("*/*", "exr"), ("image/x-exr", "exr"), (rawframe.MEDIA_TYPE, "raw"),
    (f"image/x-exr, {rawframe.MEDIA_TYPE}", "exr"), (f"{rawframe.MEDIA_TYPE}, image/x-exr", "raw"),
    (f"image/x-exr;q=0.5, {rawframe.MEDIA_TYPE};q=0.9", "raw"), (f"{rawframe.MEDIA_TYPE};q=0, image/png", "png"),
    ("image/png, image/x-exr", "png"), ("text/html", "exr"),
])
def test_accept_picks_the_answer(accept, want):
    assert response_format(accept) == want


@pytest.mark.parametrize("comp", sorted(COMPRESSIONS))
def test_each_exr_compression_round_trips(client, comp):
    ref = client.post("/v1/denoise?float=true&compression=none", content=exr_bytes(full_frame()), headers=EXR)
    r = client.post(f"/v1/denoise?float=true&compression={comp}", content=exr_bytes(full_frame()), headers=EXR)
    assert r.status_code == 200 and r.headers["content-type"] == "image/x-exr"
    lossy = comp.startswith("dwa")
    if lossy:
        np.testing.assert_allclose(rgb_of(r.content), rgb_of(ref.content), rtol=0.05, atol=0.05)
    else:
        np.testing.assert_array_equal(rgb_of(r.content), rgb_of(ref.content))


def _raw_bytes(client, url, **kw):
    """(status, headers, the body bytes as sent on the wire: not inflated)."""
    with client.stream("POST", url, **kw) as r:
        return r.status_code, r.headers, b"".join(r.iter_raw())


@pytest.mark.parametrize("accept", [rawframe.MEDIA_TYPE, "image/x-exr"])
def test_gzip_answers_round_trip(client, accept):
    body = exr_bytes(full_frame())
    q = {"float": "true", "compression": "none"}
    hdr = {**EXR, "Accept": accept}
    plain = client.post("/v1/denoise", params=q, content=body, headers=hdr)
    for params, extra in (({**q, "encoding": "gzip"}, {}), (q, {"Accept-Encoding": "gzip, identity;q=0"})):
        status, headers, wire = _raw_bytes(client, "/v1/denoise", content=body, params=params,
                                           headers={**hdr, **extra})
        assert status == 200 and headers["content-encoding"] == "gzip" and "Accept-Encoding" in headers["vary"]
        assert gzip.decompress(wire) == plain.content and len(wire) != len(plain.content)
    # an offer of gzip alone (httpx sends one by default) keeps the answer uncompressed
    status, headers, wire = _raw_bytes(client, "/v1/denoise", content=body, params=q,
                                       headers={**hdr, "Accept-Encoding": "gzip, deflate"})
    assert "content-encoding" not in headers and wire == plain.content


def test_encoding_choices_that_cannot_be_met(client):
    body = exr_bytes(full_frame())
    _err(client.post("/v1/denoise?encoding=br", content=body, headers=EXR), 422, "validation_error",
         "encoding", "identity, gzip")
    _err(client.post("/v1/denoise", content=body, headers={**EXR, "Accept-Encoding": "br, identity;q=0"}),
         406, "not_acceptable", "identity")


def test_gzip_request_bodies(client, rec):
    f = full_frame(seed=8)
    sid = _session(client)
    r = client.post(f"/v1/sessions/{sid}/frames", content=gzip.compress(rawframe.encode_frame(f)),
                    headers={**RAW, "Content-Encoding": "gzip"})
    assert r.status_code == 200, r.text
    np.testing.assert_array_equal(rec.frames[-1].gbuffer.position, f.gbuffer.position)
    body = rawframe.encode_frame(full_frame(seed=9))  # two gzip members (concatenated gzip files): one body
    half = len(body) // 2
    r = client.post(f"/v1/sessions/{sid}/frames?frame_index=1",
                    content=gzip.compress(body[:half]) + gzip.compress(body[half:]),
                    headers={**RAW, "Content-Encoding": "gzip"})
    assert r.status_code == 200, r.text
    np.testing.assert_array_equal(rec.frames[-1].color, full_frame(seed=9).color)
    _err(client.post("/v1/denoise", content=b"not gzip at all", headers={**RAW, "Content-Encoding": "gzip"}),
         400, "invalid_encoding", "gzip")
    _err(client.post("/v1/denoise", content=gzip.compress(GOOD)[:-30], headers={**RAW, "Content-Encoding": "gzip"}),
         400, "invalid_encoding", "truncated")
    _err(client.post("/v1/denoise", content=GOOD, headers={**RAW, "Content-Encoding": "br"}),
         415, "unsupported_media_type", "Content-Encoding", "gzip")
    with TestClient(create_app(ServerConfig(warmup=False, max_body_bytes=100_000), engine=FakeEngine())) as c:
        bomb = zlib.compress(bytes(50_000_000), 9)  # 50 MB of zeros in ~50 kB
        assert len(bomb) < 100_000
        _err(c.post("/v1/denoise", content=bomb, headers={**RAW, "Content-Encoding": "gzip"}),
             413, "body_too_large", "inflates", "max_body_bytes=100000")


def test_png_preview_still_wins_with_preview_png(client):
    r = client.post("/v1/denoise?preview=png", content=rawframe.encode_frame(full_frame()),
                    headers={**RAW, "Accept": rawframe.MEDIA_TYPE})
    assert r.status_code == 200 and r.headers["content-type"] == "image/png" and r.content[:4] == b"\x89PNG"


def test_openapi_lists_the_raw_type(client):
    spec = client.get("/openapi.json").json()
    for path in ("/v1/sessions/{session_id}/frames", "/v1/denoise"):
        op = spec["paths"][path]["post"]
        assert rawframe.MEDIA_TYPE in op["requestBody"]["content"], path
        assert {rawframe.MEDIA_TYPE, "image/x-exr", "image/png"} <= set(op["responses"]["200"]["content"])
        names = {p["name"] for p in op["parameters"]}
        assert {"encoding", "compression", "float", "aov"} <= names
    assert rawframe.MEDIA_TYPE not in spec["paths"]["/v1/preview"]["post"]["requestBody"]["content"]


# --- over a real socket and through the worker process ---------------------------------------------------
def test_raw_over_http_with_gzip_both_ways():
    import httpx

    f = full_frame(seed=11)
    with serve_fake() as (url, _proc, _log), httpx.Client(base_url=url, timeout=30) as c:
        sid = c.post("/v1/sessions", json={"width": W, "height": H}).json()["id"]
        r = c.post(f"/v1/sessions/{sid}/frames", params={"float": "true", "encoding": "gzip"},
                   content=gzip.compress(rawframe.encode_frame(f, "half")),
                   headers={**RAW, "Content-Encoding": "gzip", "Accept": rawframe.MEDIA_TYPE})
        assert r.status_code == 200, r.text
        assert r.headers["content-encoding"] == "gzip"
        rgb, _ = rawframe.decode_image(r.content)  # httpx inflated it
        np.testing.assert_array_equal(rgb, f.color.astype(np.float16).astype(np.float32))


@pytest.mark.skipif(have_opencl_pipeline() is not None, reason=str(have_opencl_pipeline()))
@pytest.mark.parametrize("where", ["worker process", "in process"])
def test_raw_through_the_opencl_engine_equals_the_library(cl_device, where):
    """Read-only planes straight from the body (in process) or copied to shared memory (worker)."""
    from denoiser import Denoiser, DenoiserSettings
    from server.engine import Engine
    from server.worker import WorkerEngine

    eng = WorkerEngine(None, threads=2, deadline_s=60.0) if where == "worker process" else Engine(cl_device)
    try:
        with TestClient(create_app(ServerConfig(warmup=False), engine=eng)) as c:
            sid = _session(c)
            local = Denoiser(W, H, DenoiserSettings(), device=cl_device)
            for t in range(3):
                f = full_frame(seed=12, index=t)
                sent = rawframe.decode_frame(rawframe.encode_frame(f, "half"), index=t)
                r = c.post(f"/v1/sessions/{sid}/frames?float=true&aov=history",
                           content=rawframe.encode_frame(f, "half"), headers={**RAW, "Accept": rawframe.MEDIA_TYPE})
                assert r.status_code == 200, r.text
                rgb, aovs = rawframe.decode_image(r.content)
                np.testing.assert_array_equal(rgb, local.denoise(sent))
                np.testing.assert_array_equal(aovs["history"], local.history_length())
    finally:
        if hasattr(eng, "close"):
            eng.close()


@pytest.mark.skipif(have_opencl_pipeline() is not None, reason=str(have_opencl_pipeline()))
@pytest.mark.parametrize("where", ["in process", "worker process"])
def test_half_answers_are_converted_on_the_device_and_equal_the_float_ones_rounded(cl_device, monkeypatch, where):
    """A half answer (raw or EXR) asks the denoiser for half (the OpenCL one converts on its device, in this
    process or in the worker, which writes it into the shared block); the body is the library's float
    result rounded to half, bit for bit; float answers ask for float."""
    from denoiser import Denoiser, DenoiserSettings
    from denoiser.io import read_exr
    from denoiser.pipeline import Denoiser as PipelineDenoiser
    from server.engine import Engine
    from server.worker import RemoteDenoiser, WorkerEngine

    asked = []
    cls = RemoteDenoiser if where == "worker process" else PipelineDenoiser
    plain, local_denoise = cls.denoise, PipelineDenoiser.denoise

    def spy(self, frame, half=False):
        asked.append(half)
        return plain(self, frame, half)

    eng = WorkerEngine(None, threads=2, deadline_s=60.0) if where == "worker process" else Engine(cl_device)
    try:
        with TestClient(create_app(ServerConfig(warmup=False), engine=eng)) as c:
            sid = _session(c)
            local = Denoiser(W, H, DenoiserSettings(), device=cl_device)
            monkeypatch.setattr(cls, "denoise", spy)
            for t, accept in enumerate((rawframe.MEDIA_TYPE, "image/x-exr", rawframe.MEDIA_TYPE)):
                f = full_frame(seed=5, index=t)
                sent = rawframe.decode_frame(rawframe.encode_frame(f, "half"), index=t)
                r = c.post(f"/v1/sessions/{sid}/frames", content=rawframe.encode_frame(f, "half"),
                           headers={**RAW, "Accept": accept})
                assert r.status_code == 200, r.text
                if accept == "image/x-exr":
                    ch = read_exr(r.content)
                    got = np.stack([ch[k] for k in "RGB"], -1)
                else:
                    got = rawframe.decode_planes(r.content).planes["color"]  # as stored
                want = local_denoise(local, sent).astype(np.float16)
                assert got.dtype == np.float16
                np.testing.assert_array_equal(got.view(np.uint16), want.view(np.uint16))
            body = rawframe.encode_frame(full_frame(seed=5, index=3), "half")
            r = c.post(f"/v1/sessions/{sid}/frames?float=true", content=body,
                       headers={**RAW, "Accept": rawframe.MEDIA_TYPE})
            assert r.status_code == 200, r.text
        assert asked == [True, True, True, False]
    finally:
        if hasattr(eng, "close"):
            eng.close()


def test_decoding_runs_in_the_pool_and_overlaps(monkeypatch, client):
    """Two sessions' bodies decode at the same time, off the event loop: /healthz answers meanwhile. No
    clock: both decodes must be inside the decoder at once (a barrier), and /healthz must answer while
    both are still held there; decoding on the loop, or one decode at a time, breaks the barrier."""
    import server.routes as routes

    real = routes.decode_raw
    inside = threading.Barrier(3, timeout=30)  # the two decodes and this thread
    release = threading.Event()

    def slow(*a, **kw):
        inside.wait()
        release.wait(30)
        return real(*a, **kw)

    monkeypatch.setattr(routes, "decode_raw", slow)
    sids = [_session(client), _session(client)]
    res = {}

    def post(sid):
        res[sid] = client.post(f"/v1/sessions/{sid}/frames", content=rawframe.encode_frame(minimal_frame()),
                               headers=RAW)

    threads = [threading.Thread(target=post, args=(sid,)) for sid in sids]
    for t in threads:
        t.start()
    inside.wait()  # both bodies are being decoded now
    try:
        assert client.get("/healthz").status_code == 200  # while both decodes are held
    finally:
        release.set()
    for t in threads:
        t.join()
    assert all(r.status_code == 200 for r in res.values())
