// Prefiltered specular environment for one cube face at one mip (Karis 2013, split sum, first factor):
//   L(r) ~ sum_i L(l_i) (n.l_i) / sum_i (n.l_i), with n = v = r, h_i GGX-importance-sampled (alpha = rough^2).
// Filtered importance sampling (Krivanek & Colbert 2008): each sample reads the source at the mip whose
// texel solid angle matches the sample's, which removes the fireflies of a fixed sample count.
#if defined VERTEX_SHADER
#include "_fullscreen.glsl"
#elif defined FRAGMENT_SHADER
#include "_common.glsl"
in vec2 v_uv;
out vec4 f_color;
uniform samplerCube u_source;
uniform int u_face;
uniform float u_roughness;
uniform float u_source_size;   // texels per face side at level 0
uniform vec2 u_target_size;
void main() {
    vec3 n = cube_face_direction(u_face, gl_FragCoord.xy / u_target_size);
    float alpha = u_roughness * u_roughness;
    vec3 sum = vec3(0.0);
    float weight = 0.0;
    float texel_solid_angle = 4.0 * PI / (6.0 * u_source_size * u_source_size);
    for (uint i = 0u; i < uint(SAMPLE_COUNT); ++i) {
        vec3 h = importance_sample_ggx(hammersley(i, uint(SAMPLE_COUNT)), alpha, n);
        vec3 l = reflect(-n, h);
        float n_dot_l = dot(n, l);
        if (n_dot_l > 0.0) {
            float n_dot_h = max(dot(n, h), 0.0);
            float pdf = d_ggx(n_dot_h, alpha) / 4.0 + 1e-6;   // pdf(l) with n = v: D(h) (n.h) / (4 v.h)
            float sample_solid_angle = 1.0 / (float(SAMPLE_COUNT) * pdf);
            float lod = alpha == 0.0 ? 0.0 : max(0.5 * log2(sample_solid_angle / texel_solid_angle) + 1.0, 0.0);
            sum += textureLod(u_source, l, lod).rgb * n_dot_l;
            weight += n_dot_l;
        }
    }
    f_color = vec4(sum / max(weight, 1e-6), 1.0);
}
#endif
