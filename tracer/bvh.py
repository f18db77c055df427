"""Bounding volume hierarchy over triangles: binned SAH build on the host (numpy).

The build makes a binary tree: node ``i`` has bounds ``lo[i]``, ``hi[i]``; ``count[i] > 0`` is a
leaf holding triangles ``first[i] .. first[i]+count[i]-1`` of the reordered triangle list; otherwise
its children are nodes ``first[i]`` and ``first[i] + 1``. Node 0 is the root. The SAH prices a leaf
by its packets of `PACKET` triangles (the kernel tests 4 triangles at once).

`collapse4` turns it into what ``kernels/trace_bvh.h`` traverses: 4-wide nodes whose child boxes
are stored as SoA float4 rows, and leaves of 4-triangle SoA packets (see `Wide`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BINS = 16
MAX_LEAF = 8
PACKET = 4  # triangles tested together by the kernel
TRAVERSAL_COST = 1.0  # relative to one triangle test
INTERSECT_COST = 1.0


@dataclass(frozen=True)
class BVH:
    lo: np.ndarray  # (N,3) float32
    hi: np.ndarray  # (N,3) float32
    first: np.ndarray  # (N,) int32: first triangle (leaf) or left child (interior)
    count: np.ndarray  # (N,) int32: triangles in a leaf, 0 for interior nodes
    order: np.ndarray  # (T,) int64: triangle index (input order) of each reordered slot

    @property
    def nodes(self) -> int:
        return len(self.count)

    def depth(self) -> int:
        d = np.zeros(self.nodes, int)
        for i in range(self.nodes):
            if self.count[i] == 0:
                d[self.first[i]] = d[self.first[i] + 1] = d[i] + 1
        return int(d.max()) + 1

    def sah_cost(self) -> float:
        """SAH cost of the tree relative to the root's area (lower is better)."""
        ext = self.hi - self.lo
        area = 2 * (ext[:, 0] * ext[:, 1] + ext[:, 1] * ext[:, 2] + ext[:, 2] * ext[:, 0])
        root = max(float(area[0]), 1e-30)
        inner = self.count == 0
        packets = -(-self.count // PACKET)
        return float((TRAVERSAL_COST * area[inner].sum() + INTERSECT_COST * (area * packets).sum()) / root)


def _area(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    e = np.maximum(hi - lo, 0.0)
    return 2.0 * (e[..., 0] * e[..., 1] + e[..., 1] * e[..., 2] + e[..., 2] * e[..., 0])


def build(triangles: np.ndarray, bins: int = BINS, max_leaf: int = MAX_LEAF) -> BVH:
    """Binned-SAH BVH over `triangles` (T,3,3). Leaves hold at most `max_leaf` triangles."""
    tri = np.asarray(triangles, dtype=np.float64)
    if tri.ndim != 3 or tri.shape[1:] != (3, 3) or len(tri) == 0:
        raise ValueError(f"triangles: expected (T,3,3) with T >= 1, got {tri.shape}")
    tlo, thi = tri.min(axis=1), tri.max(axis=1)
    cen = (tlo + thi) * 0.5
    n_tri = len(tri)
    cap = 2 * n_tri
    lo = np.zeros((cap, 3))
    hi = np.zeros((cap, 3))
    first = np.zeros(cap, np.int64)
    count = np.zeros(cap, np.int64)
    order_out = []
    n_nodes = 1
    n_placed = 0
    stack = [(0, np.arange(n_tri))]
    while stack:
        node, idx = stack.pop()
        lo[node], hi[node] = tlo[idx].min(axis=0), thi[idx].max(axis=0)
        split = _split(idx, tlo, thi, cen, bins) if len(idx) > 1 else None
        leaf_cost = INTERSECT_COST * -(-len(idx) // PACKET)
        if split is not None:
            cost, left, right = split
            # relative SAH: cost already divided by the node's area
            if cost >= leaf_cost and len(idx) <= max_leaf:
                split = None
        elif len(idx) > max_leaf:  # degenerate centroids: split in half by index
            half = len(idx) // 2
            split = (0.0, idx[:half], idx[half:])
        if split is None:
            first[node] = n_placed
            count[node] = len(idx)
            order_out.append(idx)
            n_placed += len(idx)
            continue
        _, left, right = split
        first[node] = n_nodes
        count[node] = 0
        stack.append((n_nodes + 1, right))
        stack.append((n_nodes, left))
        n_nodes += 2
    order = np.concatenate(order_out)
    return BVH(lo[:n_nodes].astype(np.float32), hi[:n_nodes].astype(np.float32),
               first[:n_nodes].astype(np.int32), count[:n_nodes].astype(np.int32), order)


def _split(idx, tlo, thi, cen, bins):
    """Best binned-SAH split of triangles `idx`: (cost / node area, left idx, right idx) or None."""
    c = cen[idx]
    cmin, cmax = c.min(axis=0), c.max(axis=0)
    ext = cmax - cmin
    node_area = _area(tlo[idx].min(axis=0), thi[idx].max(axis=0))
    if node_area <= 0 or ext.max() <= 0:
        return None
    best = (np.inf, -1, -1)
    bin_of = {}
    for axis in range(3):
        if ext[axis] <= 0:
            continue
        b = np.minimum(((c[:, axis] - cmin[axis]) / ext[axis] * bins).astype(np.int64), bins - 1)
        bin_of[axis] = b
        cnt = np.bincount(b, minlength=bins)
        srt = np.argsort(b, kind="stable")
        nz = np.flatnonzero(cnt)
        starts = np.concatenate([[0], np.cumsum(cnt[nz])[:-1]])
        blo = np.full((bins, 3), np.inf)
        bhi = np.full((bins, 3), -np.inf)
        blo[nz] = np.minimum.reduceat(tlo[idx][srt], starts, axis=0)
        bhi[nz] = np.maximum.reduceat(thi[idx][srt], starts, axis=0)
        # prefix (left of split k: bins < k+1) and suffix sweeps
        llo, lhi = np.minimum.accumulate(blo, axis=0), np.maximum.accumulate(bhi, axis=0)
        rlo = np.minimum.accumulate(blo[::-1], axis=0)[::-1]
        rhi = np.maximum.accumulate(bhi[::-1], axis=0)[::-1]
        lcnt = np.cumsum(cnt)[:-1]
        rcnt = n_r = len(idx) - lcnt
        la = np.where(lcnt > 0, _area(llo[:-1], lhi[:-1]), 0.0)
        ra = np.where(n_r > 0, _area(rlo[1:], rhi[1:]), 0.0)
        cost = TRAVERSAL_COST + INTERSECT_COST * (la * -(-lcnt // PACKET) + ra * -(-rcnt // PACKET)) / node_area
        cost = np.where((lcnt > 0) & (rcnt > 0), cost, np.inf)
        k = int(np.argmin(cost))
        if cost[k] < best[0]:
            best = (float(cost[k]), axis, k)
    if best[1] < 0:
        return None
    mask = bin_of[best[1]] <= best[2]
    return best[0], idx[mask], idx[~mask]



WIDE_ROWS = 7  # float4 rows per 4-wide node
EMPTY_LO, EMPTY_HI = 1e30, -1e30  # bounds of an unused child slot: no ray enters it


@dataclass(frozen=True)
class Wide:
    """A 4-wide BVH ready for the kernel.

    nodes: (N,7,4) float32. Rows 0..5 are lo.x, lo.y, lo.z, hi.x, hi.y, hi.z of the four children
    (SoA); row 6 holds the children as int bits: ``c >= 0`` an inner node, ``c < 0`` a leaf
    ``-(1 + (first_packet << 2 | packets))``. Unused slots have empty bounds.
    packets: (P,10,4) float32: rows v0.x, v0.y, v0.z, e1.x, e1.y, e1.z, e2.x, e2.y, e2.z for four
    triangles, row 9 their triangle slots (int bits; padding lanes are degenerate and never hit).
    """

    nodes: np.ndarray
    packets: np.ndarray

    def __len__(self) -> int:
        return len(self.nodes)


def collapse4(b: BVH, triangles: np.ndarray) -> Wide:
    """The 4-wide form of `b`; `triangles` (T,3,3) are in the tree's reordered slot order."""
    tri = np.asarray(triangles, dtype=np.float32)
    ext = b.hi.astype(np.float64) - b.lo.astype(np.float64)
    area = ext[:, 0] * ext[:, 1] + ext[:, 1] * ext[:, 2] + ext[:, 2] * ext[:, 0]
    packets: list[np.ndarray] = []

    def leaf_code(n: int) -> int:
        first, count = int(b.first[n]), int(b.count[n])
        start = len(packets)
        for k in range(first, first + count, PACKET):
            rows = np.arange(k, min(k + PACKET, first + count))
            p = np.zeros((10, 4), np.float32)
            t = tri[rows]
            v0, e1, e2 = t[:, 0], t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
            for j, a in enumerate((v0, e1, e2)):
                p[3 * j:3 * j + 3, :len(rows)] = a.T
            p[9] = np.zeros(4, np.int32).view(np.float32)
            p[9, :len(rows)] = rows.astype(np.int32).view(np.float32)
            packets.append(p)
        n_pk = len(packets) - start
        if n_pk > 3:
            raise ValueError(f"leaf of {count} triangles needs {n_pk} packets (at most 3)")
        return -(1 + (start << 2 | n_pk))

    # gather up to 4 children per wide node by opening the largest inner child
    order: list[tuple[int, list[int]]] = []
    todo = [0]
    while todo:
        n = todo.pop()
        kids = [n] if b.count[n] > 0 else [int(b.first[n]), int(b.first[n]) + 1]
        while len(kids) < 4:
            inner = [k for k in kids if b.count[k] == 0]
            if not inner:
                break
            k = max(inner, key=lambda i: area[i])
            kids.remove(k)
            kids += [int(b.first[k]), int(b.first[k]) + 1]
        order.append((n, kids))
        todo += [k for k in kids if b.count[k] == 0][::-1]
    index = {n: i for i, (n, _) in enumerate(order)}
    nodes = np.zeros((len(order), WIDE_ROWS, 4), np.float32)
    nodes[:, 0:3] = EMPTY_LO
    nodes[:, 3:6] = EMPTY_HI
    codes = np.zeros((len(order), 4), np.int32)
    for i, (_, kids) in enumerate(order):
        for j, k in enumerate(kids):
            nodes[i, 0:3, j] = b.lo[k]
            nodes[i, 3:6, j] = b.hi[k]
            codes[i, j] = leaf_code(k) if b.count[k] > 0 else index[k]
    nodes[:, 6] = codes.view(np.float32)
    return Wide(nodes, np.stack(packets) if packets else np.zeros((0, 10, 4), np.float32))
