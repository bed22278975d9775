#version 300 es
// A full-viewport triangle pair from gl_VertexID (no buffers).
void main() {
  vec2 corner = vec2(float((gl_VertexID & 1) << 1), float(gl_VertexID & 2)) - 1.0;
  gl_Position = vec4(corner, 0.0, 1.0);
}
