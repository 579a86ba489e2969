// Screen-space glyph quads; a_pos in pixels from the top-left corner.
in vec2 a_pos;
in vec2 a_uv;
uniform vec2 u_screen;
uniform vec2 u_offset;
out vec2 v_uv;

void main() {
    vec2 p = a_pos + u_offset;
    v_uv = a_uv;
    gl_Position = vec4(2.0 * p.x / u_screen.x - 1.0, 1.0 - 2.0 * p.y / u_screen.y, 0.0, 1.0);
}
