// The ground plane y = 0 (the local-scene proxy of differential rendering): diffuse albedo under the SH
// irradiance of the up direction (one value for the whole plane: E(+Y) = sum_k E_k Y_k(+Y), evaluated
// once on the CPU at the frame's SH order), times the contact-shadow AO texture baked from the object (render.ao),
// or with shadowed SH transfer (Sloan 2002) from three transfer textures when USE_PRT is defined.
// SHADOWED_LIGHTS: a fitted lighting model's lights, each a disk light with its own shadow map
// (_model_shadows.glsl). USE_SUN: the probe's sun as a disk light with its soft shadow (_shadow.glsl); the SH irradiance and
// radiance are then those of the probe's remainder without the sun.
// USE_BOUNCE: the light the object casting the contact shadow bounces onto the plane, albedo (1 - A) Lbar(x)
// ("AO with bleeding": the object hides the fraction 1 - A of the cosine-weighted hemisphere and sends
// Lbar(x), its exit radiance as seen from x, baked on the AO texture's grid; render.Renderer.plane_bounce).
// u_ao then holds the AO in r (the same values) and Lbar(x) in gba, so both come from one fetch.
#if defined VERTEX_SHADER
in vec2 in_xz;
uniform mat4 u_view_proj;
uniform float u_half_size;
out vec3 v_world;
void main() {
    v_world = vec3(in_xz.x * u_half_size, 0.0, in_xz.y * u_half_size);
    gl_Position = u_view_proj * vec4(v_world, 1.0);
}
#elif defined FRAGMENT_SHADER
#include "_common.glsl"
#if defined(USE_SUN) || defined(SHADOWED_LIGHTS)
#include "_shadow.glsl"
#endif
#ifdef SHADOWED_LIGHTS
#include "_model_shadows.glsl"
#endif
#ifdef USE_SUN
#ifdef USE_SUN_MASK
uniform sampler2D u_sun_mask;   // the plane's sun visibility in the shadow map's texels (sun_mask.glsl)
#endif
#endif
in vec3 v_world;
out vec4 f_color;
uniform vec3 u_albedo;
uniform float u_ao_amount;
uniform float u_env_scale;
uniform float u_ao_extent;      // the AO texture covers |x - ox|, |z - oz| <= extent
uniform vec2 u_ao_offset;       // (ox, oz): where the baked object now stands on the plane
uniform sampler2D u_ao;         // r: AO (USE_BOUNCE: gba Lbar(x), the object's exit radiance seen from x)
uniform vec3 u_sky_irradiance;  // E(+Y), zero without image-based lighting
#if LIGHT_COUNT > 0
uniform vec4 u_light_position[LIGHT_COUNT];  // as in scene.glsl: w = 0 direction, w = 1 point
uniform vec3 u_light_radiance[LIGHT_COUNT];
#endif
#ifdef USE_PRT
uniform vec3 u_sh_radiance[9];
uniform sampler2D u_transfer0;
uniform sampler2D u_transfer1;
uniform sampler2D u_transfer2;
#endif
void main() {
#ifdef OUTPUT_NORMAL
    f_color = vec4(0.0, 1.0, 0.0, 0.0);
    return;
#else
    vec2 uv = ((v_world.xz - u_ao_offset) / u_ao_extent) * 0.5 + 0.5;
    bool inside = all(greaterThanEqual(uv, vec2(0.0))) && all(lessThanEqual(uv, vec2(1.0)));
    vec3 unshadowed = u_albedo / PI * max(u_sky_irradiance, vec3(0.0));
    vec3 color = unshadowed;
    if (inside) {
#ifdef USE_PRT
        vec3 a = texture(u_transfer0, uv).rgb, b = texture(u_transfer1, uv).rgb, c = texture(u_transfer2, uv).rgb;
        float tk[9] = float[9](a.x, a.y, a.z, b.x, b.y, b.z, c.x, c.y, c.z);
        vec3 shadowed = vec3(0.0);
        for (int k = 0; k < 9; ++k) shadowed += tk[k] * u_sh_radiance[k];
        color = mix(unshadowed, u_albedo * max(shadowed, vec3(0.0)), u_ao_amount);
#else
        color = unshadowed * mix(1.0, texture(u_ao, uv).r, u_ao_amount);
#endif
#ifdef USE_BOUNCE
        vec4 ao_bounce = texture(u_ao, uv);
        color += u_albedo * ((1.0 - ao_bounce.r) * u_ao_amount) * ao_bounce.gba;
#endif
    }
#ifdef USE_SUN
#ifdef USE_SUN_MASK
    vec2 s = (u_shadow_matrix * vec4(v_world, 1.0)).xy;
    float lit = any(lessThan(s, vec2(0.0))) || any(greaterThan(s, vec2(1.0))) ? 1.0 : texture(u_sun_mask, s).r;
#else
    float lit = sun_visibility(v_world, vec3(0.0, 1.0, 0.0));
#endif
    color += u_albedo / PI * u_sun_irradiance * max(u_sun_direction.y, 0.0) * lit;
#endif
#ifdef SHADOWED_LIGHTS
    // the fitted model's lights, each with its own soft shadow (u_sky_irradiance is the rest of the model)
    {
        float lit[SHADOWED_LIGHTS];
        model_light_cosines(v_world, vec3(0.0, 1.0, 0.0), vec3(0.0, 1.0, 0.0), lit);
        color += u_albedo / PI * model_lights(lit);
    }
#endif
    color *= u_env_scale;
#if LIGHT_COUNT > 0
    // Analytic lights on the plane: Lambert, unshadowed (the AO texture is ambient occlusion only).
    for (int i = 0; i < LIGHT_COUNT; ++i) {
        vec3 l = u_light_position[i].xyz;
        vec3 e = u_light_radiance[i];
        if (u_light_position[i].w == 0.0) {
            l = normalize(l);
        } else {
            vec3 to_light = l - v_world;
            float d2 = max(dot(to_light, to_light), 1e-8);
            l = to_light / sqrt(d2);
            e /= d2;
        }
        color += u_albedo / PI * e * max(l.y, 0.0);
    }
#endif
    f_color = vec4(color, 0.0);
#endif
}
#endif
