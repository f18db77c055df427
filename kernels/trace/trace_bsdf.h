/* Materials (tracer/scene.py Material): Lambert, glossy (Lambert under a GGX dielectric coat), metal.
 *
 * Microfacet BRDF as in the course notes: f = F(i,h) G(i,o,h) D(h) / (4 (n.i)(n.o)) with the GGX
 * NDF D, Smith's separable shadowing-masking G = G1(i) G1(o) and Schlick's Fresnel
 * R(θ) = R0 + (1 - R0)(1 - cos θ)^5. Directions are in the local frame (z = shading normal), both
 * pointing away from the surface. Importance sampling draws visible normals (Heitz 2018), so the
 * sampled weight f·cos/pdf of the metal lobe is F·G1(i) <= 1.
 */
#ifndef TRACE_BSDF_H
#define TRACE_BSDF_H

#include "trace_common.h"

#define MAT_DIFFUSE 0
#define MAT_GLOSSY 1
#define MAT_METAL 2
/* lobe-selection probability bounds of the glossy material */
#define GLOSSY_PICK_MIN 0.1f
#define GLOSSY_PICK_MAX 0.9f

typedef struct {
    float3 albedo;
    float3 emission;
    int kind;
    float alpha; /* GGX alpha = roughness^2 */
    float spec;  /* normal-incidence reflectance of the glossy coat */
} Material;

inline Material load_material(__global const float4 *mats, int m)
{
    Material r;
    float4 a = mats[3 * m], b = mats[3 * m + 1], c = mats[3 * m + 2];
    r.albedo = a.xyz;
    r.kind = (int)a.w;
    r.emission = b.xyz;
    r.alpha = b.w;
    r.spec = c.x;
    return r;
}

/* the G-buffer albedo (docs/design.md §3.4): diffuse albedo; metal F0; glossy F0 + (1 - F0) albedo */
inline float3 gbuffer_albedo(Material m)
{
    if (m.kind == MAT_METAL)
        return m.albedo;
    if (m.kind == MAT_GLOSSY)
        return m.spec + (1.0f - m.spec) * m.albedo;
    return m.albedo;
}

inline float pow5(float x)
{
    float x2 = x * x;
    return x2 * x2 * x;
}

inline float3 fresnel_schlick(float3 f0, float c) { return f0 + (1.0f - f0) * pow5(1.0f - clamp(c, 0.0f, 1.0f)); }

inline float ggx_d(float a2, float cos_h)
{
    float t = cos_h * cos_h * (a2 - 1.0f) + 1.0f;
    return a2 / (PI_F * t * t);
}

/* Smith G1 for GGX: 2 cos / (cos + sqrt(a2 + (1 - a2) cos^2)) */
inline float ggx_g1(float a2, float c) { return 2.0f * c / (c + sqrt(a2 + (1.0f - a2) * c * c)); }

/* microfacet lobe: returns f, writes the VNDF pdf of wi */
inline float3 ggx_eval(float3 f0, float alpha, float3 wo, float3 wi, float *pdf)
{
    float3 h = normalize(wo + wi);
    float a2 = alpha * alpha;
    float d = ggx_d(a2, h.z);
    float g1o = ggx_g1(a2, wo.z), g1i = ggx_g1(a2, wi.z);
    *pdf = g1o * d / (4.0f * wo.z);
    return fresnel_schlick(f0, dot(wo, h)) * (d * g1o * g1i / (4.0f * wo.z * wi.z));
}

/* visible-normal sample (Heitz 2018, "Sampling the GGX distribution of visible normals") */
inline float3 ggx_sample_h(float alpha, float3 wo, float u1, float u2)
{
    float3 vh = normalize((float3)(alpha * wo.x, alpha * wo.y, wo.z));
    float lensq = vh.x * vh.x + vh.y * vh.y;
    float3 t1 = lensq > 0.0f ? (float3)(-vh.y, vh.x, 0.0f) * rsqrt(lensq) : (float3)(1.0f, 0.0f, 0.0f);
    float3 t2 = cross(vh, t1);
    float r = sqrt(u1), phi = 2.0f * PI_F * u2;
    float p1 = r * cos(phi), p2 = r * sin(phi);
    float s = 0.5f * (1.0f + vh.z);
    p2 = (1.0f - s) * sqrt(max(0.0f, 1.0f - p1 * p1)) + s * p2;
    float3 nh = p1 * t1 + p2 * t2 + sqrt(max(0.0f, 1.0f - p1 * p1 - p2 * p2)) * vh;
    return normalize((float3)(alpha * nh.x, alpha * nh.y, max(1e-6f, nh.z)));
}

inline float glossy_pick(Material m, float cos_o)
{
    float fs = m.spec + (1.0f - m.spec) * pow5(1.0f - cos_o);
    float fd = (1.0f - fs) * luminance3(m.albedo);
    return clamp(fs / max(fs + fd, 1e-6f), GLOSSY_PICK_MIN, GLOSSY_PICK_MAX);
}

/* f(wo, wi) (without the cosine) and the pdf of bsdf_sample producing wi; *f_spec gets the part of f
 * that is the microfacet lobe (all of it for metal, none for diffuse, the coat for glossy) */
inline float3 bsdf_eval_split(Material m, float3 wo, float3 wi, float *pdf, float3 *f_spec)
{
    *pdf = 0.0f;
    *f_spec = (float3)(0.0f);
    if (wo.z <= 0.0f || wi.z <= 0.0f)
        return (float3)(0.0f);
    if (m.kind == MAT_DIFFUSE) {
        *pdf = wi.z / PI_F;
        return m.albedo / PI_F;
    }
    if (m.kind == MAT_METAL) {
        *f_spec = ggx_eval(m.albedo, m.alpha, wo, wi, pdf);
        return *f_spec;
    }
    float ps = glossy_pick(m, wo.z), pdf_s;
    float3 fs = ggx_eval((float3)(m.spec), m.alpha, wo, wi, &pdf_s);
    float fo = m.spec + (1.0f - m.spec) * pow5(1.0f - wo.z);
    *pdf = ps * pdf_s + (1.0f - ps) * wi.z / PI_F;
    *f_spec = fs;
    return fs + (1.0f - fo) * m.albedo / PI_F;
}

inline float3 bsdf_eval(Material m, float3 wo, float3 wi, float *pdf)
{
    float3 f_spec;
    return bsdf_eval_split(m, wo, wi, pdf, &f_spec);
}

/* sample wi; returns f·cos/pdf (0 if the sample is invalid) and writes wi and its pdf, and the share of
 * the returned weight that is the microfacet lobe's (per channel, 0 where the weight is 0) */
inline float3 bsdf_sample_split(Material m, float3 wo, float u0, float u1, float u2, float3 *wi, float *pdf,
                                float3 *spec_share)
{
    *pdf = 0.0f;
    *spec_share = (float3)(0.0f);
    if (wo.z <= 0.0f)
        return (float3)(0.0f);
    bool spec = m.kind == MAT_METAL || (m.kind == MAT_GLOSSY && u0 < glossy_pick(m, wo.z));
    if (spec) {
        float3 h = ggx_sample_h(m.alpha, wo, u1, u2);
        *wi = 2.0f * dot(wo, h) * h - wo;
    } else {
        float r = sqrt(u1), phi = 2.0f * PI_F * u2;
        *wi = (float3)(r * cos(phi), r * sin(phi), sqrt(max(0.0f, 1.0f - u1)));
    }
    if ((*wi).z <= 0.0f)
        return (float3)(0.0f);
    float3 f_spec;
    float3 f = bsdf_eval_split(m, wo, *wi, pdf, &f_spec);
    if (!(*pdf > 0.0f))
        return (float3)(0.0f);
    *spec_share = select((float3)(0.0f), f_spec / f, f > 0.0f);
    return f * ((*wi).z / *pdf);
}

/* bsdf_sample_split without the share (inlined, the compiler drops its computation) */
inline float3 bsdf_sample(Material m, float3 wo, float u0, float u1, float u2, float3 *wi, float *pdf)
{
    float3 spec_share;
    return bsdf_sample_split(m, wo, u0, u1, u2, wi, pdf, &spec_share);
}

#endif
