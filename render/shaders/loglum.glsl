// log(delta + L_w) of the scene (Reinhard et al. 2002, eq. 1), into a power-of-two texture whose mip
// chain then reduces it to the mean on the GPU: L_avg = exp(mean log(delta + L_w)).
#if defined VERTEX_SHADER
#include "_fullscreen.glsl"
#elif defined FRAGMENT_SHADER
#include "_common.glsl"
in vec2 v_uv;
out vec4 f_color;
uniform sampler2D u_source;
uniform float u_delta;
void main() {
    float l = luminance(max(textureLod(u_source, v_uv, 0.0).rgb, vec3(0.0)));
    f_color = vec4(log(u_delta + l), 0.0, 0.0, 1.0);
}
#endif
