// The report's built-in plot viewer: draws the figures of report.html without plotly.js.
// Each figure is a <script type="application/json" data-plot=ID> element holding {data, layout}
// in plotly's figure format (the subset report.py writes): a "surface" trace is drawn with WebGL
// (orbit with the mouse, wheel to zoom, double-click to reset), "scatter" line traces as SVG.
// Arrays are plain lists or typed arrays {dtype, bdata, shape} (base64 of little-endian bytes); a
// surface's z may be 16-bit levels with zscale = [offset, step] (report.py's _surface_z).
// When a plot is drawn, its element gets data-rendered="1" and its page box in data-bbox.
(function () {
  'use strict';
  var SVGNS = 'http://www.w3.org/2000/svg';
  var TYPES = {f4: Float32Array, f8: Float64Array, u1: Uint8Array, i1: Int8Array, u2: Uint16Array,
               i2: Int16Array, u4: Uint32Array, i4: Int32Array};

  function arr(a) {
    if (a && a.bdata !== undefined) {
      var bin = atob(a.bdata), n = bin.length, buf = new ArrayBuffer(n), u8 = new Uint8Array(buf);
      for (var i = 0; i < n; i++) u8[i] = bin.charCodeAt(i);
      return new TYPES[a.dtype](buf);
    }
    return Float64Array.from((a || []).map(function (v) { return v === null ? NaN : v; }));
  }

  function mark(el) {
    var r = el.getBoundingClientRect();
    el.setAttribute('data-bbox', [r.left + window.scrollX, r.top + window.scrollY, r.width, r.height]
      .map(Math.round).join(','));
    el.setAttribute('data-rendered', '1');
  }

  function text(s) { return String(s === undefined || s === null ? '' : s); }

  function titleOf(t) { return t && typeof t === 'object' ? text(t.text) : text(t); }

  // ------------------------------------------------------------------ nice ticks (1-2-5)
  function ticks(lo, hi, n) {
    if (!(hi > lo)) { hi = lo + 1; }
    var raw = (hi - lo) / Math.max(n, 1), mag = Math.pow(10, Math.floor(Math.log10(raw))), f = raw / mag;
    var step = (f <= 1 ? 1 : f <= 2 ? 2 : f <= 5 ? 5 : 10) * mag, out = [];
    for (var v = Math.ceil(lo / step - 1e-9) * step; v <= hi + step * 1e-9; v += step) out.push(v);
    var dec = Math.max(0, -Math.floor(Math.log10(step) + 1e-9));
    return out.map(function (v) { return [v, v.toFixed(dec)]; });
  }

  function svgEl(name, attrs, parent) {
    var e = document.createElementNS(SVGNS, name);
    for (var k in attrs) e.setAttribute(k, attrs[k]);
    if (parent) parent.appendChild(e);
    return e;
  }

  // ------------------------------------------------------------------ line charts (SVG)
  function drawLines(el, fig) {
    var lay = fig.layout || {}, traces = (fig.data || []).map(function (t) {
      return {x: arr(t.x), y: arr(t.y), name: text(t.name), line: t.line || {}, opacity: t.opacity === undefined ? 1 : t.opacity};
    });
    function render() {
      el.textContent = '';
      var W = Math.max(el.clientWidth, 200), H = Math.max(el.clientHeight, 150);
      var m = {l: 64, r: 16, t: 34, b: 46};
      var xr = (lay.xaxis || {}).range, x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
      traces.forEach(function (t) {
        for (var i = 0; i < t.x.length; i++) {
          var xv = t.x[i], yv = t.y[i];
          if (isFinite(xv)) { x0 = Math.min(x0, xv); x1 = Math.max(x1, xv); }
          if (isFinite(xv) && isFinite(yv)) { y0 = Math.min(y0, yv); y1 = Math.max(y1, yv); }
        }
      });
      if (xr) { x0 = xr[0]; x1 = xr[1]; }
      if (!isFinite(y0)) { y0 = 0; y1 = 1; }
      var pad = (y1 - y0) * 0.05 || 0.5; y0 -= pad; y1 += pad;
      if (!(x1 > x0)) { x1 = x0 + 1; }
      var pw = W - m.l - m.r, ph = H - m.t - m.b;
      function px(v) { return m.l + (v - x0) / (x1 - x0) * pw; }
      function py(v) { return m.t + (1 - (v - y0) / (y1 - y0)) * ph; }
      var svg = svgEl('svg', {'class': 'hv-svg', width: W, height: H, viewBox: '0 0 ' + W + ' ' + H,
                              'font-family': 'system-ui, sans-serif', 'font-size': 12}, el);
      var ax = svgEl('g', {'class': 'hv-axes'}, svg);
      ticks(x0, x1, Math.max(2, Math.round(pw / 90))).forEach(function (t) {
        var X = px(t[0]);
        svgEl('line', {x1: X, x2: X, y1: m.t, y2: m.t + ph, stroke: '#e6e9ee'}, ax);
        svgEl('text', {x: X, y: m.t + ph + 16, 'text-anchor': 'middle', fill: '#444'}, ax).textContent = t[1];
      });
      ticks(y0, y1, Math.max(2, Math.round(ph / 55))).forEach(function (t) {
        var Y = py(t[0]);
        svgEl('line', {x1: m.l, x2: m.l + pw, y1: Y, y2: Y, stroke: '#e6e9ee'}, ax);
        svgEl('text', {x: m.l - 6, y: Y + 4, 'text-anchor': 'end', fill: '#444'}, ax).textContent = t[1];
      });
      svgEl('rect', {x: m.l, y: m.t, width: pw, height: ph, fill: 'none', stroke: '#9aa3ad'}, ax);
      svgEl('text', {x: m.l + pw / 2, y: H - 8, 'text-anchor': 'middle', fill: '#222'}, ax).textContent =
        titleOf((lay.xaxis || {}).title);
      svgEl('text', {x: 14, y: m.t + ph / 2, 'text-anchor': 'middle', fill: '#222',
                     transform: 'rotate(-90 14 ' + (m.t + ph / 2) + ')'}, ax).textContent = titleOf((lay.yaxis || {}).title);
      var clip = 'clip-' + el.id;
      svgEl('rect', {x: m.l, y: m.t, width: pw, height: ph}, svgEl('clipPath', {id: clip}, svgEl('defs', {}, svg)));
      var lines = svgEl('g', {'clip-path': 'url(#' + clip + ')'}, svg), lx = m.l;
      traces.forEach(function (t) {
        var d = '', pen = false;
        for (var i = 0; i < t.x.length; i++) {
          if (isFinite(t.x[i]) && isFinite(t.y[i])) {
            d += (pen ? 'L' : 'M') + px(t.x[i]).toFixed(2) + ' ' + py(t.y[i]).toFixed(2);
            pen = true;
          } else { pen = false; }  // a gap: NaN is not joined across
        }
        var dash = {dot: '2 3', dash: '6 4'}[t.line.dash] || 'none', colour = t.line.color || '#1f77b4';
        svgEl('path', {'class': 'hv-line', d: d, fill: 'none', stroke: colour, 'stroke-width': t.line.width || 2,
                       'stroke-dasharray': dash, opacity: t.opacity}, lines);
        if (t.name) {  // legend above the plot, left to right
          svgEl('line', {x1: lx, x2: lx + 22, y1: 14, y2: 14, stroke: colour, 'stroke-width': t.line.width || 2,
                         'stroke-dasharray': dash, opacity: t.opacity}, svg);
          var lab = svgEl('text', {x: lx + 27, y: 18, fill: '#222'}, svg);
          lab.textContent = t.name;
          lx += 27 + lab.getComputedTextLength() + 18;
        }
      });
    }
    render();
    var last = el.clientWidth;
    window.addEventListener('resize', function () { if (el.clientWidth !== last) { last = el.clientWidth; render(); } });
  }

  // ------------------------------------------------------------------ 3-D surface (WebGL)
  function mat4mul(a, b) {
    var o = new Float32Array(16);
    for (var i = 0; i < 4; i++) for (var j = 0; j < 4; j++) {
      var s = 0;
      for (var k = 0; k < 4; k++) s += a[k * 4 + j] * b[i * 4 + k];
      o[i * 4 + j] = s;
    }
    return o;
  }

  function perspective(fovy, aspect, near, far) {
    var f = 1 / Math.tan(fovy / 2), nf = 1 / (near - far);
    return new Float32Array([f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) * nf, -1, 0, 0, 2 * far * near * nf, 0]);
  }

  function lookAt(e, c, up) {
    var z = [e[0] - c[0], e[1] - c[1], e[2] - c[2]], zl = Math.hypot(z[0], z[1], z[2]);
    z = z.map(function (v) { return v / zl; });
    var x = [up[1] * z[2] - up[2] * z[1], up[2] * z[0] - up[0] * z[2], up[0] * z[1] - up[1] * z[0]];
    var xl = Math.hypot(x[0], x[1], x[2]) || 1;
    x = x.map(function (v) { return v / xl; });
    var y = [z[1] * x[2] - z[2] * x[1], z[2] * x[0] - z[0] * x[2], z[0] * x[1] - z[1] * x[0]];
    function d(a) { return -(a[0] * e[0] + a[1] * e[1] + a[2] * e[2]); }
    return new Float32Array([x[0], y[0], z[0], 0, x[1], y[1], z[1], 0, x[2], y[2], z[2], 0, d(x), d(y), d(z), 1]);
  }

  function shader(gl, type, src) {
    var s = gl.createShader(type);
    gl.shaderSource(s, src);
    gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
    return s;
  }

  function program(gl, vs, fs) {
    var p = gl.createProgram();
    gl.attachShader(p, shader(gl, gl.VERTEX_SHADER, vs));
    gl.attachShader(p, shader(gl, gl.FRAGMENT_SHADER, fs));
    gl.linkProgram(p);
    if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(p));
    return p;
  }

  var VS = 'attribute vec3 p; attribute vec3 n; attribute float c; uniform mat4 m; varying float v;' +
    'uniform vec3 l; void main() { gl_Position = m * vec4(p, 1.0);' +
    ' v = c * (0.8 + 0.45 * abs(dot(normalize(n), l))); }';
  var FS = 'precision mediump float; varying float v; uniform float k;' +
    'void main() { float g = clamp(v * k, 0.0, 1.0); gl_FragColor = vec4(g, g, g, 1.0); }';

  function drawSurface(el, fig) {
    var t = fig.data[0], sc = (fig.layout || {}).scene || {}, ar = sc.aspectratio || {x: 1, y: 1, z: 0.3};
    var xs = arr(t.x), ys = arr(t.y), zs = arr(t.z), tex = arr(t.surfacecolor);
    if (t.zscale) {  // 16-bit levels: height = offset + level * step; the top level is "no depth"
      var q = zs, off = t.zscale[0], stp = t.zscale[1];
      zs = new Float32Array(q.length);
      for (var j = 0; j < q.length; j++) zs[j] = q[j] === 65535 ? NaN : off + q[j] * stp;
    }
    var nx = xs.length, ny = ys.length, cmin = t.cmin || 0, cmax = t.cmax || 255;
    var x0 = xs[0], x1 = xs[nx - 1], y0 = ys[0], y1 = ys[ny - 1], z0 = Infinity, z1 = -Infinity;
    for (var i = 0; i < zs.length; i++) if (isFinite(zs[i])) { z0 = Math.min(z0, zs[i]); z1 = Math.max(z1, zs[i]); }
    if (!isFinite(z0)) { z0 = 0; z1 = 1; }
    var rev = (sc.yaxis || {}).autorange === 'reversed';
    function X(v) { return ((v - x0) / ((x1 - x0) || 1) - 0.5) * ar.x; }
    function Y(v) { var f = (v - y0) / ((y1 - y0) || 1) - 0.5; return (rev ? -f : f) * ar.y; }
    function Z(v) { return ((v - z0) / ((z1 - z0) || 1) - 0.5) * ar.z; }
    var nv = nx * ny, pos = new Float32Array(nv * 3), nrm = new Float32Array(nv * 3), col = new Float32Array(nv);
    for (var r = 0; r < ny; r++) for (var c = 0; c < nx; c++) {
      var k = r * nx + c, z = zs[k];
      pos[3 * k] = X(xs[c]); pos[3 * k + 1] = Y(ys[r]); pos[3 * k + 2] = isFinite(z) ? Z(z) : 0;
      col[k] = (tex.length ? (tex[k] - cmin) / (cmax - cmin) : 0.7);
    }
    function zAt(r, c) { return (r < 0 || c < 0 || r >= ny || c >= nx) ? NaN : zs[r * nx + c]; }
    for (r = 0; r < ny; r++) for (c = 0; c < nx; c++) {  // normals from central differences, NaN-aware
      k = r * nx + c;
      var zl = zAt(r, c - 1), zr = zAt(r, c + 1), zu = zAt(r - 1, c), zd = zAt(r + 1, c), zc = zs[k];
      var dx = (isFinite(zr) ? zr : zc) - (isFinite(zl) ? zl : zc), dy = (isFinite(zd) ? zd : zc) - (isFinite(zu) ? zu : zc);
      var sx = ((isFinite(zr) ? 1 : 0) + (isFinite(zl) ? 1 : 0)) * (ar.x / ((nx - 1) || 1));
      var sy = ((isFinite(zd) ? 1 : 0) + (isFinite(zu) ? 1 : 0)) * (ar.y / ((ny - 1) || 1)) * (rev ? -1 : 1);
      var gx = sx ? dx * ar.z / ((z1 - z0) || 1) / sx : 0, gy = sy ? dy * ar.z / ((z1 - z0) || 1) / sy : 0;
      nrm[3 * k] = -gx; nrm[3 * k + 1] = -gy; nrm[3 * k + 2] = 1;
    }
    var idx = [];
    for (r = 0; r + 1 < ny; r++) for (c = 0; c + 1 < nx; c++) {  // a quad whose four corners have a depth
      var a = r * nx + c, b = a + 1, d = a + nx, e = d + 1;
      if (isFinite(zs[a]) && isFinite(zs[b]) && isFinite(zs[d]) && isFinite(zs[e])) idx.push(a, d, b, b, d, e);
    }
    var canvas = document.createElement('canvas');
    canvas.className = 'hv-gl';
    canvas.style.width = '100%';
    canvas.style.height = '100%';
    canvas.style.display = 'block';
    canvas.style.cursor = 'grab';
    el.textContent = '';
    el.style.position = 'relative';
    var cap = document.createElement('div');
    cap.className = 'hv-title';
    cap.style.cssText = 'position:absolute;left:10px;top:6px;font-size:13px;color:#222;pointer-events:none';
    cap.textContent = titleOf((fig.layout || {}).title) + ' \u00b7 x ' + x0.toPrecision(4) + '\u2013' +
      x1.toPrecision(4) + ' \u00b5m, y ' + y0.toPrecision(4) + '\u2013' + y1.toPrecision(4) + ' \u00b5m, z ' +
      z0.toPrecision(4) + '\u2013' + z1.toPrecision(4) + ' \u00b5m';
    el.appendChild(canvas);
    el.appendChild(cap);
    var gl = canvas.getContext('webgl', {antialias: true, preserveDrawingBuffer: true}) ||
             canvas.getContext('experimental-webgl');
    if (!gl) throw new Error('this browser has no WebGL: the 3-D surface cannot be drawn');
    var big = nv > 65535;
    if (big && !gl.getExtension('OES_element_index_uint')) throw new Error('WebGL without 32-bit indices');
    var prog = program(gl, VS, FS), lineProg = program(gl,
      'attribute vec3 p; uniform mat4 m; void main() { gl_Position = m * vec4(p, 1.0); }',
      'precision mediump float; void main() { gl_FragColor = vec4(0.55, 0.6, 0.66, 1.0); }');
    function buffer(data, target) {
      var b = gl.createBuffer();
      gl.bindBuffer(target || gl.ARRAY_BUFFER, b);
      gl.bufferData(target || gl.ARRAY_BUFFER, data, gl.STATIC_DRAW);
      return b;
    }
    var bp = buffer(pos), bn = buffer(nrm), bc = buffer(col);
    var bi = buffer(big ? new Uint32Array(idx) : new Uint16Array(idx), gl.ELEMENT_ARRAY_BUFFER);
    var hx = ar.x / 2, hy = ar.y / 2, hz = ar.z / 2, box = [];
    [[-1, -1], [1, -1], [1, 1], [-1, 1]].forEach(function (q, i, all) {  // the box's 12 edges
      var n = all[(i + 1) % 4];
      box.push(q[0] * hx, q[1] * hy, -hz, n[0] * hx, n[1] * hy, -hz, q[0] * hx, q[1] * hy, hz, n[0] * hx, n[1] * hy, hz,
               q[0] * hx, q[1] * hy, -hz, q[0] * hx, q[1] * hy, hz);
    });
    var bb = buffer(new Float32Array(box));
    var eye0 = (sc.camera || {}).eye || {x: 0.8, y: -0.95, z: 0.68};
    var view = {};
    function reset() {
      var ex = eye0.x, ey = rev ? eye0.y : -eye0.y, ez = eye0.z;
      view.az = Math.atan2(ey, ex); view.el = Math.atan2(ez, Math.hypot(ex, ey));
      view.dist = 0.85 * 0.5 * Math.hypot(ar.x, ar.y, ar.z) / Math.sin(0.375);  // the box's sphere fills the view
    }
    reset();
    function draw() {
      var w = canvas.clientWidth, h = canvas.clientHeight, dpr = window.devicePixelRatio || 1;
      if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(h * dpr)) {
        canvas.width = Math.round(w * dpr); canvas.height = Math.round(h * dpr);
      }
      gl.viewport(0, 0, canvas.width, canvas.height);
      gl.clearColor(1, 1, 1, 1);
      gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
      gl.enable(gl.DEPTH_TEST);
      var ce = Math.cos(view.el), eye = [view.dist * ce * Math.cos(view.az), view.dist * ce * Math.sin(view.az),
                                          view.dist * Math.sin(view.el)];
      var mvp = mat4mul(perspective(0.75, w / Math.max(h, 1), view.dist / 50, view.dist * 5), lookAt(eye, [0, 0, 0], [0, 0, 1]));
      gl.useProgram(prog);
      gl.uniformMatrix4fv(gl.getUniformLocation(prog, 'm'), false, mvp);
      var L = [-0.35, -0.35, 0.87];
      gl.uniform3fv(gl.getUniformLocation(prog, 'l'), L);
      gl.uniform1f(gl.getUniformLocation(prog, 'k'), 0.85);
      [['p', bp, 3], ['n', bn, 3], ['c', bc, 1]].forEach(function (s) {
        var loc = gl.getAttribLocation(prog, s[0]);
        gl.bindBuffer(gl.ARRAY_BUFFER, s[1]);
        gl.enableVertexAttribArray(loc);
        gl.vertexAttribPointer(loc, s[2], gl.FLOAT, false, 0, 0);
      });
      gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, bi);
      gl.drawElements(gl.TRIANGLES, idx.length, big ? gl.UNSIGNED_INT : gl.UNSIGNED_SHORT, 0);
      ['n', 'c'].forEach(function (s) { gl.disableVertexAttribArray(gl.getAttribLocation(prog, s)); });
      gl.useProgram(lineProg);
      gl.uniformMatrix4fv(gl.getUniformLocation(lineProg, 'm'), false, mvp);
      var lp = gl.getAttribLocation(lineProg, 'p');
      gl.bindBuffer(gl.ARRAY_BUFFER, bb);
      gl.enableVertexAttribArray(lp);
      gl.vertexAttribPointer(lp, 3, gl.FLOAT, false, 0, 0);
      gl.drawArrays(gl.LINES, 0, box.length / 3);
    }
    var drag = null;
    canvas.addEventListener('mousedown', function (ev) { drag = [ev.clientX, ev.clientY]; canvas.style.cursor = 'grabbing'; });
    window.addEventListener('mouseup', function () { drag = null; canvas.style.cursor = 'grab'; });
    window.addEventListener('mousemove', function (ev) {
      if (!drag) return;
      view.az -= (ev.clientX - drag[0]) * 0.01;
      view.el = Math.max(-1.55, Math.min(1.55, view.el + (ev.clientY - drag[1]) * 0.01));
      drag = [ev.clientX, ev.clientY];
      window.requestAnimationFrame(draw);
    });
    canvas.addEventListener('wheel', function (ev) {
      ev.preventDefault();
      view.dist *= Math.exp(0.001 * ev.deltaY);
      window.requestAnimationFrame(draw);
    }, {passive: false});
    canvas.addEventListener('dblclick', function () { reset(); window.requestAnimationFrame(draw); });
    window.addEventListener('resize', function () { window.requestAnimationFrame(draw); });
    draw();
  }

  document.querySelectorAll('script[type="application/json"][data-plot]').forEach(function (n) {
    var el = document.getElementById(n.getAttribute('data-plot'));
    try {
      var fig = JSON.parse(n.textContent);
      if (fig.data && fig.data.length && fig.data[0].type === 'surface') drawSurface(el, fig);
      else drawLines(el, fig);
      window.requestAnimationFrame(function () { mark(el); });
    } catch (err) {
      el.setAttribute('data-error', String(err));
      el.textContent = 'plot failed: ' + err;
    }
  });
})();
