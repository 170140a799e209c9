// Half-resolution step of the glare chain: the mean of the 2x2 source block under each target texel
// (one bilinear tap at the block centre, clamped at the borders). With BRIGHT_PASS it also applies the
// soft-knee bright pass to the exposed scene:
//   c' = c * max(soft, b - T) / b, soft = clamp(b - T + K, 0, 2K)^2 / (4K), b = max(r, g, b), K = knee T.
#if defined VERTEX_SHADER
#include "_fullscreen.glsl"
#elif defined FRAGMENT_SHADER
#include "_common.glsl"
in vec2 v_uv;
out vec4 f_color;
uniform sampler2D u_source;
#ifdef BRIGHT_PASS
uniform sampler2D u_adapted;    // 1x1: adapted log-average luminance
uniform float u_key;
uniform float u_exposure;       // 2^EV
uniform float u_threshold;
uniform float u_knee;
uniform int u_auto_exposure;
#endif
void main() {
    vec3 c = texture(u_source, v_uv).rgb;
#ifdef BRIGHT_PASS
    float scale = u_exposure * (u_auto_exposure == 1 ? u_key / max(texelFetch(u_adapted, ivec2(0), 0).r, 1e-6) : 1.0);
    c *= scale;
    float b = max(c.r, max(c.g, c.b));
    float k = max(u_knee * u_threshold, 1e-5);
    float soft = clamp(b - u_threshold + k, 0.0, 2.0 * k);
    soft = soft * soft / (4.0 * k);
    c *= max(soft, b - u_threshold) / max(b, 1e-6);
#endif
    f_color = vec4(c, 1.0);
}
#endif
