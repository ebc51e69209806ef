// The 3D view of report.html: three.js renders the scene that kama.view.report writes into the
// page as JSON (<script id="kama-scene" type="application/json">). Every position in it is
// already in the viewer's frame (the glTF / OpenGL camera frame: x right, y up, z toward the
// viewer, the photo's camera at the origin looking down -z); this file converts nothing.
//
// Scene JSON: {timeline: [frame labels], fps, camera: {yfov, aspect} | null, plane: 4 corners
// (top-left, top-right, bottom-right, bottom-left) | null, photo: data URL | null, target:
// [x, y, z] (the orbit centre), layers: [{person, label, colour: [r, g, b], glb: base64,
// animated, frames: [per timeline entry the index i of the layer's entries below, -1 absent],
// times: [per entry i its animation time], ok: [per entry], target: [per entry K*3 numbers,
// null missing], fitted: [...]}]}.
//
// Built into kama/data/viewer/viewer.min.js by scripts/build_viewer.sh (three.js bundled).
import * as THREE from "three";
import { GLTFLoader } from "three/examples/jsm/loaders/GLTFLoader.js";
import { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";

const status = { errors: [], ready: false };
window.kamaViewer = status;
window.addEventListener("error", (e) => status.errors.push(String(e.message || e)));
window.addEventListener("unhandledrejection", (e) => status.errors.push(String(e.reason && e.reason.stack || e.reason)));

function decode(b64) {
  const s = atob(b64);
  const out = new Uint8Array(s.length);
  for (let i = 0; i < s.length; i++) out[i] = s.charCodeAt(i);
  return out.buffer;
}

function points(colour, size) {
  const g = new THREE.BufferGeometry();
  g.setAttribute("position", new THREE.BufferAttribute(new Float32Array(0), 3));
  const m = new THREE.PointsMaterial({ color: new THREE.Color(...colour), size, sizeAttenuation: false, depthTest: false });
  const p = new THREE.Points(g, m);
  p.renderOrder = 2;
  return p;
}

function lines(colour) {
  const g = new THREE.BufferGeometry();
  g.setAttribute("position", new THREE.BufferAttribute(new Float32Array(0), 3));
  const l = new THREE.LineSegments(g, new THREE.LineBasicMaterial({ color: new THREE.Color(...colour), depthTest: false }));
  l.renderOrder = 1;
  return l;
}

function setPositions(obj, values) {
  obj.geometry.setAttribute("position", new THREE.BufferAttribute(new Float32Array(values), 3));
  obj.geometry.computeBoundingSphere();
}

async function photoPlane(corners, url) {
  const g = new THREE.BufferGeometry();
  g.setAttribute("position", new THREE.BufferAttribute(new Float32Array(corners.flat()), 3));
  g.setAttribute("uv", new THREE.BufferAttribute(new Float32Array([0, 1, 1, 1, 1, 0, 0, 0]), 2));
  g.setIndex([0, 3, 2, 0, 2, 1]);
  const tex = await new THREE.TextureLoader().loadAsync(url);
  status.photo = true;
  tex.colorSpace = THREE.SRGBColorSpace;
  return new THREE.Mesh(g, new THREE.MeshBasicMaterial({ map: tex, side: THREE.DoubleSide }));
}

function frustum(corners) {
  const v = [];
  for (let i = 0; i < 4; i++) v.push(0, 0, 0, ...corners[i], ...corners[i], ...corners[(i + 1) % 4]);
  const g = new THREE.BufferGeometry();
  g.setAttribute("position", new THREE.BufferAttribute(new Float32Array(v), 3));
  return new THREE.LineSegments(g, new THREE.LineBasicMaterial({ color: 0x303030 }));
}

async function main() {
  const data = JSON.parse(document.getElementById("kama-scene").textContent);
  const root = document.getElementById("kama-view");
  const canvasBox = root.querySelector(".canvas");
  const W = canvasBox.clientWidth, H = canvasBox.clientHeight;
  const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  renderer.setSize(W, H);
  renderer.setClearColor(0xf2f2f2, 1);
  canvasBox.appendChild(renderer.domElement);

  const scene = new THREE.Scene();
  const yfov = data.camera ? THREE.MathUtils.radToDeg(data.camera.yfov) : 50;
  const camera = new THREE.PerspectiveCamera(yfov, W / H, 0.01, 1000);
  const light = new THREE.DirectionalLight(0xffffff, 2.2);
  light.position.set(0, 0, 0);
  light.target.position.set(0, 0, -1);
  camera.add(light, light.target);
  scene.add(camera, new THREE.AmbientLight(0xffffff, 0.6));
  const controls = new OrbitControls(camera, renderer.domElement);
  const target = new THREE.Vector3(...data.target);

  const depth = Math.max(0.5, -target.z);
  const photoView = () => {  // the photo's own view: at the origin, looking down -z
    camera.up.set(0, 1, 0);
    camera.position.set(0, 0, 0);
    controls.target.set(0, 0, -depth);
    controls.update();
  };
  const sideView = () => {  // from the image's left, at the body's depth, looking at the body
    camera.up.set(0, 1, 0);
    controls.target.copy(target);
    camera.position.set(target.x - depth, target.y, target.z);
    controls.update();
  };

  let photo = null, cone = null;
  if (data.plane) {
    cone = frustum(data.plane);
    scene.add(cone);
    if (data.photo) {
      photo = await photoPlane(data.plane, data.photo);
      scene.add(photo);
    }
  }

  const loader = new GLTFLoader();
  const layers = [];
  for (const spec of data.layers) {
    const gltf = await loader.parseAsync(decode(spec.glb), "");
    const colour = new THREE.Color(...spec.colour);
    gltf.scene.traverse((o) => {
      if (o.isMesh) {
        o.material = new THREE.MeshStandardMaterial({ color: colour, roughness: 0.7, metalness: 0 });
        o.frustumCulled = false;  // a skinned mesh's bounds are its rest pose's
      }
    });
    gltf.scene.children.filter((o) => o.isCamera).forEach((c) => gltf.scene.remove(c));
    const dark = spec.colour.map((c) => 0.45 * c);
    const layer = { spec, node: gltf.scene, target: points(dark, 7), fitted: points([0.05, 0.05, 0.05], 5),
                    residual: lines([0.9, 0.1, 0.1]), mixer: null };
    if (gltf.animations.length) {
      layer.mixer = new THREE.AnimationMixer(gltf.scene);
      layer.mixer.clipAction(gltf.animations[0]).play();
    }
    scene.add(layer.node, layer.target, layer.fitted, layer.residual);
    layers.push(layer);
  }

  const ui = (id) => root.querySelector(`[data-kama="${id}"]`);
  const labels = [...new Set(layers.map((l) => l.spec.label))];
  const shown = Object.fromEntries(labels.map((l, i) => [l, i === labels.length - 1 || labels.length === 1]));
  const toggles = ui("toggles");
  const addToggle = (text, on, change) => {
    const box = document.createElement("label");
    const input = document.createElement("input");
    input.type = "checkbox";
    input.checked = on;
    input.addEventListener("change", () => { change(input.checked); draw(); });
    box.append(input, " " + text);
    toggles.appendChild(box);
  };
  if (labels.length > 1) for (const l of labels) addToggle(l, shown[l], (v) => (shown[l] = v));
  let showKeypoints = true, showResiduals = true;
  addToggle("keypoints", true, (v) => (showKeypoints = v));
  addToggle("residuals", true, (v) => (showResiduals = v));
  if (photo) addToggle("photo", true, (v) => (photo.visible = cone.visible = v));

  let frame = 0;
  const slider = ui("frame"), label = ui("frame-label"), play = ui("play");
  const T = data.timeline.length;
  slider.max = String(T - 1);
  if (T < 2) ui("player").style.display = "none";

  function update() {
    for (const layer of layers) {
      const s = layer.spec, local = s.frames[frame];
      const on = shown[s.label] && local >= 0 && s.ok[local];
      layer.node.visible = on;
      layer.target.visible = on && showKeypoints;
      layer.fitted.visible = on && showKeypoints;
      layer.residual.visible = on && showResiduals;
      if (!on) continue;
      if (layer.mixer) layer.mixer.setTime(s.times[local]);
      const tg = s.target[local], ft = s.fitted[local];
      const a = [], b = [], r = [];
      for (let k = 0; k < ft.length; k += 3) {
        if (ft[k] !== null) b.push(ft[k], ft[k + 1], ft[k + 2]);
        if (tg[k] !== null) {
          a.push(tg[k], tg[k + 1], tg[k + 2]);
          if (ft[k] !== null) r.push(tg[k], tg[k + 1], tg[k + 2], ft[k], ft[k + 1], ft[k + 2]);
        }
      }
      setPositions(layer.target, a);
      setPositions(layer.fitted, b);
      setPositions(layer.residual, r);
    }
    label.textContent = T > 1 ? `frame ${data.timeline[frame]} (${frame + 1}/${T})` : "";
  }
  function draw() {
    update();
    controls.update();
    renderer.render(scene, camera);
  }
  slider.addEventListener("input", () => { frame = Number(slider.value); draw(); });
  let timer = null;
  play.addEventListener("click", () => {
    if (timer) { clearInterval(timer); timer = null; play.textContent = "play"; return; }
    play.textContent = "pause";
    timer = setInterval(() => { frame = (frame + 1) % T; slider.value = String(frame); draw(); }, 1000 / data.fps);
  });
  ui("photo-view").addEventListener("click", () => { photoView(); draw(); });
  ui("side-view").addEventListener("click", () => { sideView(); draw(); });
  controls.addEventListener("change", () => renderer.render(scene, camera));

  photoView();
  draw();
  const r = canvasBox.getBoundingClientRect();
  Object.assign(status, { layers: layers.length, frames: T, canvas: [r.left, r.top, W, H], fov: camera.fov,
                          aspect: camera.aspect, setFrame: (i) => { frame = i; slider.value = String(i); draw(); },
                          look: (from, at) => { camera.position.set(...from); controls.target.set(...at); draw(); } });
  status.ready = true;
}

main().catch((err) => {
  status.errors.push(String(err && err.stack || err));
  console.error(err);
});
