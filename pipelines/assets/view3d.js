// scanmap report: the 3D view (map points, obstacle boxes, camera path) in the floor frame, z up.
// Data: the JSON of pipelines/report_view3d.view3d_data in <script id="view3d-data">.
import { OrbitControls } from 'scanmap-orbit';

const THREE = window.THREE;
const el = document.getElementById('view3d');
const data = JSON.parse(document.getElementById('view3d-data').textContent);

function floats(b64) { const u = Uint8Array.from(atob(b64), c => c.charCodeAt(0)); return new Float32Array(u.buffer); }
function bytes(b64) { return Uint8Array.from(atob(b64), c => c.charCodeAt(0)); }

function pointsObject(xyz, rgb, size) {
  const g = new THREE.BufferGeometry();
  g.setAttribute('position', new THREE.BufferAttribute(xyz, 3));
  g.setAttribute('color', new THREE.BufferAttribute(rgb, 3, true));
  return new THREE.Points(g, new THREE.PointsMaterial({ size: size, sizeAttenuation: false, vertexColors: true }));
}

function boxObjects(corners, k) {
  // corners (k, 8, 3): translucent faces and their edges
  const faces = [], edges = [];
  for (let b = 0; b < k; b++) {
    for (const f of data.faces) faces.push(8 * b + f[0], 8 * b + f[1], 8 * b + f[2]);
    for (const e of data.edges) edges.push(8 * b + e[0], 8 * b + e[1]);
  }
  const mk = (index) => {
    const g = new THREE.BufferGeometry();
    g.setAttribute('position', new THREE.BufferAttribute(corners, 3));
    g.setIndex(index);
    return g;
  };
  const mesh = new THREE.Mesh(mk(faces), new THREE.MeshBasicMaterial(
    { color: 0xb22222, transparent: true, opacity: 0.18, depthWrite: false, side: THREE.DoubleSide }));
  const lines = new THREE.LineSegments(mk(edges), new THREE.LineBasicMaterial({ color: 0xb22222 }));
  return [mesh, lines];
}

function centres(corners, k) {
  const c = [];
  for (let b = 0; b < k; b++) {
    const v = new THREE.Vector3();
    for (let i = 0; i < 8; i++) v.add(new THREE.Vector3(corners[24 * b + 3 * i], corners[24 * b + 3 * i + 1], corners[24 * b + 3 * i + 2]));
    c.push(v.multiplyScalar(1 / 8));
  }
  return c;
}

function overlay(layers) {
  const legend = document.createElement('div');
  legend.className = 'v3-legend';
  legend.innerHTML = 'floor frame: z up from the fitted floor; grid 1 m<br>';
  for (const [name, objs] of layers) {
    const label = document.createElement('label');
    const box = document.createElement('input');
    box.type = 'checkbox'; box.checked = true;
    box.onchange = () => { for (const o of objs) o.visible = box.checked; draw(); };
    label.append(box, ' ' + name);
    legend.append(label, document.createElement('br'));
  }
  const bars = document.createElement('div');
  bars.className = 'v3-bars';
  for (const b of data.bars) {
    const d = document.createElement('div');
    d.className = 'v3-bar';
    d.innerHTML = `<span>${b.title}</span><span>${b.max.toFixed(2)}</span><div class="g" style="background:${b.css}"></div><span>${b.min.toFixed(2)}</span>`;
    bars.append(d);
  }
  const tip = document.createElement('div');
  tip.className = 'v3-tip';
  el.append(legend, bars, tip);
  return tip;
}

let renderer, scene, camera;
function draw() { renderer.render(scene, camera); }

function build() {
  renderer = new THREE.WebGLRenderer({ antialias: true });
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  renderer.setSize(el.clientWidth, el.clientHeight);
  el.append(renderer.domElement);
  scene = new THREE.Scene();
  scene.background = new THREE.Color(0xffffff);

  const P = floats(data.points), corners = floats(data.boxes), cams = floats(data.cams);
  const map = pointsObject(P, bytes(data.point_rgb), 2);
  const [faces, edges] = boxObjects(corners, data.n_boxes);
  const path = new THREE.Line(new THREE.BufferGeometry(), new THREE.LineBasicMaterial({ color: 0x808080 }));
  path.geometry.setAttribute('position', new THREE.BufferAttribute(cams, 3));
  const camDots = pointsObject(cams, bytes(data.cam_rgb), 6);
  scene.add(map, faces, edges, path, camDots);

  const bounds = new THREE.Box3().setFromBufferAttribute(map.geometry.getAttribute('position'));
  if (data.n_boxes) bounds.union(new THREE.Box3().setFromArray(corners));
  if (cams.length) bounds.union(new THREE.Box3().setFromArray(cams));
  if (bounds.isEmpty()) bounds.set(new THREE.Vector3(-1, -1, 0), new THREE.Vector3(1, 1, 1));  // nothing to frame
  const centre = bounds.getCenter(new THREE.Vector3()), size = bounds.getSize(new THREE.Vector3());
  const extent = Math.max(size.x, size.y, size.z, 0.5);
  const grid = new THREE.GridHelper(Math.ceil(extent) + 2, Math.ceil(extent) + 2, 0xbbbbbb, 0xdddddd);
  grid.rotation.x = Math.PI / 2;
  grid.position.set(Math.round(centre.x), Math.round(centre.y), 0);
  scene.add(grid, new THREE.AxesHelper(0.5));

  camera = new THREE.PerspectiveCamera(45, el.clientWidth / el.clientHeight, extent / 1000, extent * 20);
  camera.up.set(0, 0, 1);
  camera.position.copy(centre).add(new THREE.Vector3(0.75, -0.95, 0.65).multiplyScalar(extent));
  const controls = new OrbitControls(camera, renderer.domElement);
  controls.target.copy(centre);
  controls.update();
  controls.addEventListener('change', draw);

  const tip = overlay([[`map (${data.n_points.toLocaleString()} of ${data.n_map.toLocaleString()} points)`, [map]],
                       [`boxes (${data.n_boxes})`, [faces, edges]], ['camera path', [path, camDots]]]);
  const labelled = centres(corners, data.n_boxes).map((p, i) => [p, data.box_text[i], () => faces.visible]);
  for (let i = 0; i < cams.length / 3; i++) {
    labelled.push([new THREE.Vector3(cams[3 * i], cams[3 * i + 1], cams[3 * i + 2]), data.cam_text[i], () => path.visible]);
  }
  renderer.domElement.addEventListener('pointermove', (ev) => hover(ev, labelled, tip));
  window.addEventListener('resize', () => {
    camera.aspect = el.clientWidth / el.clientHeight;
    camera.updateProjectionMatrix();
    renderer.setSize(el.clientWidth, el.clientHeight);
    draw();
  });
}

function hover(ev, labelled, tip) {
  // the nearest labelled point (box centre, camera) within 10 px of the pointer
  const r = renderer.domElement.getBoundingClientRect();
  const x = ev.clientX - r.left, y = ev.clientY - r.top;
  let best = null, bestD = 100;
  for (const [p, text, shown] of labelled) {
    if (!shown()) continue;
    const s = p.clone().project(camera);
    if (s.z > 1) continue;
    const dx = (s.x + 1) / 2 * r.width - x, dy = (1 - s.y) / 2 * r.height - y;
    if (dx * dx + dy * dy < bestD) { bestD = dx * dx + dy * dy; best = text; }
  }
  tip.style.display = best ? 'block' : 'none';
  if (best) { tip.textContent = best; tip.style.left = (x + 12) + 'px'; tip.style.top = (y + 12) + 'px'; }
}

try {
  build();
  draw();
  el.dataset.renderMs = Math.round(performance.now());
  el.dataset.rendered = 'webgl';
} catch (err) {
  // no WebGL (an old browser, a locked-down machine): say so where the view would be
  el.dataset.rendered = 'no-webgl';
  el.insertAdjacentHTML('beforeend', '<p style="padding:1em">The 3D view needs WebGL, which this browser does not offer: '
    + String(err.message || err) + '</p>');
}
