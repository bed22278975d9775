#version 300 es
// The frame over the model's background, as the window shows it (Frame.over): rgb + (1 − a)·bg.
precision highp float;
uniform highp sampler2D frame;  // RGBA32F (r, g, b, opacity), rendered with GL's rows: texel
                                // row 0 is the image's bottom row, as the canvas's row 0 is
uniform vec3 background;
uniform vec2 size;              // canvas pixels
out vec4 color;

void main() {
  vec2 uv = gl_FragCoord.xy / size;
  vec4 c = texture(frame, uv);
  color = vec4(clamp(c.rgb + (1.0 - c.a) * background, 0.0, 1.0), 1.0);
}
