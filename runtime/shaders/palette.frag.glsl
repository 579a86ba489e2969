// Resolves baked animation into a bone palette: each fragment is one texel of the
// bone texture (runtime/skinning.py layout: 3 texels, the affine rows, per matrix),
// matrix m = instance * J + joint, evaluated from the instance's (clip, time) in
// u_anim. The skinning shader then reads it like CPU-uploaded bones, so far
// characters are interpolated once per bone, not once per vertex influence.
#include "baked.glsl"

uniform sampler2D u_anim;      // one texel per instance: (first, frames, fps, time)
uniform int u_joint_count;
uniform int u_matrix_count;    // instances * joints
uniform int u_width;           // texels per palette row (a multiple of 3)
out vec4 f_row;

void main() {
    ivec2 p = ivec2(gl_FragCoord.xy);
    int i = p.y * u_width + p.x;
    int m = i / 3;
    if (m >= u_matrix_count) discard;
    int inst = m / u_joint_count;
    int j = m - inst * u_joint_count;
    int aw = textureSize(u_anim, 0).x;
    vec4 anim = texelFetch(u_anim, ivec2(inst % aw, inst / aw), 0);
    int row0, row1;
    float a;
    baked_frames(anim, u_joint_count, row0, row1, a);
    mat4 b = baked_bone(j, row0, row1, a);
    int r = i - 3 * m;
    f_row = vec4(b[0][r], b[1][r], b[2][r], b[3][r]);
}
