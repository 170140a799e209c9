// Depth only: the shadow maps render.ao bakes visibility from, and the depth pre-pass of cube captures.
#if defined VERTEX_SHADER
in vec3 in_position;
uniform mat4 u_mvp;
void main() { gl_Position = u_mvp * vec4(in_position, 1.0); }
#elif defined FRAGMENT_SHADER
out vec4 f_color;
void main() { f_color = vec4(gl_FragCoord.z); }
#endif
