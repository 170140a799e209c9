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

float shadow_depth_at(vec2 uv) { return texture(u_shadow_map, uv).r; }

// Lit fraction of the sun's disk at world point p with normal n [3].
float sun_visibility(vec3 p, vec3 n) {
    if (u_shadow_enabled == 0.0) return 1.0;
    float tilt = 1.0 - abs(dot(n, u_sun_direction));
    vec3 q = p + n * (NORMAL_OFFSET_TEXELS * u_shadow_texel * tilt);
    vec3 s = (u_shadow_matrix * vec4(q, 1.0)).xyz;
    if (any(lessThan(s.xy, vec2(0.0))) || any(greaterThan(s.xy, vec2(1.0)))) return 1.0;
    float z = s.z - DEPTH_BIAS_TEXELS * u_shadow_texel / u_shadow_range;
    float to_texels = u_shadow_range * u_sun_tan_radius / u_shadow_texel;
    float search = clamp(s.z * to_texels, 1.0, MAX_KERNEL_TEXELS) / u_shadow_resolution;
    float sum = 0.0;
    int count = 0;
    for (int i = 0; i < SEARCH_TAPS; ++i) {
        float d = shadow_depth_at(s.xy + vogel_disk(i, SEARCH_TAPS) * search);
        if (d < z && d < 1.0) { sum += d; ++count; }
    }
    if (count == 0) return 1.0;
    float blocker = sum / float(count);
    float radius = clamp((z - blocker) * to_texels, 1.0, MAX_KERNEL_TEXELS) / u_shadow_resolution;
    float lit = 0.0;
    for (int i = 0; i < PCF_TAPS; ++i) {
        float d = shadow_depth_at(s.xy + vogel_disk(i, PCF_TAPS) * radius);
        lit += (d >= z || d >= 1.0) ? 1.0 : 0.0;
    }
    return lit / float(PCF_TAPS);
}
#endif
