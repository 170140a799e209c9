// A fitted diffuse lighting model (fitting.fit_lighting, a light.json) instead of the probe's own SH:
// E(n), the irradiance (not divided by pi) at unit world normal n, as fitting.lighting_models defines it.
// DIFFUSE_MODEL: 0 SH (u_sh, SH_ORDER; _common.glsl), 1 ZH3 (Roughton et al. 2024), 2 ambient cube
// (McTaggart 2004), 3 spherical Gaussians (MODEL_LOBES lobes; E of a unit lobe read from u_sg_table, the
// table of fitting._sg at (s = sin(alpha/2), ln lambda), bilinear). MODEL_LIGHTS (0..4) directional lights
// add E_i max(n.l_i, 0), unshadowed: the model's lights, as its irradiance holds them.
#ifndef SONDA_MODEL
#define SONDA_MODEL
#if DIFFUSE_MODEL == 1
uniform vec3 u_lighting[5];            // E_00, E_1-1, E_10, E_11 and the zonal band-2 coefficient
uniform vec3 u_model_axis;          // the zonal axis
#elif DIFFUSE_MODEL == 2
uniform vec3 u_lighting[6];            // +x, -x, +y, -y, +z, -z
#elif DIFFUSE_MODEL == 3
uniform vec3 u_lighting[MODEL_LOBES];  // each lobe's RGB amplitude (radiance units)
uniform vec4 u_model_lobe[MODEL_LOBES];  // xyz its axis, w its row in u_sg_table (a texture coordinate)
uniform sampler2D u_sg_table;
#endif
#if MODEL_LIGHTS > 0
uniform vec3 u_model_light_direction[MODEL_LIGHTS];
uniform vec3 u_model_light_irradiance[MODEL_LIGHTS];
#endif

vec3 model_irradiance(vec3 n) {
    vec3 e = vec3(0.0);
#if DIFFUSE_MODEL == 0
    e = sh_eval(u_sh, n);
#elif DIFFUSE_MODEL == 1
    float t = dot(u_model_axis, n);
    e = 0.282094792 * u_lighting[0] + 0.488602512 * (n.y * u_lighting[1] + n.z * u_lighting[2] + n.x * u_lighting[3])
        + (1.5 * t * t - 0.5) * u_lighting[4];
#elif DIFFUSE_MODEL == 2
    vec3 n2 = n * n;
    e = n2.x * (n.x > 0.0 ? u_lighting[0] : u_lighting[1]) + n2.y * (n.y > 0.0 ? u_lighting[2] : u_lighting[3])
        + n2.z * (n.z > 0.0 ? u_lighting[4] : u_lighting[5]);
#elif DIFFUSE_MODEL == 3
    for (int k = 0; k < MODEL_LOBES; ++k) {
        float c = clamp(dot(u_model_lobe[k].xyz, n), -1.0, 1.0);
        float s = sqrt(max(0.5 - 0.5 * c, 0.0));
        vec2 uv = vec2((s * float(SG_TABLE_ANGLES - 1) + 0.5) / float(SG_TABLE_ANGLES), u_model_lobe[k].w);
        e += u_lighting[k] * texture(u_sg_table, uv).r;
    }
#endif
#if MODEL_LIGHTS > 0
    for (int i = 0; i < MODEL_LIGHTS; ++i)
        e += u_model_light_irradiance[i] * max(dot(n, u_model_light_direction[i]), 0.0);
#endif
    return e;
}
#endif
