// The environment behind the scene: the probe cube map at each pixel's view direction (level 0).
#if defined VERTEX_SHADER
#define FAR_PLANE
#include "_fullscreen.glsl"
#elif defined FRAGMENT_SHADER
#include "_env.glsl"
in vec2 v_uv;
out vec4 f_color;
#ifdef ENV_ENCODING
uniform sampler2DArray u_env;     // an encoded format (_env.glsl)
#else
uniform samplerCube u_env;
#endif
uniform mat4 u_inv_view_proj_rot;   // inverse of projection * rotation-only view
uniform float u_env_scale;
void main() {
    vec4 p = u_inv_view_proj_rot * vec4(v_uv * 2.0 - 1.0, 1.0, 1.0);
    vec3 d = normalize(p.xyz / p.w);
#ifdef ENV_ENCODING
    vec3 sky = env_lookup(u_env, d, 0.0, 0.0);
#else
    vec3 sky = textureLod(u_env, d, 0.0).rgb;
#endif
    f_color = vec4(sky * u_env_scale, 0.0);  // alpha 0: not the object
}
#endif
