// Second factor of the split sum (Karis 2013, eq. 8): integral of the GGX-Smith BRDF times (n.l),
// as F0 * A + B, tabulated over x = n.v and y = roughness with SAMPLE_COUNT GGX samples.
// Smith G with Schlick's k = alpha / 2 (Karis's choice for image-based lighting).
#if defined VERTEX_SHADER
#include "_fullscreen.glsl"
#elif defined FRAGMENT_SHADER
#include "_common.glsl"
in vec2 v_uv;
out vec4 f_color;
uniform vec2 u_size;
float g1(float n_dot_x, float k) { return n_dot_x / (n_dot_x * (1.0 - k) + k); }
void main() {
    vec2 st = gl_FragCoord.xy / u_size;
    float n_dot_v = max(st.x, 1e-4);
    float roughness = st.y;
    float alpha = roughness * roughness;
    vec3 v = vec3(sqrt(1.0 - n_dot_v * n_dot_v), 0.0, n_dot_v);
    vec3 n = vec3(0.0, 0.0, 1.0);
    float a = 0.0, b = 0.0, k = alpha / 2.0;
    for (uint i = 0u; i < uint(SAMPLE_COUNT); ++i) {
        vec3 h = importance_sample_ggx(hammersley(i, uint(SAMPLE_COUNT)), alpha, n);
        vec3 l = reflect(-v, h);
        float n_dot_l = clamp(l.z, 0.0, 1.0);
        float n_dot_h = clamp(h.z, 0.0, 1.0);
        float v_dot_h = clamp(dot(v, h), 0.0, 1.0);
        if (n_dot_l > 0.0) {
            float g_vis = g1(n_dot_l, k) * g1(n_dot_v, k) * v_dot_h / max(n_dot_h * n_dot_v, 1e-6);
            float fc = pow(1.0 - v_dot_h, 5.0);
            a += (1.0 - fc) * g_vis;
            b += fc * g_vis;
        }
    }
    f_color = vec4(a / float(SAMPLE_COUNT), b / float(SAMPLE_COUNT), 0.0, 1.0);
}
#endif
