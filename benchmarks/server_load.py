"""HTTP service load: frames/s and p50/p99 latency with 1, 4 and 16 concurrent sessions, beside the
library's in-process rate, in the same run on the same device.

    python benchmarks/server_load.py [--size 640x360] [--seconds 6] [--sessions 1,4,16] [--inflight 2]

Starts ``python -m svgf serve`` on a free loopback port. Each session is one client thread that
streams canonical float EXR frames (the synthetic scene, 8 distinct frames cycled) and waits for
each half-float result, for `--seconds`. Rows:

- ``library``: ``Denoiser.denoise`` in process (Frame in, array out);
- ``library+exr``: the same plus decoding the request EXR and encoding the response EXR in process
  (what the server does besides HTTP);
- ``http xN <codec>``: N sessions over HTTP, one request in flight each; latency is client-side,
  per frame (request sent to response read);
- ``http x1 <codec> qK``: one session keeping K requests in flight (a pipelining client: the server
  decodes frame i+1 while it denoises frame i, frames still processed in order).

"overhead" is mean latency over the library's (1 session, 1 in flight), else library fps over fps.
Target: HTTP + EXR overhead <= 25% at 640x360. Writes benchmarks/results/server_load.json.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def _pct(xs, q):
    return float(np.percentile(np.asarray(xs) * 1e3, q)) if xs else float("nan")


def _row(name, sessions, frames, wall, lat):
    return {"mode": name, "sessions": sessions, "frames": frames, "seconds": round(wall, 2),
            "fps": round(frames / wall, 2), "mean_ms": round(statistics.fmean(lat) * 1e3, 2),
            "p50_ms": round(_pct(lat, 50), 2), "p99_ms": round(_pct(lat, 99), 2)}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _timed(seconds, fn, min_frames=5):
    lat, t0 = [], time.perf_counter()
    while time.perf_counter() - t0 < seconds or len(lat) < min_frames:
        t1 = time.perf_counter()
        fn(len(lat))
        lat.append(time.perf_counter() - t1)
    return time.perf_counter() - t0, lat


async def _body(data: bytes, sent: asyncio.Event):
    yield data
    sent.set()


async def _http_async(httpx, url, n, w, h, bodies, seconds, codec, inflight):
    exr = {"Content-Type": "image/x-exr"}
    lat: list[float] = []
    limits = httpx.Limits(max_connections=inflight + 1, max_keepalive_connections=inflight + 1)
    clients = [httpx.AsyncClient(base_url=url, timeout=120, limits=limits) for _ in range(n)]
    try:
        sids = []
        for c in clients:
            r = await c.post("/v1/sessions", json={"width": w, "height": h})
            sids.append(r.json()["id"])
            # warm-up frame (untimed): PoCL specialises kernels per size on the first launch
            await c.post(f"/v1/sessions/{sids[-1]}/frames", content=bodies[0], headers=exr,
                         params={"frame_index": 0, "compression": codec})

        async def one_session(c, sid):
            pending: list = []
            sent = None  # set once the previous request's body is handed to its socket
            i, t0 = 1, time.perf_counter()
            while True:
                while len(pending) < inflight and time.perf_counter() - t0 < seconds:
                    if sent is not None:
                        await sent.wait()  # frames leave in order (one connection per request in flight)
                    sent = asyncio.Event()
                    q = {"frame_index": i, "compression": codec}
                    req = c.post(f"/v1/sessions/{sid}/frames", content=_body(bodies[i % len(bodies)], sent),
                                 headers=exr, params=q)
                    pending.append((asyncio.ensure_future(req), time.perf_counter()))
                    i += 1
                if not pending:
                    return
                task, t1 = pending.pop(0)
                r = await task
                if r.status_code != 200:
                    raise SystemExit(f"http x{n}: {r.status_code} {r.text}")
                lat.append(time.perf_counter() - t1)

        t0 = time.perf_counter()
        await asyncio.gather(*(one_session(c, sid) for c, sid in zip(clients, sids, strict=True)))
        wall = time.perf_counter() - t0
        for c, sid in zip(clients, sids, strict=True):
            await c.delete(f"/v1/sessions/{sid}")
    finally:
        for c in clients:
            await c.aclose()
    name = f"http x{n} {codec}" + (f" q{inflight}" if inflight > 1 else "")
    return _row(name, n, len(lat), wall, lat)


def _http_row(httpx, url, n, w, h, bodies, seconds, codec, inflight=1):
    """`n` sessions streaming for `seconds`, each keeping `inflight` requests in flight."""
    return asyncio.run(_http_async(httpx, url, n, w, h, bodies, seconds, codec, inflight))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="640x360")
    ap.add_argument("--seconds", type=float, default=6.0, help="Per row (the run takes ~14x this).")
    ap.add_argument("--codecs", default="zip,none", help="EXR compression of requests and responses, one "
                    "set of rows each (zip: what write_canonical writes; none: cheapest to code).")
    ap.add_argument("--sessions", default="1,4,16")
    ap.add_argument("--inflight", type=int, default=2, help="Also run 1 session keeping this many requests "
                    "in flight (pipelined: decode of frame i+1 overlaps denoising of frame i); 1 = off.")
    ap.add_argument("--workers", type=int, default=4, help="Server worker threads (svgf serve --workers).")
    ap.add_argument("--device", default=None)
    ap.add_argument("--out", default=str(RESULTS / "server_load.json"))
    args = ap.parse_args(argv)

    import httpx

    from datasets_gen.synthetic import scene
    from denoiser import Denoiser
    from denoiser.device import Device
    from denoiser.io import write_canonical
    from server.codec import decode_frame, encode_image
    from svgf.jobs.args import parse_size

    w, h = parse_size(args.size)
    counts = [int(n) for n in args.sessions.split(",")]
    frames = [scene(w, h, t, speed=1.0)[0] for t in range(8)]
    codecs = args.codecs.split(",")
    bodies: dict[str, list[bytes]] = {}
    with tempfile.TemporaryDirectory() as d:
        for codec in codecs:
            bodies[codec] = []
            for i, f in enumerate(frames):
                write_canonical(Path(d) / f"{i}.exr", f, compression=codec)
                bodies[codec].append((Path(d) / f"{i}.exr").read_bytes())
    dev = Device.select(args.device)
    rows = []

    # --- in process -------------------------------------------------------------------------------
    den = Denoiser(w, h, device=dev)
    den.denoise(frames[0])  # warm-up: kernel build / PoCL specialisation for this size
    wall, lat = _timed(args.seconds, lambda i: den.denoise(frames[i % 8]))
    rows.append(_row("library", 1, len(lat), wall, lat))
    den.reset()

    for codec in codecs:
        def with_exr(i, codec=codec):
            f = decode_frame(bodies[codec][i % 8], i, max_size=(w, h))
            encode_image(den.denoise(f), compression=codec)

        wall, lat = _timed(args.seconds, with_exr)
        rows.append(_row(f"library+exr {codec}", 1, len(lat), wall, lat))
    den = None  # free its device buffers before the server allocates its own

    # --- over HTTP --------------------------------------------------------------------------------
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    env = {**os.environ, "SVGF_DEVICE": dev.info.spec}
    log = tempfile.TemporaryFile(mode="w+")
    cmd = [sys.executable, "-m", "svgf", "serve", "--host", "127.0.0.1", "--port", str(port),
           "--no-access-log", "--max-sessions", str(max(counts) + 1), "--workers", str(args.workers),
           "--log-level", "warning"]
    server = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                if httpx.get(url + "/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if server.poll() is not None or time.monotonic() > deadline:
                log.seek(0)
                raise SystemExit(f"server did not start:\n{log.read()}")
            time.sleep(0.2)
        for codec in codecs:
            for n in counts:
                rows.append(_http_row(httpx, url, n, w, h, bodies[codec], args.seconds, codec))
            if args.inflight > 1:
                rows.append(_http_row(httpx, url, 1, w, h, bodies[codec], args.seconds, codec, args.inflight))
    finally:
        server.terminate()
        server.wait(timeout=20)
        log.close()

    lib = rows[0]
    for r in rows:
        if r["sessions"] == 1 and " q" not in r["mode"]:
            r["overhead_pct"] = round((r["mean_ms"] / lib["mean_ms"] - 1) * 100, 1)
        else:
            r["overhead_pct"] = round((lib["fps"] / r["fps"] - 1) * 100, 1)
    print(f"device: {dev.describe()}  size {w}x{h}  {args.seconds:g} s per row  server workers {args.workers}"
          f"  host CPUs {os.cpu_count()}")
    print(f"{'mode':20s} {'sessions':>8s} {'frames':>7s} {'fps':>7s} {'mean ms':>8s} {'p50 ms':>8s} "
          f"{'p99 ms':>8s} {'overhead':>9s}")
    for r in rows:
        print(f"{r['mode']:20s} {r['sessions']:8d} {r['frames']:7d} {r['fps']:7.2f} {r['mean_ms']:8.2f} "
              f"{r['p50_ms']:8.2f} {r['p99_ms']:8.2f} {r['overhead_pct']:8.1f}%")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"benchmark": "server_load", "device": dev.describe(), "width": w, "height": h,
                               "seconds_per_row": args.seconds, "server_workers": args.workers,
                               "host": platform.node(), "cpus": os.cpu_count(),
                               "time": time.strftime("%Y-%m-%dT%H:%M:%S"), "rows": rows}, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
