#version 300 es
// Volume rendering along each ray: the WebGL2 copy of viewer/shaders/composite.comp (dense path)
// and train.rendering.volumetric_rendering, parity-tested in tests/viewer/test_web.py. One
// fragment per ray of a band of rows; the band's samples are texels (i, ray) of `samples`:
// rgb and raw σ, zero where the occupancy grid skipped a sample (α = 0 adds exactly nothing).
// compositor.js injects LAST_DELTA and MAX_SAMPLES as #defines after the #version line.
precision highp float;
precision highp int;

#ifndef LAST_DELTA
#define LAST_DELTA 1e9
#endif
#ifndef MAX_SAMPLES
#define MAX_SAMPLES 1024
#endif

uniform highp sampler2D samples;  // [band rays, N] RGBA32F: rgb, σ
uniform highp sampler2D depths;   // [1, N] R32F: the shared t_i
uniform int n_samples;
uniform int width;                // image width
uniform int first_row;            // the band's first image row
uniform int height;               // image height (gl_FragCoord.y counts from the bottom)
out vec4 result;                  // (r, g, b, opacity)

void main() {
  int column = int(gl_FragCoord.x);
  int row = height - 1 - int(gl_FragCoord.y);
  int ray = (row - first_row) * width + column;
  vec3 color = vec3(0.0);
  float opacity = 0.0;
  float transmittance = 1.0;  // exclusive: T_1 = 1, T_i = Π_{j<i} exp(−σ_j δ_j)
  float t = texelFetch(depths, ivec2(0, 0), 0).r;
  for (int i = 0; i < MAX_SAMPLES; ++i) {
    if (i >= n_samples) break;
    float t_next = (i + 1 < n_samples) ? texelFetch(depths, ivec2(i + 1, 0), 0).r : 0.0;
    // δ_N = 1e9: the last sample absorbs whatever the ray has left
    float delta = (i + 1 < n_samples) ? t_next - t : LAST_DELTA;
    vec4 s = texelFetch(samples, ivec2(i, ray), 0);
    float sigma = max(s.a, 0.0);  // ReLU here, not in the network
    float survival = exp(-sigma * delta);
    float weight = transmittance * (1.0 - survival);
    color += weight * s.rgb;
    opacity += weight;
    transmittance *= survival;
    t = t_next;
  }
  result = vec4(color, opacity);
}
