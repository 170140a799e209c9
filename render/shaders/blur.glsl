// One direction of a separable Gaussian: weights exp(-x^2 / (2 sigma^2)) for |x| <= 3 sigma, normalised.
#if defined VERTEX_SHADER
#include "_fullscreen.glsl"
#elif defined FRAGMENT_SHADER
in vec2 v_uv;
out vec4 f_color;
uniform sampler2D u_source;
uniform vec2 u_step;     // one texel along the blur direction, in uv
uniform float u_sigma;   // in texels of this level
void main() {
    int radius = int(ceil(3.0 * u_sigma));
    vec3 sum = vec3(0.0);
    float weight = 0.0;
    for (int i = -radius; i <= radius; ++i) {
        float w = exp(-float(i * i) / (2.0 * u_sigma * u_sigma));
        sum += w * texture(u_source, v_uv + float(i) * u_step).rgb;
        weight += w;
    }
    f_color = vec4(sum / weight, 1.0);
}
#endif
