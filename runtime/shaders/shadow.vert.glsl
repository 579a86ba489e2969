// Blob contact shadows: one ground quad per instance under its model matrix,
// multiplied into the framebuffer (blend DST_COLOR, ZERO).
in vec2 a_corner;            // [-1, 1]^2
in mat4 i_model;
uniform mat4 u_view_proj;
uniform vec3 u_shadow_center; // model space, on the ground (y = 0)
uniform vec2 u_shadow_radius; // model space, x and z half-extents
out vec2 v_corner;

void main() {
    v_corner = a_corner;
    vec3 p = u_shadow_center + vec3(a_corner.x * u_shadow_radius.x, 0.004, a_corner.y * u_shadow_radius.y);
    gl_Position = u_view_proj * (i_model * vec4(p, 1.0));
}
