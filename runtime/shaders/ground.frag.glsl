// A lit checkerboard of 1 m tiles with anti-aliased edges.
#include "common.glsl"
#include "lighting.glsl"

in vec3 v_world;
uniform vec3 u_ground_albedo_a;   // linear
uniform vec3 u_ground_albedo_b;
out vec4 f_color;

void main() {
    vec2 p = v_world.xz;
    vec2 w = max(fwidth(p), vec2(1e-4));
    vec2 s = clamp(0.5 + 0.5 * sin(3.14159265 * p) / (3.14159265 * w * 0.5), 0.0, 1.0);
    float checker = abs(s.x - s.y);
    vec3 albedo = mix(u_ground_albedo_a, u_ground_albedo_b, checker);
    f_color = vec4(linear_to_srgb(shade(albedo, vec3(0.0, 1.0, 0.0), v_world)), 1.0);
}
