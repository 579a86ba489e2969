in vec2 v_corner;
uniform float u_shadow_strength;
out vec4 f_color;

void main() {
    float d = length(v_corner);
    if (d >= 1.0) discard;
    float a = u_shadow_strength * (1.0 - smoothstep(0.15, 1.0, d));
    f_color = vec4(vec3(1.0 - a), 1.0);
}
