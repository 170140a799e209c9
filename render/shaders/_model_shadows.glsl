// The fitted lighting model's directional lights as disk lights, each with its own soft shadow map
// (render.renderer.DiffuseModel, render.shadow.ShadowMap; the same PCSS as the sun's, _shadow.glsl):
// E_i max(n.l_i, 0) V_i(p), and with MODEL_LIGHT_SPECULAR each light's GGX highlight under the same
// V_i, carrying the irradiance taken out of the reflected probe round it (u_light_specular:
// Environment.specular_without). SHADOWED_LIGHTS 1..4; one sampler per light (GLSL 3.30 indexes
// sampler arrays by constants only).
#ifndef SONDA_MODEL_SHADOWS
#define SONDA_MODEL_SHADOWS
uniform mat4 u_light_shadow_matrix[SHADOWED_LIGHTS];
uniform vec4 u_light_shadow[SHADOWED_LIGHTS];      // enabled (casters), texel, range, resolution
uniform vec4 u_light_disk[SHADOWED_LIGHTS];        // xyz towards the light, w tan of its angular radius
uniform vec3 u_light_irradiance[SHADOWED_LIGHTS];  // RGB irradiance at normal incidence (the diffuse term)
#ifdef MODEL_LIGHT_SPECULAR
uniform vec3 u_light_specular[SHADOWED_LIGHTS];    // RGB irradiance the reflections lost round the light
#endif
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

// max(n.l_i, 0) V_i(p) for light i (0 without a shadow lookup where the light is behind the surface)
float lit_cosine(sampler2D map, int i, vec3 p, vec3 n, vec3 n_shadow) {
    vec3 l = u_light_disk[i].xyz;
    float c = max(dot(n, l), 0.0);
    if (c <= 0.0) return 0.0;
    vec4 s = u_light_shadow[i];
    return c * disk_light_visibility(map, u_light_shadow_matrix[i], s.x, s.y, s.z, s.w, u_light_disk[i].w, l, p,
                                     n_shadow);
}

// each light's max(n.l_i, 0) V_i(p), looked up once a pixel: the diffuse sum and the highlights share it.
// n shades, n_shadow offsets the shadow lookup (the geometric normal)
void model_light_cosines(vec3 p, vec3 n, vec3 n_shadow, out float lit[SHADOWED_LIGHTS]) {
    lit[0] = lit_cosine(u_light_shadow_map0, 0, p, n, n_shadow);
#if SHADOWED_LIGHTS > 1
    lit[1] = lit_cosine(u_light_shadow_map1, 1, p, n, n_shadow);
#endif
#if SHADOWED_LIGHTS > 2
    lit[2] = lit_cosine(u_light_shadow_map2, 2, p, n, n_shadow);
#endif
#if SHADOWED_LIGHTS > 3
    lit[3] = lit_cosine(u_light_shadow_map3, 3, p, n, n_shadow);
#endif
}

// sum_i E_i max(n.l_i, 0) V_i(p)
vec3 model_lights(float lit[SHADOWED_LIGHTS]) {
    vec3 e = vec3(0.0);
    for (int i = 0; i < SHADOWED_LIGHTS; ++i) e += u_light_irradiance[i] * lit[i];
    return e;
}
#endif
