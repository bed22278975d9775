"""nerf-onnx viewer: shows an exported model with numpy, onnxruntime, moderngl and glfw (no torch).

Pipeline (one module per stage): `camera` (pure orbit camera) -> `rays` (numpy rays, depths,
points) -> onnxruntime -> `compositor` (GLSL volume rendering, parity-tested against
`train.rendering.volumetric_rendering`) -> `display` (full-screen quad). `gl` creates the context
and loads shader sources. Importing this package imports nothing heavy.
"""
