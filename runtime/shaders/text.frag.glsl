// Glyph coverage from a single-channel atlas, drawn with alpha blending.
in vec2 v_uv;
uniform sampler2D u_font;
uniform vec4 u_color;
out vec4 f_color;

void main() {
    float a = texture(u_font, v_uv).r;
    f_color = vec4(u_color.rgb, u_color.a * a);
}
