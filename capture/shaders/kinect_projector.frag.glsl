#version 330
in float v_z;
layout(location = 0) out float f_z;

void main() {
    f_z = v_z;
}
