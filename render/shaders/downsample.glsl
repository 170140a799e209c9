// Half-resolution step of the glare chain: the mean of the source texels under each target texel. A target
// of half an even size covers 2 x 2 texels (one bilinear tap at the block centre); with BOX (a size is odd)
// a target texel covers u_ratio = size / floor(size / 2) texels, up to 3 along an axis, each weighted by
// its overlap (a box filter: no row or column of the source is skipped, and the mean is kept). With
// BRIGHT_PASS it also applies the soft-knee bright pass to the exposed scene:
//   c' = c * max(soft, b - T) / b, soft = clamp(b - T + K, 0, 2K)^2 / (4K), b = max(r, g, b), K = knee T.
#if defined VERTEX_SHADER
#include "_fullscreen.glsl"
#elif defined FRAGMENT_SHADER
#include "_common.glsl"
in vec2 v_uv;
out vec4 f_color;
uniform sampler2D u_source;
#ifdef BOX
uniform vec2 u_ratio;           // source texels per target texel along x and y (a size is odd)
#endif
#ifdef BRIGHT_PASS
uniform sampler2D u_adapted;    // 1x1: adapted log-average luminance
uniform float u_key;
uniform float u_exposure;       // 2^EV
uniform float u_threshold;
uniform float u_knee;
uniform int u_auto_exposure;
#endif
vec3 box_mean() {
#ifndef BOX
    return texture(u_source, v_uv).rgb;  // halving exactly (a separate program: llvmpipe runs both sides of a branch)
#else
    ivec2 last = textureSize(u_source, 0) - 1;
    vec2 lo = floor(gl_FragCoord.xy) * u_ratio;
    vec2 hi = lo + u_ratio;
    vec3 sum = vec3(0.0);
    for (int j = 0; j < 3; ++j) {
        float y = floor(lo.y) + float(j);
        float wy = max(min(hi.y, y + 1.0) - max(lo.y, y), 0.0);
        for (int i = 0; i < 3; ++i) {
            float x = floor(lo.x) + float(i);
            float w = wy * max(min(hi.x, x + 1.0) - max(lo.x, x), 0.0);
            if (w > 0.0) sum += w * texelFetch(u_source, min(ivec2(int(x), int(y)), last), 0).rgb;
        }
    }
    return sum / (u_ratio.x * u_ratio.y);
#endif
}
void main() {
    vec3 c = box_mean();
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
