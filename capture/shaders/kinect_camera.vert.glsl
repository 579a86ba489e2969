#version 330
// Camera pass: camera-frame position and normal per fragment, and vertex colour.
uniform mat4 u_world_to_view;
uniform mat4 u_clip;
in vec3 in_position;
in vec3 in_normal;
in vec4 in_color;
out vec3 v_pos;
out vec3 v_normal;
out vec4 v_color;

void main() {
    vec4 p = u_world_to_view * vec4(in_position, 1.0);
    v_pos = p.xyz;
    v_normal = mat3(u_world_to_view) * in_normal;
    v_color = in_color;
    gl_Position = u_clip * p;
}
