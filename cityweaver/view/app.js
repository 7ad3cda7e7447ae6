// cityweaver view: the page's script. It reads the gzip+base64 payload written by
// cityweaver/view/payload.py, builds one three.js mesh per chunk (a few meshes however many
// buildings), colours buildings by legend class, and answers clicks with the building's
// attributes and findings. window.cwView is its interface for tests and the bench.
(function () {
  'use strict';
  const T = THREE;
  const $ = (id) => document.getElementById(id);
  const view = { ready: false, error: null, stats: {}, selected: null };
  window.cwView = view;
  const t0 = performance.now();

  function fail(err) {
    view.error = String((err && err.stack) || err);
    $('cw-status').textContent = 'cannot show the buildings: ' + err;
    $('cw-status').style.display = '';
    console.error(err);
  }

  async function readPayload() {
    const text = $('cw-data').textContent.trim();
    let bytes;
    if (Uint8Array.fromBase64) {           // native (Chrome 140+, Firefox 133+, Safari 18.2+)
      bytes = Uint8Array.fromBase64(text);
    } else {
      const bin = atob(text);
      bytes = new Uint8Array(bin.length);
      for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
    }
    const stream = new Blob([bytes]).stream().pipeThrough(new DecompressionStream('gzip'));
    const buf = await new Response(stream).arrayBuffer();
    const n = new DataView(buf).getUint32(0, true);
    const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 4, n)));
    return { header, block: buf.slice(4 + n) };
  }

  const ARRAYS = { f32: Float32Array, u16: Uint16Array, u32: Uint32Array, u8: Uint8Array };
  const arrayOf = (block, ref) => new ARRAYS[ref.type](block, ref.offset, ref.length);

  function hexBytes(hex) {
    const v = parseInt(hex.slice(1), 16);
    return [(v >> 16) & 255, (v >> 8) & 255, v & 255];
  }

  // Flat shading from screen-space derivatives: no per-face normals need to be stored, and
  // an upward face shows its legend colour exactly (factor 1), walls darker by orientation.
  const VERTEX = `
    attribute vec3 cwColor;
    varying vec3 vColor;
    varying vec3 vPos;
    void main() {
      vColor = cwColor;
      vPos = (modelMatrix * vec4(position, 1.0)).xyz;
      gl_Position = projectionMatrix * viewMatrix * vec4(vPos, 1.0);
    }`;
  const FRAGMENT = `
    varying vec3 vColor;
    varying vec3 vPos;
    void main() {
      vec3 n = normalize(cross(dFdx(vPos), dFdy(vPos)));
      float up = clamp(n.z, 0.0, 1.0);
      float side = 0.58 + 0.22 * (0.5 + 0.5 * dot(normalize(n.xy + vec2(1e-6)),
                                                 normalize(vec2(-0.6, -0.8))));
      float f = n.z < -0.2 ? 0.5 : mix(side, 1.0, up * up);
      gl_FragColor = vec4(vColor * f, 1.0);
    }`;

  function buildLayer(header, block, spec, index) {
    const group = new T.Group();
    group.name = spec.name;
    const material = new T.ShaderMaterial({ vertexShader: VERTEX, fragmentShader: FRAGMENT,
                                            side: T.DoubleSide });
    const layer = { spec, group, chunks: [], index, byId: new Map() };
    spec.buildings.forEach((b, i) => layer.byId.set(b.id, i));
    for (const c of spec.chunks) {
      const positions = arrayOf(block, c.positions);
      const geometry = new T.BufferGeometry();
      geometry.setAttribute('position', new T.BufferAttribute(positions, 3));
      const colors = new Uint8Array(positions.length);
      const colorAttr = new T.BufferAttribute(colors, 3, true);
      geometry.setAttribute('cwColor', colorAttr);
      geometry.setIndex(new T.BufferAttribute(arrayOf(block, c.indices), 1));
      geometry.computeBoundingSphere();
      geometry.computeBoundingBox();
      const mesh = new T.Mesh(geometry, material);
      mesh.matrixAutoUpdate = false;
      const chunk = { spec: c, mesh, colors, colorAttr, nVertices: positions.length / 3,
                      firstVertex: arrayOf(block, c.firstVertex),
                      firstIndex: arrayOf(block, c.firstIndex) };
      mesh.userData.chunk = chunk;
      layer.chunks.push(chunk);
      group.add(mesh);
    }
    return layer;
  }

  // vertex range [v0, v1) of building k (layer order) and its chunk
  function vertexRange(layer, k) {
    for (const c of layer.chunks) {
      if (k >= c.spec.b0 && k < c.spec.b1) {
        const j = k - c.spec.b0;
        const v1 = j + 1 < c.firstVertex.length ? c.firstVertex[j + 1] : c.nVertices;
        return [c, c.firstVertex[j], v1];
      }
    }
    return [null, 0, 0];
  }

  function paintBuilding(layer, k, rgb) {
    const [c, v0, v1] = vertexRange(layer, k);
    if (!c) return;
    for (let v = v0; v < v1; v++) c.colors.set(rgb, 3 * v);
    c.colorAttr.needsUpdate = true;
  }

  // a legend entry clicked: the other classes fade towards the background
  let onlyClass = null;
  const fade = (rgb) => rgb.map((x, i) => Math.round(x * 0.15 + [244, 244, 240][i] * 0.85));
  const legendRgb = (s) => s.legend.map((e, i) => (onlyClass === null || i === onlyClass
    ? hexBytes(e.color) : fade(hexBytes(e.color))));

  function classColor(layer, scheme, k) {
    const s = layer.spec.schemes[scheme];
    return legendRgb(s)[s.classes[k]];
  }

  function paintLayer(layer, scheme) {
    const s = layer.spec.schemes[scheme];
    const rgb = legendRgb(s);
    for (const c of layer.chunks) {
      for (let j = 0; j < c.spec.b1 - c.spec.b0; j++) {
        const col = rgb[s.classes[c.spec.b0 + j]];
        const v1 = j + 1 < c.firstVertex.length ? c.firstVertex[j + 1] : c.nVertices;
        for (let v = c.firstVertex[j]; v < v1; v++) c.colors.set(col, 3 * v);
      }
      c.colorAttr.needsUpdate = true;
    }
  }

  function highlight(rgb) {
    return rgb.map((x) => Math.round(x + (255 - x) * 0.4));
  }

  function legendHtml(layers, scheme) {
    const first = layers[0].spec.schemes[scheme];
    const counts = first.legend.map((e, i) => layers.reduce(
      (n, l) => n + l.spec.schemes[scheme].legend[i].count, 0));
    const rows = first.legend.map((e, i) =>
      `<div class="cw-row${counts[i] ? '' : ' empty'}" data-color="${e.color}" data-class="${i}"` +
      ` title="click: show only these; again: all">` +
      `<span class="cw-swatch" style="background:${e.color}"></span>` +
      `<span>${esc(e.label)}</span><span class="cw-count">${counts[i]}</span></div>`);
    return `<h2>${esc(first.title)}</h2>` + rows.join('');
  }

  function esc(s) {
    return String(s).replace(/[&<>"]/g, (c) => ({ '&': '&amp;', '<': '&lt;', '>': '&gt;',
                                                    '"': '&quot;' }[c]));
  }

  function valueText(v) {
    if (v === null || v === undefined) return '—';
    if (typeof v === 'object') return JSON.stringify(v);
    return String(v);
  }

  // nested attribute objects (PLATEAU's uro: groups) as one row per leaf, "group / key"
  function flatRows(obj, prefix, out) {
    for (const [k, v] of Object.entries(obj || {})) {
      const key = prefix ? prefix + ' / ' + k : k;
      if (v && typeof v === 'object' && !Array.isArray(v)) flatRows(v, key, out);
      else out.push(`<tr><td>${esc(key)}</td><td>${esc(valueText(v))}</td></tr>`);
    }
    return out;
  }

  function panelHtml(layer, b) {
    // cityweaver's own attributes (cw_bmqi, cw_method, ...) first: what the page is about
    const attrs = Object.entries(b.attributes || {});
    const ordered = Object.fromEntries([...attrs.filter(([k]) => k.startsWith('cw_')),
                                        ...attrs.filter(([k]) => !k.startsWith('cw_'))]);
    const rows = flatRows(ordered, '', []);
    let findings;
    if (b.findings === null || b.findings === undefined) {
      findings = '<div>not validated (no cw_errors; run cityweaver validate -o, or give ' +
                 '--report)</div>';
    } else if (b.findings.length === 0) {
      findings = '<div class="ok">valid: no findings</div>';
    } else {
      findings = '<ul>' + b.findings.map((f) => `<li class="${f.warning ? 'warn' : 'bad'}">` +
        `${f.warning ? 'warning ' : ''}${esc(f.code)} ` +
        `${esc(f.description || '')}${f.object && f.object !== b.id ? ' in ' + esc(f.object) : ''}` +
        `${f.id !== undefined && f.id !== '' ? ' (' + esc(valueText(f.id)) + ')' : ''}` +
        `${f.info ? ': ' + esc(f.info) : ''}</li>`).join('') + '</ul>';
    }
    const ev = b.evaluation ? '<h3>evaluation</h3><table>' + Object.entries(b.evaluation).map(
      ([k, v]) => `<tr><td>${esc(k)}</td><td>${esc(valueText(v))}</td></tr>`).join('') +
      '</table>' : '';
    const parts = b.parts && b.parts.length ? `<div>parts: ${b.parts.map(esc).join(', ')}</div>` : '';
    return '<button id="cw-close" title="close">×</button>' +
      '<button id="cw-focus" title="zoom to this building">zoom to</button>' +
      `<h2 id="cw-selected-id">${esc(b.id)}</h2><div>${esc(b.type || '')} · ${esc(layer.spec.name)}` +
      `</div>${parts}<h3>validator findings</h3>${findings}${ev}<h3>attributes</h3>` +
      `<table>${rows.join('')}</table>`;
  }

  async function main() {
    const { header, block } = await readPayload();
    const tInflated = performance.now();
    view.header = header;
    const canvas = $('cw-canvas');
    // no preserveDrawingBuffer (it costs GPUs a copy per frame): who reads the canvas
    // renders first in the same task (cwView.canvasPNG)
    const renderer = new T.WebGLRenderer({ canvas, antialias: true });
    renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
    renderer.setClearColor(0xf4f4f0, 1);
    const scene = new T.Scene();
    const layers = header.layers.map((spec, i) => buildLayer(header, block, spec, i));
    layers.forEach((l) => scene.add(l.group));
    view.layers = layers;

    // extent of everything, for the camera and the ground plane
    const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
    for (const l of layers) for (let a = 0; a < 3; a++) {
      lo[a] = Math.min(lo[a], l.spec.bbox[a]); hi[a] = Math.max(hi[a], l.spec.bbox[a + 3]);
    }
    const width = Math.max(hi[0] - lo[0], hi[1] - lo[1], 10);
    const shift = (hi[0] - lo[0]) * 1.15 + 10;   // side by side: the ground truth to the east

    const ground = await groundMesh(header, block, lo, hi, width);
    scene.add(ground);
    const ground2 = layers.length > 1 ? ground.clone() : null;
    if (ground2) { ground2.position.x += shift; ground2.updateMatrix(); scene.add(ground2); }

    const camera = new T.PerspectiveCamera(40, 1, Math.max(width / 2000, 0.05), width * 50);
    camera.up.set(0, 0, 1);
    const controls = new T.OrbitControls(camera, canvas);
    controls.screenSpacePanning = false;
    controls.maxPolarAngle = Math.PI * 0.495;
    // the camera looks at everything shown from the south-south-east, 40° down
    const home = (sideBySide) => {
      const x1 = hi[0] + (sideBySide ? shift : 0);
      const w = Math.max(x1 - lo[0], hi[1] - lo[1], 10);
      const centre = new T.Vector3((lo[0] + x1) / 2, (lo[1] + hi[1]) / 2, (lo[2] + hi[2]) / 3);
      controls.target.copy(centre);
      const d = w * 1.35 + (hi[2] - lo[2]);
      camera.position.set(centre.x + d * 0.25, centre.y - d * 0.75, centre.z + d * 0.8);
      controls.update();
    };

    let pending = false;
    const render = () => {
      pending = false;
      renderer.render(scene, camera);
      const v = new T.Vector3();
      camera.getWorldDirection(v);
      const heading = Math.atan2(v.x, v.y) * 180 / Math.PI;  // clockwise from north
      $('cw-north-arrow').setAttribute('transform', `rotate(${-heading})`);
    };
    const requestRender = () => { if (!pending) { pending = true; requestAnimationFrame(render); } };
    const resize = () => {
      const w = window.innerWidth, h = window.innerHeight;
      renderer.setSize(w, h, false);
      camera.aspect = w / h; camera.updateProjectionMatrix(); requestRender();
    };
    controls.addEventListener('change', requestRender);
    window.addEventListener('resize', resize);

    // colour schemes
    let scheme = header.colorBy;
    const select = $('cw-color');
    for (const s of header.schemes) {
      const o = document.createElement('option');
      o.value = s; o.textContent = layers[0].spec.schemes[s].title; select.appendChild(o);
    }
    const colorBy = (s) => {
      if (s !== scheme) onlyClass = null;
      scheme = s; select.value = s;
      layers.forEach((l) => paintLayer(l, s));
      $('cw-legend').innerHTML = legendHtml(layers, s);
      for (const row of $('cw-legend').querySelectorAll('.cw-row')) {
        const i = Number(row.dataset.class);
        row.classList.toggle('only', onlyClass === i);
        row.addEventListener('click', () => { onlyClass = onlyClass === i ? null : i; colorBy(scheme); });
      }
      if (view.selected) paintBuilding(view.selected.layer, view.selected.k,
                                       highlight(classColor(view.selected.layer, s, view.selected.k)));
      requestRender();
    };
    select.addEventListener('change', () => colorBy(select.value));

    // compare: toggle or side by side
    let mode = 'generated';
    const setMode = (m) => {
      const refit = (m === 'side by side') !== (mode === 'side by side');
      mode = m;
      if (layers.length > 1) {
        layers[0].group.visible = m !== 'ground truth';
        layers[1].group.visible = m !== 'generated';
        layers[1].group.position.x = m === 'side by side' ? shift : 0;
        layers[1].group.updateMatrixWorld(true);
        for (const c of layers[1].chunks) c.mesh.updateMatrixWorld(true);
        if (ground2) ground2.visible = m === 'side by side';
        if (refit) home(m === 'side by side');
      }
      for (const b of $('cw-modes').children) b.classList.toggle('on', b.dataset.mode === m);
      requestRender();
    };
    if (layers.length > 1) {
      for (const m of ['generated', 'ground truth', 'side by side']) {
        const b = document.createElement('button');
        b.textContent = m; b.dataset.mode = m;
        b.addEventListener('click', () => setMode(m));
        $('cw-modes').appendChild(b);
      }
    }

    // picking: a click (not a drag) casts a ray into the visible chunks
    const raycaster = new T.Raycaster();
    const pickAt = (x, y) => {
      const r = canvas.getBoundingClientRect();
      const ndc = new T.Vector2(((x - r.left) / r.width) * 2 - 1, -((y - r.top) / r.height) * 2 + 1);
      raycaster.setFromCamera(ndc, camera);
      const meshes = layers.filter((l) => l.group.visible).flatMap((l) => l.chunks.map((c) => c.mesh));
      const hit = raycaster.intersectObjects(meshes, false)[0];
      if (!hit) return null;
      const chunk = hit.object.userData.chunk;
      const layer = layers.find((l) => l.chunks.includes(chunk));
      const entry = hit.faceIndex * 3;
      let a = 0, b = chunk.firstIndex.length - 2;   // last building whose first index <= entry
      while (a < b) { const m = (a + b + 1) >> 1; if (chunk.firstIndex[m] <= entry) a = m; else b = m - 1; }
      return { layer, k: chunk.spec.b0 + a };
    };
    const selectBuilding = (layer, k) => {
      if (view.selected) {
        const s = view.selected;
        paintBuilding(s.layer, s.k, classColor(s.layer, scheme, s.k));
      }
      const panel = $('cw-panel');
      if (layer === null) { view.selected = null; panel.style.display = 'none'; requestRender(); return; }
      view.selected = { layer, k, id: layer.spec.buildings[k].id };
      paintBuilding(layer, k, highlight(classColor(layer, scheme, k)));
      panel.innerHTML = panelHtml(layer, layer.spec.buildings[k]);
      panel.style.display = 'block';
      $('cw-close').addEventListener('click', () => selectBuilding(null, 0));
      $('cw-focus').addEventListener('click', () => focusBuilding(layer, k));
      requestRender();
    };
    // look at one building from the current direction, close enough to fill a third of the view
    const focusBuilding = (layer, k, scale) => {
      const [c, v0, v1] = vertexRange(layer, k);
      if (!c) return;
      const p = c.mesh.geometry.attributes.position.array;
      const a = [Infinity, Infinity, Infinity], b = [-Infinity, -Infinity, -Infinity];
      for (let v = v0; v < v1; v++) for (let i = 0; i < 3; i++) {
        a[i] = Math.min(a[i], p[3 * v + i]); b[i] = Math.max(b[i], p[3 * v + i]);
      }
      const centre = new T.Vector3((a[0] + b[0]) / 2 + layer.group.position.x,
                                   (a[1] + b[1]) / 2, (a[2] + b[2]) / 2);
      const size = Math.max(b[0] - a[0], b[1] - a[1], b[2] - a[2], 5);
      const dir = camera.position.clone().sub(controls.target).normalize();
      controls.target.copy(centre);
      camera.position.copy(centre).add(dir.multiplyScalar(size * (scale || 3.2)));
      controls.update();
      requestRender();
    };
    let down = null;
    canvas.addEventListener('pointerdown', (e) => { down = [e.clientX, e.clientY]; });
    canvas.addEventListener('pointerup', (e) => {
      if (!down || Math.hypot(e.clientX - down[0], e.clientY - down[1]) > 4) return;
      const p = pickAt(e.clientX, e.clientY);
      selectBuilding(p ? p.layer : null, p ? p.k : 0);
    });

    // the interface for tests and the bench
    const layerNamed = (name) => (name ? layers.find((l) => l.spec.name === name) : layers[0]);
    view.ids = (name) => { const l = layerNamed(name); return l ? l.spec.buildings.map((b) => b.id) : null; };
    view.colorBy = colorBy;
    view.setMode = setMode;
    view.home = () => { home(mode === 'side by side'); requestRender(); };
    view.renderNow = render;
    view.canvasPNG = () => { render(); return canvas.toDataURL('image/png'); };
    // mean ms per frame of n frames orbiting 1° each, each drawn to the end (a one-pixel
    // readPixels waits for it, where finish() may not): the bench's figure
    view.orbitFrames = (n) => {
      const gl = renderer.getContext();
      const px = new Uint8Array(4);
      const start = performance.now();
      for (let i = 0; i < n; i++) {
        const off = camera.position.clone().sub(controls.target);
        off.applyAxisAngle(new T.Vector3(0, 0, 1), Math.PI / 180);
        camera.position.copy(controls.target).add(off);
        camera.lookAt(controls.target);
        render();
        gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, px);
      }
      const ms = (performance.now() - start) / n;
      controls.update();
      return ms;
    };
    view.select = (id, name) => {
      const l = layerNamed(name); const k = l ? l.byId.get(id) : undefined;
      selectBuilding(k === undefined ? null : l, k || 0);
      return k !== undefined;
    };
    view.focus = (id, name, scale) => {
      const l = layerNamed(name); const k = l ? l.byId.get(id) : undefined;
      if (k !== undefined) focusBuilding(l, k, scale);
      return k !== undefined;
    };
    view.selectedId = () => (view.selected ? view.selected.id : null);
    view.pickAt = (x, y) => { const p = pickAt(x, y); return p ? p.layer.spec.buildings[p.k].id : null; };
    view.screenPositionOf = (id, name) => {
      const l = layerNamed(name); const k = l ? l.byId.get(id) : undefined;
      if (k === undefined || !l.group.visible) return null;
      const a = l.spec.buildings[k].anchor;
      const p = new T.Vector3(a[0] + l.group.position.x, a[1], a[2]).project(camera);
      const r = canvas.getBoundingClientRect();
      if (Math.abs(p.x) > 1 || Math.abs(p.y) > 1 || Math.abs(p.z) > 1) return null;  // off screen
      return { x: r.left + (p.x + 1) / 2 * r.width, y: r.top + (1 - p.y) / 2 * r.height };
    };
    view.onlyClass = (i) => { onlyClass = i; colorBy(scheme); };
    view.legendColors = () => [...document.querySelectorAll('#cw-legend .cw-row:not(.empty)')]
      .map((e) => e.dataset.color);

    // find a building by id; the datalist of ids is filled on first focus, not at load
    $('cw-find-id').addEventListener('focus', () => {
      const ids = $('cw-ids');
      if (ids.childElementCount) return;
      const seen = new Set(layers.flatMap((l) => l.spec.buildings.map((b) => b.id)));
      ids.append(...[...seen].slice(0, 20000).map((id) => {
        const o = document.createElement('option'); o.value = id; return o;
      }));
    }, { once: true });
    $('cw-find').addEventListener('submit', (e) => {
      e.preventDefault();
      const id = $('cw-find-id').value.trim();
      let l = layers.find((x) => x.group.visible && x.byId.has(id)) || layers.find((x) => x.byId.has(id));
      $('cw-find-msg').textContent = l ? '' : 'no such id';
      if (!l) return;
      if (!l.group.visible) setMode(l.spec.name);
      selectBuilding(l, l.byId.get(id));
      focusBuilding(l, l.byId.get(id));
    });

    const tBuilt = performance.now();
    colorBy(scheme);
    setMode('generated');
    home();
    resize();
    render();
    renderer.getContext().readPixels(0, 0, 1, 1, renderer.getContext().RGBA,
                                     renderer.getContext().UNSIGNED_BYTE, new Uint8Array(4));
    $('cw-status').style.display = 'none';
    const triangles = layers.reduce((n, l) => n + l.chunks.reduce(
      (m, c) => m + c.mesh.geometry.index.count / 3, 0), 0);
    view.stats = { buildings: layers.reduce((n, l) => n + l.spec.buildings.length, 0),
                   triangles, meshes: layers.reduce((n, l) => n + l.chunks.length, 0),
                   loadMs: performance.now() - t0, inflateMs: tInflated - t0,
                   buildMs: tBuilt - tInflated, firstFrameMs: performance.now() - tBuilt };
    view.ready = true;
  }

  // the ortho crop, or a plain ground, a little below the lowest building
  async function groundMesh(header, block, lo, hi, width) {
    const g = header.ground;
    let size = [width * 8, width * 8], centre = [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2];
    let material = new T.MeshBasicMaterial({ color: 0xdcdcd2 });
    if (g) {
      const blob = new Blob([arrayOf(block, g.image)], { type: g.mime });
      const img = new Image();
      img.src = URL.createObjectURL(blob);
      await img.decode();
      const tex = new T.Texture(img);
      tex.colorSpace = T.SRGBColorSpace;
      tex.needsUpdate = true;
      material = new T.MeshBasicMaterial({ map: tex });
      size = [g.side, g.side]; centre = g.center;
    }
    const mesh = new T.Mesh(new T.PlaneGeometry(size[0], size[1]), material);
    mesh.position.set(centre[0], centre[1], lo[2] - Math.max(0.02, width * 1e-4));
    mesh.updateMatrix();
    mesh.name = 'ground';
    return mesh;
  }

  main().catch(fail);
})();
