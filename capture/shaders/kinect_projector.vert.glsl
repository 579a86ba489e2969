#version 330
// Projector pass: linear depth of the scene as the IR projector sees it.
// Positions are world metres; u_world_to_view maps them into the projector's OpenCV
// frame (x right, y down, z forward) and u_clip into GL clip space.
uniform mat4 u_world_to_view;
uniform mat4 u_clip;
in vec3 in_position;
out float v_z;

void main() {
    vec4 p = u_world_to_view * vec4(in_position, 1.0);
    v_z = p.z;
    gl_Position = u_clip * p;
}
