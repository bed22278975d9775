// WebGL2 compositing: bands of rays' samples in, an RGBA32F frame (r, g, b, opacity) out.
// The shader sources are the .frag / .vert files beside this one, fetched once; constants are
// injected as #defines after the #version line, never by string formatting of the body.

const LAST_DELTA = "1e9";

async function source(name) {
  const response = await fetch(new URL(name, import.meta.url));
  if (!response.ok) throw new Error(`${name}: HTTP ${response.status}`);
  return response.text();
}

function withDefines(text, defines) {
  const [first, ...rest] = text.split("\n");
  const lines = Object.entries(defines).map(([k, v]) => `#define ${k} ${v}`);
  return [first, ...lines, ...rest].join("\n");
}

function program(gl, vertex, fragment) {
  const compile = (type, text) => {
    const shader = gl.createShader(type);
    gl.shaderSource(shader, text);
    gl.compileShader(shader);
    if (!gl.getShaderParameter(shader, gl.COMPILE_STATUS)) {
      throw new Error(`shader: ${gl.getShaderInfoLog(shader)}`);
    }
    return shader;
  };
  const p = gl.createProgram();
  gl.attachShader(p, compile(gl.VERTEX_SHADER, vertex));
  gl.attachShader(p, compile(gl.FRAGMENT_SHADER, fragment));
  gl.linkProgram(p);
  if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error(`link: ${gl.getProgramInfoLog(p)}`);
  return p;
}

export class Compositor {
  static async create(canvas, maxSamples) {
    const gl = canvas.getContext("webgl2", { antialias: false, preserveDrawingBuffer: true });
    if (!gl) throw new Error("this browser has no WebGL2");
    if (!gl.getExtension("EXT_color_buffer_float")) {
      throw new Error("this browser's WebGL2 cannot render to float textures (EXT_color_buffer_float)");
    }
    const [vert, comp, disp] = await Promise.all(
      [source("quad.vert"), source("composite.frag"), source("display.frag")]);
    const defines = { LAST_DELTA, MAX_SAMPLES: String(maxSamples) };
    return new Compositor(gl, program(gl, vert, withDefines(comp, defines)), program(gl, vert, disp));
  }

  constructor(gl, composite, display) {
    this.gl = gl;
    this.composite = composite;
    this.display = display;
    this.maxRows = gl.getParameter(gl.MAX_TEXTURE_SIZE);
    this.samples = this._texture();
    this.depths = this._texture();
    this.frame = null;
    this.framebuffer = gl.createFramebuffer();
  }

  _texture() {
    const gl = this.gl;
    const texture = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D, texture);
    for (const [k, v] of [[gl.TEXTURE_MIN_FILTER, gl.NEAREST], [gl.TEXTURE_MAG_FILTER, gl.NEAREST],
      [gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE], [gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE]]) {
      gl.texParameteri(gl.TEXTURE_2D, k, v);
    }
    return texture;
  }

  // Rays per band: whole rows, at most the texture height.
  rowsPerBand(width) {
    return Math.max(1, Math.floor(this.maxRows / width));
  }

  begin(width, height, depths) {
    const gl = this.gl;
    if (!this.frame || this.size[0] !== width || this.size[1] !== height) {
      if (this.frame) gl.deleteTexture(this.frame);
      this.frame = this._texture();
      gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA32F, width, height, 0, gl.RGBA, gl.FLOAT, null);
      this.size = [width, height];
    }
    gl.bindTexture(gl.TEXTURE_2D, this.depths);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.R32F, depths.length, 1, 0, gl.RED, gl.FLOAT, depths);
    this.n = depths.length;
  }

  // band: Float32Array [rows·width·N·4] (rgb, σ per sample), image rows firstRow..firstRow+rows
  band(firstRow, rows, band) {
    const gl = this.gl;
    const [width, height] = this.size;
    gl.bindTexture(gl.TEXTURE_2D, this.samples);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA32F, this.n, rows * width, 0, gl.RGBA, gl.FLOAT, band);
    gl.bindFramebuffer(gl.FRAMEBUFFER, this.framebuffer);
    gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, this.frame, 0);
    gl.viewport(0, 0, width, height);
    gl.enable(gl.SCISSOR_TEST);
    gl.scissor(0, height - firstRow - rows, width, rows);  // GL rows count from the bottom
    gl.useProgram(this.composite);
    gl.activeTexture(gl.TEXTURE0);
    gl.bindTexture(gl.TEXTURE_2D, this.samples);
    gl.activeTexture(gl.TEXTURE1);
    gl.bindTexture(gl.TEXTURE_2D, this.depths);
    const u = (name) => gl.getUniformLocation(this.composite, name);
    gl.uniform1i(u("samples"), 0);
    gl.uniform1i(u("depths"), 1);
    gl.uniform1i(u("n_samples"), this.n);
    gl.uniform1i(u("width"), width);
    gl.uniform1i(u("height"), height);
    gl.uniform1i(u("first_row"), firstRow);
    gl.drawArrays(gl.TRIANGLE_STRIP, 0, 4);
    gl.disable(gl.SCISSOR_TEST);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    gl.activeTexture(gl.TEXTURE0);
  }

  // The frame [H, W, 4] float32 (r, g, b, opacity), rows from the top.
  read() {
    const gl = this.gl;
    const [width, height] = this.size;
    gl.bindFramebuffer(gl.FRAMEBUFFER, this.framebuffer);
    gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, this.frame, 0);
    const pixels = new Float32Array(width * height * 4);
    gl.readPixels(0, 0, width, height, gl.RGBA, gl.FLOAT, pixels);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    const flipped = new Float32Array(pixels.length);  // GL's row 0 is the bottom
    for (let y = 0; y < height; y++) {
      flipped.set(pixels.subarray((height - 1 - y) * width * 4, (height - y) * width * 4), y * width * 4);
    }
    return flipped;
  }

  // Draw the frame over `background` onto the canvas (its own size).
  show(background) {
    const gl = this.gl;
    const canvas = gl.canvas;
    gl.viewport(0, 0, canvas.width, canvas.height);
    gl.useProgram(this.display);
    gl.activeTexture(gl.TEXTURE0);
    gl.bindTexture(gl.TEXTURE_2D, this.frame);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
    gl.uniform1i(gl.getUniformLocation(this.display, "frame"), 0);
    gl.uniform3fv(gl.getUniformLocation(this.display, "background"), background);
    gl.uniform2f(gl.getUniformLocation(this.display, "size"), canvas.width, canvas.height);
    gl.drawArrays(gl.TRIANGLE_STRIP, 0, 4);
  }
}
