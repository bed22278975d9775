#version 430
// Volume rendering along each ray: the GLSL copy of train.rendering.volumetric_rendering,
// parity-tested against it in tests/viewer/test_compositor.py. One invocation per ray.
// Python (viewer/compositor.py) injects LOCAL_SIZE_X, LAST_DELTA, OUTPUT_IMAGES and PACKED as
// #defines; the defaults below only keep the file compilable on its own.
// PACKED: the samples of ray r are entries ray_start[r] .. ray_start[r + 1] − 1 of the inputs, each
// with its index into the shared depths (the samples a skipping infer evaluated, in order along the
// ray); the ones left out have σ = 0, which adds exactly nothing below (α = 0, T unchanged), so
// walking only the listed ones gives the dense result bit for bit, in work ∝ the listed samples.

#ifndef LOCAL_SIZE_X
#define LOCAL_SIZE_X 64
#endif
#ifndef LAST_DELTA
#define LAST_DELTA 1e9
#endif
#ifndef OUTPUT_IMAGES
#define OUTPUT_IMAGES 0
#endif
#ifndef PACKED
#define PACKED 0
#endif

layout(local_size_x = LOCAL_SIZE_X) in;

// Plain float arrays: in std430 a vec3[] pads every element to 16 bytes, numpy's [.., 3] doesn't.
layout(std430, binding = 0) readonly buffer SampleRgb { float sample_rgb[]; };      // [n_rays, N, 3]
layout(std430, binding = 1) readonly buffer SampleSigma { float sample_sigma[]; };  // [n_rays, N]
layout(std430, binding = 2) readonly buffer SampleDepth { float sample_depth[]; };  // [N] or [n_rays, N]
#if PACKED
// rgb [k, 3], sigma [k]; depths [N] shared by every ray
layout(std430, binding = 4) readonly buffer SampleIndex { uint sample_index[]; };   // [k]
layout(std430, binding = 5) readonly buffer RayStart { uint ray_start[]; };         // [n_rays + 1]
#endif

#if OUTPUT_IMAGES
// Ray r goes to pixel first_pixel + r, row-major, texture row 0 = image row 0 (top).
layout(rgba32f, binding = 0) uniform writeonly image2D color_image;  // (r, g, b, opacity)
layout(r32f, binding = 1) uniform writeonly image2D depth_image;     // expected depth
uniform uint first_pixel;
#else
layout(std430, binding = 3) writeonly buffer RayOut { float ray_out[]; };  // [n_rays, 5]: r g b depth opacity
#endif

uniform uint n_rays;
uniform uint n_samples;        // any N >= 1
uniform bool per_ray_depths;   // depths [n_rays, N] instead of one [N] row shared by all rays

void main() {
    // 2-D grid of groups so more than 65535 · LOCAL_SIZE_X rays fit in one dispatch
    uint ray = gl_GlobalInvocationID.x + gl_GlobalInvocationID.y * gl_NumWorkGroups.x * LOCAL_SIZE_X;
    if (ray >= n_rays) {
        return;
    }
    vec3 color = vec3(0.0);
    float depth = 0.0;
    float opacity = 0.0;
    float transmittance = 1.0;  // exclusive: T_1 = 1, T_i = Π_{j<i} exp(−σ_j δ_j), a running product as torch.cumprod
#if PACKED
    for (uint j = ray_start[ray]; j < ray_start[ray + 1u]; ++j) {
        uint i = sample_index[j];
        float t = sample_depth[i];
        // the dense shader's δ_i = t_{i+1} − t_i (and δ_N = LAST_DELTA), the same float32 subtraction
        float delta = (i + 1u < n_samples) ? sample_depth[i + 1u] - t : LAST_DELTA;
        float sigma = max(sample_sigma[j], 0.0);
        float survival = exp(-sigma * delta);
        float weight = transmittance * (1.0 - survival);
        uint c = 3u * j;
        color += weight * vec3(sample_rgb[c], sample_rgb[c + 1u], sample_rgb[c + 2u]);
        depth += weight * t;
        opacity += weight;
        transmittance *= survival;
    }
#else
    uint base = ray * n_samples;
    uint depth_base = per_ray_depths ? base : 0u;
    float t = sample_depth[depth_base];
    for (uint i = 0u; i < n_samples; ++i) {
        float t_next = (i + 1u < n_samples) ? sample_depth[depth_base + i + 1u] : 0.0;
        // δ_N = 1e9: the last sample absorbs whatever the ray has left
        float delta = (i + 1u < n_samples) ? t_next - t : LAST_DELTA;
        float sigma = max(sample_sigma[base + i], 0.0);  // ReLU here, not in the network
        float survival = exp(-sigma * delta);            // 1 − α_i; σ huge: exp(−inf) = 0
        float weight = transmittance * (1.0 - survival);
        uint c = 3u * (base + i);
        color += weight * vec3(sample_rgb[c], sample_rgb[c + 1u], sample_rgb[c + 2u]);
        depth += weight * t;
        opacity += weight;
        transmittance *= survival;
        t = t_next;
    }
#endif

#if OUTPUT_IMAGES
    uint pixel = first_pixel + ray;
    uint width = uint(imageSize(color_image).x);
    ivec2 xy = ivec2(int(pixel % width), int(pixel / width));
    imageStore(color_image, xy, vec4(color, opacity));
    imageStore(depth_image, xy, vec4(depth, 0.0, 0.0, 0.0));
#else
    uint o = 5u * ray;
    ray_out[o] = color.r;
    ray_out[o + 1u] = color.g;
    ray_out[o + 2u] = color.b;
    ray_out[o + 3u] = depth;
    ray_out[o + 4u] = opacity;
#endif
}
