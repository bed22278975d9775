#version 430
// One triangle that covers the viewport (no vertex buffer): ids 0, 1, 2 -> (-1,-1), (3,-1), (-1,3).

out vec2 uv;  // [0, 1]² over the viewport, (0, 0) bottom-left

void main() {
    vec2 position = vec2(float((gl_VertexID & 1) << 2), float((gl_VertexID & 2) << 1)) - 1.0;
    uv = position * 0.5 + 0.5;
    gl_Position = vec4(position, 0.0, 1.0);
}
