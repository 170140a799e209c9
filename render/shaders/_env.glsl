// The environment's encoded storage formats (render/environment.py, irradiance/encodings.py), decoded
// texel by texel and filtered after decoding. ENV_ENCODING: 1 RGBE8 (Ward 1991: m * 2^(E - 136)),
// 2 RGBM8 (Karis 2009: q/255 * M/255 * range), 3 LogLuv32 (Ward Larson 1998). The texture is an RGBA8
// 2D array, one layer per cube face in GL's order, row 0 at t = 0 as a cube face is uploaded.
// Filtering is seamless, as GL's TEXTURE_CUBE_MAP_SEAMLESS: a footprint texel past the face's edge is
// the texel of the neighbouring face that its centre's direction (on the face's plane, extended) meets.
#ifndef SONDA_ENV
#define SONDA_ENV
#ifdef ENV_ENCODING
#include "_common.glsl"
uniform float u_env_rgbm_range;

vec3 env_decode(vec4 texel) {
    vec4 c = floor(texel * 255.0 + 0.5);  // the stored codes
#if ENV_ENCODING == 1
    return c.a == 0.0 ? vec3(0.0) : c.rgb * exp2(c.a - 136.0);
#elif ENV_ENCODING == 2
    return c.rgb / 255.0 * (c.a / 255.0 * u_env_rgbm_range);
#else
    float le = c.r * 256.0 + c.g;
    if (le == 0.0) return vec3(0.0);
    float y = exp2((le + 0.5) / 256.0 - 64.0);
    float u = (c.b + 0.5) / 410.0, v = (c.a + 0.5) / 410.0;
    float d = 6.0 * u - 16.0 * v + 12.0;
    float x_c = 9.0 * u / d, y_c = 4.0 * v / d;
    vec3 xyz = vec3(x_c / y_c * y, y, (1.0 - x_c - y_c) / y_c * y);
    // XYZ -> linear sRGB (D65), the inverse of irradiance.encodings' matrix
    mat3 to_rgb = mat3(3.2409699, -0.9692436, 0.0556301,
                       -1.5373832, 1.8759675, -0.2039770,
                       -0.4986108, 0.0415551, 1.0569715);
    return max(to_rgb * xyz, vec3(0.0));
#endif
}

// The face and (s, t) in [0, 1]^2 of direction d: the major-axis table of the GL specification.
int env_face(vec3 d, out vec2 st) {
    vec3 a = abs(d);
    int face;
    float sc, tc, ma;
    if (a.x >= a.y && a.x >= a.z) {
        face = d.x > 0.0 ? 0 : 1; ma = a.x; sc = d.x > 0.0 ? -d.z : d.z; tc = -d.y;
    } else if (a.y >= a.z) {
        face = d.y > 0.0 ? 2 : 3; ma = a.y; sc = d.x; tc = d.y > 0.0 ? d.z : -d.z;
    } else {
        face = d.z > 0.0 ? 4 : 5; ma = a.z; sc = d.z > 0.0 ? d.x : -d.x; tc = -d.y;
    }
    st = vec2(sc, tc) / (2.0 * ma) + 0.5;
    return face;
}

// One decoded texel; past the face's edge, the neighbouring face's texel (seamless).
vec3 env_texel(sampler2DArray codes, int face, ivec2 xy, int level, ivec2 size) {
    if (any(lessThan(xy, ivec2(0))) || any(greaterThanEqual(xy, size))) {
        vec2 st;
        int other = env_face(cube_face_direction(face, (vec2(xy) + 0.5) / vec2(size)), st);
        ivec2 there = clamp(ivec2(floor(st * vec2(size))), ivec2(0), size - 1);
        return env_decode(texelFetch(codes, ivec3(there, other), level));
    }
    return env_decode(texelFetch(codes, ivec3(xy, face), level));
}

// Bilinear after decoding over the 2x2 texels round (s, t).
vec3 env_bilinear(sampler2DArray codes, int face, vec2 st, int level) {
    ivec2 size = textureSize(codes, level).xy;
    vec2 p = st * vec2(size) - 0.5;
    vec2 i0 = floor(p);
    vec2 f = p - i0;
    ivec2 lo = ivec2(i0);
    vec3 c00 = env_texel(codes, face, lo, level, size);
    vec3 c10 = env_texel(codes, face, lo + ivec2(1, 0), level, size);
    vec3 c01 = env_texel(codes, face, lo + ivec2(0, 1), level, size);
    vec3 c11 = env_texel(codes, face, lo + ivec2(1, 1), level, size);
    return mix(mix(c00, c10, f.x), mix(c01, c11, f.x), f.y);
}

// Trilinear after decoding: the two mips round lod, at most max_level.
vec3 env_lookup(sampler2DArray codes, vec3 d, float lod, float max_level) {
    vec2 st;
    int face = env_face(d, st);
    float l = clamp(lod, 0.0, max_level);
    float l0 = floor(l);
    vec3 a = env_bilinear(codes, face, st, int(l0));
    if (l - l0 < 1e-4) return a;
    return mix(a, env_bilinear(codes, face, st, int(min(l0 + 1.0, max_level))), l - l0);
}
#endif
#endif
