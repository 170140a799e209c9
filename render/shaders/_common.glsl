// Shared constants and functions, included by the program files.
// References:
//  [1] Sloan 2008, "Stupid Spherical Harmonics (SH) Tricks" (real SH, recurrences).
//  [2] Karis 2013, "Real Shading in Unreal Engine 4" (GGX importance sampling, split sum).
//  [3] Walter et al. 2007, "Microfacet Models for Refraction through Rough Surfaces" (GGX).
#ifndef SONDA_COMMON
#define SONDA_COMMON
const float PI = 3.14159265358979;

#ifdef SH_ORDER
#define SH_COUNT ((SH_ORDER + 1) * (SH_ORDER + 1))
// K_l^m of the orthonormal real basis, index l*(l+1)+m for m >= 0 (injected from Python: SH_NORMS).
const float SH_K[SH_COUNT] = float[SH_COUNT](SH_NORMS);

// sum_k c_k Y_k(d) for the real orthonormal SH up to SH_ORDER, index k = l(l+1)+m, no Condon-Shortley
// phase, on the world direction d = (x, y, z) with z the polar axis (band 1: y, z, x times 0.488603).
// Y_lm = K_lm Q_l^m(z) * {1, sqrt2 Re (x+iy)^m, sqrt2 Im (x+iy)^|m|}; Q by the Legendre recurrence [1].
#if SH_ORDER <= 2
// Orders 0-2 written out: the recurrence below for these terms (Q_1^0 = z, Q_1^1 = 1, Q_2^0 = (3z^2 - 1)/2,
// Q_2^1 = 3z, Q_2^2 = 3; (x + iy)^2 = x^2 - y^2 + 2ixy). llvmpipe runs every side of the recurrence's
// branches: the loop form made the bunny's diffuse shading at 1280x720 take 19 ms instead of 8.
vec3 sh_eval(vec3 c[SH_COUNT], vec3 d) {
    vec3 sum = c[0] * SH_K[0];
#if SH_ORDER >= 1
    const float S2 = 1.41421356237;
    sum += c[2] * (SH_K[2] * d.z) + (c[3] * d.x + c[1] * d.y) * (S2 * SH_K[3]);
#endif
#if SH_ORDER >= 2
    sum += c[6] * (SH_K[6] * (1.5 * d.z * d.z - 0.5)) + (c[7] * d.x + c[5] * d.y) * (S2 * SH_K[7] * 3.0 * d.z)
         + (c[8] * (d.x * d.x - d.y * d.y) + c[4] * (2.0 * d.x * d.y)) * (S2 * SH_K[8] * 3.0);
#endif
    return sum;
}
#else
vec3 sh_eval(vec3 c[SH_COUNT], vec3 d) {
    vec3 sum = vec3(0.0);
    float re = 1.0, im = 0.0;   // (x + i y)^m
    float qmm = 1.0;            // Q_m^m = (2m - 1)!!
    for (int m = 0; m <= SH_ORDER; ++m) {
        float q2 = 0.0, q1 = 0.0;
        for (int l = m; l <= SH_ORDER; ++l) {
            float q;
            if (l == m) q = qmm;
            else if (l == m + 1) q = d.z * float(2 * m + 1) * qmm;
            else q = (float(2 * l - 1) * d.z * q1 - float(l + m - 1) * q2) / float(l - m);
            q2 = q1; q1 = q;
            int k = l * (l + 1);
            if (m == 0) {
                sum += c[k] * (SH_K[k] * q);
            } else {
                float a = 1.41421356237 * SH_K[k + m] * q;
                sum += c[k + m] * (a * re) + c[k - m] * (a * im);
            }
        }
        float nre = re * d.x - im * d.y;
        im = re * d.y + im * d.x;
        re = nre;
        qmm *= float(2 * m + 1);
    }
    return sum;
}
#endif
#endif

// Van der Corput radical inverse: the Hammersley point set for fixed-count quadrature [2].
vec2 hammersley(uint i, uint n) {
    uint b = i;
    b = (b << 16u) | (b >> 16u);
    b = ((b & 0x55555555u) << 1u) | ((b & 0xAAAAAAAAu) >> 1u);
    b = ((b & 0x33333333u) << 2u) | ((b & 0xCCCCCCCCu) >> 2u);
    b = ((b & 0x0F0F0F0Fu) << 4u) | ((b & 0xF0F0F0F0u) >> 4u);
    b = ((b & 0x00FF00FFu) << 8u) | ((b & 0xFF00FF00u) >> 8u);
    return vec2(float(i) / float(n), float(b) * 2.3283064365386963e-10);
}

// GGX half vector about n for alpha = roughness^2 [2, eq. (importance sample GGX)].
vec3 importance_sample_ggx(vec2 xi, float alpha, vec3 n) {
    float phi = 2.0 * PI * xi.x;
    float cos_t = sqrt((1.0 - xi.y) / (1.0 + (alpha * alpha - 1.0) * xi.y));
    float sin_t = sqrt(max(0.0, 1.0 - cos_t * cos_t));
    vec3 h = vec3(sin_t * cos(phi), sin_t * sin(phi), cos_t);
    vec3 up = abs(n.z) < 0.999 ? vec3(0.0, 0.0, 1.0) : vec3(1.0, 0.0, 0.0);
    vec3 tx = normalize(cross(up, n));
    vec3 ty = cross(n, tx);
    return tx * h.x + ty * h.y + n * h.z;
}

// GGX normal distribution D(h) [3, eq. 33].
float d_ggx(float n_dot_h, float alpha) {
    float a2 = alpha * alpha;
    float d = n_dot_h * n_dot_h * (a2 - 1.0) + 1.0;
    return a2 / (PI * d * d);
}

// Direction of texel (s, t) in [0,1]^2 of cube face f, the OpenGL major-axis table (+X,-X,+Y,-Y,+Z,-Z).
vec3 cube_face_direction(int f, vec2 st) {
    vec2 c = st * 2.0 - 1.0;
    vec3 d;
    if (f == 0) d = vec3(1.0, -c.y, -c.x);
    else if (f == 1) d = vec3(-1.0, -c.y, c.x);
    else if (f == 2) d = vec3(c.x, 1.0, c.y);
    else if (f == 3) d = vec3(c.x, -1.0, -c.y);
    else if (f == 4) d = vec3(c.x, -c.y, 1.0);
    else d = vec3(-c.x, -c.y, -1.0);
    return normalize(d);
}

float luminance(vec3 c) { return dot(c, vec3(0.2126, 0.7152, 0.0722)); }  // Rec. 709 / sRGB primaries
#endif
