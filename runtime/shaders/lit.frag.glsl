// Skinned characters: vertex colour x base-colour texture x base colour factor, lit;
// cut out where alpha is below the mesh's cutoff (glTF MASK).
#include "common.glsl"
#include "lighting.glsl"

in vec3 v_world;
in vec3 v_normal;
in vec2 v_uv;
in vec4 v_color;

uniform sampler2D u_base_texture;   // sRGB storage: samples come back linear
uniform vec4 u_base_color;     // linear RGBA factor (glTF baseColorFactor)
uniform bool u_textured;
uniform float u_alpha_cutoff;  // glTF MASK cutoff; negative: opaque, alpha ignored

out vec4 f_color;

void main() {
    vec4 albedo = v_color * u_base_color;
    if (u_textured) {
        albedo *= texture(u_base_texture, v_uv);
    }
    if (albedo.a < u_alpha_cutoff) discard;
    vec3 n = normalize(v_normal);
    if (!gl_FrontFacing) n = -n;
    f_color = vec4(linear_to_srgb(shade(albedo.rgb, n, v_world)), 1.0);
}
