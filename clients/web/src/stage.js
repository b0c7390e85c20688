// The three.js stage: renderer, orbit camera, floor grid, lights and the label layer.
// The avatar frame is three's world frame: Y up, the figures face +Z, metres.

import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';
import { CSS2DRenderer } from 'three/addons/renderers/CSS2DRenderer.js';

const BACKGROUND = 0x20262e;
const UP = new THREE.Vector3(0, 1, 0);
const LABEL_ROOM_M = 0.35; // above the highest joint: the name labels
const MARGIN_M = 0.15; // around the joints: the body's surface and some air
const FOLLOW_TIME_S = 1.0; // the camera's easing time constant while it follows the avatars

export class Stage {
  /** Throws when WebGL is not available (the caller shows a message; the panel still works). */
  constructor(container, { antialias = true, pixelRatio = Math.min(window.devicePixelRatio, 2) } = {}) {
    this.container = container;
    this.renderer = new THREE.WebGLRenderer({ antialias });
    this.renderer.setPixelRatio(pixelRatio);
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
    this.renderTimes = [];
    this.insets = [0, 0, 0];
    this.subject = null; // () => the avatars' joint positions, for following
    this.following = true; // until the user moves the camera
    this.controls.addEventListener('start', () => { this.following = false; });
    new ResizeObserver(() => this.resize()).observe(container);
    this.resize();
    this.renderer.setAnimationLoop(() => this.render());
  }

  /**
   * Keep the panel (its right and bottom edges, px from the top left corner) and a bar along
   * the bottom (its height, px) out of the picture: the view is shifted so that the orbit
   * target sits in the middle of the larger free part, right of the panel or below it.
   */
  setInsets(panelRightPx, panelBottomPx, bottomBarPx = 0) {
    this.insets = [panelRightPx, panelBottomPx, bottomBarPx];
    this.resize();
  }

  resize() {
    const w = Math.max(1, this.container.clientWidth);
    const h = Math.max(1, this.container.clientHeight);
    this.renderer.setSize(w, h);
    this.labels.setSize(w, h);
    const [pr, pb, bar] = this.insets;
    const bottom = Math.min(Math.max(h - bar, h / 2), h);
    const candidates = []; // free rectangles [x0, y0, x1, y1]: right of the panel, below it
    if (pr < 0.7 * w) candidates.push([pr, 0, w, bottom]);
    if (pb < 0.7 * bottom) candidates.push([0, pb, w, bottom]);
    const area = ([x0, y0, x1, y1]) => (x1 - x0) * (y1 - y0);
    const [x0, y0, x1, y1] = candidates.length ? candidates.reduce((p, q) => (area(q) > area(p) ? q : p)) : [0, 0, w, bottom];
    // a virtual image (fullW x fullH) whose centre is the free part's centre (cx, cy); we see w x h of it
    const cx = (x0 + x1) / 2;
    const cy = (y0 + y1) / 2;
    const fullW = 2 * Math.max(cx, w - cx);
    const fullH = 2 * Math.max(cy, h - cy);
    this.camera.aspect = fullW / fullH;
    this.camera.setViewOffset(fullW, fullH, fullW / 2 - cx, fullH / 2 - cy, w, h);
    this.camera.updateProjectionMatrix();
    // tan(half the free part's field of view) = tan(fov / 2) * these
    this.freeScale = { x: (x1 - x0) / fullH, y: (y1 - y0) / fullH };
  }

  render() {
    const t = performance.now();
    if (this.following && this.subject) this.follow(this.subject(), Math.min((t - (this.lastRenderMs ?? t)) / 1000, 0.5));
    this.lastRenderMs = t;
    this.controls.update();
    this.renderer.render(this.scene, this.camera);
    this.labels.render(this.scene, this.camera);
    this.renderMs = performance.now() - t;
    this.frames += 1;
    this.renderTimes.push(t);
    while (this.renderTimes[0] < t - 1000) this.renderTimes.shift();
  }

  /** Renders in the last second. */
  get fps() {
    return this.renderTimes.length;
  }

  /**
   * The orbit target and camera distance that show a set of world points (flat [x, y, z, ...]
   * arrays, metres) from a view direction (unit vector from the target to the camera), with
   * a margin; null for no points.
   */
  framing(pointArrays, dir) {
    const box = new THREE.Box3();
    const v = new THREE.Vector3();
    for (const pts of pointArrays) for (let i = 0; i < pts.length; i += 3) box.expandByPoint(v.fromArray(pts, i));
    if (box.isEmpty()) return null;
    const centre = box.getCenter(new THREE.Vector3());
    centre.y = (Math.min(box.min.y, 0) + box.max.y + LABEL_ROOM_M) / 2;
    // camera axes for this direction: right, up, and back (= dir, towards the camera)
    const back = dir.clone().normalize();
    const right = new THREE.Vector3().crossVectors(UP, back).normalize();
    const up = new THREE.Vector3().crossVectors(back, right);
    const tanFull = Math.tan(THREE.MathUtils.degToRad(this.camera.fov) / 2);
    const tanV = tanFull * this.freeScale.y;
    const tanH = tanFull * this.freeScale.x;
    let dist = 0;
    const need = (p) => {
      v.copy(p).sub(centre);
      const z = v.dot(back);
      dist = Math.max(dist, (Math.abs(v.dot(right)) + MARGIN_M) / tanH + z, (Math.abs(v.dot(up)) + MARGIN_M) / tanV + z);
    };
    const p = new THREE.Vector3();
    for (const pts of pointArrays) {
      for (let i = 0; i < pts.length; i += 3) need(p.fromArray(pts, i));
    }
    need(p.set(centre.x, box.max.y + LABEL_ROOM_M, centre.z)); // the labels
    need(p.set(centre.x, Math.min(box.min.y, 0), centre.z)); // the floor under the feet
    return { centre, dist: Math.max(dist, 1.5) };
  }

  /** Aim the camera at the points from the figures' front (+Z), a little to the side and above. */
  fit(pointArrays) {
    const dir = new THREE.Vector3(0.38, 0.32, 1).normalize();
    const f = this.framing(pointArrays, dir);
    if (!f) return;
    this.controls.target.copy(f.centre);
    this.camera.position.copy(f.centre).addScaledVector(dir, f.dist);
    this.controls.update();
  }

  /**
   * Ease the camera towards framing the points from where it looks now (the avatars walk
   * about); dt seconds since the last call. Called while the user has not taken the camera.
   */
  follow(pointArrays, dt) {
    const dir = this.camera.position.clone().sub(this.controls.target).normalize();
    const f = this.framing(pointArrays, dir);
    if (!f) return;
    const k = 1 - Math.exp(-dt / FOLLOW_TIME_S);
    const dist = THREE.MathUtils.lerp(this.camera.position.distanceTo(this.controls.target), f.dist, k);
    this.controls.target.lerp(f.centre, k);
    this.camera.position.copy(this.controls.target).addScaledVector(dir, dist);
  }
}
