// Linear-blend or (DUAL_QUATERNION) dual-quaternion skinning, up to 4 influences,
// instanced.
// Default: instance i's bone matrices are matrices i_anim.x * J .. + J-1 of the bone
//   texture u_matrices (uploaded once per frame for all instances of the mesh, or
//   resolved from baked animation by the palette pass).
// NORMAL_MAP: the tangents are skinned too, for the fragment shader's normal map.
// BAKED: the vertex shader itself reads the baked animation texture u_baked by the
//   instance's i_anim = (first frame, frame count, fps, time) (see baked.glsl).
#include "common.glsl"
#include "quat.glsl"
#ifdef BAKED
#include "baked.glsl"
#endif

in vec3 a_position;
in vec3 a_normal;
in vec2 a_uv;
in vec4 a_color;      // sRGB, normalised
in uvec4 a_joints;
in vec4 a_weights;
#ifdef NORMAL_MAP
in vec4 a_tangent;    // xyz along u, w handedness (glTF TANGENT)
#endif

in mat4 i_model;
in vec4 i_tint;       // linear RGBA multiplier
in vec4 i_anim;

uniform mat4 u_view_proj;
uniform sampler2D u_matrices;
uniform int u_joint_count;

out vec3 v_world;
out vec3 v_normal;
out vec2 v_uv;
out vec4 v_color;
#ifdef NORMAL_MAP
out vec4 v_tangent;
#endif

#ifndef INFLUENCES
#define INFLUENCES 4
#endif

#ifdef BAKED
int g_row0, g_row1;
float g_mix;
mat4 bone_matrix(int j) { return baked_bone(j, g_row0, g_row1, g_mix); }
#else
int g_row;
mat4 bone_matrix(int j) { return fetch_matrix(u_matrices, g_row + j); }
#endif

void main() {
    ivec4 j = ivec4(a_joints);
#ifdef BAKED
    baked_frames(i_anim, u_joint_count, g_row0, g_row1, g_mix);
#else
    g_row = int(i_anim.x) * u_joint_count;
#endif
    // INFLUENCES (4, 2 or 1) is the level's largest influence count: far levels keep
    // fewer (runtime/lod.py), and each influence dropped saves a quarter of the work.
#ifdef DUAL_QUATERNION
    DualBlend acc = DualBlend(vec4(0.0), vec4(0.0), 0.0);
    dq_add(acc, bone_matrix(j.x), a_weights.x);
#if INFLUENCES > 1
    dq_add(acc, bone_matrix(j.y), a_weights.y);
#endif
#if INFLUENCES > 2
    dq_add(acc, bone_matrix(j.z), a_weights.z);
    dq_add(acc, bone_matrix(j.w), a_weights.w);
#endif
    mat4 skin = dq_matrix(acc);
#else
    mat4 skin = a_weights.x * bone_matrix(j.x);
#if INFLUENCES > 1
    skin += a_weights.y * bone_matrix(j.y);
#endif
#if INFLUENCES > 2
    skin += a_weights.z * bone_matrix(j.z);
    skin += a_weights.w * bone_matrix(j.w);
#endif
#endif
    vec4 world = i_model * (skin * vec4(a_position, 1.0));
    v_world = world.xyz;
    v_normal = mat3(i_model) * (mat3(skin) * a_normal);
#ifdef NORMAL_MAP
    v_tangent = vec4(mat3(i_model) * (mat3(skin) * a_tangent.xyz), a_tangent.w);
#endif
    v_uv = a_uv;
    v_color = vec4(srgb_to_linear(a_color.rgb), a_color.a) * i_tint;
    gl_Position = u_view_proj * world;
}
