// The 3-D view of an assembly (robot and configuration pages), drawn with the vendored
// three.js. The geometry comes from the server (robot_service.geometry_of: joint points
// and axes per leg, leg ends, platform points, tool origin, in the base frame B, mm) as
// JSON in #robot-geometry; this script only draws it. The calibrated model is drawn at
// nominal + factor x (calibrated - nominal), so a sub-millimetre calibration is visible.
// Everything works from the keyboard: the buttons, and arrow keys / + / - / 0 on the view.
import * as THREE from "./vendor/three/three.module.min.js";

const NOMINAL = 0x7d8893;
const CALIBRATED = 0xd9480f;
const BACKGROUND = 0xf7f9fb;
const STEP = Math.PI / 12; // 15 degrees a key press

const host = document.getElementById("robot3d");
const statusLine = document.getElementById("view3d-status");
const data = JSON.parse(document.getElementById("robot-geometry").textContent);

function say(text) {
  statusLine.textContent = text;
}

/** Every point of an assembly, flattened: [x, y, z] arrays, in a fixed order. */
function points(model) {
  const out = [];
  for (const leg of model.legs) {
    for (const j of leg.joints) out.push(j.p);
    out.push(leg.end);
  }
  return out.concat(model.platform, [model.tool]);
}

/** The calibrated assembly with its difference from the nominal one scaled by f. */
function exaggerated(nom, cal, f) {
  const mix = (a, b) => a.map((x, k) => x + f * (b[k] - x));
  return {
    legs: nom.legs.map((leg, i) => ({
      name: leg.name,
      joints: leg.joints.map((j, k) => ({ ...cal.legs[i].joints[k], p: mix(j.p, cal.legs[i].joints[k].p) })),
      end: mix(leg.end, cal.legs[i].end),
    })),
    platform: nom.platform.map((p, k) => mix(p, cal.platform[k])),
    tool: mix(nom.tool, cal.tool),
  };
}

function bounds(model) {
  const box = new THREE.Box3();
  for (const p of points(model)) box.expandByPoint(new THREE.Vector3(...p));
  return box;
}

/** A rod (cylinder) from a to b. */
function rod(a, b, radius, material) {
  const va = new THREE.Vector3(...a);
  const vb = new THREE.Vector3(...b);
  const len = va.distanceTo(vb);
  const mesh = new THREE.Mesh(new THREE.CylinderGeometry(radius, radius, Math.max(len, 1e-9), 12), material);
  mesh.position.copy(va).add(vb).multiplyScalar(0.5);
  mesh.quaternion.setFromUnitVectors(new THREE.Vector3(0, 1, 0), vb.sub(va).normalize());
  return mesh;
}

/** The meshes of one assembly: links, joints (cubes actuated, balls passive), spherical
 * joints (rings), platform (a translucent polygon and its edges), base polygon, tool. */
function assembly(model, color, size) {
  const group = new THREE.Group();
  const solid = new THREE.MeshLambertMaterial({ color });
  const light = new THREE.MeshLambertMaterial({ color: new THREE.Color(color).lerp(new THREE.Color(0xffffff), 0.35) });
  const r = size / 160;
  const joint = size / 45;
  for (const leg of model.legs) {
    const chain = leg.joints.map((j) => j.p).concat([leg.end]);
    for (let k = 1; k < chain.length; k++) group.add(rod(chain[k - 1], chain[k], r, solid));
    for (const j of leg.joints) {
      const geo = j.actuated ? new THREE.BoxGeometry(joint, joint, joint) : new THREE.SphereGeometry(joint / 1.8, 16, 12);
      const m = new THREE.Mesh(geo, j.actuated ? solid : light);
      m.position.set(...j.p);
      m.quaternion.setFromUnitVectors(new THREE.Vector3(0, 0, 1), new THREE.Vector3(...j.axis));
      group.add(m);
    }
    const ring = new THREE.Mesh(new THREE.TorusGeometry(joint / 1.6, joint / 6, 8, 24), solid);
    ring.position.set(...leg.end);
    group.add(ring);
  }
  const first = model.legs.map((leg) => leg.joints[0].p);
  for (let k = 0; k < first.length; k++) group.add(rod(first[k], first[(k + 1) % first.length], r / 2, light));
  const plat = model.platform;
  for (let k = 0; k < plat.length; k++) group.add(rod(plat[k], plat[(k + 1) % plat.length], r * 1.5, solid));
  const fan = [];
  for (let k = 1; k + 1 < plat.length; k++) fan.push(...plat[0], ...plat[k], ...plat[k + 1]);
  const face = new THREE.BufferGeometry();
  face.setAttribute("position", new THREE.Float32BufferAttribute(fan, 3));
  face.computeVertexNormals();
  const faceMat = new THREE.MeshLambertMaterial({ color, transparent: true, opacity: 0.35, side: THREE.DoubleSide });
  group.add(new THREE.Mesh(face, faceMat));
  const tool = new THREE.Mesh(new THREE.SphereGeometry(joint / 2.5, 12, 8), solid);
  tool.position.set(...model.tool);
  group.add(tool);
  const centre = plat.reduce((a, p) => a.map((x, k) => x + p[k] / plat.length), [0, 0, 0]);
  group.add(rod(centre, model.tool, r / 2, light));
  return group;
}

function dispose(group) {
  group.traverse((o) => {
    if (o.geometry) o.geometry.dispose();
    if (o.material) o.material.dispose();
  });
}

function main() {
  let renderer;
  try {
    // preserveDrawingBuffer: the picture can be read back (screenshots, tests)
    renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  } catch (err) {
    say("The 3-D view needs WebGL, which this browser does not offer (" + err.message + "). The modules below list the assembly.");
    host.dataset.drawn = "no-webgl";
    return;
  }
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  host.appendChild(renderer.domElement);
  const scene = new THREE.Scene();
  scene.background = new THREE.Color(BACKGROUND);
  scene.add(new THREE.AmbientLight(0xffffff, 1.6));
  const sun = new THREE.DirectionalLight(0xffffff, 2.2);
  scene.add(sun);

  const nominal = data.nominal;
  const box = bounds(nominal);
  const centre = box.getCenter(new THREE.Vector3());
  const size = Math.max(box.getSize(new THREE.Vector3()).length(), 1);
  const grid = new THREE.GridHelper(size * 1.5, 12, 0xc3cad2, 0xdde2e7);
  grid.rotation.x = Math.PI / 2; // the base plane z = 0 of B
  scene.add(grid);
  scene.add(new THREE.AxesHelper(size / 5));
  const nominalGroup = assembly(nominal, NOMINAL, size);
  scene.add(nominalGroup);
  let calibratedGroup = null;

  const camera = new THREE.PerspectiveCamera(40, 1, size / 100, size * 20);
  camera.up.set(0, 0, 1);
  const home = { azimuth: -Math.PI / 3, elevation: Math.PI / 7, distance: size * 1.25 };
  const view = { ...home };

  const showNominal = document.getElementById("show-nominal");
  const showCalibrated = document.getElementById("show-calibrated");
  const factorBox = document.getElementById("factor");

  function factor() {
    const f = Number(factorBox.value);
    return Number.isFinite(f) && f >= 0 ? f : 1;
  }

  function rebuildCalibrated() {
    if (calibratedGroup) {
      scene.remove(calibratedGroup);
      dispose(calibratedGroup);
      calibratedGroup = null;
    }
    if (data.calibrated) {
      calibratedGroup = assembly(exaggerated(nominal, data.calibrated, factor()), CALIBRATED, size);
      scene.add(calibratedGroup);
    }
  }

  function render() {
    const w = host.clientWidth || 640;
    const h = host.clientHeight || 480;
    renderer.setSize(w, h, false);
    renderer.domElement.style.width = w + "px";
    renderer.domElement.style.height = h + "px";
    camera.aspect = w / h;
    const c = Math.cos(view.elevation);
    camera.position.set(
      centre.x + view.distance * c * Math.cos(view.azimuth),
      centre.y + view.distance * c * Math.sin(view.azimuth),
      centre.z + view.distance * Math.sin(view.elevation),
    );
    camera.lookAt(centre);
    camera.updateProjectionMatrix();
    sun.position.copy(camera.position).add(new THREE.Vector3(0, 0, size));
    nominalGroup.visible = showNominal.checked;
    if (calibratedGroup) calibratedGroup.visible = showCalibrated.checked;
    renderer.render(scene, camera);
    host.dataset.drawn = "1";
    const shown = [showNominal.checked ? "nominal" : null, calibratedGroup && showCalibrated.checked ? `calibrated (difference × ${factor()})` : null].filter(Boolean);
    const deg = (x) => Math.round((x * 180) / Math.PI);
    say(`Showing ${shown.join(" and ") || "nothing"}; view from azimuth ${deg(view.azimuth)}°, elevation ${deg(view.elevation)}°.`);
  }

  const turns = {
    left: () => (view.azimuth -= STEP),
    right: () => (view.azimuth += STEP),
    up: () => (view.elevation = Math.min(view.elevation + STEP, Math.PI / 2 - 0.01)),
    down: () => (view.elevation = Math.max(view.elevation - STEP, -Math.PI / 2 + 0.01)),
    in: () => (view.distance = Math.max(view.distance / 1.25, size / 20)),
    out: () => (view.distance = Math.min(view.distance * 1.25, size * 10)),
    top: () => Object.assign(view, { azimuth: -Math.PI / 2, elevation: Math.PI / 2 - 0.01 }),
    front: () => Object.assign(view, { azimuth: -Math.PI / 2, elevation: 0 }),
    reset: () => Object.assign(view, home),
  };
  for (const b of document.querySelectorAll("#view3d-controls [data-turn]")) {
    b.addEventListener("click", () => {
      turns[b.dataset.turn]();
      render();
    });
  }
  const keys = { ArrowLeft: "left", ArrowRight: "right", ArrowUp: "up", ArrowDown: "down", "+": "in", "=": "in", "-": "out", 0: "reset" };
  host.addEventListener("keydown", (e) => {
    const t = keys[e.key];
    if (!t) return;
    e.preventDefault();
    turns[t]();
    render();
  });
  let drag = null;
  host.addEventListener("pointerdown", (e) => {
    drag = { x: e.clientX, y: e.clientY };
    host.setPointerCapture(e.pointerId);
  });
  host.addEventListener("pointerup", () => (drag = null));
  host.addEventListener("pointermove", (e) => {
    if (!drag) return;
    view.azimuth -= (e.clientX - drag.x) * 0.01;
    view.elevation = Math.max(-1.55, Math.min(1.55, view.elevation + (e.clientY - drag.y) * 0.01));
    drag = { x: e.clientX, y: e.clientY };
    render();
  });
  host.addEventListener("wheel", (e) => {
    e.preventDefault();
    (e.deltaY < 0 ? turns.in : turns.out)();
    render();
  }, { passive: false });
  showNominal.addEventListener("change", render);
  showCalibrated.addEventListener("change", render);
  factorBox.addEventListener("input", () => {
    rebuildCalibrated();
    render();
  });
  new ResizeObserver(render).observe(host);
  rebuildCalibrated();
  render();
}

main();
