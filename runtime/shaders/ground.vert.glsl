// The ground plane y = 0: one big quad.
in vec2 a_xz;
uniform mat4 u_view_proj;
out vec3 v_world;

void main() {
    v_world = vec3(a_xz.x, 0.0, a_xz.y);
    gl_Position = u_view_proj * vec4(v_world, 1.0);
}
