"""Batches on a real Ray cluster of two raylets on this machine (``ray.cluster_utils.Cluster``, bound
to 127.0.0.1, dashboard and usage stats off, token authentication with a token of its own): units
run in parallel on both nodes and write the bytes of the single-process `svgf denoise`; chunked
shots with ``warmup="all"`` are exact; a worker that dies is replaced and its unit retried with the
same output; a resumed batch schedules only the units with missing outputs.

Skipped when Ray is not installed (``pip install 'svgf-denoiser[cluster]'``)."""

from __future__ import annotations

import importlib.util
import os
import secrets

import pytest
from test_cluster_local import denoise_alone, outputs_of, same_bytes, write_shot

from cluster.plan import load_manifest, plan, shot
from cluster.runner import run_batch

pytestmark = pytest.mark.skipif(importlib.util.find_spec("ray") is None,
                                reason="ray is not installed (pip install 'svgf-denoiser[cluster]')")

_ENV = {
    "RAY_USAGE_STATS_ENABLED": "0",
    # resolve "this machine" to the loopback address, not the host's network address
    "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0",
    "RAY_AUTH_TOKEN": secrets.token_hex(16),
}


@pytest.fixture(scope="module")
def ray_cluster(cl_device):
    saved = {k: os.environ.get(k) for k in _ENV}
    os.environ.update(_ENV)
    import ray
    from ray.cluster_utils import Cluster

    node = {"num_cpus": 1, "node_ip_address": "127.0.0.1", "object_store_memory": 75 * 2**20}
    c = Cluster(initialize_head=True, head_node_args={**node, "include_dashboard": False},
                enable_token_auth=True)
    c.add_node(**node)
    try:
        ray.init(address=c.address, log_to_driver=False, logging_level="WARNING")
        c.wait_for_nodes()
        yield c
    finally:
        ray.shutdown()
        c.shutdown()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@pytest.fixture(scope="module")
def data(tmp_path_factory, cl_device):
    root = tmp_path_factory.mktemp("cluster-ray")
    shots = {f"s{k}": write_shot(root, f"s{k}", 5, seed=k) for k in range(4)}
    shots["long"] = write_shot(root, "long", 12, seed=9)
    return root, shots


def test_four_shots_in_parallel_write_the_cli_bytes(ray_cluster, data, tmp_path):
    import json

    from svgf.cli import cli

    root, shots = data
    cli.main(["denoise", shots["s0"], "-o", str(tmp_path / "cli/s0_####.exr"), "-q"], standalone_mode=False)
    ref = {k: denoise_alone(shots[k], str(tmp_path / f"ref/{k}_####.exr")) for k in list(shots)[1:4]}
    ref["s0"] = outputs_of(str(tmp_path / "cli/s0_####.exr"), range(1, 6))
    manifest = tmp_path / "batch.json"
    manifest.write_text(json.dumps([{"name": k, "input": shots[k], "output": f"out/{k}_####.exr"}
                                    for k in ("s0", "s1", "s2", "s3")]))
    p = plan(load_manifest(manifest))
    summ = run_batch(p, "auto", log_dir=tmp_path / "logs")
    assert (summ.done, summ.frames_written, summ.retries) == (4, 20, 0)
    assert len(summ.nodes) == 2, f"the units ran on {summ.nodes}: expected both raylets"
    for k in ("s0", "s1", "s2", "s3"):
        assert same_bytes(outputs_of(str(tmp_path / f"out/{k}_####.exr"), range(1, 6)), ref[k]), k
    text = (tmp_path / "logs/s2_1-5.log").read_text()
    assert "POCL_MAX_PTHREAD_COUNT=1" in text and "1 compute units" in text  # capped at the unit's CPU


def test_chunked_shot_with_warmup_all_is_exact(ray_cluster, data, tmp_path):
    root, shots = data
    whole = denoise_alone(shots["long"], str(tmp_path / "ref/l_####.exr"))
    p = plan([shot(shots["long"], str(tmp_path / "out/l_####.exr"), name="l")], chunk=3, warmup="all")
    summ = run_batch(p, "auto")
    assert summ.done == 4 and len(summ.nodes) == 2
    assert same_bytes(outputs_of(str(tmp_path / "out/l_####.exr"), range(1, 13)), whole)


def test_a_killed_worker_is_retried_with_the_same_output(ray_cluster, data, tmp_path):
    root, shots = data
    ref = denoise_alone(shots["s1"], str(tmp_path / "ref/s1_####.exr"))
    marker = str(tmp_path / "die-once")
    open(marker, "w").close()

    def dies_once(unit, **kw):  # a local function: Ray ships it by value
        import os
        import signal

        from cluster.unit import run_unit

        if os.path.exists(marker):
            os.unlink(marker)
            os.kill(os.getpid(), signal.SIGKILL)
        return run_unit(unit, **kw)

    p = plan([shot(shots["s1"], str(tmp_path / "out/s1_####.exr"), name="s1")])
    summ = run_batch(p, "auto", unit_fn=dies_once, retries=2, log_dir=tmp_path / "logs")
    assert not os.path.exists(marker) and summ.retries == 1 and summ.done == 1
    assert same_bytes(outputs_of(str(tmp_path / "out/s1_####.exr"), range(1, 6)), ref)
    text = (tmp_path / "logs/s1_1-5.log").read_text()
    assert "--- attempt 1 ---\nfailed:" in text and "retrying" in text and "--- attempt 2 ---" in text


def test_resume_schedules_only_the_missing_units(ray_cluster, data, tmp_path):
    root, shots = data
    out = str(tmp_path / "out/l_####.exr")
    first = run_batch(plan([shot(shots["long"], out, name="l")], chunk=3, warmup=2), "auto")
    assert first.done == 4
    before = {p: p.read_bytes() for p in outputs_of(out, range(1, 13))}
    for p in outputs_of(out, [5, 11, 12]):
        p.unlink()
    again = plan([shot(shots["long"], out, name="l")], chunk=3, warmup=2)
    assert [u.id for u in again.units] == ["l:4-6", "l:10-12"]
    ran = []
    summ = run_batch(again, "auto", on_unit=lambda r: ran.append(r.unit))
    assert sorted(ran) == ["l:10-12", "l:4-6"] and summ.frames_written == 3 and summ.frames_skipped == 9
    assert all(p.read_bytes() == b for p, b in before.items())


def test_svgf_batch_on_the_cluster(ray_cluster, data, tmp_path, capsys):
    from test_cluster_local import run_cli

    root, shots = data
    ref = denoise_alone(shots["s3"], str(tmp_path / "ref/s3_####.exr"))
    code, out, err = run_cli(["batch", shots["s3"], "-o", str(tmp_path / "out/s3_####.exr"), "--cluster", "auto",
                              "--chunk", "2", "--warmup", "all"], capsys)
    assert code == 0, err
    assert out.startswith("batch (auto): 3/3 units, 5 frames written (11 denoised with warm-up"), out
    assert same_bytes(outputs_of(str(tmp_path / "out/s3_####.exr"), range(1, 6)), ref)
