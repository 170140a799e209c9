// Second factor of the split sum (Karis 2013, eq. 8): integral of the GGX-Smith BRDF times (n.l),
// as F0 * A + B, tabulated over x = n.v and y = roughness with SAMPLE_COUNT GGX samples.
// Masking-shadowing: the height-correlated Smith G of GGX (Heitz 2014, "Understanding the Masking-Shadowing
// Function in Microfacet-Based BRDFs", eq. 99), the glTF 2.0 specification's (appendix B), through its
// visibility term V = G / (4 n.l n.v) = 0.5 / (n.l sqrt(n.v^2 (1 - a^2) + a^2) + n.v sqrt(n.l^2 (1 - a^2) + a^2)).
// Karis's Schlick-Smith with k = alpha / 2 was 9 % darker than Mitsuba's GGX on a rough (0.6) metal sphere
// in a white furnace, most of it at grazing angles (experiments/results/materials.md).
#if defined VERTEX_SHADER
#include "_fullscreen.glsl"
#elif defined FRAGMENT_SHADER
#include "_common.glsl"
in vec2 v_uv;
out vec4 f_color;
uniform vec2 u_size;
float visibility(float n_dot_l, float n_dot_v, float alpha) {
    float a2 = alpha * alpha;
    float gv = n_dot_l * sqrt(n_dot_v * n_dot_v * (1.0 - a2) + a2);
    float gl = n_dot_v * sqrt(n_dot_l * n_dot_l * (1.0 - a2) + a2);
    return 0.5 / max(gv + gl, 1e-12);
}
void main() {
    vec2 st = gl_FragCoord.xy / u_size;
    float n_dot_v = max(st.x, 1e-4);
    float roughness = st.y;
    float alpha = roughness * roughness;
    vec3 v = vec3(sqrt(1.0 - n_dot_v * n_dot_v), 0.0, n_dot_v);
    vec3 n = vec3(0.0, 0.0, 1.0);
    float a = 0.0, b = 0.0;
    for (uint i = 0u; i < uint(SAMPLE_COUNT); ++i) {
        vec3 h = importance_sample_ggx(hammersley(i, uint(SAMPLE_COUNT)), alpha, n);
        vec3 l = reflect(-v, h);
        float n_dot_l = clamp(l.z, 0.0, 1.0);
        float n_dot_h = clamp(h.z, 0.0, 1.0);
        float v_dot_h = clamp(dot(v, h), 0.0, 1.0);
        if (n_dot_l > 0.0) {
            // f (n.l) / pdf with pdf(l) = D (n.h) / (4 v.h): 4 V (n.l) (v.h) / (n.h), F apart
            float g_vis = 4.0 * visibility(n_dot_l, n_dot_v, alpha) * n_dot_l * v_dot_h / max(n_dot_h, 1e-6);
            float fc = pow(1.0 - v_dot_h, 5.0);
            a += (1.0 - fc) * g_vis;
            b += fc * g_vis;
        }
    }
    f_color = vec4(a / float(SAMPLE_COUNT), b / float(SAMPLE_COUNT), 0.0, 1.0);
}
#endif
