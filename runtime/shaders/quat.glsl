// Quaternions (vec4, scalar-last like the rest of the project) and dual-quaternion
// skinning (runtime/skinning.py documents the method; cpu_skin is its reference).

// Rotation matrix of a unit quaternion.
mat3 quat_to_mat3(vec4 q) {
    vec3 q2 = q.xyz * 2.0;
    float xx = q.x * q2.x, yy = q.y * q2.y, zz = q.z * q2.z;
    float xy = q.x * q2.y, xz = q.x * q2.z, yz = q.y * q2.z;
    float wx = q.w * q2.x, wy = q.w * q2.y, wz = q.w * q2.z;
    return mat3(1.0 - yy - zz, xy + wz, xz - wy,
                xy - wz, 1.0 - xx - zz, yz + wx,
                xz + wy, yz - wx, 1.0 - xx - yy);
}

#ifdef DUAL_QUATERNION
// Unit quaternion of a rotation matrix (m[column][row]; Shepperd's branches keep the
// division away from zero).
vec4 quat_from_mat3(mat3 m) {
    float tr = m[0][0] + m[1][1] + m[2][2];
    if (tr > 0.0) {
        float s = 0.5 / sqrt(tr + 1.0);
        return vec4((m[1][2] - m[2][1]) * s, (m[2][0] - m[0][2]) * s, (m[0][1] - m[1][0]) * s, 0.25 / s);
    }
    if (m[0][0] > m[1][1] && m[0][0] > m[2][2]) {
        float s = 2.0 * sqrt(1.0 + m[0][0] - m[1][1] - m[2][2]);
        return vec4(0.25 * s, (m[1][0] + m[0][1]) / s, (m[2][0] + m[0][2]) / s, (m[1][2] - m[2][1]) / s);
    }
    if (m[1][1] > m[2][2]) {
        float s = 2.0 * sqrt(1.0 + m[1][1] - m[0][0] - m[2][2]);
        return vec4((m[1][0] + m[0][1]) / s, 0.25 * s, (m[2][1] + m[1][2]) / s, (m[2][0] - m[0][2]) / s);
    }
    float s = 2.0 * sqrt(1.0 + m[2][2] - m[0][0] - m[1][1]);
    return vec4((m[2][0] + m[0][2]) / s, (m[2][1] + m[1][2]) / s, 0.25 * s, (m[0][1] - m[1][0]) / s);
}

// A running blend of bones as dual quaternions: real part, dual part, scale.
struct DualBlend { vec4 r; vec4 d; float s; };

// Adds bone matrix b (a rotation, a uniform scale, a translation) with weight w, its
// real part turned into the hemisphere of the blend's first (a zero blend takes it as
// it is).
void dq_add(inout DualBlend acc, mat4 b, float w) {
    mat3 m = mat3(b);
    float s = pow(max(determinant(m), 1e-30), 1.0 / 3.0);
    vec4 r = quat_from_mat3(m * (1.0 / s));
    vec3 t = b[3].xyz;
    vec4 d = 0.5 * vec4(r.w * t + cross(t, r.xyz), -dot(t, r.xyz));    // (t, 0) * r
    float k = dot(acc.r, r) < 0.0 ? -w : w;
    acc.r += k * r;
    acc.d += k * d;
    acc.s += w * s;
}

// The blend as a skinning matrix: the normalised dual quaternion's rotation times the
// blended scale, and its translation 2 d conj(r).
mat4 dq_matrix(DualBlend acc) {
    float n = length(acc.r);
    vec4 r = acc.r / n;
    vec4 d = acc.d / n;
    vec3 t = 2.0 * (r.w * d.xyz - d.w * r.xyz + cross(r.xyz, d.xyz));
    mat3 m = acc.s * quat_to_mat3(r);
    return mat4(vec4(m[0], 0.0), vec4(m[1], 0.0), vec4(m[2], 0.0), vec4(t, 1.0));
}
#endif
