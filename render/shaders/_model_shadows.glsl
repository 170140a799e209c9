// The fitted lighting model's directional lights as disk lights, each with its own soft shadow map
// (render.renderer.DiffuseModel, render.shadow.ShadowMap; the same PCSS as the sun's, _shadow.glsl):
// E_i max(n.l_i, 0) V_i(p). SHADOWED_LIGHTS 1..4; one sampler per light (GLSL 3.30 indexes sampler
// arrays by constants only).
#ifndef SONDA_MODEL_SHADOWS
#define SONDA_MODEL_SHADOWS
uniform mat4 u_light_shadow_matrix[SHADOWED_LIGHTS];
uniform vec4 u_light_shadow[SHADOWED_LIGHTS];      // enabled (casters), texel, range, resolution
uniform vec4 u_light_disk[SHADOWED_LIGHTS];        // xyz towards the light, w tan of its angular radius
uniform vec3 u_light_irradiance[SHADOWED_LIGHTS];  // RGB irradiance at normal incidence
uniform sampler2D u_light_shadow_map0;
#if SHADOWED_LIGHTS > 1
uniform sampler2D u_light_shadow_map1;
#endif
#if SHADOWED_LIGHTS > 2
uniform sampler2D u_light_shadow_map2;
#endif
#if SHADOWED_LIGHTS > 3
uniform sampler2D u_light_shadow_map3;
#endif

vec3 shadowed_light(sampler2D map, int i, vec3 p, vec3 n, vec3 n_shadow) {
    vec3 l = u_light_disk[i].xyz;
    float c = max(dot(n, l), 0.0);
    if (c <= 0.0) return vec3(0.0);
    vec4 s = u_light_shadow[i];
    return u_light_irradiance[i] * c
        * disk_light_visibility(map, u_light_shadow_matrix[i], s.x, s.y, s.z, s.w, u_light_disk[i].w, l, p, n_shadow);
}

// sum_i E_i max(n.l_i, 0) V_i(p): n shades, n_shadow offsets the shadow lookup (the geometric normal)
vec3 model_lights(vec3 p, vec3 n, vec3 n_shadow) {
    vec3 e = shadowed_light(u_light_shadow_map0, 0, p, n, n_shadow);
#if SHADOWED_LIGHTS > 1
    e += shadowed_light(u_light_shadow_map1, 1, p, n, n_shadow);
#endif
#if SHADOWED_LIGHTS > 2
    e += shadowed_light(u_light_shadow_map2, 2, p, n, n_shadow);
#endif
#if SHADOWED_LIGHTS > 3
    e += shadowed_light(u_light_shadow_map3, 3, p, n, n_shadow);
#endif
    return e;
}
#endif
