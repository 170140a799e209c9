// log(delta + L_w) of the scene (Reinhard et al. 2002, eq. 1), summed over blocks into a power-of-two
// RG32F target (r: sum of logs, g: texel count) whose mip chain then reduces it on the GPU. The blocks
// [t W / P, (t + 1) W / P) partition the scene, so every scene texel is counted exactly once and
// r / g at the top mip is exactly mean(log(delta + L_w)); L_avg = exp of it.
#if defined VERTEX_SHADER
#include "_fullscreen.glsl"
#elif defined FRAGMENT_SHADER
#include "_common.glsl"
in vec2 v_uv;
out vec4 f_color;
uniform sampler2D u_source;
uniform float u_delta;
uniform int u_target_size;
void main() {
    ivec2 size = textureSize(u_source, 0);
    ivec2 t = ivec2(gl_FragCoord.xy);
    ivec2 lo = t * size / u_target_size;
    ivec2 hi = (t + 1) * size / u_target_size;
    float sum = 0.0, count = 0.0;
    for (int y = lo.y; y < hi.y; ++y)
        for (int x = lo.x; x < hi.x; ++x) {
            float l = luminance(max(texelFetch(u_source, ivec2(x, y), 0).rgb, vec3(0.0)));
            sum += log(u_delta + l);
            count += 1.0;
        }
    f_color = vec4(sum, count, 0.0, 1.0);
}
#endif
