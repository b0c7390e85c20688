// The three.js stage: renderer, orbit camera, floor grid, lights and the label layer.
// The avatar frame is three's world frame: Y up, the figures face +Z, metres.

import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';
import { CSS2DRenderer } from 'three/addons/renderers/CSS2DRenderer.js';

const BACKGROUND = 0x20262e;

export class Stage {
  /** Throws when WebGL is not available (the caller shows a message; the panel still works). */
  constructor(container) {
    this.container = container;
    this.renderer = new THREE.WebGLRenderer({ antialias: true });
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio, 2));
    container.append(this.renderer.domElement);
    this.labels = new CSS2DRenderer();
    this.labels.domElement.className = 'label-layer';
    container.append(this.labels.domElement);

    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color(BACKGROUND);
    this.scene.fog = new THREE.Fog(BACKGROUND, 12, 28);
    this.camera = new THREE.PerspectiveCamera(40, 1, 0.05, 200);
    this.camera.position.set(2.5, 2.0, 6.0);
    this.controls = new OrbitControls(this.camera, this.labels.domElement);
    this.controls.target.set(0, 0.9, 0);
    this.controls.enableDamping = true;
    this.controls.maxPolarAngle = Math.PI * 0.495; // stay above the floor
    this.controls.update();

    this.scene.add(new THREE.HemisphereLight(0xe8eeff, 0x3a3630, 1.8));
    const sun = new THREE.DirectionalLight(0xffffff, 2.0);
    sun.position.set(3, 6, 5);
    this.scene.add(sun);
    this.scene.add(new THREE.GridHelper(60, 60, 0x8a96a6, 0x4a5460)); // 1 m squares; the fog hides its edge

    this.avatars = new THREE.Group();
    this.scene.add(this.avatars);
    this.frames = 0;
    new ResizeObserver(() => this.resize()).observe(container);
    this.resize();
    this.renderer.setAnimationLoop(() => this.render());
  }

  resize() {
    const w = Math.max(1, this.container.clientWidth);
    const h = Math.max(1, this.container.clientHeight);
    this.renderer.setSize(w, h);
    this.labels.setSize(w, h);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
  }

  render() {
    this.controls.update();
    this.renderer.render(this.scene, this.camera);
    this.labels.render(this.scene, this.camera);
    this.frames += 1;
  }

  /**
   * Aim the camera at a set of world points (flat [x, y, z, ...] arrays, metres): from the
   * figures' front (+Z), a little to the side and above, at a distance that shows them all.
   */
  fit(pointArrays) {
    const box = new THREE.Box3();
    const v = new THREE.Vector3();
    for (const pts of pointArrays) for (let i = 0; i < pts.length; i += 3) box.expandByPoint(v.fromArray(pts, i));
    if (box.isEmpty()) return;
    box.min.y = Math.min(box.min.y, 0);
    box.expandByScalar(0.25);
    const centre = box.getCenter(new THREE.Vector3());
    const size = box.getSize(new THREE.Vector3());
    const vFov = THREE.MathUtils.degToRad(this.camera.fov);
    const hFov = 2 * Math.atan(Math.tan(vFov / 2) * this.camera.aspect);
    const dist = Math.max((size.y / 2) / Math.tan(vFov / 2), (Math.hypot(size.x, size.z) / 2) / Math.tan(hFov / 2)) + size.z / 2;
    const dir = new THREE.Vector3(0.38, 0.30, 1).normalize();
    this.controls.target.copy(centre);
    this.camera.position.copy(centre).addScaledVector(dir, Math.max(dist, 2.5));
    this.camera.near = 0.05;
    this.camera.far = Math.max(200, dist * 4);
    this.camera.updateProjectionMatrix();
    this.controls.update();
  }
}
