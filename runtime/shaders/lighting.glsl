// Hemisphere + directional lighting and distance fog, in linear RGB.
uniform vec3 u_sun_dir;        // unit vector towards the sun
uniform vec3 u_sun_color;
uniform vec3 u_sky_color;
uniform vec3 u_ground_color;
uniform vec3 u_fog_color;      // linear RGB
uniform float u_fog_density;   // per metre
uniform vec3 u_eye;

// glow: light the surface gives off (glTF emissive), added before the fog.
vec3 shade_glowing(vec3 albedo, vec3 glow, vec3 n, vec3 world) {
    float hemi = 0.5 + 0.5 * n.y;
    vec3 ambient = mix(u_ground_color, u_sky_color, hemi);
    float sun = max(dot(n, u_sun_dir), 0.0);
    vec3 c = albedo * (ambient + u_sun_color * sun) + glow;
    float fog = 1.0 - exp(-u_fog_density * distance(world, u_eye));
    return mix(c, u_fog_color, fog);
}

vec3 shade(vec3 albedo, vec3 n, vec3 world) {
    return shade_glowing(albedo, vec3(0.0), n, world);
}
