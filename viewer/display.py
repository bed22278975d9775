"""Full-screen display of the compositor's textures (shaders/quad.vert + quad.frag).

Draws into whatever framebuffer is bound (the window's, or an offscreen one in tests), over the
current viewport. Texture row 0 is the top image row, so the picture appears upright in a window;
note that `Framebuffer.read()` returns rows bottom-up.
"""

from __future__ import annotations

from viewer.gl import load_shader_source

MODES = {"rgb": 0, "depth": 1, "opacity": 2}


class Display:
    """A textured full-screen triangle with a mode switch: 'rgb', 'depth' (grey between near and
    far) or 'opacity' (grey). smooth: bilinear filtering when the texture is smaller than the
    viewport (rendering at reduced resolution), else nearest."""

    def __init__(self, ctx, smooth: bool = True):
        self.ctx = ctx
        self.program = ctx.program(vertex_shader=load_shader_source("quad.vert"),
                                   fragment_shader=load_shader_source("quad.frag"))
        self.program["color_texture"].value = 0
        self.program["depth_texture"].value = 1
        self.vao = ctx.vertex_array(self.program, [])
        filter_ = ctx.LINEAR if smooth else ctx.NEAREST
        self.sampler = ctx.sampler(filter=(filter_, filter_), repeat_x=False, repeat_y=False)

    def draw(self, color_texture, depth_texture=None, mode: str = "rgb", near: float = 0.0,
             far: float = 1.0, background=(0.0, 0.0, 0.0)) -> None:
        """Draw color_texture (RGBA32F: rgb, opacity) or depth_texture (R32F) over the viewport.

        mode: 'rgb' (colour + (1 − opacity)·background), 'depth' (needs depth_texture; grey,
        black at near, white at far) or 'opacity' (grey).
        """
        if mode not in MODES:
            raise ValueError(f"mode must be one of {sorted(MODES)}, got {mode!r}")
        if mode == "depth":
            if depth_texture is None:
                raise ValueError("mode 'depth' needs a depth_texture")
            if not far > near:
                raise ValueError(f"far must be > near, got near={near}, far={far}")
        self.program["mode"].value = MODES[mode]
        self.program["near"].value = float(near)
        self.program["far"].value = float(far)
        self.program["background"].value = tuple(float(c) for c in background)
        self.sampler.use(0)
        self.sampler.use(1)
        color_texture.use(0)
        (depth_texture if depth_texture is not None else color_texture).use(1)
        self.vao.render(self.ctx.TRIANGLES, vertices=3)

    def release(self) -> None:
        self.vao.release()
        self.sampler.release()
        self.program.release()
