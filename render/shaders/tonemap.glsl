// Combine and tone map (Reinhard, Stark, Shirley & Ferwerda 2002, "Photographic Tone Reproduction"):
//   L = a / L_avg * L_w                     (eq. 2, key a, L_avg the adapted log-average luminance)
//   L_d = L (1 + L / L_white^2) / (1 + L)   (eq. 4)
// applied to luminance, colour scaled by L_d / L_w; exposure 2^EV multiplies before; glare (the weighted
// sum of the blurred bright-pass levels) is added in exposed units; then the sRGB transfer function
// (IEC 61966-2-1) for an 8-bit target.
#if defined VERTEX_SHADER
#include "_fullscreen.glsl"
#elif defined FRAGMENT_SHADER
#include "_common.glsl"
in vec2 v_uv;
out vec4 f_color;
uniform sampler2D u_scene;
uniform sampler2D u_adapted;
#ifdef GLARE
uniform sampler2D u_glare;      // the weighted glare levels, at half resolution (glare_combine.glsl)
#endif
uniform float u_exposure;
uniform float u_key;
uniform float u_white;
uniform int u_auto_exposure;
uniform int u_tonemap;
uniform int u_srgb;
vec3 srgb_encode(vec3 c) {
    c = clamp(c, 0.0, 1.0);
    return mix(12.92 * c, 1.055 * pow(c, vec3(1.0 / 2.4)) - 0.055, step(0.0031308, c));
}
void main() {
    vec3 c = texture(u_scene, v_uv).rgb;
    float scale = u_exposure * (u_auto_exposure == 1 ? u_key / max(texelFetch(u_adapted, ivec2(0), 0).r, 1e-6) : 1.0);
    c = max(c * scale, vec3(0.0));
#ifdef GLARE
    c += texture(u_glare, v_uv).rgb;
#endif
    if (u_tonemap == 1) {
        float l = luminance(c);
        float ld = l * (1.0 + l / (u_white * u_white)) / (1.0 + l);
        c = l > 0.0 ? c * (ld / l) : vec3(0.0);
    }
    f_color = vec4(u_srgb == 1 ? srgb_encode(c) : clamp(c, 0.0, 1.0), 1.0);
}
#endif
