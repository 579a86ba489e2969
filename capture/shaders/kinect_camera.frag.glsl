#version 330
// Writes the noise-free depth z (metres along the optical axis), the cosine of the
// angle between surface normal and camera ray, and whether the IR projector (offset by
// u_projector in camera coordinates) sees this point: it does when the point is not
// farther than the projector's own depth map at the pixel it projects to. Colour is
// the vertex colour (sRGB) lit by an ambient term, a headlight and a key light.
uniform sampler2D u_projector_depth;
uniform vec3 u_projector;      // projector centre in camera coordinates (metres)
uniform vec4 u_projector_k;    // projector map fx, fy, cx, cy (pixels)
uniform vec2 u_bias;           // shadow test tolerance: metres + fraction of depth
uniform vec3 u_key_light;      // unit direction towards the key light, camera frame
uniform vec3 u_light;          // ambient, headlight, key light strengths
in vec3 v_pos;
in vec3 v_normal;
in vec4 v_color;
layout(location = 0) out vec4 f_color;
layout(location = 1) out vec4 f_geom;

void main() {
    vec3 n = normalize(v_normal);
    vec3 to_cam = normalize(-v_pos);
    float c = dot(n, to_cam);
    if (c < 0.0) {
        n = -n;
        c = -c;
    }
    float shadow = 1.0;
    vec3 pp = v_pos - u_projector;
    if (pp.z > 0.0) {
        vec2 uv = u_projector_k.xy * pp.xy / pp.z + u_projector_k.zw;
        ivec2 px = ivec2(floor(uv + 0.5));
        ivec2 size = textureSize(u_projector_depth, 0);
        if (px.x >= 0 && px.y >= 0 && px.x < size.x && px.y < size.y) {
            float zmap = texelFetch(u_projector_depth, px, 0).r;
            shadow = (zmap > 0.0 && pp.z > zmap + u_bias.x + u_bias.y * pp.z) ? 1.0 : 0.0;
        }
    }
    vec3 albedo = pow(v_color.rgb, vec3(2.2));
    float light = u_light.x + u_light.y * c + u_light.z * max(dot(n, u_key_light), 0.0);
    f_color = vec4(pow(clamp(albedo * light, 0.0, 1.0), vec3(1.0 / 2.2)), 1.0);
    f_geom = vec4(v_pos.z, c, shadow, 1.0);
}
