// The glare: the weighted sum of the blurred bright-pass levels (post.py), made once at the first level's
// resolution (half the frame) so that the tone map reads one glare texture instead of four. Level 0 is
// read at its own texel centres (exactly its texels), the coarser levels bilinearly as the tone map read them.
#if defined VERTEX_SHADER
#include "_fullscreen.glsl"
#elif defined FRAGMENT_SHADER
in vec2 v_uv;
out vec4 f_color;
uniform sampler2D u_glare0;
uniform sampler2D u_glare1;
uniform sampler2D u_glare2;
uniform sampler2D u_glare3;
uniform vec4 u_glare_weights;
void main() {
    vec3 c = u_glare_weights.x * texture(u_glare0, v_uv).rgb + u_glare_weights.y * texture(u_glare1, v_uv).rgb
           + u_glare_weights.z * texture(u_glare2, v_uv).rgb + u_glare_weights.w * texture(u_glare3, v_uv).rgb;
    f_color = vec4(c, 1.0);
}
#endif
