// Supersampling resolve: the mean of each FACTOR x FACTOR block of the big target (a box filter).
#if defined VERTEX_SHADER
#include "_fullscreen.glsl"
#elif defined FRAGMENT_SHADER
in vec2 v_uv;
out vec4 f_color;
uniform sampler2D u_source;
void main() {
    ivec2 base = ivec2(gl_FragCoord.xy) * FACTOR;
    vec4 sum = vec4(0.0);
    for (int j = 0; j < FACTOR; ++j)
        for (int i = 0; i < FACTOR; ++i)
            sum += texelFetch(u_source, base + ivec2(i, j), 0);
    f_color = sum / float(FACTOR * FACTOR);
}
#endif
