/* Shared maths of the path tracer (kernels/trace.cl): random numbers, buffer layouts, camera.
 *
 * Buffer layouts (written by tracer/pathtracer.py):
 *   nodes  float4[WIDE_ROWS*N]  4-wide nodes: children's lo.x, lo.y, lo.z, hi.x, hi.y, hi.z (SoA),
 *                       child codes (int bits: >= 0 inner node, < 0 leaf -(1 + (packet << 2 | count)))
 *   packs  float4[PACKET_ROWS*P]  4 triangles SoA: v0.xyz, e1.xyz, e2.xyz rows, triangle indices
 *   tris   float4[3*T]  v0, e1 = v1-v0, e2 = v2-v0 (object space of the owning instance)
 *   tnorm  float4[3*T]  shading normals at v0, v1, v2 (object space)
 *   tinfo  int2[T]      (material index, object id >= 1)
 *   mats   float4[3*M]  (albedo.rgb, kind), (emission.rgb, GGX alpha), (specular F0, 0, 0, 0)
 *   inst   float4[INST_STRIDE*I]  world->object rows 0..2 (this frame), previous frame's
 *                       object->world rows 3..5, world bounds lo (w: root node as int bits), hi
 *   lights float4[3*L]  world-space emitter triangles v0 (w: triangle index as int bits), e1, e2
 *   lcdf   float[L]     cumulative selection probability (proportional to area x luminance)
 *   tlpdf  float[T]     area density of next-event estimation choosing a point on triangle t
 *   cam    float4[8]    this frame: eye, right*tan_x, up*tan_y, forward; then the previous frame's
 */
#ifndef TRACE_COMMON_H
#define TRACE_COMMON_H

#define PI_F 3.14159265358979f
#define INST_STRIDE 8
#define WIDE_ROWS 7
#define PACKET_ROWS 10
#define STACK_SIZE 64
#define RAY_EPS 1e-4f

/* ---- random numbers: a PCG hash per (seed, frame, pixel, sample, bounce), then a PCG stream ---- */
inline uint pcg_hash(uint v)
{
    uint state = v * 747796405u + 2891336453u;
    uint word = ((state >> ((state >> 28u) + 4u)) ^ state) * 277803737u;
    return (word >> 22u) ^ word;
}

inline uint rng_init(uint seed, uint frame, uint pixel, uint sample, uint bounce)
{
    return pcg_hash(bounce + pcg_hash(sample + pcg_hash(pixel + pcg_hash(frame + pcg_hash(seed)))));
}

/* uniform in [0, 1) */
inline float rng_next(uint *state)
{
    *state = pcg_hash(*state);
    return (float)(*state >> 8) * (1.0f / 16777216.0f);
}

/* ---- small vector helpers ---- */
inline float3 ld3(__global const float4 *a, int i) { return a[i].xyz; }

inline float3 xform_point(__global const float4 *rows, float3 p)
{
    return (float3)(dot(rows[0].xyz, p) + rows[0].w, dot(rows[1].xyz, p) + rows[1].w, dot(rows[2].xyz, p) + rows[2].w);
}

inline float3 xform_vector(__global const float4 *rows, float3 v)
{
    return (float3)(dot(rows[0].xyz, v), dot(rows[1].xyz, v), dot(rows[2].xyz, v));
}

/* normal from object to world: transpose of the world->object linear part */
inline float3 xform_normal(__global const float4 *w2o, float3 n)
{
    return normalize(n.x * w2o[0].xyz + n.y * w2o[1].xyz + n.z * w2o[2].xyz);
}

inline float luminance3(float3 c) { return 0.2126f * c.x + 0.7152f * c.y + 0.0722f * c.z; }

/* orthonormal basis around unit n (Duff et al. 2017) */
inline void onb(float3 n, float3 *t, float3 *b)
{
    float s = n.z >= 0.0f ? 1.0f : -1.0f;
    float a = -1.0f / (s + n.z);
    float c = n.x * n.y * a;
    *t = (float3)(1.0f + s * n.x * n.x * a, s * c, -s * n.x);
    *b = (float3)(c, s + n.y * n.y * a, -n.y);
}

/* ---- camera ---- */
/* direction through image point (px, py) in pixels (row 0 at the top) */
inline float3 camera_dir(__global const float4 *cam, float px, float py, int width, int height)
{
    float sx = px / (float)width * 2.0f - 1.0f;
    float sy = 1.0f - py / (float)height * 2.0f;
    return normalize(cam[3].xyz + sx * cam[1].xyz + sy * cam[2].xyz);
}

/* pixel position of view-space offset d = p - eye; returns false if behind the camera */
inline bool camera_project_dir(__global const float4 *cam, float3 d, int width, int height, float2 *px)
{
    float f = dot(d, cam[3].xyz);
    if (!(f > 1e-6f))
        return false;
    float3 r = cam[1].xyz, u = cam[2].xyz;
    float sx = dot(d, r) / (dot(r, r) * f); /* r = right * tan_x: dot(d, right) / (tan_x f) */
    float sy = dot(d, u) / (dot(u, u) * f);
    *px = (float2)((sx + 1.0f) * 0.5f * (float)width, (1.0f - sy) * 0.5f * (float)height);
    return true;
}

#endif
