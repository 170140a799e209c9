// Mesh shading under image-based lighting (and optional analytic lights).
// References:
//  [1] Ramamoorthi & Hanrahan 2001, "An Efficient Representation for Irradiance Environment Maps":
//      E(n) = sum_k E_k Y_k(n) with E_k = A_l L_k (the coefficients arrive already convolved).
//  [2] Karis 2013, "Real Shading in Unreal Engine 4": split-sum specular, prefiltered mips, BRDF LUT.
//  [3] Schlick 1994, "An Inexpensive BRDF Model for Physically-based Rendering": Fresnel.
//  [4] Sloan, Kautz & Snyder 2002, "Precomputed Radiance Transfer": diffuse shadowed transfer
//      L_o = albedo * sum_k T_k L_k with T_k = (1/pi) int V(w) max(n.w, 0) Y_k(w) dw (order 2, 9 terms).
//  [5] Blinn 1977, "Models of Light Reflection for Computer Synthesized Pictures": analytic lights.
//  [6] _shadow.glsl: the probe's sun as a disk light with a soft shadow map (render/sun.py, shadow.py);
//      the SH coefficients are then the probe's remainder without the sun.
//  [7] Khronos, glTF 2.0 specification, appendix B (metallic-roughness BRDF): F0 = mix(0.04, c, m),
//      c_diff = c (1 - m); textures: base colour (sRGB, decoded on the CPU), metallic (b) and roughness
//      (g), tangent-space normals (B = w N x T), occlusion (r: the image-based terms only), emissive.
// Defines: SH_ORDER (0..8), SH_NORMS, USE_BENT_NORMALS, USE_PRT, USE_SPECULAR, USE_IBL, USE_SUN,
//          USE_BASE_COLOR_MAP, USE_METALLIC_ROUGHNESS_MAP, USE_NORMAL_MAP, USE_OCCLUSION_MAP,
//          USE_EMISSIVE_MAP (each with <MAP>_UV1: read at the second set of texture coordinates, glTF's
//          texCoord 1, as the Khronos Sample Viewer's UVSet does), LIGHT_COUNT (0..8), OUTPUT_NORMAL (an AOV: world normal instead of radiance),
//          DIFFUSE_MODEL, MODEL_LOBES, MODEL_LIGHTS, SG_TABLE_ANGLES (a fitted lighting model: _model.glsl),
//          SHADOWED_LIGHTS (its lights with their own shadows: _model_shadows.glsl), MODEL_LIGHT_SPECULAR
//          (each of them a shadowed GGX highlight, beside the reflections of the probe without them).
#if defined VERTEX_SHADER
in vec3 in_position;
in vec3 in_normal;
in float in_ao;
in vec3 in_bent;
in vec3 in_t0;
in vec3 in_t1;
in vec3 in_t2;
in vec2 in_uv;
in vec2 in_uv1;
in vec3 in_color;
in vec4 in_tangent;
uniform mat4 u_model;
uniform mat3 u_normal_matrix;
uniform mat4 u_view_proj;
out vec3 v_world;
out vec3 v_normal;
out vec3 v_bent;
out float v_ao;
out vec3 v_t0;
out vec3 v_t1;
out vec3 v_t2;
out vec2 v_uv;
out vec2 v_uv1;
out vec3 v_color;
out vec4 v_tangent;
void main() {
    vec4 w = u_model * vec4(in_position, 1.0);
    v_world = w.xyz;
    v_normal = u_normal_matrix * in_normal;
    v_uv = in_uv;
    v_uv1 = in_uv1;
    v_color = in_color;
    v_tangent = vec4(mat3(u_model) * in_tangent.xyz, in_tangent.w);
    v_bent = u_normal_matrix * in_bent;
    v_ao = in_ao;
    v_t0 = in_t0; v_t1 = in_t1; v_t2 = in_t2;
    gl_Position = u_view_proj * w;
}
#elif defined FRAGMENT_SHADER
#include "_common.glsl"
#if defined(USE_SUN) || defined(SHADOWED_LIGHTS)
#include "_shadow.glsl"
#endif
#ifdef SHADOWED_LIGHTS
#include "_model_shadows.glsl"
#endif
in vec3 v_world;
in vec3 v_normal;
in vec3 v_bent;
in float v_ao;
in vec3 v_t0;
in vec3 v_t1;
in vec3 v_t2;
in vec2 v_uv;
in vec2 v_uv1;
in vec3 v_color;
in vec4 v_tangent;
out vec4 f_color;
#ifdef BASE_COLOR_MAP_UV1
#define BASE_COLOR_UV v_uv1
#else
#define BASE_COLOR_UV v_uv
#endif
#ifdef METALLIC_ROUGHNESS_MAP_UV1
#define METALLIC_ROUGHNESS_UV v_uv1
#else
#define METALLIC_ROUGHNESS_UV v_uv
#endif
#ifdef NORMAL_MAP_UV1
#define NORMAL_UV v_uv1
#else
#define NORMAL_UV v_uv
#endif
#ifdef OCCLUSION_MAP_UV1
#define OCCLUSION_UV v_uv1
#else
#define OCCLUSION_UV v_uv
#endif
#ifdef EMISSIVE_MAP_UV1
#define EMISSIVE_UV v_uv1
#else
#define EMISSIVE_UV v_uv
#endif
uniform vec3 u_eye;
uniform vec3 u_albedo;         // base colour factor [7]
uniform float u_specular;      // dielectric Schlick F0 (0: no specular lobe)
uniform float u_metallic;
uniform float u_roughness;
uniform vec3 u_emissive;
uniform float u_normal_scale;
uniform float u_occlusion_strength;
#ifdef USE_BASE_COLOR_MAP
uniform sampler2D u_base_color_map;
#endif
#ifdef USE_METALLIC_ROUGHNESS_MAP
uniform sampler2D u_metallic_roughness_map;
#endif
#ifdef USE_NORMAL_MAP
uniform sampler2D u_normal_map;
#endif
#ifdef USE_OCCLUSION_MAP
uniform sampler2D u_occlusion_map;
#endif
#ifdef USE_EMISSIVE_MAP
uniform sampler2D u_emissive_map;
#endif
uniform float u_ao_amount;     // 1: baked AO on, 0: off (a uniform, so the preview toggles it freely)
uniform float u_env_scale;
#ifdef SH_ORDER
uniform vec3 u_sh[SH_COUNT];   // irradiance coefficients E_k [1]
#endif
#ifdef DIFFUSE_MODEL
#include "_model.glsl"
#endif
#ifdef USE_PRT
uniform vec3 u_sh_radiance[9]; // radiance coefficients L_k, order 2 [4]
#endif
#ifdef USE_SPECULAR
#include "_env.glsl"
#ifdef ENV_ENCODING
uniform sampler2DArray u_env_specular;  // an encoded format, filtered after decoding (_env.glsl)
#else
uniform samplerCube u_env_specular;
#endif
uniform float u_specular_max_lod;
uniform sampler2D u_brdf_lut;
#endif
#if LIGHT_COUNT > 0
uniform vec4 u_light_position[LIGHT_COUNT];  // w = 0: direction towards the light; w = 1: a point
uniform vec3 u_light_radiance[LIGHT_COUNT];  // irradiance at normal incidence (directional), or intensity
uniform float u_shininess;
#endif

#ifdef USE_SPECULAR
// A distant disk light's GGX specular BRDF, D V F [2, 7] (glTF's height-correlated Smith V): times
// E (n.l) it is the light's highlight. The disk widens the lobe by about half its angular radius in
// half-vector space, and the spread of the normal across the pixel widens it too (geometric specular
// antialiasing, after Tokuyoshi & Kaplanyan 2019), so that a mirror's small, bright light is not missed
// between pixels. normal_spread: min(2 |fwidth(n)|^2, 0.18), taken in uniform control flow by the
// caller (derivatives inside a branch some pixels of a quad skip are undefined).
vec3 disk_specular(vec3 n, vec3 v, vec3 l, float tan_radius, float roughness, vec3 f0, float n_dot_v,
                   float normal_spread) {
    float n_dot_l = max(dot(n, l), 0.0);
    vec3 h = normalize(l + v);
    float n_dot_h = max(dot(n, h), 0.0);
    float v_dot_h = clamp(dot(v, h), 0.0, 1.0);  // pow of a negative rounding error is NaN
    float a = roughness * roughness;
    float a2 = min(a * a + 0.25 * tan_radius * tan_radius + normal_spread, 1.0);
    float t = n_dot_h * n_dot_h * (a2 - 1.0) + 1.0;
    float d = a2 / (PI * t * t);
    float vis = 0.5 / max(n_dot_l * sqrt(n_dot_v * n_dot_v * (1.0 - a2) + a2)
                          + n_dot_v * sqrt(n_dot_l * n_dot_l * (1.0 - a2) + a2), 1e-12);
    vec3 fresnel = f0 + (1.0 - f0) * pow(1.0 - v_dot_h, 5.0);
    return d * vis * fresnel;
}
#endif

void main() {
    vec3 n_geometric = normalize(v_normal);
    vec3 v = normalize(u_eye - v_world);
    float facing = 1.0;
    if (dot(n_geometric, v) < 0.0 && !gl_FrontFacing) facing = -1.0;  // open meshes: shade the side we see
    n_geometric *= facing;
#ifdef OUTPUT_NORMAL
    f_color = vec4(n_geometric, 1.0);
    return;
#else
    vec3 n = n_geometric;
#ifdef USE_NORMAL_MAP
    {
        // the tangent frame of [7], flipped with the normal on a back face
        vec3 t = v_tangent.xyz - n * dot(n, v_tangent.xyz);
        t = dot(t, t) > 1e-20 ? normalize(t) * facing : vec3(0.0);
        vec3 b = v_tangent.w * cross(n, t);
        vec3 tn = texture(u_normal_map, NORMAL_UV).xyz * 2.0 - 1.0;
        tn.xy *= u_normal_scale;
        vec3 mapped = tn.x * t + tn.y * b + tn.z * n;
        if (dot(t, t) > 0.0 && dot(mapped, mapped) > 1e-20) n = normalize(mapped);
    }
#endif
    vec3 base = u_albedo * v_color;
#ifdef USE_BASE_COLOR_MAP
    base *= texture(u_base_color_map, BASE_COLOR_UV).rgb;
#endif
    float metallic = u_metallic;
    float roughness = u_roughness;
#ifdef USE_METALLIC_ROUGHNESS_MAP
    vec4 mr = texture(u_metallic_roughness_map, METALLIC_ROUGHNESS_UV);
    roughness *= mr.g;
    metallic *= mr.b;
#endif
    float occlusion = 1.0;
#ifdef USE_OCCLUSION_MAP
    occlusion = 1.0 + u_occlusion_strength * (texture(u_occlusion_map, OCCLUSION_UV).r - 1.0);
#endif
    vec3 f0 = mix(vec3(u_specular), base, metallic);
    vec3 diffuse_color = base * ((1.0 - metallic) * (1.0 - u_specular));  // the rest is the specular lobe's
    float n_dot_v = clamp(dot(n, v), 1e-4, 1.0);
    vec3 color = vec3(0.0);
#ifdef USE_IBL
#if defined(USE_PRT)
    // transfer packed 3 per attribute: T_0..T_8 as (t0.xyz, t1.xyz, t2.xyz)
    float tk[9] = float[9](v_t0.x, v_t0.y, v_t0.z, v_t1.x, v_t1.y, v_t1.z, v_t2.x, v_t2.y, v_t2.z);
    vec3 shadowed = vec3(0.0);
    for (int k = 0; k < 9; ++k) shadowed += tk[k] * u_sh_radiance[k];
#ifdef SH_ORDER
    vec3 unshadowed = diffuse_color / PI * max(sh_eval(u_sh, n), vec3(0.0));
#else
    vec3 unshadowed = vec3(0.0);
#endif
    color += mix(unshadowed, diffuse_color * max(shadowed, vec3(0.0)), u_ao_amount) * (u_env_scale * occlusion);
#elif defined(SH_ORDER) || defined(DIFFUSE_MODEL)
#ifdef USE_BENT_NORMALS
    // the bake's bent normal moves the (mapped) normal as it moves the surface's
    vec3 n_diffuse = normalize(n + u_ao_amount * (normalize(v_bent) - n_geometric));
#else
    vec3 n_diffuse = n;
#endif
#ifdef DIFFUSE_MODEL
    vec3 irradiance = max(model_irradiance(n_diffuse), vec3(0.0));
#else
    vec3 irradiance = max(sh_eval(u_sh, n_diffuse), vec3(0.0));
#endif
    float ao = mix(1.0, v_ao, u_ao_amount);
    color += diffuse_color / PI * irradiance * (ao * u_env_scale * occlusion);
#endif
#ifdef SHADOWED_LIGHTS
    // the fitted model's lights: Lambert with their own shadows instead of AO, as the sun [6]
    float light_lit[SHADOWED_LIGHTS];
    model_light_cosines(v_world, n, n_geometric, light_lit);
    color += diffuse_color / PI * model_lights(light_lit) * u_env_scale;
#endif
#ifdef USE_SUN
    // the sun [6]: Lambert with its shadow instead of AO (the AO is the remainder's occlusion)
    float sun_cos = max(dot(n, u_sun_direction), 0.0);
    float sun_lit = sun_cos > 0.0 ? sun_visibility(v_world, n_geometric) : 0.0;
    color += diffuse_color / PI * u_sun_irradiance * sun_cos * sun_lit * u_env_scale;
#endif
#ifdef USE_SPECULAR
    vec3 r = reflect(-v, n);
#ifndef NO_DOMINANT_DIRECTION
    {
        // the lobe's dominant direction moves from r towards n as it widens (Lagarde & de Rousiers 2014,
        // "Moving Frostbite to PBR", eq. 55-56, their fit for GGX): the prefiltered lookup then reads
        // where a rough lobe gathers its light
        float a = roughness * roughness;
        r = normalize(mix(n, r, (1.0 - a) * (sqrt(1.0 - a) + a)));
    }
#endif
#ifdef ENV_ENCODING
    vec3 prefiltered = env_lookup(u_env_specular, r, roughness * u_specular_max_lod, u_specular_max_lod);
#else
    vec3 prefiltered = textureLod(u_env_specular, r, roughness * u_specular_max_lod).rgb;
#endif
    vec2 ab = texture(u_brdf_lut, vec2(n_dot_v, roughness)).rg;
    // Split sum [2]: (F0 A + B); with F0 = 1 and roughness 0 this is 1 (a perfect mirror).
    float has_f0 = step(1e-6, max(f0.r, max(f0.g, f0.b)));
    vec3 specular = prefiltered * (f0 * ab.x + ab.y * has_f0);
    // Specular occlusion: a heuristic, AO applied in proportion to roughness (a mirror's reflection
    // direction is mostly unoccluded where AO is low; a rough lobe sees the occluders as diffuse does).
    color += specular * (mix(1.0, v_ao, u_ao_amount * roughness) * u_env_scale * occlusion);
    vec3 dn = fwidth(n);
    float normal_spread = min(2.0 * dot(dn, dn), 0.18);
#if defined(USE_SUN) && !defined(NO_SUN_SPECULAR)
    // The sun's highlight [6, 7]: the reflections above are the probe's remainder, and the sun is a GGX
    // light with its shadow
    if (sun_cos > 0.0)
        color += disk_specular(n, v, u_sun_direction, u_sun_tan_radius, roughness, f0, n_dot_v, normal_spread)
               * u_sun_irradiance * (sun_cos * sun_lit * u_env_scale * has_f0);
#endif
#if defined(MODEL_LIGHT_SPECULAR) && !defined(NO_SUN_SPECULAR)
    // each of the fitted model's lights: its highlight under its own shadow (light_lit: max(n.l, 0) V,
    // above), the reflections above being the probe without them
    for (int i = 0; i < SHADOWED_LIGHTS; ++i)
        if (light_lit[i] > 0.0)
            color += disk_specular(n, v, u_light_disk[i].xyz, u_light_disk[i].w, roughness, f0, n_dot_v, normal_spread)
                   * u_light_specular[i] * (light_lit[i] * u_env_scale * has_f0);
#endif
#endif
#endif
#if LIGHT_COUNT > 0
    for (int i = 0; i < LIGHT_COUNT; ++i) {
        vec3 l;
        vec3 e = u_light_radiance[i];
        if (u_light_position[i].w == 0.0) {
            l = normalize(u_light_position[i].xyz);
        } else {
            vec3 to_light = u_light_position[i].xyz - v_world;
            float d2 = max(dot(to_light, to_light), 1e-8);
            l = to_light / sqrt(d2);
            e /= d2;  // inverse square law
        }
        float n_dot_l = max(dot(n, l), 0.0);
        vec3 h = normalize(l + v);
        // Energy-normalised Blinn-Phong: (s + 8) / (8 pi) (n.h)^s  [5]
        float spec = (u_shininess + 8.0) / (8.0 * PI) * pow(max(dot(n, h), 0.0), u_shininess);
        color += (diffuse_color / PI + f0 * spec) * e * n_dot_l;
    }
#endif
    vec3 emitted = u_emissive;
#ifdef USE_EMISSIVE_MAP
    emitted *= texture(u_emissive_map, EMISSIVE_UV).rgb;
#endif
    color += emitted;
    f_color = vec4(color, 1.0);
#endif
}
#endif
