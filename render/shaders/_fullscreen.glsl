// One triangle covering the viewport, from gl_VertexID (no vertex buffer); v_uv in [0,1]^2.
// FAR_PLANE: at depth 1, behind everything drawn (the sky, drawn last with the depth test "<=").
out vec2 v_uv;
void main() {
    vec2 p = vec2(float((gl_VertexID << 1) & 2), float(gl_VertexID & 2));
    v_uv = p;
#ifdef FAR_PLANE
    gl_Position = vec4(p * 2.0 - 1.0, 1.0, 1.0);
#else
    gl_Position = vec4(p * 2.0 - 1.0, 0.0, 1.0);
#endif
}
