// One direction of a separable Gaussian: weights exp(-x^2 / (2 sigma^2)) for |x| <= 3 sigma, normalised.
// Neighbouring taps i, i+1 are merged into one bilinear fetch at (i w_i + (i+1) w_{i+1}) / (w_i + w_{i+1})
// with weight w_i + w_{i+1} (exact for a linearly filtered texture), halving the texture reads.
// SPARSE: drawn as one instanced quad per cell of glare_mask.glsl's dilated marks (cells of u_cell texels);
// an unmarked cell's quad collapses to a point, so its pixels keep the target's clear: the Gaussian of
// zeros (post.py, sparse glare). Either way the source is read at the pixel's centre, gl_FragCoord / size.
#if defined VERTEX_SHADER
#ifdef SPARSE
uniform sampler2D u_mask;
uniform int u_cell;
uniform vec2 u_level_size;  // the target's size in texels
void main() {
    ivec2 cells = textureSize(u_mask, 0);
    ivec2 cell = ivec2(gl_InstanceID % cells.x, gl_InstanceID / cells.x);
    // two triangles (0, 1, 2), (2, 1, 3) of the corners 0 = (0, 0), 1 = (1, 0), 2 = (0, 1), 3 = (1, 1)
    int corner = int[6](0, 1, 2, 2, 1, 3)[gl_VertexID];
    // the last row and column of cells may reach past the level: the viewport clips them
    vec2 texels = vec2((cell + ivec2(corner & 1, corner >> 1)) * u_cell);
    bool marked = texelFetch(u_mask, cell, 0).r != 0.0;
    gl_Position = marked ? vec4(2.0 * texels / u_level_size - 1.0, 0.0, 1.0) : vec4(-2.0, -2.0, 0.0, 1.0);
}
#else
#include "_fullscreen.glsl"
#endif
#elif defined FRAGMENT_SHADER
out vec4 f_color;
uniform sampler2D u_source;
uniform vec2 u_step;     // one texel along the blur direction, in uv
uniform float u_sigma;   // in texels of this level
float gauss(float x) { return exp(-x * x / (2.0 * u_sigma * u_sigma)); }
void main() {
    vec2 uv = gl_FragCoord.xy / vec2(textureSize(u_source, 0));  // the target has the source's size
    int radius = int(ceil(3.0 * u_sigma));
    vec3 sum = texture(u_source, uv).rgb;
    float weight = 1.0;
    for (int i = 1; i <= radius; i += 2) {
        float w0 = gauss(float(i));
        float w1 = i + 1 <= radius ? gauss(float(i + 1)) : 0.0;
        float w = w0 + w1;
        float offset = (float(i) * w0 + float(i + 1) * w1) / w;
        sum += w * (texture(u_source, uv + offset * u_step).rgb + texture(u_source, uv - offset * u_step).rgb);
        weight += 2.0 * w;
    }
    f_color = vec4(sum / weight, 1.0);
}
#endif
