// One direction of a separable Gaussian: weights exp(-x^2 / (2 sigma^2)) for |x| <= 3 sigma, normalised.
// Neighbouring taps i, i+1 are merged into one bilinear fetch at (i w_i + (i+1) w_{i+1}) / (w_i + w_{i+1})
// with weight w_i + w_{i+1} (exact for a linearly filtered texture), halving the texture reads.
#if defined VERTEX_SHADER
#include "_fullscreen.glsl"
#elif defined FRAGMENT_SHADER
in vec2 v_uv;
out vec4 f_color;
uniform sampler2D u_source;
uniform vec2 u_step;     // one texel along the blur direction, in uv
uniform float u_sigma;   // in texels of this level
float gauss(float x) { return exp(-x * x / (2.0 * u_sigma * u_sigma)); }
void main() {
    int radius = int(ceil(3.0 * u_sigma));
    vec3 sum = texture(u_source, v_uv).rgb;
    float weight = 1.0;
    for (int i = 1; i <= radius; i += 2) {
        float w0 = gauss(float(i));
        float w1 = i + 1 <= radius ? gauss(float(i + 1)) : 0.0;
        float w = w0 + w1;
        float offset = (float(i) * w0 + float(i + 1) * w1) / w;
        sum += w * (texture(u_source, v_uv + offset * u_step).rgb + texture(u_source, v_uv - offset * u_step).rgb);
        weight += 2.0 * w;
    }
    f_color = vec4(sum / weight, 1.0);
}
#endif
