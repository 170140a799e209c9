// The sun's shadow: percentage-closer filtering with a disk light's kernel (render/shadow.py, whose
// ShadowMap.visibility is the CPU twin of sun_visibility; keep the two in step).
// References:
//  [1] Williams 1978, "Casting Curved Shadows on Curved Surfaces" (shadow maps).
//  [2] Reeves, Salesin & Cook 1987, "Rendering Antialiased Shadows with Depth Maps" (PCF).
//  [3] Fernando 2005, "Percentage-Closer Soft Shadows": blocker search, penumbra w = (z_r - z_b) tan a.
// Defines (from render.shadow.shadow_defines): SEARCH_TAPS, PCF_TAPS, MAX_KERNEL_TEXELS,
//          NORMAL_OFFSET_TEXELS, DEPTH_BIAS_TEXELS.
#ifndef SONDA_SHADOW
#define SONDA_SHADOW
uniform sampler2D u_shadow_map;      // raw depth in [0, 1] (1: nothing), NEAREST, clamped to the edge
uniform mat4 u_shadow_matrix;        // world -> (u, v, z) in [0, 1]^3, z linear along -l
uniform float u_shadow_enabled;      // 0: no casters (everything lit)
uniform float u_shadow_texel;        // world size of one texel
uniform float u_shadow_range;        // world length of z in [0, 1]
uniform float u_shadow_resolution;   // texels per side
uniform float u_sun_tan_radius;      // tan of the sun's angular radius
uniform vec3 u_sun_direction;        // unit, towards the sun
uniform vec3 u_sun_irradiance;       // RGB irradiance at normal incidence

// Vogel (sunflower) disk point i of n, radius 1.
vec2 vogel_disk(int i, int n) {
    float r = sqrt((float(i) + 0.5) / float(n));
    float t = float(i) * 2.39996322972865332;
    return r * vec2(cos(t), sin(t));
}

// Lit fraction of a disk light's disk at world point p with normal n [3], from its depth map (the sun's
// below, the fitted model's lights in _model_shadows.glsl): m world -> (u, v, z), texel, range and
// resolution of the map, tan_radius of the disk, l towards the light.
float disk_light_visibility(sampler2D map, mat4 m, float enabled, float texel, float range, float resolution,
                            float tan_radius, vec3 l, vec3 p, vec3 n) {
    if (enabled == 0.0) return 1.0;
    float tilt = 1.0 - abs(dot(n, l));
    vec3 q = p + n * (NORMAL_OFFSET_TEXELS * texel * tilt);
    vec3 s = (m * vec4(q, 1.0)).xyz;
    if (any(lessThan(s.xy, vec2(0.0))) || any(greaterThan(s.xy, vec2(1.0)))) return 1.0;
    float z = s.z - DEPTH_BIAS_TEXELS * texel / range;
    float to_texels = range * tan_radius / texel;
    float search = clamp(s.z * to_texels, 1.0, MAX_KERNEL_TEXELS) / resolution;
    float sum = 0.0;
    int count = 0;
    for (int i = 0; i < SEARCH_TAPS; ++i) {
        float d = texture(map, s.xy + vogel_disk(i, SEARCH_TAPS) * search).r;
        if (d < z && d < 1.0) { sum += d; ++count; }
    }
    if (count == 0) return 1.0;
    float blocker = sum / float(count);
    float radius = clamp((z - blocker) * to_texels, 1.0, MAX_KERNEL_TEXELS) / resolution;
    float lit = 0.0;
    for (int i = 0; i < PCF_TAPS; ++i) {
        float d = texture(map, s.xy + vogel_disk(i, PCF_TAPS) * radius).r;
        lit += (d >= z || d >= 1.0) ? 1.0 : 0.0;
    }
    return lit / float(PCF_TAPS);
}

float sun_visibility(vec3 p, vec3 n) {
    return disk_light_visibility(u_shadow_map, u_shadow_matrix, u_shadow_enabled, u_shadow_texel, u_shadow_range,
                                 u_shadow_resolution, u_sun_tan_radius, u_sun_direction, p, n);
}
#endif
