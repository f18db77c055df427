/* Ray queries: instances (linear list, world bounds) over per-instance BVHs (tracer/bvh.py layout). */
#ifndef TRACE_BVH_H
#define TRACE_BVH_H

#include "trace_common.h"

typedef struct {
    float t;    /* world distance (directions are unit in world space) */
    float u, v; /* barycentrics of v1, v2 */
    int tri;    /* global triangle index, -1 = miss */
    int inst;
} Hit;

inline float3 safe_inv(float3 d) {
    float3 a = fabs(d);
    float3 s = (float3)(d.x < 0.0f ? -1e-30f : 1e-30f, d.y < 0.0f ? -1e-30f : 1e-30f,
                        d.z < 0.0f ? -1e-30f : 1e-30f);
    return (float3)(1.0f, 1.0f, 1.0f) / (float3)(a.x > 1e-30f ? d.x : s.x, a.y > 1e-30f ? d.y : s.y,
                                                 a.z > 1e-30f ? d.z : s.z);
}

/* entry distance of the slab test, or INFINITY */
inline float slab(float3 lo, float3 hi, float3 o, float3 inv, float tmax) {
    float ax = (lo.x - o.x) * inv.x, bx = (hi.x - o.x) * inv.x;
    float ay = (lo.y - o.y) * inv.y, by = (hi.y - o.y) * inv.y;
    float az = (lo.z - o.z) * inv.z, bz = (hi.z - o.z) * inv.z;
    float tn = max(max(min(ax, bx), min(ay, by)), max(min(az, bz), 0.0f));
    float tf = min(min(max(ax, bx), max(ay, by)), min(max(az, bz), tmax));
    return tn <= tf ? tn : INFINITY;
}

/* Moller-Trumbore; updates *h if closer than h->t */
inline bool tri_hit(__global const float4 *tris, int t, float3 o, float3 d, Hit *h) {
    float3 v0 = tris[3 * t].xyz, e1 = tris[3 * t + 1].xyz, e2 = tris[3 * t + 2].xyz;
    float3 pv = cross(d, e2);
    float det = dot(e1, pv);
    if (det == 0.0f) return false;
    float inv = 1.0f / det;
    float3 tv = o - v0;
    float u = dot(tv, pv) * inv;
    if (u < 0.0f || u > 1.0f) return false;
    float3 qv = cross(tv, e1);
    float v = dot(d, qv) * inv;
    if (v < 0.0f || u + v > 1.0f) return false;
    float tt = dot(e2, qv) * inv;
    if (!(tt > 0.0f && tt < h->t)) return false;
    h->t = tt;
    h->u = u;
    h->v = v;
    h->tri = t;
    return true;
}

/* traverse one BVH from `root` with an object-space ray; any_hit: stop at the first hit */
inline bool bvh_traverse(__global const float4 *nodes, __global const float4 *tris, int root, float3 o,
                         float3 d, Hit *h, bool any_hit) {
    float3 inv = safe_inv(d);
    int stack[STACK_SIZE];
    float stack_t[STACK_SIZE];
    int sp = 0;
    int node = root;
    bool found = false;
    if (slab(nodes[2 * root].xyz, nodes[2 * root + 1].xyz, o, inv, h->t) == INFINITY) return false;
    for (;;) {
        float4 a = nodes[2 * node], b = nodes[2 * node + 1];
        int first = as_int(a.w), count = as_int(b.w);
        if (count > 0) {
            for (int i = 0; i < count; ++i) {
                if (tri_hit(tris, first + i, o, d, h)) {
                    found = true;
                    if (any_hit) return true;
                }
            }
        } else {
            int c0 = first, c1 = first + 1;
            float t0 = slab(nodes[2 * c0].xyz, nodes[2 * c0 + 1].xyz, o, inv, h->t);
            float t1 = slab(nodes[2 * c1].xyz, nodes[2 * c1 + 1].xyz, o, inv, h->t);
            if (t1 < t0) {
                int ci = c0; c0 = c1; c1 = ci;
                float tt = t0; t0 = t1; t1 = tt;
            }
            if (t0 != INFINITY) {
                if (t1 != INFINITY && sp < STACK_SIZE) {
                    stack_t[sp] = t1;
                    stack[sp++] = c1;
                }
                node = c0;
                continue;
            }
        }
        /* pop the next node that is still closer than the current hit */
        bool more = false;
        while (sp > 0) {
            --sp;
            if (stack_t[sp] < h->t) { node = stack[sp]; more = true; break; }
        }
        if (!more) break;
    }
    return found;
}

/* closest hit (any_hit = false) or occlusion test (true) over every instance, world-space ray */
inline bool scene_intersect(__global const float4 *nodes, __global const float4 *tris,
                            __global const float4 *inst, int n_inst, float3 o, float3 d, float tmax,
                            Hit *h, bool any_hit) {
    h->t = tmax;
    h->tri = -1;
    h->inst = -1;
    float3 inv = safe_inv(d);
    for (int i = 0; i < n_inst; ++i) {
        __global const float4 *in = inst + INST_STRIDE * i;
        if (slab(in[6].xyz, in[7].xyz, o, inv, h->t) == INFINITY) continue;
        float3 oo = xform_point(in, o), dd = xform_vector(in, d);
        if (bvh_traverse(nodes, tris, as_int(in[6].w), oo, dd, h, any_hit)) {
            h->inst = i;
            if (any_hit) return true;
        }
    }
    return h->tri >= 0;
}

#endif
