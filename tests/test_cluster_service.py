"""`svgf serve --cluster`: every session a named, restartable Ray actor (`server.cluster`), on a real local
Ray cluster of two raylets (the fixture of test_cluster_ray: 127.0.0.1, dashboard and usage stats off,
token authentication).

What is checked: a session's frames over HTTP are the library's; a session actor killed in the middle
of a frame gives 503 + Retry-After without losing the session, then the resent frame replays the
buffered history and is again exactly the library's (``X-History-Replayed``), or says the history was
reset when the buffer could not hold it all; a second front end serves the sessions of the first (the
token binding and the frame order live in the actor); DELETE and the idle TTL end the actor for every
front end; a session whose node dies moves to another node with its history; /v1/denoise runs as a
Ray task.

Skipped when Ray is not installed (``pip install 'svgf-denoiser[cluster]'``)."""

from __future__ import annotations

import importlib.util
import time

import numpy as np
import pytest
from test_cluster_ray import ray_cluster  # noqa: F401 (the module's cluster fixture)

from denoiser import Denoiser, DenoiserSettings
from denoiser.io import read_frame
from tests.test_server_support import frame_bytes, read_rgb, rgb_of

pytestmark = pytest.mark.skipif(importlib.util.find_spec("ray") is None,
                                reason="ray is not installed (pip install 'svgf-denoiser[cluster]')")

W, H = 40, 24
TOKENS = ("token-a", "token-b")


def _auth(k: int, exr: bool = False) -> dict:
    return {"Authorization": f"Bearer {TOKENS[k]}", **({"Content-Type": "image/x-exr"} if exr else {})}


def _client(**kw):
    from fastapi.testclient import TestClient

    from server.app import create_app
    from server.cluster import RayEngine
    from server.config import ServerConfig

    cfg = ServerConfig(warmup=False, api_token=",".join(TOKENS), reorder_wait_s=kw.pop("reorder", 0.5),
                       session_ttl_s=kw.pop("ttl", 300.0))
    engine = RayEngine("auto", cpus_per_session=kw.pop("cpus", 0.5), replay_frames=kw.pop("replay", 8),
                       ttl_s=cfg.session_ttl_s, reorder_wait_s=cfg.reorder_wait_s, deadline_s=kw.pop("deadline", 60.0),
                       warmup=False)
    return TestClient(create_app(cfg, engine=engine))


def _actor(sid: str):
    import ray

    from server.cluster import NAMESPACE, actor_name

    return ray.get_actor(actor_name(sid), namespace=NAMESPACE)


def _library(frames: list[bytes], cl_device, variances: list | None = None) -> list[np.ndarray]:
    den = Denoiser(W, H, DenoiserSettings(), device=cl_device)
    out = []
    for t, b in enumerate(frames):
        out.append(den.denoise(read_frame(b, index=t)))
        if variances is not None:
            variances.append(den.variance())
    return out


def _create(c) -> str:
    r = c.post("/v1/sessions", json={"width": W, "height": H}, headers=_auth(0))
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _post(c, sid, t, body, k=0):
    return c.post(f"/v1/sessions/{sid}/frames?frame_index={t}&float=true", content=body, headers=_auth(k, exr=True))


def _until_served(c, sid, t, body, timeout=60.0):
    """Resend frame `t` while the session answers 503 (its actor restarting), as a client would."""
    t_end = time.monotonic() + timeout
    while True:
        r = _post(c, sid, t, body)
        if r.status_code != 503:
            return r
        assert r.json()["error"] == "session_restarting", r.text
        assert "X-History-Reset" not in r.headers and int(r.headers["Retry-After"]) >= 1
        assert time.monotonic() < t_end, "the session's actor did not come back"
        time.sleep(0.2)


@pytest.fixture(scope="module")
def frames():
    return [frame_bytes(W, H, seed=5, index=t) for t in range(7)]


def test_a_session_actor_killed_mid_frame_recovers_its_exact_history(ray_cluster, frames, cl_device):  # noqa: F811
    want = _library(frames, cl_device)
    with _client() as c:
        sid = _create(c)
        actor = _actor(sid)
        import ray

        pid = ray.get(actor.info.remote())["pid"]
        for t in range(4):
            r = _post(c, sid, t, frames[t])
            assert r.status_code == 200, r.text
            np.testing.assert_array_equal(rgb_of(r.content), want[t])
        ray.get(actor.inject_crash.remote())
        r = _post(c, sid, 4, frames[4])  # the actor's process dies in the middle of this frame
        assert r.status_code == 503, r.text
        assert r.json()["error"] == "session_restarting" and int(r.headers["Retry-After"]) >= 1
        assert "X-History-Reset" not in r.headers  # the session is kept
        r = _until_served(c, sid, 4, frames[4])
        assert r.status_code == 200, r.text
        assert r.headers["X-History-Replayed"] == "4" and "X-History-Reset" not in r.headers
        np.testing.assert_array_equal(rgb_of(r.content), want[4])  # the lost history, rebuilt exactly
        assert ray.get(actor.info.remote())["pid"] != pid  # (a new process did it)
        r = _post(c, sid, 5, frames[5])
        assert r.status_code == 200 and "X-History-Replayed" not in r.headers
        np.testing.assert_array_equal(rgb_of(r.content), want[5])
        assert c.get(f"/v1/sessions/{sid}", headers=_auth(0)).json()["frames"] >= 6
        assert c.delete(f"/v1/sessions/{sid}", headers=_auth(0)).status_code == 204


def test_a_history_longer_than_the_buffer_is_replayed_in_part_and_said_reset(ray_cluster, frames):  # noqa: F811
    import ray

    with _client(replay=2) as c:
        sid = _create(c)
        for t in range(4):
            assert _post(c, sid, t, frames[t]).status_code == 200
        ray.get(_actor(sid).inject_crash.remote())
        assert _post(c, sid, 4, frames[4]).status_code == 503
        r = _until_served(c, sid, 4, frames[4])
        assert r.status_code == 200, r.text
        assert r.headers["X-History-Replayed"] == "2" and r.headers["X-History-Reset"] == "true"
        assert float(r.headers["X-History-Mean"]) <= 3.0 + 1e-6  # 2 replayed frames + this one, not 5
        c.delete(f"/v1/sessions/{sid}", headers=_auth(0))


def test_a_second_front_end_serves_the_same_sessions(ray_cluster, frames, cl_device):  # noqa: F811
    var: list = []
    want = _library(frames, cl_device, var)
    with _client() as a, _client() as b:
        sid = _create(a)
        for t in range(2):
            assert _post(a, sid, t, frames[t]).status_code == 200
        assert _post(b, sid, 2, frames[2], k=1).status_code == 404  # another token: no such session
        r = b.post(f"/v1/sessions/{sid}/frames?frame_index=2&float=true&aov=variance", content=frames[2],
                   headers=_auth(0, exr=True))  # B never saw the session: it finds the actor
        assert r.status_code == 200, r.text
        np.testing.assert_array_equal(rgb_of(r.content), want[2])  # the history A built
        np.testing.assert_array_equal(read_rgb(r.content)["variance.Y"], var[2])  # read with its frame
        r = _post(a, sid, 3, frames[3])
        np.testing.assert_array_equal(rgb_of(r.content), want[3])
        r = _post(b, sid, 3, frames[3])  # the order lives in the actor: B's view was one frame behind
        assert r.status_code == 409 and r.json()["error"] == "frame_out_of_order", r.text
        info = a.get(f"/v1/sessions/{sid}", headers=_auth(0)).json()
        assert info["frames"] == 4 and info["last_index"] == 3
        # a cut through B, the new shot's next frame through A: A's old view of the order does not refuse it
        r = b.post(f"/v1/sessions/{sid}/frames?frame_index=0&reset=true&float=true", content=frames[0],
                   headers=_auth(0, exr=True))
        assert r.status_code == 200, r.text
        r = _post(a, sid, 1, frames[1])
        assert r.status_code == 200, r.text
        np.testing.assert_array_equal(rgb_of(r.content), want[1])  # the new history: frames 0 and 1 again
        assert b.delete(f"/v1/sessions/{sid}", headers=_auth(0)).status_code == 204
        t_end = time.monotonic() + 20
        while True:  # the actor ends for A as well
            r = a.get(f"/v1/sessions/{sid}", headers=_auth(0))
            if r.status_code == 404:
                break
            assert r.status_code == 200 and time.monotonic() < t_end, r.text
            time.sleep(0.2)
        assert _post(a, sid, 2, frames[2]).status_code == 404


def test_front_ends_taking_turns_do_not_wait_for_each_other(ray_cluster, frames):  # noqa: F811
    """A load balancer alternating front ends: each front end sees every other index only; no frame waits
    out the reorder wait (10 s here), because the actor, which sees them all, does the ordering."""
    import ray

    with _client(reorder=10.0) as a, _client(reorder=10.0) as b:
        sid = _create(a)
        t0 = time.monotonic()
        for t in range(6):
            r = _post((a, b)[t % 2], sid, t, frames[t])
            assert r.status_code == 200, r.text
        assert time.monotonic() - t0 < 10.0
        # B's frames are in the actor's history, not in A's buffer: after a crash A replays its own, says reset
        ray.get(_actor(sid).inject_crash.remote())
        r = _post(a, sid, 6, frames[6])
        assert r.status_code == 503, r.text
        r = _until_served(a, sid, 6, frames[6])
        assert r.status_code == 200, r.text
        assert r.headers["X-History-Reset"] == "true" and r.headers["X-History-Replayed"] == "3"  # A's 0, 2, 4
        a.delete(f"/v1/sessions/{sid}", headers=_auth(0))


def test_an_idle_session_actor_ends_itself_after_the_ttl(ray_cluster, frames):  # noqa: F811
    with _client(ttl=1.0) as c:
        sid = _create(c)
        assert _post(c, sid, 0, frames[0]).status_code == 200
        t_end = time.monotonic() + 20
        while True:
            try:
                _actor(sid)
            except ValueError:
                break
            assert time.monotonic() < t_end, "the idle actor is still alive"
            time.sleep(0.25)
        with _client() as other:  # a front end that never saw it: 404, as for an unknown id
            assert other.get(f"/v1/sessions/{sid}", headers=_auth(0)).status_code == 404


def test_a_session_no_node_has_room_for_is_a_503_not_a_hang(ray_cluster):  # noqa: F811
    with _client(cpus=64, deadline=1.0) as c:  # the two raylets have one CPU each
        t0 = time.monotonic()
        r = c.post("/v1/sessions", json={"width": W, "height": H}, headers=_auth(0))
        assert r.status_code == 503 and r.json()["error"] == "cluster_full", r.text
        assert "SVGF_CLUSTER_CPUS" in r.json()["detail"] and int(r.headers["Retry-After"]) >= 1
        assert time.monotonic() - t0 < 30
        assert len(c.app.state.store) == 0  # nothing left behind


def test_stateless_denoise_runs_as_a_task(ray_cluster, frames, cl_device):  # noqa: F811
    want = Denoiser(W, H, DenoiserSettings(temporal=False, spatial=True), device=cl_device).denoise(
        read_frame(frames[0]))
    with _client() as c:
        r = c.post("/v1/denoise?float=true", content=frames[0], headers=_auth(0, exr=True))
        assert r.status_code == 200, r.text
        np.testing.assert_array_equal(rgb_of(r.content), want)


def test_svgf_serve_on_the_cluster_outlives_its_front_end(ray_cluster, frames, cl_device):  # noqa: F811
    """The real command on loopback, twice: the second process serves the session the first one made."""
    import httpx

    from tests.test_server_support import serve

    want = _library(frames, cl_device)
    env = {"SVGF_API_TOKEN": TOKENS[0], "SVGF_CLUSTER_CPUS": "0.5", "SVGF_WARMUP": "0"}
    args = ("--cluster", ray_cluster.address, "--no-access-log", "--log-level", "warning")
    with serve(*args, env=env) as url:
        r = httpx.post(url + "/v1/sessions", json={"width": W, "height": H}, headers=_auth(0), timeout=60)
        sid = r.json()["id"]
        for t in range(2):
            r = httpx.post(f"{url}/v1/sessions/{sid}/frames?frame_index={t}&float=true", content=frames[t],
                           headers=_auth(0, exr=True), timeout=60)
            assert r.status_code == 200, r.text
    with serve(*args, env=env) as url:  # a new front end process: nothing of the session is in it
        r = httpx.post(f"{url}/v1/sessions/{sid}/frames?frame_index=2&float=true", content=frames[2],
                       headers=_auth(0, exr=True), timeout=60)
        assert r.status_code == 200, r.text
        np.testing.assert_array_equal(rgb_of(r.content), want[2])
        assert httpx.delete(f"{url}/v1/sessions/{sid}", headers=_auth(0), timeout=60).status_code == 204


def test_a_node_that_dies_takes_the_session_to_another_node_with_its_history(ray_cluster, frames,  # noqa: F811
                                                                             cl_device):
    """The issue's case: the session's node goes away. Two extra raylets offer a resource that only the
    session's actor asks for, so it lands on one of them; that raylet is killed; Ray restarts the actor on
    the other one and the front end replays its buffered frames: the same output as without the loss."""
    import ray

    want = _library(frames, cl_device)
    spare = {"num_cpus": 1, "node_ip_address": "127.0.0.1", "object_store_memory": 75 * 2**20,
             "resources": {"svgf_spare": 1}}
    added = [ray_cluster.add_node(**spare) for _ in range(2)]
    ray_cluster.wait_for_nodes()
    try:
        with _client() as c:
            c.app.state.engine._actor_opts["resources"] = {"svgf_spare": 0.5}  # (test only: pin to the spares)
            sid = _create(c)
            for t in range(4):
                assert _post(c, sid, t, frames[t]).status_code == 200
            node = ray.get(_actor(sid).info.remote())["node"]
            victim = next(n for n in added if n.node_id == node)
            ray_cluster.remove_node(victim)
            added.remove(victim)
            r = _until_served(c, sid, 4, frames[4], timeout=120)
            assert r.status_code == 200, r.text
            assert r.headers["X-History-Replayed"] == "4" and "X-History-Reset" not in r.headers
            np.testing.assert_array_equal(rgb_of(r.content), want[4])
            assert ray.get(_actor(sid).info.remote())["node"] == added[0].node_id  # on the other spare
            c.delete(f"/v1/sessions/{sid}", headers=_auth(0))
    finally:
        for n in added:
            ray_cluster.remove_node(n)
