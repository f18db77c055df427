/* Path tracer: a G-buffer from one primary ray per pixel, through the pixel centre or through colour
 * sample 0's jittered point (trace_gbuffer), and jittered path samples accumulated into a radiance
 * buffer (trace_paths); trace_reshade traces chosen samples of a frame again through the previous
 * frame's scene (true temporal gradients). Layouts: trace_common.h.
 *
 * Integrator (one sample): next-event estimation to emissive triangles + BSDF sampling, combined
 * with the power heuristic; Russian roulette from bounce `rr_depth`; at most `max_depth` bounces,
 * so a white furnace of albedo a and emission E gives E·(1 + a + ... + a^max_depth).
 */
#include "trace_common.h"
#include "trace_bvh.h"
#include "trace_bsdf.h"

#define SCENE_ARGS                                                                             \
    __global const float4 *nodes, __global const float4 *packs, __global const float4 *tris,   \
        __global const float4 *tnorm, __global const int2 *tinfo, __global const float4 *mats, \
        __global const float4 *inst, int n_inst
#define SCENE nodes, packs, inst, n_inst

typedef struct {
    float3 p;  /* world position */
    float3 ng; /* geometric normal facing the incoming ray */
    float3 ns; /* shading normal, same side as ng */
    int mat;
    int object;
} Surface;

inline Surface surface_at(SCENE_ARGS, Hit h, float3 o, float3 d)
{
    Surface s;
    __global const float4 *w2o = inst + INST_STRIDE * h.inst;
    s.p = o + h.t * d;
    float3 e1 = tris[3 * h.tri + 1].xyz, e2 = tris[3 * h.tri + 2].xyz;
    s.ng = xform_normal(w2o, cross(e1, e2));
    float w = 1.0f - h.u - h.v;
    float3 n = w * tnorm[3 * h.tri].xyz + h.u * tnorm[3 * h.tri + 1].xyz + h.v * tnorm[3 * h.tri + 2].xyz;
    s.ns = xform_normal(w2o, n);
    if (dot(s.ng, d) > 0.0f)
        s.ng = -s.ng;
    if (dot(s.ns, s.ng) < 0.0f)
        s.ns = -s.ns;
    int2 info = tinfo[h.tri];
    s.mat = info.x;
    s.object = info.y;
    return s;
}

inline float3 sky(float3 d, float4 zenith, float4 horizon)
{
    float t = clamp(d.y, 0.0f, 1.0f);
    return mix(horizon.xyz, zenith.xyz, t);
}

inline float3 offset_origin(float3 p, float3 n)
{
    float m = fmax(fmax(fabs(p.x), fabs(p.y)), fabs(p.z));
    return p + n * (RAY_EPS * (1.0f + m));
}

inline float power_heuristic(float a, float b)
{
    float a2 = a * a, b2 = b * b;
    return a2 / fmax(a2 + b2, 1e-30f);
}

/* One primary ray per pixel: through the pixel centre, or (jitter != 0) through the same jittered
 * point as colour sample 0 of trace_paths, so that a 1-spp frame's G-buffer describes the surface its
 * colour sample saw (as a renderer's 1-sample AOVs do). Motion is from that point. */
__kernel void trace_gbuffer(SCENE_ARGS, __global const float4 *cam, int width, int height, float4 sky_zenith,
                            float4 sky_horizon, uint seed, uint frame, int jitter, __global float *depth,
                            __global float *normal, __global float *albedo, __global float *position,
                            __global float *emission, __global uint *object_id, __global float *motion)
{
    int x = get_global_id(0), y = get_global_id(1);
    if (x >= width || y >= height)
        return;
    int pix = y * width + x;
    float2 centre = (float2)(x + 0.5f, y + 0.5f);
    if (jitter) {
        uint rng = rng_init(seed, frame, (uint)pix, 0u, 0u); /* trace_paths' bounce-0 stream of sample 0 */
        float jx = rng_next(&rng), jy = rng_next(&rng);
        centre = (float2)(x + jx, y + jy);
    }
    float3 o = cam[0].xyz;
    float3 d = camera_dir(cam, centre.x, centre.y, width, height);
    Hit h;
    float2 prev = centre;
    if (!scene_intersect(SCENE, o, d, INFINITY, &h, false)) {
        depth[pix] = INFINITY;
        vstore3((float3)(0.0f), pix, normal);
        vstore3((float3)(0.0f), pix, albedo);
        vstore3((float3)(0.0f), pix, position);
        vstore3(sky(d, sky_zenith, sky_horizon), pix, emission);
        object_id[pix] = 0u;
        /* the sky is at infinity: only the camera's rotation moves it */
        if (!camera_project_dir(cam + 4, d, width, height, &prev))
            prev = (float2)(-1e4f, -1e4f);
        vstore2(prev - centre, pix, motion);
        return;
    }
    Surface s = surface_at(nodes, packs, tris, tnorm, tinfo, mats, inst, n_inst, h, o, d);
    Material m = load_material(mats, s.mat);
    depth[pix] = dot(s.p - o, cam[3].xyz);
    vstore3(s.ns, pix, normal);
    vstore3(gbuffer_albedo(m), pix, albedo);
    vstore3(s.p, pix, position);
    vstore3(m.emission, pix, emission);
    object_id[pix] = (uint)s.object;
    /* exact motion: object space of this frame -> world of the previous frame -> previous camera */
    __global const float4 *in = inst + INST_STRIDE * h.inst;
    float3 p_prev = xform_point(in + 3, xform_point(in, s.p));
    if (!camera_project_dir(cam + 4, p_prev - cam[4].xyz, width, height, &prev))
        prev = (float2)(-1e4f, -1e4f);
    vstore2(prev - centre, pix, motion);
}

/* one path sample through image point (px, py). With `split`, *spec gets the part of the radiance that
 * left the first hit by its microfacet lobe (metal, the glossy coat): next-event estimation there by the
 * lobe's part of f, everything after it by the lobe's share of the first BSDF sample's weight (per
 * channel; an unbiased split of the one-sample lobe mixture). The rest, emission included, is diffuse. */
inline float3 radiance(SCENE_ARGS, __global const float4 *lights, __global const float *lcdf,
                       __global const float *tlpdf, int n_lights, float4 sky_zenith, float4 sky_horizon, float3 o,
                       float3 d, int max_depth, int rr_depth, uint rng_base, uint *n_rays, int split, float3 *spec)
{
    float3 L = (float3)(0.0f), beta = (float3)(1.0f), share = (float3)(0.0f);
    Hit h;
    *n_rays += 1u;
    if (!scene_intersect(SCENE, o, d, INFINITY, &h, false))
        return sky(d, sky_zenith, sky_horizon);
    Surface s = surface_at(nodes, packs, tris, tnorm, tinfo, mats, inst, n_inst, h, o, d);
    Material m = load_material(mats, s.mat);
    L += m.emission; /* bounce 0: seen directly */
    for (int depth = 1; depth <= max_depth; ++depth) {
        uint rng = pcg_hash(rng_base + (uint)depth);
        float3 t, b;
        onb(s.ns, &t, &b);
        float3 wo_w = -d;
        float3 wo = (float3)(dot(wo_w, t), dot(wo_w, b), dot(wo_w, s.ns));
        float3 origin = offset_origin(s.p, s.ng);

        /* 1. next-event estimation: one point on one emitter, MIS-weighted against the BSDF */
        if (n_lights > 0) {
            float ul = rng_next(&rng), u1 = rng_next(&rng), u2 = rng_next(&rng);
            int lo = 0, hi = n_lights - 1;
            while (lo < hi) {
                int mid = (lo + hi) >> 1;
                if (lcdf[mid] <= ul)
                    lo = mid + 1;
                else
                    hi = mid;
            }
            float4 lv0 = lights[3 * lo];
            float3 le1 = lights[3 * lo + 1].xyz, le2 = lights[3 * lo + 2].xyz;
            int ltri = as_int(lv0.w);
            float su = sqrt(u1);
            float3 lp = lv0.xyz + le1 * (su * (1.0f - u2)) + le2 * (su * u2);
            float3 ln = normalize(cross(le1, le2));
            float3 to = lp - origin;
            float dist2 = dot(to, to);
            float dist = sqrt(dist2);
            float3 wi_w = to / dist;
            float cos_l = fabs(dot(ln, wi_w));
            float3 wi = (float3)(dot(wi_w, t), dot(wi_w, b), dot(wi_w, s.ns));
            if (cos_l > 1e-6f && dot(wi_w, s.ng) > 0.0f && wi.z > 0.0f) {
                float pdf_b;
                float3 f_spec;
                float3 f = bsdf_eval_split(m, wo, wi, &pdf_b, &f_spec);
                float pdf_l = tlpdf[ltri] * dist2 / cos_l;
                if (pdf_b > 0.0f && pdf_l > 0.0f) {
                    Hit sh;
                    *n_rays += 1u;
                    if (!scene_intersect(SCENE, origin, wi_w, dist * (1.0f - 1e-3f), &sh, true)) {
                        float3 le = load_material(mats, tinfo[ltri].x).emission;
                        /* L's statement as it always was: a change here would change the fused
                         * multiply-adds the compiler makes, so the colour's last bits */
                        L += beta * f * le * (wi.z * power_heuristic(pdf_l, pdf_b) / pdf_l);
                        if (split)
                            *spec += (depth == 1 ? beta * f_spec : beta * f * share) * le *
                                     (wi.z * power_heuristic(pdf_l, pdf_b) / pdf_l);
                    }
                }
            }
        }

        /* 2. continue the path by sampling the BSDF */
        float u0 = rng_next(&rng), u1 = rng_next(&rng), u2 = rng_next(&rng);
        float3 wi;
        float pdf_b;
        float3 w;
        if (split && depth == 1)
            w = bsdf_sample_split(m, wo, u0, u1, u2, &wi, &pdf_b, &share);
        else
            w = bsdf_sample(m, wo, u0, u1, u2, &wi, &pdf_b);
        if (!(pdf_b > 0.0f))
            break;
        d = normalize(wi.x * t + wi.y * b + wi.z * s.ns);
        if (dot(d, s.ng) <= 0.0f)
            break; /* shading normal sent it below the surface */
        beta *= w;
        o = origin;
        *n_rays += 1u;
        if (!scene_intersect(SCENE, o, d, INFINITY, &h, false)) {
            L += beta * sky(d, sky_zenith, sky_horizon);
            if (split)
                *spec += beta * share * sky(d, sky_zenith, sky_horizon);
            break;
        }
        s = surface_at(nodes, packs, tris, tnorm, tinfo, mats, inst, n_inst, h, o, d);
        m = load_material(mats, s.mat);

        /* 3. emission found by the BSDF sample, MIS-weighted against next-event estimation */
        if (m.emission.x > 0.0f || m.emission.y > 0.0f || m.emission.z > 0.0f) {
            float cos_l = fabs(dot(s.ng, d));
            float pdf_l = tlpdf[h.tri] * h.t * h.t / fmax(cos_l, 1e-12f);
            L += beta * m.emission * power_heuristic(pdf_b, pdf_l);
            if (split)
                *spec += beta * share * m.emission * power_heuristic(pdf_b, pdf_l);
        }

        /* 4. Russian roulette on the path throughput */
        if (depth >= rr_depth) {
            float q = fmin(fmax(fmax(beta.x, beta.y), beta.z), 0.95f);
            if (rng_next(&rng) >= q)
                break;
            beta /= q;
        }
    }
    return L;
}

/* The primary ray of sample `sample` of pixel (x, y): its jitter from the bounce-0 stream (the
 * direction into *d), and the base of the bounce streams b >= 1, pcg_hash(base + b), returned. */
inline uint primary_ray(__global const float4 *cam, int width, int height, uint seed, uint frame, int x, int y,
                        uint sample, float3 *d)
{
    uint rng = rng_init(seed, frame, (uint)(y * width + x), sample, 0u);
    float jx = rng_next(&rng), jy = rng_next(&rng);
    *d = camera_dir(cam, x + jx, y + jy, width, height);
    return pcg_hash(rng);
}

/* Sample `sample` of pixel (x, y). trace_paths and trace_reshade both call it, so a re-shaded sample
 * takes exactly the random numbers and primary ray of the frame's own sample. */
inline float3 pixel_sample(SCENE_ARGS, __global const float4 *lights, __global const float *lcdf,
                           __global const float *tlpdf, int n_lights, __global const float4 *cam, int width, int height,
                           float4 sky_zenith, float4 sky_horizon, uint seed, uint frame, int x, int y, uint sample,
                           int max_depth, int rr_depth, uint *n_rays, int split, float3 *spec)
{
    float3 d;
    uint base = primary_ray(cam, width, height, seed, frame, x, y, sample, &d);
    return radiance(nodes, packs, tris, tnorm, tinfo, mats, inst, n_inst, lights, lcdf, tlpdf, n_lights, sky_zenith,
                    sky_horizon, cam[0].xyz, d, max_depth, rr_depth, base, n_rays, split, spec);
}

__kernel void trace_paths(SCENE_ARGS, __global const float4 *lights, __global const float *lcdf,
                          __global const float *tlpdf, int n_lights, __global const float4 *cam, int width, int height,
                          float4 sky_zenith, float4 sky_horizon, uint seed, uint frame, int sample0, int n_samples,
                          int max_depth, int rr_depth, __global float *accum, __global uint *ray_count, int split,
                          __global float *accum_spec)
{
    int x = get_global_id(0), y = get_global_id(1);
    if (x >= width || y >= height)
        return;
    int pix = y * width + x;
    float3 sum = vload3(pix, accum);
    float3 sum_spec = split ? vload3(pix, accum_spec) : (float3)(0.0f);
    uint n_rays = 0u;
    for (int k = 0; k < n_samples; ++k) {
        float3 spec = (float3)(0.0f);
        float3 L = pixel_sample(nodes, packs, tris, tnorm, tinfo, mats, inst, n_inst, lights, lcdf, tlpdf, n_lights,
                                cam, width, height, sky_zenith, sky_horizon, seed, frame, x, y, (uint)(sample0 + k),
                                max_depth, rr_depth, &n_rays, split, &spec);
        if (isfinite(L.x) && isfinite(L.y) && isfinite(L.z)) {
            const float3 l = fmax(L, (float3)(0.0f));
            sum += l;
            sum_spec += clamp(spec, (float3)(0.0f), l); /* the same sample's specular part (never above it) */
        }
    }
    vstore3(sum, pix, accum);
    if (split) /* the specular part of accum (radiance()'s split) */
        vstore3(sum_spec, pix, accum_spec);
    ray_count[pix] += n_rays; /* rays traced (primary, bounce and shadow), for benchmarks */
}

/* Re-shading for true temporal gradients (A-SVGF, Schied et al. 2018; our variant: docs/design.md
 * §4.6): sample 0 of each listed pixel of this frame -- its jitter, its random numbers, this frame's
 * camera -- traced again through the *previous* frame's scene (`inst`, `lights`, `lcdf`, `tlpdf` of
 * frame - 1). Where nothing but the camera moved the result equals the frame's own sample bit for
 * bit; where a light or an object moved the difference is the change, without the sampling noise
 * that hides it in a block mean. One work-item per entry of `pixels` (a pixel index, or -1: none,
 * written as 0); `out` gets 3 floats per entry (negative or non-finite radiance as 0, like
 * trace_paths' accumulation). */
__kernel void trace_reshade(SCENE_ARGS, __global const float4 *lights, __global const float *lcdf,
                            __global const float *tlpdf, int n_lights, __global const float4 *cam, int width,
                            int height, float4 sky_zenith, float4 sky_horizon, uint seed, uint frame, int max_depth,
                            int rr_depth, __global const int *pixels, int count, __global float *out)
{
    int i = get_global_id(0);
    if (i >= count)
        return;
    int pix = pixels[i];
    float3 L = (float3)(0.0f);
    if (pix >= 0 && pix < width * height) {
        uint n_rays = 0u;
        float3 spec;
        L = pixel_sample(nodes, packs, tris, tnorm, tinfo, mats, inst, n_inst, lights, lcdf, tlpdf, n_lights, cam,
                         width, height, sky_zenith, sky_horizon, seed, frame, pix % width, pix / width, 0u, max_depth,
                         rr_depth, &n_rays, 0, &spec);
        if (!(isfinite(L.x) && isfinite(L.y) && isfinite(L.z)))
            L = (float3)(0.0f);
        L = fmax(L, (float3)(0.0f));
    }
    vstore3(L, i, out);
}
