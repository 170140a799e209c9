// Differential rendering (Debevec 1998, section 5) of one frame on the GPU, for the preview:
//   final = max((1 - a) * plate + ((with + (1 - a) * bounce) - (1 - a) * without), 0)
// with a the object's supersampled coverage (alpha of the "with" pass). The same formula, in the same
// order, as render.composite.differential_composite (NumPy, the stills); see that module for why.
#if defined VERTEX_SHADER
#include "_fullscreen.glsl"
#elif defined FRAGMENT_SHADER
in vec2 v_uv;
out vec4 f_color;
uniform sampler2D u_plate;     // linear background, RGB
uniform sampler2D u_with;      // object + shadowed plane, alpha = coverage
uniform sampler2D u_without;   // the plane alone
uniform sampler2D u_bounce;    // light the object bounces onto the plane (Compositor.bounce_map)
void main() {
    ivec2 p = ivec2(gl_FragCoord.xy);
    vec4 w = texelFetch(u_with, p, 0);
    float a = clamp(w.a, 0.0, 1.0);
    float keep = 1.0 - a;
    vec3 with_rgb = w.rgb + keep * texelFetch(u_bounce, p, 0).rgb;
    vec3 final = keep * texelFetch(u_plate, p, 0).rgb + (with_rgb - keep * texelFetch(u_without, p, 0).rgb);
    f_color = vec4(max(final, vec3(0.0)), a);
}
#endif
