// Baked animation textures (runtime/baked.py): per frame and joint two texels, the
// bone's rotation quaternion q and (t, s) with t the posed joint position and s a
// uniform scale, then one texel per joint with its bind position c (from texel
// u_centers on), so that B p = s R(q) (p - c) + t. q is nlerped and (t, s) lerped
// between the two neighbouring frames.
// anim = (first frame, frame count (negative: clamp instead of loop), fps, time s).

#include "quat.glsl"

uniform sampler2D u_baked;
uniform int u_centers;

vec4 baked_texel(int i) {
    int w = textureSize(u_baked, 0).x;
    return texelFetch(u_baked, ivec2(i % w, i / w), 0);
}

// The frames (first bone index of each, in units of bones) and the mix between them.
void baked_frames(vec4 anim, int joint_count, out int row0, out int row1, out float a) {
    float frames = abs(anim.y);
    float last = max(frames - 1.0, 0.0);
    float f = anim.w * anim.z;
    f = (anim.y > 0.0 && last > 0.0) ? mod(f, last) : clamp(f, 0.0, last);
    float f0 = min(floor(f), max(last - 1.0, 0.0));
    a = clamp(f - f0, 0.0, 1.0);
    row0 = (int(anim.x) + int(f0)) * joint_count;
    row1 = (int(anim.x) + int(min(f0 + 1.0, last))) * joint_count;
}

mat4 baked_bone(int j, int row0, int row1, float a) {
    int i0 = 2 * (row0 + j);
    int i1 = 2 * (row1 + j);
    vec4 q0 = baked_texel(i0);
    vec4 q1 = baked_texel(i1);
    vec4 ts = mix(baked_texel(i0 + 1), baked_texel(i1 + 1), a);
    vec3 c = baked_texel(u_centers + j).xyz;
    vec4 q = normalize(mix(q0, dot(q0, q1) < 0.0 ? -q1 : q1, a));
    mat3 r = ts.w * quat_to_mat3(q);
    return mat4(vec4(r[0], 0.0), vec4(r[1], 0.0), vec4(r[2], 0.0), vec4(ts.xyz - r * c, 1.0));
}
