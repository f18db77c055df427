"""HTTP service load: frames/s and p50/p99 latency with 1, 4 and 16 concurrent sessions, beside the
library's in-process rate, in the same run on the same device, with EXR and with raw bodies.

    python benchmarks/server_load.py [--size 640x360] [--seconds 3] [--sessions 1,4,16] [--inflight 2]
                                     [--codecs zip,raw] [--raw-dtype float32] [--raw-answer float32] [--rounds 3]

Starts ``python -m svgf serve`` on a free loopback port (the OpenCL work in its worker process, as
deployed). Each session is one client task that streams frames of the synthetic scene (8 distinct
frames cycled) and waits for each half-float result, for `--seconds`. Codecs: an EXR compression
(zip: what write_canonical writes; none: the cheapest EXR) for float EXR requests and half EXR
answers, or ``raw``: application/x-svgf-frame requests (`--raw-dtype` planes, depth always float32)
and half raw answers (Accept: application/x-svgf-frame). Rows:

- ``library``: ``Denoiser.denoise`` in process (Frame in, array out);
- ``library+<codec>``: the same plus decoding the request body and encoding the answer in process
  (what the server does besides HTTP and the worker's shared memory);
- ``http xN <codec>``: N sessions over HTTP, one request in flight each; latency is client-side,
  per frame (request sent to response read);
- ``http x1 <codec> sock``: the same with a lean client instead of httpx (one keep-alive socket, the
  request handed to the kernel in one call, the answer read into a reused buffer): what the service's
  HTTP costs a C/C++ client, the httpx client's own parsing and copies left out;
- ``http x1 <codec> qK``: one session keeping K requests in flight (a pipelining client: the server
  decodes frame i+1 while it denoises frame i, frames still processed in order).

``raw`` sends float32 planes and asks float32 answers (``--raw-dtype``/``--raw-answer``): nothing to
convert, the most bytes; ``raw-half`` sends half planes (depth float32) and gets half answers.

The 1-session rows (library, library+codec, http x1, http x1 sock) run interleaved, `--rounds` bursts each, so that
on a shared machine each sees the same load and their ratios come from one run.

``vs lib`` is fps over the library's fps (goal at 640x360: 1 session >= 75% with EXR, >= 90% with raw).
CPU time is reported beside wall: ``cpu ms/f`` is the CPU of the process(es) doing the row's work
per frame (in process: this process; over HTTP: the server and its worker process), ``client``
this process's (the HTTP client) per frame. Writes benchmarks/results/server_load.json.
"""

from __future__ import annotations

import argparse
import asyncio
import functools
import json
import os
import platform
import select
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.parse
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def _pct(xs, q):
    return float(np.percentile(np.asarray(xs) * 1e3, q)) if xs else float("nan")


def _row(name, sessions, frames, wall, lat, cpu_s, client_cpu_s=0.0):
    return {"mode": name, "sessions": sessions, "frames": frames, "seconds": round(wall, 2),
            "fps": round(frames / wall, 2), "mean_ms": round(statistics.fmean(lat) * 1e3, 2),
            "p50_ms": round(_pct(lat, 50), 2), "p99_ms": round(_pct(lat, 99), 2),
            "cpu_ms_per_frame": round(cpu_s / frames * 1e3, 2),
            "client_cpu_ms_per_frame": round(client_cpu_s / frames * 1e3, 2)}


_TICK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def _tree_cpu(pid: int) -> float:
    """CPU seconds (user + system) of process `pid` and its descendants, from /proc (0 where there is none)."""
    try:
        stats = {}
        for d in os.listdir("/proc"):
            if d.isdigit():
                try:
                    text = Path(f"/proc/{d}/stat").read_text()
                except OSError:
                    continue
                f = text[text.rindex(")") + 2:].split()  # after "pid (comm) ": state ppid ...
                stats[int(d)] = (int(f[1]), (int(f[11]) + int(f[12])) / _TICK)
    except OSError:
        return 0.0
    total, todo = 0.0, [pid]
    while todo:
        p = todo.pop()
        if p in stats:
            total += stats[p][1]
        todo += [c for c, (pp, _) in stats.items() if pp == p]
    return total


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _frame_query(codec: str, raw_half: bool) -> tuple[dict, dict]:
    """(headers, query) of a frame request in `codec` (an EXR compression, or raw)."""
    from server.rawframe import MEDIA_TYPE

    if codec.startswith("raw"):
        half = raw_half or codec == "raw-half"
        return {"Content-Type": MEDIA_TYPE, "Accept": MEDIA_TYPE}, ({} if half else {"float": "true"})
    return {"Content-Type": "image/x-exr"}, {"compression": codec}


class _Stream:
    """One session over HTTP, one request in flight (a plain client): ``stream(i)`` sends frame i."""

    def __init__(self, client, w, h, bodies, codec, raw_half):
        self.client, self.bodies = client, bodies
        self.headers, self.query = _frame_query(codec, raw_half)
        r = client.post("/v1/sessions", json={"width": w, "height": h})
        r.raise_for_status()
        self.sid, self.index, self.parts = r.json()["id"], 0, []
        self(0)  # warm-up frame (untimed): PoCL specialises kernels per size on the first launch
        self.parts.clear()

    def __call__(self, _i):
        i = self.index
        r = self.client.post(f"/v1/sessions/{self.sid}/frames", content=self.bodies[i % len(self.bodies)],
                             headers=self.headers, params={"frame_index": i, **self.query})
        if r.status_code != 200:
            raise SystemExit(f"http x1: {r.status_code} {r.text}")
        self.index += 1
        self.parts.append((float(r.headers["x-denoise-ms"]), float(r.headers["x-elapsed-ms"])))

    def close(self):
        self.client.delete(f"/v1/sessions/{self.sid}")


class _SocketStream(_Stream):
    """`_Stream` with a lean client: one keep-alive socket, each request's head and body handed to the
    kernel in one call, the answer read into a reused buffer and not decoded (what a C/C++ client's
    HTTP costs; httpx spends ~10 CPU ms a 640x360 raw float32 frame in its own parsing and copies)."""

    def __init__(self, client, w, h, bodies, codec, raw_half):
        self.addr, self.sock = (client.base_url.host, client.base_url.port), None
        self.buf = bytearray(1 << 16)
        super().__init__(client, w, h, bodies, codec, raw_half)

    def _connect(self) -> None:
        """A connection to send on: a new one when there is none or the server closed it (its keep-alive
        time passes while the other interleaved rows run)."""
        if self.sock is not None and select.select([self.sock], [], [], 0)[0] and \
                not self.sock.recv(1, socket.MSG_PEEK):
            self.sock.close()
            self.sock = None
        if self.sock is None:
            self.sock = socket.create_connection(self.addr, timeout=120)
            self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def __call__(self, _i):
        i = self.index
        body = self.bodies[i % len(self.bodies)]
        query = urllib.parse.urlencode({"frame_index": i, **self.query})
        head = "".join([f"POST /v1/sessions/{self.sid}/frames?{query} HTTP/1.1\r\n",
                        f"Host: {self.addr[0]}:{self.addr[1]}\r\n",
                        *(f"{k}: {v}\r\n" for k, v in self.headers.items()),
                        f"Content-Length: {len(body)}\r\n\r\n"]).encode()
        self._connect()
        sent = self.sock.sendmsg([head, body])  # may stop short: the rest by sendall
        if sent < len(head):
            self.sock.sendall(head[sent:])
            sent = len(head)
        self.sock.sendall(memoryview(body)[sent - len(head):])
        status, headers = self._answer()
        if status != 200:
            raise SystemExit(f"http x1 (socket client): {status}")
        self.index += 1
        self.parts.append((float(headers["x-denoise-ms"]), float(headers["x-elapsed-ms"])))

    def _recv(self, view) -> int:
        n = self.sock.recv_into(view)
        if n == 0:
            raise SystemExit("http x1 (socket client): the server closed the connection")
        return n

    def _answer(self) -> tuple[int, dict]:
        """Status and headers of one answer; its body read (Content-Length) into self.buf."""
        have = 0
        while (end := self.buf.find(b"\r\n\r\n", 0, have)) < 0:
            if have == len(self.buf):
                self.buf.extend(bytes(len(self.buf)))
            have += self._recv(memoryview(self.buf)[have:])
        lines = bytes(self.buf[:end]).decode("latin-1").split("\r\n")
        headers = dict((k.strip().lower(), v.strip()) for k, _, v in (ln.partition(":") for ln in lines[1:]))
        if "content-length" not in headers:
            raise SystemExit(f"http x1 (socket client): an answer without Content-Length: {lines[0]}")
        total = end + 4 + int(headers["content-length"])
        if total > len(self.buf):
            self.buf.extend(bytes(total - len(self.buf)))
        while have < total:
            have += self._recv(memoryview(self.buf)[have:total])
        return int(lines[0].split()[1]), headers

    def close(self):
        if self.sock is not None:
            self.sock.close()
        super().close()


class _Acc:
    """Frames, latencies, wall and CPU of one mode over several bursts."""

    def __init__(self):
        self.lat, self.wall, self.cpu, self.client_cpu, self.fn = [], 0.0, 0.0, 0.0, None

    def run(self, fn, seconds, server_pid=None, min_frames=2):
        self.fn = fn
        t0, c0 = time.perf_counter(), time.process_time()
        s0 = _tree_cpu(server_pid) if server_pid else 0.0
        n = 0
        while time.perf_counter() - t0 < seconds or n < min_frames:
            t1 = time.perf_counter()
            fn(len(self.lat))
            self.lat.append(time.perf_counter() - t1)
            n += 1
        self.wall += time.perf_counter() - t0
        own = time.process_time() - c0
        if server_pid:
            self.cpu += _tree_cpu(server_pid) - s0
            self.client_cpu += own
        else:
            self.cpu += own

    def row(self, name):
        r = _row(name, 1, len(self.lat), self.wall, self.lat, self.cpu, self.client_cpu)
        if isinstance(self.fn, _Stream) and self.fn.parts:
            den, elapsed = (statistics.fmean(x) for x in zip(*self.fn.parts, strict=True))
            r.update(denoise_ms=round(den, 2), server_other_ms=round(elapsed - den, 2),
                     http_ms=round(r["mean_ms"] - elapsed, 2))
        return r


async def _body(data: bytes, sent: asyncio.Event):
    yield data
    sent.set()


async def _http_async(httpx, url, n, w, h, bodies, seconds, codec, inflight, server_pid, raw_half):
    exr, query = _frame_query(codec, raw_half)
    lat: list[float] = []
    parts: list[tuple[float, float]] = []  # (X-Denoise-Ms, X-Elapsed-Ms) of each answer
    limits = httpx.Limits(max_connections=inflight + 1, max_keepalive_connections=inflight + 1)
    clients = [httpx.AsyncClient(base_url=url, timeout=120, limits=limits) for _ in range(n)]
    try:
        sids = []
        for c in clients:
            r = await c.post("/v1/sessions", json={"width": w, "height": h})
            sids.append(r.json()["id"])
            # warm-up frame (untimed): PoCL specialises kernels per size on the first launch
            r = await c.post(f"/v1/sessions/{sids[-1]}/frames", content=bodies[0], headers=exr,
                             params={"frame_index": 0, **query})
            if r.status_code != 200:
                raise SystemExit(f"http x{n} {codec}: {r.status_code} {r.text}")

        async def one_session(c, sid):
            pending: list = []
            sent = None  # set once the previous request's body is handed to its socket
            i, t0 = 1, time.perf_counter()
            while True:
                while len(pending) < inflight and time.perf_counter() - t0 < seconds:
                    if sent is not None:
                        await sent.wait()  # frames leave in order (one connection per request in flight)
                    sent = asyncio.Event()
                    q = {"frame_index": i, **query}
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
                parts.append((float(r.headers["x-denoise-ms"]), float(r.headers["x-elapsed-ms"])))

        t0, c0, s0 = time.perf_counter(), time.process_time(), _tree_cpu(server_pid)
        await asyncio.gather(*(one_session(c, sid) for c, sid in zip(clients, sids, strict=True)))
        wall = time.perf_counter() - t0
        cpu, client_cpu = _tree_cpu(server_pid) - s0, time.process_time() - c0
        for c, sid in zip(clients, sids, strict=True):
            await c.delete(f"/v1/sessions/{sid}")
    finally:
        for c in clients:
            await c.aclose()
    name = f"http x{n} {codec}" + (f" q{inflight}" if inflight > 1 else "")
    row = _row(name, n, len(lat), wall, lat, cpu, client_cpu)
    # where a frame's latency goes: the worker's denoise call (shared-memory copies and the pipe included),
    # the rest of the server's time after the body arrived (decode, turn wait, encode), the rest (HTTP)
    den, elapsed = (statistics.fmean(x) for x in zip(*parts, strict=True))
    row.update(denoise_ms=round(den, 2), server_other_ms=round(elapsed - den, 2),
               http_ms=round(row["mean_ms"] - elapsed, 2))
    return row


def _http_row(httpx, url, n, w, h, bodies, seconds, codec, server_pid, raw_half, inflight=1):
    """`n` sessions streaming for `seconds`, each keeping `inflight` requests in flight."""
    return asyncio.run(_http_async(httpx, url, n, w, h, bodies, seconds, codec, inflight, server_pid, raw_half))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="640x360")
    ap.add_argument("--seconds", type=float, default=3.0, help="Per row (the run takes ~15x this).")
    ap.add_argument("--codecs", default="zip,raw,raw-half", help="Body formats, one set of rows each: an EXR "
                    "compression of requests and responses (zip: what write_canonical writes; none: cheapest "
                    "EXR), raw (application/x-svgf-frame both ways, --raw-dtype / --raw-answer planes) or "
                    "raw-half (half planes both ways, depth float32).")
    ap.add_argument("--raw-dtype", default="float32", choices=("half", "float32"), help="Raw requests' float "
                    "planes (depth stays float32: half would turn depths past 65504 into misses). float32: "
                    "nothing to convert (the fast choice on a local link); half: half the bytes, ~4 ns a value "
                    "to widen.")
    ap.add_argument("--raw-answer", default="float32", choices=("half", "float32"),
                    help="Raw answers' planes (float32 = float=true: nothing to convert).")
    ap.add_argument("--sessions", default="1,4,16")
    ap.add_argument("--rounds", type=int, default=3, help="The 1-session rows (library, library+codec, http x1) "
                    "run interleaved in this many rounds of seconds/rounds each, so that each sees the same load.")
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
    from server import rawframe
    from server.codec import decode_frame, decode_raw, encode_image
    from svgf.jobs.args import parse_size

    w, h = parse_size(args.size)
    counts = [int(n) for n in args.sessions.split(",")]
    frames = [scene(w, h, t, speed=1.0)[0] for t in range(8)]
    codecs = args.codecs.split(",")
    bodies: dict[str, list[bytes]] = {}
    raw_half = args.raw_answer == "half"
    raw_dtypes = {k: "float32" if k in ("depth", "object_id") else args.raw_dtype for k in rawframe.FRAME_PLANES}
    half_dtypes = {k: "float32" if k in ("depth", "object_id") else "half" for k in rawframe.FRAME_PLANES}
    with tempfile.TemporaryDirectory() as d:
        for codec in codecs:
            bodies[codec] = []
            for i, f in enumerate(frames):
                if codec == "raw":
                    bodies[codec].append(rawframe.encode_frame(f, raw_dtypes))
                    continue
                if codec == "raw-half":
                    bodies[codec].append(rawframe.encode_frame(f, half_dtypes))
                    continue
                write_canonical(Path(d) / f"{i}.exr", f, compression=codec)
                bodies[codec].append((Path(d) / f"{i}.exr").read_bytes())
    dev = Device.select(args.device)

    # --- the server (started first: its worker compiles the kernels meanwhile) ----------------------
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    env = {**os.environ, "SVGF_DEVICE": dev.info.spec}
    log = tempfile.TemporaryFile(mode="w+")
    cmd = [sys.executable, "-m", "svgf", "serve", "--host", "127.0.0.1", "--port", str(port),
           "--no-access-log", "--max-sessions", str(max(counts) + 2 * len(codecs) + 1), "--workers", str(args.workers),
           "--log-level", "warning"]
    server = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        den = Denoiser(w, h, device=dev)
        den.denoise(frames[0])  # warm-up: kernel build / PoCL specialisation for this size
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

        # --- 1 session: in process and over HTTP, interleaved in rounds (each sees the same load) --------
        def with_codec(i, codec):
            if codec.startswith("raw"):
                rawframe.encode_image(den.denoise(decode_raw(bodies[codec][i % 8], i, max_size=(w, h))),
                                      half=raw_half or codec == "raw-half")
            else:
                encode_image(den.denoise(decode_frame(bodies[codec][i % 8], i, max_size=(w, h))), compression=codec)

        modes = {"library": lambda i: den.denoise(frames[i % 8])}
        modes.update({f"library+{c}": functools.partial(with_codec, codec=c) for c in codecs})
        with httpx.Client(base_url=url, timeout=120) as client:
            for c in codecs:
                modes[f"http x1 {c}"] = _Stream(client, w, h, bodies[c], c, raw_half)
            for c in codecs:
                modes[f"http x1 {c} sock"] = _SocketStream(client, w, h, bodies[c], c, raw_half)
            acc = {m: _Acc() for m in modes}
            for _ in range(args.rounds):
                for m, fn in modes.items():
                    acc[m].run(fn, args.seconds / args.rounds, server.pid if m.startswith("http") else None)
            for s in modes.values():
                if isinstance(s, _Stream):
                    s.close()
        den = None  # free its device buffers
        rows = [acc[m].row(m) for m in modes]

        # --- more sessions, and a pipelining client ---------------------------------------------------
        for codec in codecs:
            for n in counts:
                if n > 1:
                    rows.append(_http_row(httpx, url, n, w, h, bodies[codec], args.seconds, codec, server.pid,
                                          raw_half))
            if args.inflight > 1:
                rows.append(_http_row(httpx, url, 1, w, h, bodies[codec], args.seconds, codec, server.pid,
                                      raw_half, args.inflight))
    finally:
        server.terminate()
        server.wait(timeout=20)
        log.close()

    lib = rows[0]
    for r in rows:
        r["vs_library_pct"] = round(r["fps"] / lib["fps"] * 100, 1)
    sizes = {c: round(statistics.fmean(map(len, b)) / 2**20, 2) for c, b in bodies.items()}
    print(f"device: {dev.describe()}  size {w}x{h}  {args.seconds:g} s per row  server workers {args.workers}"
          f"  host CPUs {os.cpu_count()}  load {os.getloadavg()[0]:.1f}  request MiB {sizes}  raw: {args.raw_dtype} "
          f"requests, {args.raw_answer} answers; EXR: float requests, half answers")
    print(f"{'mode':20s} {'sessions':>8s} {'frames':>7s} {'fps':>7s} {'vs lib':>7s} {'mean ms':>8s} {'p50 ms':>8s} "
          f"{'p99 ms':>8s} {'cpu ms/f':>9s} {'client':>7s}  {'latency: denoise + server + http (ms)'}")
    for r in rows:
        print(f"{r['mode']:20s} {r['sessions']:8d} {r['frames']:7d} {r['fps']:7.2f} {r['vs_library_pct']:6.1f}% "
              f"{r['mean_ms']:8.2f} {r['p50_ms']:8.2f} {r['p99_ms']:8.2f} {r['cpu_ms_per_frame']:9.1f} "
              f"{r['client_cpu_ms_per_frame']:7.1f}" + (f"  {r['denoise_ms']:.1f} + {r['server_other_ms']:.1f} + "
                                                        f"{r['http_ms']:.1f}" if "http_ms" in r else ""))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"benchmark": "server_load", "device": dev.describe(), "width": w, "height": h,
                               "seconds_per_row": args.seconds, "server_workers": args.workers,
                               "raw_dtype": args.raw_dtype, "raw_answer": args.raw_answer, "request_mib": sizes,
                               "load_average": os.getloadavg()[0],
                               "host": platform.node(), "cpus": os.cpu_count(),
                               "time": time.strftime("%Y-%m-%dT%H:%M:%S"), "rows": rows}, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
