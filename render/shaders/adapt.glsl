// Temporal adaptation (Pattanaik et al. 2000 style exponential decay) of the log-average luminance:
//   L_a <- L_a + (L_avg - L_a) (1 - exp(-dt / tau)); with u_rate = 1 it is the current frame's L_avg.
#if defined VERTEX_SHADER
#include "_fullscreen.glsl"
#elif defined FRAGMENT_SHADER
in vec2 v_uv;
out vec4 f_color;
uniform sampler2D u_log_luminance;   // RG mip chain (sum of logs, count); the top level gives the mean
uniform int u_top_level;
uniform sampler2D u_previous;        // 1x1
uniform float u_rate;
void main() {
    vec2 top = texelFetch(u_log_luminance, ivec2(0), u_top_level).rg;
    float current = exp(top.r / max(top.g, 1e-30));
    float previous = texelFetch(u_previous, ivec2(0), 0).r;
    if (!(previous > 0.0)) previous = current;   // first frame
    f_color = vec4(mix(previous, current, u_rate), 0.0, 0.0, 1.0);
}
#endif
