// Shared by every rapid-avatar shader: colour space, lighting, matrix textures.
// (#version and #defines are prepended by runtime.gl.ResourceScope.program.)

vec3 srgb_to_linear(vec3 c) {
    return mix(c / 12.92, pow((c + 0.055) / 1.055, vec3(2.4)), step(0.04045, c));
}

vec3 linear_to_srgb(vec3 c) {
    c = clamp(c, 0.0, 1.0);
    return mix(c * 12.92, 1.055 * pow(c, vec3(1.0 / 2.4)) - 0.055, step(0.0031308, c));
}

// Affine matrix m of a bone texture: texels 3m .. 3m+2 in row-major texel order, one
// matrix row each (runtime/skinning.py documents the layout; width is a multiple of 3).
// Returns the mat4 whose rows are the three texels and (0, 0, 0, 1).
mat4 fetch_matrix(sampler2D tex, int m) {
    int t = 3 * m;
    int w = textureSize(tex, 0).x;
    ivec2 p = ivec2(t % w, t / w);
    vec4 r0 = texelFetch(tex, p, 0);
    vec4 r1 = texelFetch(tex, p + ivec2(1, 0), 0);
    vec4 r2 = texelFetch(tex, p + ivec2(2, 0), 0);
    return mat4(vec4(r0.x, r1.x, r2.x, 0.0), vec4(r0.y, r1.y, r2.y, 0.0),
                vec4(r0.z, r1.z, r2.z, 0.0), vec4(r0.w, r1.w, r2.w, 1.0));
}
