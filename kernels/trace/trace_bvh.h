/* Ray queries: instances (linear list, world bounds) over per-instance 4-wide BVHs (tracer/bvh.py Wide). */
#ifndef TRACE_BVH_H
#define TRACE_BVH_H

#include "trace_common.h"

#define BARY_EPS 1e-6f

typedef struct {
    float t;    /* world distance (directions are unit in world space) */
    float u, v; /* barycentrics of v1, v2 */
    int tri;    /* global triangle index, -1 = miss */
    int inst;
} Hit;

inline float3 safe_inv(float3 d)
{
    float3 a = fabs(d);
    float3 s = (float3)(d.x < 0.0f ? -1e-30f : 1e-30f, d.y < 0.0f ? -1e-30f : 1e-30f, d.z < 0.0f ? -1e-30f : 1e-30f);
    return (float3)(1.0f, 1.0f, 1.0f) /
           (float3)(a.x > 1e-30f ? d.x : s.x, a.y > 1e-30f ? d.y : s.y, a.z > 1e-30f ? d.z : s.z);
}

/* entry distance of the slab test, or INFINITY */
inline float slab(float3 lo, float3 hi, float3 o, float3 inv, float tmax)
{
    float ax = (lo.x - o.x) * inv.x, bx = (hi.x - o.x) * inv.x;
    float ay = (lo.y - o.y) * inv.y, by = (hi.y - o.y) * inv.y;
    float az = (lo.z - o.z) * inv.z, bz = (hi.z - o.z) * inv.z;
    float tn = max(max(min(ax, bx), min(ay, by)), max(min(az, bz), 0.0f));
    float tf = min(min(max(ax, bx), max(ay, by)), min(max(az, bz), tmax));
    return tn <= tf ? tn : INFINITY;
}

/* four triangles of a packet (SoA rows, tracer/bvh.py Wide) against one ray; updates *h */
inline bool packet_hit(__global const float4 *pk, float3 o, float3 d, Hit *h)
{
    float4 e1x = pk[3], e1y = pk[4], e1z = pk[5], e2x = pk[6], e2y = pk[7], e2z = pk[8];
    float4 px = d.y * e2z - d.z * e2y, py = d.z * e2x - d.x * e2z, pz = d.x * e2y - d.y * e2x;
    float4 det = e1x * px + e1y * py + e1z * pz;
    float4 inv = 1.0f / det;
    float4 tx = o.x - pk[0], ty = o.y - pk[1], tz = o.z - pk[2];
    float4 u = (tx * px + ty * py + tz * pz) * inv;
    float4 qx = ty * e1z - tz * e1y, qy = tz * e1x - tx * e1z, qz = tx * e1y - ty * e1x;
    float4 v = (d.x * qx + d.y * qy + d.z * qz) * inv;
    float4 t = (e2x * qx + e2y * qy + e2z * qz) * inv;
    /* a slightly widened barycentric test closes cracks along shared edges (rounding) */
    int4 ok =
        (det != 0.0f) & (u >= -BARY_EPS) & (v >= -BARY_EPS) & (u + v <= 1.0f + BARY_EPS) & (t > 0.0f) & (t < h->t);
    if (!any(ok))
        return false;
    t = select((float4)(INFINITY), t, ok);
    float tm = fmin(fmin(t.x, t.y), fmin(t.z, t.w));
    int lane = t.x == tm ? 0 : (t.y == tm ? 1 : (t.z == tm ? 2 : 3));
    float ua[4] = {u.x, u.y, u.z, u.w}, va[4] = {v.x, v.y, v.z, v.w};
    int4 ids = as_int4(pk[9]);
    int ia[4] = {ids.x, ids.y, ids.z, ids.w};
    h->t = tm;
    h->u = ua[lane];
    h->v = va[lane];
    h->tri = ia[lane];
    return true;
}

/* traverse one 4-wide BVH from wide node `root` with an object-space ray; any_hit: stop at the
 * first hit. Children are entered nearest first; popped nodes farther than the hit are skipped. */
inline bool bvh_traverse(__global const float4 *nodes, __global const float4 *packs, int root, float3 o, float3 d,
                         Hit *h, bool any_hit)
{
    float3 inv = safe_inv(d);
    /* near/far planes by the ray's direction signs: rows 0..2 are lo, 3..5 hi */
    int nx = inv.x >= 0.0f ? 0 : 3, ny = inv.y >= 0.0f ? 1 : 4, nz = inv.z >= 0.0f ? 2 : 5;
    int fx = 3 - nx, fy = 5 - ny, fz = 7 - nz;
    float4 ox = o.x * inv.x, oy = o.y * inv.y, oz = o.z * inv.z;
    int stack[STACK_SIZE];
    float stack_t[STACK_SIZE];
    int sp = 0;
    int node = root;
    bool found = false;
    for (;;) {
        if (node >= 0) {
            __global const float4 *nd = nodes + WIDE_ROWS * node;
            float4 tn = fmax(fmax(nd[nx] * inv.x - ox, nd[ny] * inv.y - oy), fmax(nd[nz] * inv.z - oz, 0.0f));
            float4 tf = fmin(fmin(nd[fx] * inv.x - ox, nd[fy] * inv.y - oy), fmin(nd[fz] * inv.z - oz, h->t));
            int4 hit = tn <= tf;
            if (any(hit)) {
                int4 ch = as_int4(nd[6]);
                float ta[4] = {tn.x, tn.y, tn.z, tn.w};
                int ca[4] = {ch.x, ch.y, ch.z, ch.w};
                int ha[4] = {hit.x, hit.y, hit.z, hit.w};
                /* insertion sort of the entered children by entry distance (any order for any_hit) */
                float st[4];
                int sc[4];
                int n = 0;
                for (int k = 0; k < 4; ++k) {
                    if (!ha[k])
                        continue;
                    int j = n++;
                    while (!any_hit && j > 0 && st[j - 1] > ta[k]) {
                        st[j] = st[j - 1];
                        sc[j] = sc[j - 1];
                        --j;
                    }
                    st[j] = ta[k];
                    sc[j] = ca[k];
                }
                for (int k = n - 1; k >= 1 && sp < STACK_SIZE; --k) {
                    stack_t[sp] = st[k];
                    stack[sp++] = sc[k];
                }
                node = sc[0];
                continue;
            }
        } else {
            int code = -node - 1;
            __global const float4 *pk = packs + PACKET_ROWS * (code >> 2);
            for (int k = 0; k < (code & 3); ++k) {
                if (packet_hit(pk + PACKET_ROWS * k, o, d, h)) {
                    found = true;
                    if (any_hit)
                        return true;
                }
            }
        }
        /* pop the next node that is still closer than the current hit */
        bool more = false;
        while (sp > 0) {
            --sp;
            if (stack_t[sp] < h->t) {
                node = stack[sp];
                more = true;
                break;
            }
        }
        if (!more)
            break;
    }
    return found;
}

/* closest hit (any_hit = false) or occlusion test (true) over every instance, world-space ray */
inline bool scene_intersect(__global const float4 *nodes, __global const float4 *packs, __global const float4 *inst,
                            int n_inst, float3 o, float3 d, float tmax, Hit *h, bool any_hit)
{
    h->t = tmax;
    h->tri = -1;
    h->inst = -1;
    float3 inv = safe_inv(d);
    for (int i = 0; i < n_inst; ++i) {
        __global const float4 *in = inst + INST_STRIDE * i;
        if (slab(in[6].xyz, in[7].xyz, o, inv, h->t) == INFINITY)
            continue;
        float3 oo = xform_point(in, o), dd = xform_vector(in, d);
        if (bvh_traverse(nodes, packs, as_int(in[6].w), oo, dd, h, any_hit)) {
            h->inst = i;
            if (any_hit)
                return true;
        }
    }
    return h->tri >= 0;
}

#endif
