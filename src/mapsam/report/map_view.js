// mapsam's 3D map view: a WebGL2 viewer of the semantic meshes in MAPSAM_VIEWS (inlined by
// mapsam/report/map_view.py). Orbit, pan and zoom; colour modes; the camera path.
(function () {
  "use strict";
  const canvas = document.getElementById("mv-canvas");
  const sceneSel = document.getElementById("mv-scene");
  const modeSel = document.getElementById("mv-mode");
  const legend = document.getElementById("mv-legend");
  const notes = document.getElementById("mv-notes");
  const gl = canvas.getContext("webgl2", { preserveDrawingBuffer: true, antialias: true });
  if (!gl) {
    notes.textContent = "This browser has no WebGL2: the 3D view cannot be drawn.";
    return;
  }
  const decode = (b64, Type) => {
    const bin = atob(b64);
    const bytes = new Uint8Array(bin.length);
    for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
    return new Type(bytes.buffer);
  };
  const compile = (type, src) => {
    const s = gl.createShader(type);
    gl.shaderSource(s, src);
    gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
    return s;
  };
  const program = gl.createProgram();
  gl.attachShader(program, compile(gl.VERTEX_SHADER, `#version 300 es
    in vec3 pos; in vec3 col; in vec3 nrm;
    uniform mat4 mvp; uniform vec3 eye; uniform float lit; uniform float size;
    out vec3 c;
    void main() {
      gl_Position = mvp * vec4(pos, 1.0);
      gl_PointSize = size;
      float l = lit > 0.5 ? abs(dot(normalize(nrm), normalize(eye - pos))) : 1.0;
      c = col * (0.35 + 0.65 * l);
    }`));
  gl.attachShader(program, compile(gl.FRAGMENT_SHADER, `#version 300 es
    precision mediump float; in vec3 c; out vec4 o;
    void main() { o = vec4(c, 1.0); }`));
  gl.linkProgram(program);
  gl.useProgram(program);
  const loc = (n) => gl.getAttribLocation(program, n);
  const uni = (n) => gl.getUniformLocation(program, n);

  const cache = {};
  function buffers(view) {
    if (cache[view.name]) return cache[view.name];
    const v = decode(view.vertices, Float32Array);
    const f = decode(view.faces, Uint32Array);
    const n = new Float32Array(v.length);
    for (let t = 0; t < f.length; t += 3) {
      const a = 3 * f[t], b = 3 * f[t + 1], c = 3 * f[t + 2];
      const ux = v[b] - v[a], uy = v[b + 1] - v[a + 1], uz = v[b + 2] - v[a + 2];
      const wx = v[c] - v[a], wy = v[c + 1] - v[a + 1], wz = v[c + 2] - v[a + 2];
      const nx = uy * wz - uz * wy, ny = uz * wx - ux * wz, nz = ux * wy - uy * wx;
      for (const k of [a, b, c]) { n[k] += nx; n[k + 1] += ny; n[k + 2] += nz; }
    }
    const make = (data, target = gl.ARRAY_BUFFER) => {
      const b = gl.createBuffer();
      gl.bindBuffer(target, b);
      gl.bufferData(target, data, gl.STATIC_DRAW);
      return b;
    };
    const colours = {};
    for (const [mode, b64] of Object.entries(view.colours)) {
      const c8 = decode(b64, Uint8Array), c = new Float32Array(c8.length);
      for (let i = 0; i < c8.length; i++) c[i] = c8[i] / 255;
      colours[mode] = make(c);
    }
    const path = decode(view.path, Float32Array);
    const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
    for (let i = 0; i < v.length; i++) {
      lo[i % 3] = Math.min(lo[i % 3], v[i]);
      hi[i % 3] = Math.max(hi[i % 3], v[i]);
    }
    const black = new Float32Array(path.length), green = new Float32Array(path.length);
    for (let i = 1; i < green.length; i += 3) green[i] = 1.0;
    cache[view.name] = {
      pos: make(v), nrm: make(n), colours, count: f.length,
      idx: make(f, gl.ELEMENT_ARRAY_BUFFER), path: make(path), pathCount: path.length / 3,
      black: make(black), green: make(green), flat: make(new Float32Array(path.length)),
      centre: lo.map((l, i) => (l + hi[i]) / 2),
      radius: Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]) / 2 || 1,
    };
    return cache[view.name];
  }

  // Column-major 4x4 helpers.
  const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
  const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
    a[0] * b[1] - a[1] * b[0]];
  const norm = (a) => { const l = Math.hypot(...a) || 1; return a.map((x) => x / l); };
  const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
  function lookAt(eye, at, up) {
    const z = norm(sub(eye, at)), x = norm(cross(up, z)), y = cross(z, x);
    return [x[0], y[0], z[0], 0, x[1], y[1], z[1], 0, x[2], y[2], z[2], 0,
      -dot(x, eye), -dot(y, eye), -dot(z, eye), 1];
  }
  function perspective(fovy, aspect, near, far) {
    const f = 1 / Math.tan(fovy / 2);
    return [f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) / (near - far), -1,
      0, 0, (2 * far * near) / (near - far), 0];
  }
  function mul(a, b) {
    const o = new Array(16).fill(0);
    for (let c = 0; c < 4; c++) for (let r = 0; r < 4; r++)
      for (let k = 0; k < 4; k++) o[c * 4 + r] += a[k * 4 + r] * b[c * 4 + k];
    return o;
  }

  const state = { view: null, yaw: 0.8, pitch: 0.6, dist: 3, target: [0, 0, 0] };
  function basis() {
    const up = norm(state.view.up);
    const side = norm(cross(up, Math.abs(up[0]) < 0.9 ? [1, 0, 0] : [0, 1, 0]));
    const fwd = cross(side, up);
    return { up, side, fwd };
  }
  function eye() {
    const { up, side, fwd } = basis(), cp = Math.cos(state.pitch);
    const d = [0, 1, 2].map((i) => cp * (Math.cos(state.yaw) * side[i] +
      Math.sin(state.yaw) * fwd[i]) + Math.sin(state.pitch) * up[i]);
    return state.target.map((t, i) => t + state.dist * d[i]);
  }
  function attrib(name, buffer) {
    gl.bindBuffer(gl.ARRAY_BUFFER, buffer);
    gl.enableVertexAttribArray(loc(name));
    gl.vertexAttribPointer(loc(name), 3, gl.FLOAT, false, 0, 0);
  }
  function draw() {
    const b = buffers(state.view), e = eye();
    gl.viewport(0, 0, canvas.width, canvas.height);
    gl.clearColor(1, 1, 1, 1);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    gl.enable(gl.DEPTH_TEST);
    const proj = perspective(0.9, canvas.width / canvas.height, state.dist / 100, state.dist * 10);
    gl.uniformMatrix4fv(uni("mvp"), false, mul(proj, lookAt(e, state.target, basis().up)));
    gl.uniform3fv(uni("eye"), e);
    gl.uniform1f(uni("lit"), 1);
    gl.uniform1f(uni("size"), 1);
    attrib("pos", b.pos); attrib("nrm", b.nrm); attrib("col", b.colours[modeSel.value]);
    gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, b.idx);
    gl.drawElements(gl.TRIANGLES, b.count, gl.UNSIGNED_INT, 0);
    if (b.pathCount) {
      gl.uniform1f(uni("lit"), 0);
      attrib("pos", b.path); attrib("nrm", b.flat); attrib("col", b.black);
      gl.drawArrays(gl.LINE_STRIP, 0, b.pathCount);
      gl.uniform1f(uni("size"), 8);
      attrib("col", b.green);
      gl.drawArrays(gl.POINTS, 0, 1);
    }
  }
  function showLegend() {
    const v = state.view, mode = modeSel.value;
    const swatch = (rgb, text) => `<span><i style="background:rgb(${rgb.join(",")})"></i>` +
      `${text}</span>`;
    if (mode === "class") legend.innerHTML = v.classes.map(([n, c]) => swatch(c, n)).join("");
    else if (mode === "confidence") legend.innerHTML = swatch([230, 60, 40], "posterior 0.5 or less") +
      swatch([135, 75, 120], "0.99") + swatch([40, 90, 200], "0.9999 and above");
    else legend.innerHTML = swatch([225, 225, 225], "never changed") +
      swatch([200, 20, 160], "changed in every view") + swatch([200, 200, 200], "not seen");
    notes.textContent = v.notes.join("; ");
  }
  function pick() {
    state.view = MAPSAM_VIEWS[sceneSel.selectedIndex];
    const keep = modeSel.value;
    modeSel.innerHTML = Object.keys(state.view.colours).map((m) => `<option>${m}</option>`).join("");
    if (state.view.colours[keep]) modeSel.value = keep;
    const b = buffers(state.view);
    state.target = b.centre.slice();
    state.dist = 2.2 * b.radius;
    showLegend();
    draw();
  }
  let drag = null;
  canvas.addEventListener("mousedown", (ev) => { drag = [ev.clientX, ev.clientY, ev.shiftKey]; });
  window.addEventListener("mouseup", () => { drag = null; });
  window.addEventListener("mousemove", (ev) => {
    if (!drag) return;
    const dx = ev.clientX - drag[0], dy = ev.clientY - drag[1];
    drag[0] = ev.clientX; drag[1] = ev.clientY;
    if (drag[2]) {
      const e = eye(), fwd = norm(sub(state.target, e)), right = norm(cross(fwd, basis().up));
      const up = cross(right, fwd), k = state.dist / canvas.height;
      state.target = state.target.map((t, i) => t - k * (dx * right[i] - dy * up[i]));
    } else {
      state.yaw -= dx * 0.01;
      state.pitch = Math.max(-1.5, Math.min(1.5, state.pitch + dy * 0.01));
    }
    draw();
  });
  canvas.addEventListener("wheel", (ev) => {
    ev.preventDefault();
    state.dist *= Math.exp(ev.deltaY * 0.001);
    draw();
  }, { passive: false });
  sceneSel.addEventListener("change", pick);
  modeSel.addEventListener("change", () => { showLegend(); draw(); });
  pick();
})();
