#version 430
// Shows the compositor's textures: colour over a background, depth or opacity as grey.

in vec2 uv;
out vec4 frag_color;

uniform sampler2D color_texture;  // RGBA32F: r, g, b, opacity (texture row 0 = top image row)
uniform sampler2D depth_texture;  // R32F: expected depth Σ w t
uniform int mode;                 // 0 colour, 1 depth, 2 opacity
uniform float near;               // depth shown black ...
uniform float far;                // ... to white
uniform vec3 background;          // colour behind the unabsorbed part of each ray

void main() {
    // texture row 0 holds the top image row, so flip: the viewport's top samples t = 0
    vec2 st = vec2(uv.x, 1.0 - uv.y);
    vec4 color = texture(color_texture, st);
    vec3 shown;
    if (mode == 1) {
        // an empty ray has depth 0 <= near, so it shows black like the nearest surfaces
        shown = vec3(clamp((texture(depth_texture, st).r - near) / (far - near), 0.0, 1.0));
    } else if (mode == 2) {
        shown = vec3(color.a);
    } else {
        shown = color.rgb + (1.0 - color.a) * background;
    }
    frag_color = vec4(shown, 1.0);
}
