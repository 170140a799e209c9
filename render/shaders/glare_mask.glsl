// Where the glare blur has anything to blur (post.py, sparse glare). A glare level is zero wherever the
// bright pass found nothing, which under a sunny sky is most of the frame; a Gaussian of those zeros is
// exactly zero, so the blur passes skip every pixel whose footprint holds no non-zero texel.
// BUILD: one texel per u_cell x u_cell block of the level: 1 if any texel of the block is non-zero.
// Otherwise (dilate): the maximum over the 3 x 3 neighbouring cells, so that a cell is 1 wherever any
// pixel in it has a non-zero texel within u_cell texels (post.py makes the cell at least the blur's
// reach, ceil(3 sigma)).
#if defined VERTEX_SHADER
#include "_fullscreen.glsl"
#elif defined FRAGMENT_SHADER
out vec4 f_color;
uniform sampler2D u_source;
uniform int u_cell;
void main() {
    ivec2 cell = ivec2(gl_FragCoord.xy);
    ivec2 size = textureSize(u_source, 0);
    float any_texel = 0.0;
#ifdef BUILD
    ivec2 first = cell * u_cell;
    for (int y = 0; y < u_cell; ++y) {
        for (int x = 0; x < u_cell; ++x) {
            ivec2 p = min(first + ivec2(x, y), size - 1);
            vec3 c = texelFetch(u_source, p, 0).rgb;
            // a NaN counts as non-zero: the blur then spreads it as it always did
            if (!(all(equal(c, vec3(0.0))))) any_texel = 1.0;
        }
    }
#else
    for (int y = -1; y <= 1; ++y)
        for (int x = -1; x <= 1; ++x)
            any_texel = max(any_texel, texelFetch(u_source, clamp(cell + ivec2(x, y), ivec2(0), size - 1), 0).r);
#endif
    f_color = vec4(any_texel, 0.0, 0.0, 1.0);
}
#endif
