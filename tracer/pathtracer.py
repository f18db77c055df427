"""`PathTracer`: uploads a `Scene` once, renders any frame of it as a `Frame` (docs/design.md §3.2).

    pt = PathTracer(scenes.get("room"), 640, 360)
    frame = pt.render(5)            # 1 spp noisy colour + noise-free G-buffer + exact motion
    ref = pt.render(5, spp=256)     # reference: the average of 256 samples of the same frame
    frame = pt.render(5, reshade_block=4)  # + re-shaded samples: true temporal gradients (frame.reshade)

Geometry is split into instances: every static object is baked into one world-space BVH, every
animated object gets its own object-space BVH, so a frame only updates instance matrices and the
(world-space) emitter list. The G-buffer comes from one ray through each pixel centre; colour
samples are jittered inside the pixel (so a reference is anti-aliased).

Frame fields (docs/design.md §3.2, §3.4): ``depth`` is the distance along the camera axis (``inf`` on a miss);
``normal`` the shading normal turned towards the camera ((0,0,0) on a miss); ``albedo`` the
material's `Material.gbuffer_albedo` (0 on a miss); ``emission`` the first hit's emitted radiance,
and on a miss the sky radiance (so ``color − emission`` is 0 there and remodulation restores the
sky); ``object_id`` the 1-based index in ``scene.objects``; ``motion`` = previous − current pixel
position of the surface point (its object-space point through the previous frame's transform and
camera; sky pixels move with the camera's rotation only). A point behind the previous camera gets
a motion that lands far off-screen (−1e4, −1e4), which reads as a disocclusion. The previous
frame of frame ``n`` is ``n − 1`` of the scene's animation, also for the first frame rendered.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from denoiser.frame import Frame, GBuffer
from tracer import bvh as bvh_mod
from tracer.camera import Camera
from tracer.scene import KINDS, Scene

PROGRAM = "trace.cl"
INST_STRIDE = 8  # float4 rows per instance, as in kernels/trace_common.h
CHUNK_SPP = 16  # samples per kernel launch (keeps a launch short on GPUs with watchdogs)
GBUFFER_RAYS = ("centre", "sample")
"""Where the G-buffer's one ray per pixel goes: the pixel centre, or colour sample 0's jittered point."""


@dataclass
class _Group:
    objects: list[int]  # 0-based object indices
    static: bool
    root: int = 0  # root node in the concatenated node array
    lo: np.ndarray | None = None  # object-space bounds of the root
    hi: np.ndarray | None = None


class PathTracer:
    """Renders frames of `scene` at `width` x `height`.

    max_depth: bounces after the primary hit (default 4). rr_depth: first bounce at which Russian
    roulette may end a path. seed: the same seed gives the same image (per frame, pixel, sample).
    gbuffer: ``"centre"`` (default) traces the G-buffer through each pixel centre (noise-free,
    aliased like a rasteriser's); ``"sample"`` through the jittered point of colour sample 0, so that
    at 1 spp the G-buffer is the one the colour sample saw, as in a production renderer's AOVs.
    """

    def __init__(self, scene: Scene, width: int, height: int, *, max_depth: int = 4, rr_depth: int = 3,
                 seed: int = 0, gbuffer: str = "centre", device=None):
        if width < 1 or height < 1:
            raise ValueError(f"size: expected positive width and height, got {width}x{height}")
        if max_depth < 0:
            raise ValueError(f"max_depth: expected >= 0, got {max_depth}")
        if gbuffer not in GBUFFER_RAYS:
            raise ValueError(f"gbuffer: expected one of {', '.join(GBUFFER_RAYS)}, got {gbuffer!r}")
        self.gbuffer = gbuffer
        from denoiser.device import Device

        self.scene = scene
        self.width, self.height = int(width), int(height)
        self.max_depth, self.rr_depth, self.seed = int(max_depth), int(rr_depth), int(seed) & 0xFFFFFFFF
        self.device = device if device is not None else Device.default()
        self.build_seconds = 0.0
        self._prepare()
        cl = self.device.cl
        self._prog = self.device.program(PROGRAM)
        self._k_gbuf = cl.Kernel(self._prog, "trace_gbuffer")
        self._k_path = cl.Kernel(self._prog, "trace_paths")
        self._k_reshade = cl.Kernel(self._prog, "trace_reshade")
        self._upload_static()

    # ---- host-side scene preparation -------------------------------------------------------------
    def _prepare(self) -> None:
        t0 = time.perf_counter()
        sc = self.scene
        mats, mat_of = [], []
        for o in sc.objects:
            if o.material not in mats:
                mats.append(o.material)
            mat_of.append(mats.index(o.material))
        self._materials = mats
        static = [i for i, o in enumerate(sc.objects) if o.is_static]
        groups = [_Group(static, True)] if static else []
        groups += [_Group([i], False) for i, o in enumerate(sc.objects) if not o.is_static]
        nodes, packs, tris, norms, info = [], [], [], [], []
        node_off = tri_off = pack_off = 0
        self._emissive = []  # (group index, object index, local triangle rows in group order)
        for gi, g in enumerate(groups):
            t_list, n_list, i_list = [], [], []
            for oi in g.objects:
                o = sc.objects[oi]
                t, n = o.mesh.triangles().astype(np.float64), o.mesh.corner_normals().astype(np.float64)
                if g.static:  # bake the constant transform into world space
                    m = o.transform(sc.frames[0])
                    t = t @ m[:3, :3].T + m[:3, 3]
                    nm = np.linalg.inv(m[:3, :3]).T
                    n = n @ nm.T
                    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-30)
                t_list.append(t)
                n_list.append(n)
                i_list.append(np.tile([mat_of[oi], oi + 1], (len(t), 1)))
            t, n, inf = np.concatenate(t_list), np.concatenate(n_list), np.concatenate(i_list)
            b = bvh_mod.build(t)
            t, n, inf = t[b.order], n[b.order], inf[b.order]
            wide = bvh_mod.collapse4(b, t)
            wn, pk = wide.nodes.copy(), wide.packets.copy()
            codes = wn[:, 6].view(np.int32)
            leaf = codes < 0
            lc = -codes[leaf] - 1
            codes[leaf] = -(1 + (((lc >> 2) + pack_off) << 2 | (lc & 3)))
            codes[~leaf] += node_off
            wn[:, 6] = codes.view(np.float32)
            pk[:, 9] = (pk[:, 9].view(np.int32) + tri_off).view(np.float32)
            nodes.append(wn)
            packs.append(pk)
            g.root, g.lo, g.hi = node_off, b.lo[0].astype(np.float64), b.hi[0].astype(np.float64)
            tri4 = np.zeros((len(t), 3, 4), np.float32)
            tri4[:, 0, :3] = t[:, 0]
            tri4[:, 1, :3] = t[:, 1] - t[:, 0]
            tri4[:, 2, :3] = t[:, 2] - t[:, 0]
            tris.append(tri4)
            n4 = np.zeros((len(t), 3, 4), np.float32)
            n4[:, :, :3] = n
            norms.append(n4)
            info.append(inf.astype(np.int32))
            emissive = np.flatnonzero([mats[mi].is_emissive for mi in inf[:, 0]])
            if len(emissive):
                self._emissive.append((gi, tri_off + emissive, t[emissive]))
            node_off += len(wide)
            pack_off += len(pk)
            tri_off += len(t)
        self._groups = groups
        self._nodes = np.ascontiguousarray(np.concatenate(nodes).reshape(-1, 4))
        self._packs = np.ascontiguousarray(np.concatenate(packs).reshape(-1, 4))
        self._tris = np.ascontiguousarray(np.concatenate(tris).reshape(-1, 4))
        self._tnorm = np.ascontiguousarray(np.concatenate(norms).reshape(-1, 4))
        self._tinfo = np.ascontiguousarray(np.concatenate(info))
        self.n_triangles = tri_off
        self.n_nodes = node_off
        m4 = np.zeros((len(mats), 3, 4), np.float32)
        for i, m in enumerate(mats):
            m4[i, 0] = (*m.albedo, KINDS[m.kind])
            m4[i, 1] = (*m.emission, max(m.roughness ** 2, 1e-3))
            m4[i, 2, 0] = m.specular
        self._mats = m4.reshape(-1, 4)
        self.build_seconds = time.perf_counter() - t0

    def _group_matrix(self, g: _Group, frame: float) -> np.ndarray:
        return np.eye(4) if g.static else self.scene.objects[g.objects[0]].transform(frame)

    def _instances(self, frame: int) -> np.ndarray:
        out = np.zeros((len(self._groups), INST_STRIDE, 4), np.float32)
        for i, g in enumerate(self._groups):
            cur, prev = self._group_matrix(g, frame), self._group_matrix(g, frame - 1)
            out[i, 0:3] = np.linalg.inv(cur)[:3]
            out[i, 3:6] = prev[:3]
            corners = np.array([[x, y, z] for x in (g.lo[0], g.hi[0]) for y in (g.lo[1], g.hi[1])
                                for z in (g.lo[2], g.hi[2])])
            w = corners @ cur[:3, :3].T + cur[:3, 3]
            pad = 1e-5 * (1.0 + np.abs(w).max())
            out[i, 6, :3] = w.min(axis=0) - pad
            out[i, 7, :3] = w.max(axis=0) + pad
            out[i, 6, 3] = np.array([g.root], np.int32).view(np.float32)[0]
        return out.reshape(-1, 4)

    def _lights(self, frame: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World-space emitter triangles, their cumulative selection probabilities, per-triangle pdf."""
        tlpdf = np.zeros(self.n_triangles, np.float32)
        if not self._emissive:
            return np.zeros((1, 4), np.float32), np.ones(1, np.float32), tlpdf
        idx, tw = [], []
        for gi, rows, t in self._emissive:
            m = self._group_matrix(self._groups[gi], frame)
            idx.append(rows)
            tw.append(t @ m[:3, :3].T + m[:3, 3])
        idx, tw = np.concatenate(idx), np.concatenate(tw)
        e1, e2 = tw[:, 1] - tw[:, 0], tw[:, 2] - tw[:, 0]
        area = 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)
        em = np.array([self._materials[self._tinfo[i, 0]].emission for i in idx])
        weight = area * (em @ np.array([0.2126, 0.7152, 0.0722]))
        p = weight / weight.sum()
        cdf = np.cumsum(p)
        cdf[-1] = 1.0
        tlpdf[idx] = (p / np.maximum(area, 1e-30)).astype(np.float32)
        lights = np.zeros((len(idx), 3, 4), np.float32)
        lights[:, 0, :3], lights[:, 1, :3], lights[:, 2, :3] = tw[:, 0], e1, e2
        lights[:, 0, 3] = idx.astype(np.int32).view(np.float32)
        return lights.reshape(-1, 4), cdf.astype(np.float32), tlpdf

    @property
    def n_lights(self) -> int:
        return int(sum(len(r) for _, r, _ in self._emissive))

    def camera(self, frame: int) -> Camera:
        return Camera.from_key(self.scene.camera_at(frame), self.width, self.height)

    # ---- device side -----------------------------------------------------------------------------
    def _upload_static(self) -> None:
        cl = self.device.cl
        ctx = self.device.context
        mf = cl.mem_flags
        ro = mf.READ_ONLY | mf.COPY_HOST_PTR
        self._b_nodes = cl.Buffer(ctx, ro, hostbuf=self._nodes)
        self._b_packs = cl.Buffer(ctx, ro, hostbuf=self._packs)
        self._b_tris = cl.Buffer(ctx, ro, hostbuf=self._tris)
        self._b_tnorm = cl.Buffer(ctx, ro, hostbuf=self._tnorm)
        self._b_tinfo = cl.Buffer(ctx, ro, hostbuf=self._tinfo)
        self._b_mats = cl.Buffer(ctx, ro, hostbuf=self._mats)
        n = self.width * self.height
        rw = mf.READ_WRITE
        self._b_out = {name: cl.Buffer(ctx, rw, size=n * c * 4) for name, c in
                       (("depth", 1), ("normal", 3), ("albedo", 3), ("position", 3), ("emission", 3),
                        ("object_id", 1), ("motion", 2), ("accum", 3), ("rays", 1), ("accum_spec", 3))}
        self.last_rays = 0  # rays traced by the latest render_color (primary + bounce + shadow)

    def _frame_buffers(self, frame: int):
        cl = self.device.cl
        ctx = self.device.context
        ro = cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR
        lights, cdf, tlpdf = self._lights(frame)
        cam = np.concatenate([self.camera(frame).packed(), self.camera(frame - 1).packed()])
        inst = self._instances(frame)
        return (cl.Buffer(ctx, ro, hostbuf=inst), cl.Buffer(ctx, ro, hostbuf=lights),
                cl.Buffer(ctx, ro, hostbuf=cdf), cl.Buffer(ctx, ro, hostbuf=tlpdf),
                cl.Buffer(ctx, ro, hostbuf=cam), len(cdf) if self._emissive else 0)

    def _sky(self):
        z, h = self.scene.sky.colors()
        return np.array([*z, 0], np.float32), np.array([*h, 0], np.float32)

    def render(self, frame_index: int, spp: int = 1, reshade_block: int = 0) -> Frame:
        """Frame `frame_index`: the average of `spp` path samples per pixel + G-buffer + motion.

        reshade_block: with 2..16 (and spp 1) the frame also carries `denoiser.frame.Reshade` samples,
        one per reshade_block^2 block: the true temporal gradients of the denoiser's anti-lag (its
        ``antilag_block`` must be the same). They cost one path per block (1/16 more rays at 4)."""
        return self._render(frame_index, spp, reshade_block, split=False)[0]

    def _render(self, frame_index: int, spp: int, reshade_block: int, split: bool):
        """(frame, specular part of its colour or None): `render` and `render_split`."""
        if spp < 1:
            raise ValueError(f"spp: expected >= 1, got {spp}")
        if reshade_block and not (2 <= reshade_block <= 16 and spp == 1):
            raise ValueError(f"reshade_block: expected 0 (none) or 2..16 with spp 1, got {reshade_block} "
                             f"with spp {spp}")
        gbuf = self.render_gbuffer_buffers(frame_index)
        color = self.render_color(frame_index, spp, _buffers=gbuf[1], split=split)
        color, spec = color if split else (color, None)
        reshade = self.render_reshade(frame_index, reshade_block) if reshade_block else None
        return self._assemble(frame_index, color, gbuf[0], reshade), spec

    def reshade_pixels(self, frame_index: int, block: int) -> np.ndarray:
        """(ceil(H/block), ceil(W/block)) int32: the flat pixel index of each block's re-shaded sample,
        uniformly random inside the block (edge blocks: inside the image), drawn from the seed and frame
        (a fixed position would leave the same pixels unsampled every frame)."""
        h, w, b = self.height, self.width, int(block)
        gh, gw = -(-h // b), -(-w // b)
        rng = np.random.default_rng([self.seed, int(frame_index) & 0xFFFFFFFF, 0x6EADE])
        by, bx = np.indices((gh, gw))
        bw = np.minimum(b, w - bx * b)
        bh = np.minimum(b, h - by * b)
        x = bx * b + (rng.random((gh, gw)) * bw).astype(np.int64)
        y = by * b + (rng.random((gh, gw)) * bh).astype(np.int64)
        return (y * w + x).astype(np.int32)

    def render_reshade(self, frame_index: int, block: int):
        """`denoiser.frame.Reshade` of frame `frame_index`: sample 0 of one pixel per block (its random
        numbers, jitter and this frame's camera) traced through the scene of frame ``frame_index - 1``
        (its object transforms and emitters): trace.cl's trace_reshade."""
        from denoiser.frame import Reshade

        cl = self.device.cl
        q = self.device.queue
        ctx = self.device.context
        ro = cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR
        pixels = self.reshade_pixels(frame_index, block)
        lights, cdf, tlpdf = self._lights(frame_index - 1)
        cam = np.concatenate([self.camera(frame_index).packed(), self.camera(frame_index - 1).packed()])
        b_inst = cl.Buffer(ctx, ro, hostbuf=self._instances(frame_index - 1))
        b_lights, b_cdf, b_tlpdf = (cl.Buffer(ctx, ro, hostbuf=a) for a in (lights, cdf, tlpdf))
        b_cam = cl.Buffer(ctx, ro, hostbuf=cam)
        flat = np.ascontiguousarray(pixels.ravel())
        b_pix = cl.Buffer(ctx, ro, hostbuf=flat)
        b_out = cl.Buffer(ctx, cl.mem_flags.WRITE_ONLY, size=flat.size * 12)
        sz, sh = self._sky()
        self._k_reshade.set_args(self._b_nodes, self._b_packs, self._b_tris, self._b_tnorm, self._b_tinfo,
                                 self._b_mats, b_inst, np.int32(len(self._groups)), b_lights, b_cdf, b_tlpdf,
                                 np.int32(len(cdf) if self._emissive else 0), b_cam, np.int32(self.width),
                                 np.int32(self.height), sz, sh, np.uint32(self.seed),
                                 np.uint32(frame_index & 0xFFFFFFFF), np.int32(self.max_depth),
                                 np.int32(self.rr_depth), b_pix, np.int32(flat.size), b_out)
        self.device.enqueue(self._k_reshade, (flat.size,))
        out = np.empty((flat.size, 3), np.float32)
        cl.enqueue_copy(q, out, b_out)
        q.finish()
        return Reshade(int(block), pixels, out.reshape(*pixels.shape, 3))

    def render_gbuffer_buffers(self, frame_index: int):
        cl = self.device.cl
        q = self.device.queue
        bufs = self._frame_buffers(frame_index)
        inst, _, _, _, cam, _ = bufs
        sz, sh = self._sky()
        o = self._b_out
        scene_args = (self._b_nodes, self._b_packs, self._b_tris, self._b_tnorm, self._b_tinfo, self._b_mats, inst,
                      np.int32(len(self._groups)))
        self._k_gbuf.set_args(*scene_args, cam, np.int32(self.width), np.int32(self.height), sz, sh,
                              np.uint32(self.seed), np.uint32(frame_index & 0xFFFFFFFF),
                              np.int32(self.gbuffer == "sample"), o["depth"], o["normal"], o["albedo"],
                              o["position"], o["emission"], o["object_id"], o["motion"])
        self.device.enqueue(self._k_gbuf, (self.width, self.height))
        n = self.width * self.height
        host = {"depth": np.empty(n, np.float32), "normal": np.empty((n, 3), np.float32),
                "albedo": np.empty((n, 3), np.float32), "position": np.empty((n, 3), np.float32),
                "emission": np.empty((n, 3), np.float32), "object_id": np.empty(n, np.uint32),
                "motion": np.empty((n, 2), np.float32)}
        for k, a in host.items():
            cl.enqueue_copy(q, a, o[k])
        q.finish()
        return host, bufs

    def render_color(self, frame_index: int, spp: int = 1, _buffers=None, split: bool = False):
        """(H,W,3) float32 radiance: the mean of `spp` samples (samples 0..spp-1 of this frame). With
        `split`, (radiance, its specular part): what left the first hit by its microfacet lobe (metal, the
        glossy coat; trace.cl's radiance()), the same samples, so radiance - specular is the diffuse part
        plus the emission."""
        cl = self.device.cl
        q = self.device.queue
        inst, lights, cdf, tlpdf, cam, n_lights = _buffers or self._frame_buffers(frame_index)
        sz, sh = self._sky()
        accum = self._b_out["accum"]
        cl.enqueue_fill_buffer(q, accum, np.float32(0), 0, self.width * self.height * 12)
        cl.enqueue_fill_buffer(q, self._b_out["rays"], np.uint32(0), 0, self.width * self.height * 4)
        if split:
            cl.enqueue_fill_buffer(q, self._b_out["accum_spec"], np.float32(0), 0, self.width * self.height * 12)
        scene_args = (self._b_nodes, self._b_packs, self._b_tris, self._b_tnorm, self._b_tinfo, self._b_mats, inst,
                      np.int32(len(self._groups)))
        for s0 in range(0, spp, CHUNK_SPP):
            ns = min(CHUNK_SPP, spp - s0)
            self._k_path.set_args(*scene_args, lights, cdf, tlpdf, np.int32(n_lights), cam,
                                  np.int32(self.width), np.int32(self.height), sz, sh,
                                  np.uint32(self.seed), np.uint32(frame_index & 0xFFFFFFFF), np.int32(s0),
                                  np.int32(ns), np.int32(self.max_depth), np.int32(self.rr_depth), accum,
                                  self._b_out["rays"], np.int32(bool(split)), self._b_out["accum_spec"])
            self.device.enqueue(self._k_path, (self.width, self.height))
        out = np.empty((self.height, self.width, 3), np.float32)
        cl.enqueue_copy(q, out, accum)
        spec = None
        if split:
            spec = np.empty((self.height, self.width, 3), np.float32)
            cl.enqueue_copy(q, spec, self._b_out["accum_spec"])
        rays = np.empty(self.width * self.height, np.uint32)
        cl.enqueue_copy(q, rays, self._b_out["rays"])
        q.finish()
        self.last_rays = int(rays.sum(dtype=np.int64))
        if split:
            return out / np.float32(spp), spec / np.float32(spp)
        return out / np.float32(spp)

    def render_split(self, frame_index: int, spp: int = 1, reshade_block: int = 0):
        """(frame, specular, specular_albedo): `render`'s frame, the specular part of its colour ((H,W,3),
        `render_color(split=True)`) and the albedo that part is demodulated by ((H,W,3): metal F0, the
        glossy coat's F0, 0 on diffuse surfaces and misses). The diffuse part is ``frame.color - specular``
        (with the emission), its albedo ``frame.gbuffer.albedo - specular_albedo``."""
        frame, spec = self._render(frame_index, spp, reshade_block, split=True)
        table = np.zeros((len(self.scene.objects) + 1, 3), np.float32)
        for i, o in enumerate(self.scene.objects):
            m = o.material
            table[i + 1] = m.albedo if m.kind == "metal" else (m.specular,) * 3 if m.kind == "glossy" else 0.0
        return frame, spec, table[frame.gbuffer.object_id]

    def _assemble(self, frame_index: int, color: np.ndarray, host: dict, reshade=None) -> Frame:
        h, w = self.height, self.width
        g = GBuffer(normal=host["normal"].reshape(h, w, 3), depth=host["depth"].reshape(h, w),
                    albedo=host["albedo"].reshape(h, w, 3), position=host["position"].reshape(h, w, 3),
                    object_id=host["object_id"].reshape(h, w), motion=host["motion"].reshape(h, w, 2),
                    emission=host["emission"].reshape(h, w, 3))
        return Frame(color, g, index=int(frame_index), reshade=reshade)

    def describe(self) -> str:
        return (f"{self.scene.name}: {self.n_triangles} triangles, {self.n_nodes} 4-wide BVH nodes, "
                f"{len(self._groups)} instances, {self.n_lights} emitter triangles, "
                f"{self.width}x{self.height}, depth {self.max_depth}")
