"""PNG previews (Accept: image/png / preview=png on the frame routes, POST /v1/preview) and the /ui page's files."""

from __future__ import annotations

import io
import zlib

import numpy as np
import pytest
from fastapi.testclient import TestClient

from denoiser.io import tonemap
from server.app import create_app
from server.config import ServerConfig
from server.preview import png_bytes, view_image, wants_png
from tests.test_server_support import FakeEngine, frame_bytes, make_frame

W, H = 24, 16
AUTH = {"Authorization": "Bearer t0k"}
EXR = {"Content-Type": "image/x-exr", **AUTH}


@pytest.fixture
def client():
    with TestClient(create_app(ServerConfig(warmup=False, api_token="t0k"), engine=FakeEngine())) as c:
        yield c


def decode_png(data: bytes) -> np.ndarray:
    from PIL import Image

    with Image.open(io.BytesIO(data)) as im:
        assert im.mode == "RGB"
        return np.asarray(im)


def test_png_writer_is_lossless():
    img = np.random.default_rng(1).integers(0, 256, (7, 5, 3), dtype=np.uint8)
    data = png_bytes(img)
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    np.testing.assert_array_equal(decode_png(data), img)
    assert zlib.crc32(data[12:29]) == int.from_bytes(data[29:33], "big")  # IHDR CRC


def test_views():
    rgb = np.array([[[0.0, 1.0, 3.0]]], np.float32)
    exp = (np.clip(tonemap(rgb, 2.0), 0, 1) * 255 + 0.5).astype(np.uint8)
    np.testing.assert_array_equal(view_image(rgb, 2.0, "srgb"), exp)
    np.testing.assert_array_equal(view_image(rgb, 1.0, "clip"), [[[0, 255, 255]]])
    with pytest.raises(ValueError, match="view"):
        view_image(rgb, 1.0, "aces")


@pytest.mark.parametrize("accept, preview, png", [
    ("image/png", None, True), ("image/png, image/x-exr", None, True), ("image/x-exr, image/png", None, False),
    ("image/x-exr;q=0.5, image/png", None, True), ("*/*", None, False), (None, None, False),
    ("image/png", "png", True), (None, "png", True)])
def test_wants_png(accept, preview, png):
    assert wants_png(accept, preview) is png


def test_session_frame_as_png_equals_the_exr_answer_tonemapped(client):
    sid_png = client.post("/v1/sessions", json={"width": W, "height": H}, headers=AUTH).json()["id"]
    sid_exr = client.post("/v1/sessions", json={"width": W, "height": H}, headers=AUTH).json()["id"]
    for i in range(3):
        body = frame_bytes(W, H, index=i)
        r = client.post(f"/v1/sessions/{sid_png}/frames?frame_index={i}&exposure=2", content=body,
                        headers={**EXR, "Accept": "image/png"})
        assert r.status_code == 200, r.text
        assert r.headers["content-type"] == "image/png" and r.headers["X-Frame-Index"] == str(i)
        assert float(r.headers["X-History-Mean"]) == i + 1
        e = client.post(f"/v1/sessions/{sid_exr}/frames?frame_index={i}&float=true", content=body, headers=EXR)
        assert e.headers["content-type"] == "image/x-exr"
        from tests.test_server_support import rgb_of

        np.testing.assert_array_equal(decode_png(r.content), view_image(rgb_of(e.content), 2.0, "srgb"))
    r = client.post(f"/v1/sessions/{sid_png}/frames?frame_index=3&preview=png&view=clip", content=frame_bytes(W, H),
                    headers=EXR)
    assert r.headers["content-type"] == "image/png"
    r = client.post(f"/v1/sessions/{sid_png}/frames?frame_index=4&preview=png&view=aces", content=frame_bytes(W, H),
                    headers=EXR)
    assert r.status_code == 422 and "view: 'aces' not one of srgb, clip" in r.json()["detail"]


def test_stateless_denoise_as_png(client):
    r = client.post("/v1/denoise?preview=png", content=frame_bytes(W, H), headers=EXR)
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    assert decode_png(r.content).shape == (H, W, 3)


def test_preview_route(client):
    fr = make_frame(W, H, seed=3)
    from tests.test_server_support import exr_bytes

    r = client.post("/v1/preview?exposure=0.5", content=exr_bytes(fr), headers=EXR)
    assert r.status_code == 200, r.text
    assert (r.headers["X-Width"], r.headers["X-Height"]) == (str(W), str(H))
    np.testing.assert_array_equal(decode_png(r.content), view_image(fr.color, 0.5, "srgb"))
    assert client.get("/v1/preview", headers=AUTH).json()["views"].keys() == {"srgb", "clip"}
    # errors as the API words them
    r = client.post("/v1/preview", content=b"not an exr at all", headers=EXR)
    assert r.status_code == 400 and r.json()["error"] == "invalid_exr"
    assert client.get("/v1/preview").status_code == 401
    r = client.post("/v1/preview", content=exr_bytes(fr), headers={**EXR, "Authorization": "Bearer nope"})
    assert r.status_code == 401 and "not accepted" in r.json()["detail"]
    r = client.post("/v1/preview?view=x", content=exr_bytes(fr), headers=EXR)
    assert r.status_code == 422


def test_preview_body_limit_is_the_frame_limit():
    big = frame_bytes(200, 150)
    with TestClient(create_app(ServerConfig(warmup=False, max_json_bytes=1000), engine=FakeEngine())) as c:
        r = c.post("/v1/preview", content=big, headers={"Content-Type": "image/x-exr"})
        assert r.status_code == 200, r.text  # not held to the JSON limit


def test_ui_files_are_served_without_a_token(client):
    r = client.get("/ui", follow_redirects=False)
    assert r.status_code in (307, 308) and r.headers["location"] == "/ui/"
    page = client.get("/ui/")
    assert page.status_code == 200 and "text/html" in page.headers["content-type"]
    for name in ("app.js", "style.css"):
        assert f'"{name}"' in page.text
        assert client.get(f"/ui/{name}").status_code == 200
    assert "https://" not in page.text + client.get("/ui/app.js").text  # no CDN
    schema = client.get("/openapi.json").json()
    assert "/v1/preview" in schema["paths"]
    frames = schema["paths"]["/v1/sessions/{session_id}/frames"]["post"]
    assert "image/png" in frames["responses"]["200"]["content"]
