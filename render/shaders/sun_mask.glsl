// The sun's visibility on the ground plane y = 0, baked in the shadow map's own texels (render/shadow.py,
// ShadowMap.plane_mask): texel (u, v) holds sun_visibility(p, +Y) of the plane point p whose shadow-map
// coordinates are (u, v), the point where the map's ray through that texel (along -l, the map is an
// orthographic view) meets the plane. The plane shader then reads one bilinear texel instead of the
// blocker search and PCF taps per pixel: the plane is view-independent, and this changes only when a
// caster or the sun moves.
#if defined VERTEX_SHADER
#include "_fullscreen.glsl"
#elif defined FRAGMENT_SHADER
#include "_common.glsl"
#include "_shadow.glsl"
in vec2 v_uv;
out vec4 f_color;
uniform mat4 u_shadow_inverse;   // (u, v, z) in [0, 1]^3 -> world
void main() {
    vec2 uv = gl_FragCoord.xy / u_shadow_resolution;
    vec4 a = u_shadow_inverse * vec4(uv, 0.0, 1.0);
    vec4 b = u_shadow_inverse * vec4(uv, 1.0, 1.0);
    vec3 o = a.xyz / a.w, e = b.xyz / b.w;          // the texel's ray, from the light's side
    // where it meets y = 0, before the map's near plane or past its far one alike (a low sun's rays reach
    // the plane far beyond the casters' box; the per-pixel lookup compares any depth the same way)
    float lit = 1.0;
    if (abs(e.y - o.y) > 1e-12) lit = sun_visibility(mix(o, e, o.y / (o.y - e.y)), vec3(0.0, 1.0, 0.0));
    f_color = vec4(lit, 0.0, 0.0, 1.0);
}
#endif
