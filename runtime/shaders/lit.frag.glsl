// Skinned characters: vertex colour x base-colour texture x base colour factor, lit,
// with the normal map's normals (glTF: tangent-space, the frame from the vertex
// tangents) and the emissive colour x map added; cut out where alpha is below the
// mesh's cutoff (glTF MASK). NORMAL_MAP and EMISSIVE: variants for meshes with them, so
// that the others pay nothing.
#include "common.glsl"
#include "lighting.glsl"

in vec3 v_world;
in vec3 v_normal;
in vec2 v_uv;
in vec4 v_color;
#ifdef NORMAL_MAP
in vec4 v_tangent;
#endif

uniform sampler2D u_base_texture;   // sRGB storage: samples come back linear
uniform vec4 u_base_color;     // linear RGBA factor (glTF baseColorFactor)
uniform bool u_textured;
uniform float u_alpha_cutoff;  // glTF MASK cutoff; negative: opaque, alpha ignored
#ifdef NORMAL_MAP
uniform sampler2D u_normal_map;     // linear storage, glTF's encoding (2 t - 1)
uniform float u_normal_scale;
#endif
#ifdef EMISSIVE
uniform vec3 u_emissive;            // linear RGB factor (glTF emissiveFactor)
uniform sampler2D u_emissive_map;   // sRGB storage; white where the mesh has none
#endif

out vec4 f_color;

void main() {
    vec4 albedo = v_color * u_base_color;
    if (u_textured) {
        albedo *= texture(u_base_texture, v_uv);
    }
    if (albedo.a < u_alpha_cutoff) discard;
    vec3 n = normalize(v_normal);
#ifdef NORMAL_MAP
    vec3 t = v_tangent.xyz - n * dot(n, v_tangent.xyz);
    if (dot(t, t) > 1e-12) {
        t = normalize(t);
        vec3 m = texture(u_normal_map, v_uv).xyz * 2.0 - 1.0;
        m.xy *= u_normal_scale;
        n = normalize(mat3(t, cross(n, t) * v_tangent.w, n) * m);
    }
#endif
    if (!gl_FrontFacing) n = -n;       // the back of a double-sided surface: the whole frame turned
#ifdef EMISSIVE
    vec3 glow = u_emissive * texture(u_emissive_map, v_uv).rgb;
#else
    vec3 glow = vec3(0.0);
#endif
    f_color = vec4(linear_to_srgb(shade_glowing(albedo.rgb, glow, n, v_world)), 1.0);
}
