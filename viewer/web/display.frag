#version 300 es
// The frame over the model's background, as the window shows it (Frame.over): rgb + (1 − a)·bg.
precision highp float;
uniform highp sampler2D frame;  // RGBA32F (r, g, b, opacity), row 0 = the image's top row
uniform vec3 background;
uniform vec2 size;              // canvas pixels
out vec4 color;

void main() {
  vec2 uv = vec2(gl_FragCoord.x / size.x, 1.0 - gl_FragCoord.y / size.y);
  vec4 c = texture(frame, uv);
  color = vec4(clamp(c.rgb + (1.0 - c.a) * background, 0.0, 1.0), 1.0);
}
