// The 3D viewer: the fused cloud (decimated by the server to a point budget, GET /jobs/{id}/cloud)
// coloured by RGB, the cameras as frusta (GET /jobs/{id}/cameras), orbit controls, a point size, the
// ground-truth cloud as a toggle. Renders on demand, so a still view costs nothing; the drawing
// buffer is kept so the page (and its tests) can read the pixels back.
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { PLYLoader } from "three/addons/loaders/PLYLoader.js";
import { api, getJson } from "./api.js";
import { el, showProblem } from "./ui.js";

const BUDGETS = [100000, 300000, 1000000, 3000000];

async function loadCloud(jobId, source, budget) {
  const response = await api(`/jobs/${jobId}/cloud?source=${source}&max_points=${budget}`);
  const buffer = await response.arrayBuffer();
  const geometry = new PLYLoader().parse(buffer);
  return { geometry, total: Number(response.headers.get("X-Points-Total")), kept: Number(response.headers.get("X-Points-Kept")) };
}

function frustumLines(cameras, size) {
  const positions = [];
  for (const cam of cameras) {
    const K = new THREE.Matrix3().set(...cam.K.flat());
    const Kinv = K.clone().invert();
    const T = new THREE.Matrix4().set(...cam.cam_T_world.flat());
    const worldFromCam = T.clone().invert();
    const centre = new THREE.Vector3(0, 0, 0).applyMatrix4(worldFromCam);
    const corners = [
      [0, 0],
      [cam.width, 0],
      [cam.width, cam.height],
      [0, cam.height],
    ].map(([u, v]) => {
      const ray = new THREE.Vector3(u, v, 1).applyMatrix3(Kinv);
      return ray.multiplyScalar(size / ray.z).applyMatrix4(worldFromCam);
    });
    for (let i = 0; i < 4; i++) {
      positions.push(...centre.toArray(), ...corners[i].toArray());
      positions.push(...corners[i].toArray(), ...corners[(i + 1) % 4].toArray());
    }
  }
  const geometry = new THREE.BufferGeometry();
  geometry.setAttribute("position", new THREE.Float32BufferAttribute(positions, 3));
  return new THREE.LineSegments(geometry, new THREE.LineBasicMaterial({ color: 0xff5533 }));
}

export class CloudViewer {
  constructor(box, jobId, { hasGt }) {
    this.box = box;
    this.jobId = jobId;
    this.hasGt = hasGt;
    this.budget = 300000;
    this.status = el("span#viewer-status.muted", { text: "loading the point cloud…" });
    const size = el("input#point-size", { type: "range", min: 1, max: 8, step: 0.5, value: 3 });
    const budget = el("select#point-budget", {}, BUDGETS.map((b) => el("option", { value: b, text: `${b / 1000}k points` })));
    budget.value = String(this.budget);
    const gt = el("input#gt-toggle", { type: "checkbox", disabled: !hasGt });
    const frusta = el("input#frusta-toggle", { type: "checkbox", checked: true });
    const reset = el("button#view-reset", { type: "button", text: "Reset view" });
    this.canvas = el("canvas#cloud-canvas");
    const bar = el(
      "div.viewer-controls",
      {},
      el("label", {}, "point size ", size),
      el("label", {}, "budget ", budget),
      el("label", { title: hasGt ? "" : "the scene has no gt_points.ply" }, gt, " ground truth"),
      el("label", {}, frusta, " cameras"),
      reset,
      this.status,
    );
    box.replaceChildren(bar, this.canvas);
    this.renderer = new THREE.WebGLRenderer({ canvas: this.canvas, antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(window.devicePixelRatio || 1);
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color(0x11151c);
    this.camera = new THREE.PerspectiveCamera(50, 16 / 9, 0.001, 1000);
    this.controls = new OrbitControls(this.camera, this.canvas);
    this.controls.addEventListener("change", () => this.render());
    this.material = new THREE.PointsMaterial({ size: 3, vertexColors: true, sizeAttenuation: false });
    this.gtMaterial = new THREE.PointsMaterial({ size: 3, color: 0x4cd07d, sizeAttenuation: false });
    size.addEventListener("input", () => {
      this.material.size = this.gtMaterial.size = Number(size.value);
      this.render();
    });
    budget.addEventListener("change", () => {
      this.budget = Number(budget.value);
      this.loadFused().catch(showProblem);
    });
    gt.addEventListener("change", () => this.toggleGt(gt.checked).catch(showProblem));
    frusta.addEventListener("change", () => {
      if (this.frusta) this.frusta.visible = frusta.checked;
      this.render();
    });
    reset.addEventListener("click", () => this.frame());
    this.resizeObserver = new ResizeObserver(() => this.resize());
    this.resizeObserver.observe(this.box);
  }

  resize() {
    const width = this.box.clientWidth || 800;
    const height = Math.round(Math.min(560, Math.max(320, width * 0.56)));
    this.renderer.setSize(width, height, true);
    this.camera.aspect = width / height;
    this.camera.updateProjectionMatrix();
    this.render();
  }

  render() {
    this.renderer.render(this.scene, this.camera);
  }

  async loadFused() {
    this.status.textContent = "loading the point cloud…";
    const { geometry, total, kept } = await loadCloud(this.jobId, "fused", this.budget);
    if (this.points) {
      this.scene.remove(this.points);
      this.points.geometry.dispose();
    }
    this.points = new THREE.Points(geometry, this.material);
    this.scene.add(this.points);
    geometry.computeBoundingSphere();
    this.canvas.dataset.points = String(kept);
    this.fusedText = kept < total ? `${kept.toLocaleString()} of ${total.toLocaleString()} points (decimated by the server)` : `${total.toLocaleString()} points`;
    this.showStatus();
    this.render();
  }

  async load() {
    this.resize();
    await this.loadFused();
    const sphere = this.points.geometry.boundingSphere;
    this.cameras = (await getJson(`/jobs/${this.jobId}/cameras`)).items;
    const centres = this.cameras.map((c) => new THREE.Vector3().applyMatrix4(new THREE.Matrix4().set(...c.cam_T_world.flat()).invert()));
    const reach = centres.length ? centres.reduce((s, c) => s + c.distanceTo(sphere.center), 0) / centres.length : sphere.radius;
    this.reach = Math.max(sphere.radius, ...centres.map((c) => c.distanceTo(sphere.center)));
    this.frusta = frustumLines(this.cameras, Math.max(reach * 0.12, 1e-3));
    this.scene.add(this.frusta);
    this.canvas.dataset.cameras = String(this.cameras.length);
    this.frame();
    this.canvas.dataset.ready = "true";
  }

  /** Look at the cloud from the first camera, upright as that camera saw it (image y points down). */
  frame() {
    const sphere = this.points.geometry.boundingSphere;
    const target = sphere.center.clone();
    let eye = target.clone().add(new THREE.Vector3(0, 0, -sphere.radius * 2.5));
    let up = new THREE.Vector3(0, -1, 0);
    if (this.cameras && this.cameras.length) {
      const worldFromCam = new THREE.Matrix4().set(...this.cameras[0].cam_T_world.flat()).invert();
      const centre = new THREE.Vector3().applyMatrix4(worldFromCam);
      const down = new THREE.Vector3(0, 1, 0).transformDirection(worldFromCam);
      up = down.negate();
      // Behind and above the first camera, so that its frustum and the others are in view.
      const away = centre.clone().sub(target).normalize();
      const distance = Math.max((this.reach || sphere.radius) * 2.0, sphere.radius * 2.5);
      eye = target.clone().add(away.multiplyScalar(distance)).add(up.clone().multiplyScalar(distance * 0.35));
    }
    this.camera.position.copy(eye);
    this.camera.up.copy(up);
    this.camera.near = sphere.radius / 100;
    this.camera.far = (this.reach || sphere.radius) * 100 + eye.distanceTo(target);
    this.camera.updateProjectionMatrix();
    this.controls.target.copy(target);
    this.controls.update();
    this.render();
  }

  async toggleGt(on) {
    if (on && !this.gt) {
      this.status.textContent = "loading the ground-truth cloud…";
      const { geometry, kept } = await loadCloud(this.jobId, "gt", this.budget);
      this.gt = new THREE.Points(geometry, this.gtMaterial);
      this.scene.add(this.gt);
      this.gtText = `ground truth: ${kept.toLocaleString()} points (green)`;
    }
    if (this.gt) this.gt.visible = on;
    this.showStatus();
    this.render();
  }

  showStatus() {
    const gt = this.gt && this.gt.visible ? ` · ${this.gtText}` : "";
    this.status.textContent = `${this.fusedText || ""}${gt}`;
  }

  dispose() {
    this.resizeObserver.disconnect();
    this.controls.dispose();
    this.renderer.dispose();
  }
}
