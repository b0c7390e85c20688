// One avatar in the three.js scene: its body mesh from the daemon (GET avatars/<id>/body.glb,
// one glTF node per H-Anim joint, named as in the hello; docs in protocol/SPEC.md and the
// daemon's docs) posed from decoded frames, a stick figure from the hello's skeleton until
// (or unless) the mesh loads, and a name label above the head.
//
// Posing the mesh: each joint node's rotation is the decoded local rotation (three.js
// quaternions are (x, y, z, w): reordered from the wire's (w, x, y, z)) and the root
// node's translation is root_pos_m; the node rest translations are the skeleton offsets.

import * as THREE from 'three';
import { CSS2DObject } from 'three/addons/renderers/CSS2DRenderer.js';

import { Rig } from './kinematics.js';

const HEAD_JOINT = 'skullbase';
const LABEL_ABOVE_HEAD_M = 0.24;
const UP = new THREE.Vector3(0, 1, 0);
const MESH_TIMEOUT_MS = 60000; // a first build on a loaded machine takes seconds; a request the daemon dropped, forever

function jointRadius(name) {
  if (/carp|phalang/.test(name)) return 0.008; // hand and toe joints
  if (/^v[lct]\d/.test(name)) return 0.014; // vertebrae
  return 0.028;
}

/** Whether two avatar infos describe the same avatar and skeleton (then a view can be kept). */
export function sameSkeleton(a, b) {
  return a.id === b.id && a.name === b.name && JSON.stringify([a.joints, a.parents, a.offsets_m])
    === JSON.stringify([b.joints, b.parents, b.offsets_m]);
}

export class AvatarView {
  constructor(info, color) {
    this.info = info;
    this.rig = new Rig(info);
    this.color = new THREE.Color(color);
    this.group = new THREE.Group();
    this.group.name = `avatar-${info.id}`;
    this.nodes = null; // joint index -> the mesh's node, once body.glb is loaded
    this.meshRoot = null;
    this.meshError = null;
    this.meshLoading = null;
    this.meshAbort = null;
    this.disposed = false;
    this.latest = null; // {seq, t_send_s, state, worldPos, worldQuat}
    this.buildStick();
    this.buildLabel();
  }

  buildStick() {
    const n = this.rig.nJoints;
    const mat = new THREE.MeshStandardMaterial({ color: this.color, roughness: 0.55, metalness: 0.05 });
    this.joints = new THREE.InstancedMesh(new THREE.SphereGeometry(1, 12, 8), mat, n);
    this.bones = new THREE.InstancedMesh(new THREE.CylinderGeometry(1, 1, 1, 8), mat, n);
    this.joints.frustumCulled = this.bones.frustumCulled = false;
    this.radii = this.rig.names.map(jointRadius);
    this.stick = new THREE.Group();
    this.stick.add(this.joints, this.bones);
    this.group.add(this.stick);
  }

  buildLabel() {
    const div = document.createElement('div');
    div.className = 'avatar-label';
    const swatch = document.createElement('span');
    swatch.className = 'swatch';
    swatch.style.background = `#${this.color.getHexString()}`;
    div.append(swatch, document.createTextNode(this.info.name));
    this.label = new CSS2DObject(div);
    this.label.center.set(0.5, 1);
    this.group.add(this.label);
  }

  /**
   * Load the body mesh (a GLTFLoader and the URL), once: a second call while it loads or after
   * it loaded gets the same promise, which resolves to true (loaded), false (failed: the stick
   * figure stays, meshError says why, a later call tries again) or null (abandoned by
   * abortMeshLoad). A request unanswered after MESH_TIMEOUT_MS counts as failed.
   */
  loadMesh(loader, url) {
    if (!this.meshLoading) {
      const abort = new AbortController();
      this.meshAbort = abort;
      this.meshLoading = this.load(loader, url, abort.signal).then((ok) => {
        if (abort.signal.aborted) return null;
        this.meshAbort = null;
        if (!ok) this.meshLoading = null;
        return ok;
      });
    }
    return this.meshLoading;
  }

  /** Give up a load in flight (it was asked of a connection that has since closed, whose
   * answer may never come); the next loadMesh starts a new request. */
  abortMeshLoad() {
    this.meshAbort?.abort();
    this.meshAbort = null;
    this.meshLoading = null;
  }

  async load(loader, url, signal) {
    let gltf;
    try {
      const res = await fetch(url, { signal: AbortSignal.any([signal, AbortSignal.timeout(MESH_TIMEOUT_MS)]) });
      if (!res.ok) throw new Error(`HTTP ${res.status} ${res.statusText}`);
      gltf = await loader.parseAsync(await res.arrayBuffer(), '');
    } catch (e) {
      if (signal.aborted) return false;
      this.meshError = `${url}: ${e.name === 'TimeoutError' ? `no answer in ${MESH_TIMEOUT_MS / 1000} s` : e.message ?? e}`;
      return false;
    }
    if (this.disposed || signal.aborted) return false;
    if (this.disposed) return false;
    const json = gltf.parser.json;
    const byName = new Map();
    gltf.scene.traverse((obj) => {
      const idx = gltf.parser.associations.get(obj)?.nodes;
      if (idx !== undefined && json.nodes[idx].name !== undefined) byName.set(json.nodes[idx].name, obj);
    });
    const missing = this.rig.names.filter((name) => !byName.has(name));
    if (missing.length) {
      this.meshError = `${url} has no node for ${missing.length} joint(s), e.g. ${missing.slice(0, 3).join(', ')}`;
      return false;
    }
    gltf.scene.traverse((obj) => {
      if (obj.isMesh) {
        obj.material = new THREE.MeshStandardMaterial({ color: this.color, roughness: 0.6, metalness: 0.0 });
        obj.frustumCulled = false; // posed by joints: its bounding sphere is the rest pose's
      }
    });
    this.nodes = this.rig.names.map((name) => byName.get(name));
    this.meshRoot = gltf.scene;
    this.meshError = null;
    this.group.add(gltf.scene);
    this.stick.visible = false;
    if (this.latest) this.poseMesh(this.latest.state);
    return true;
  }

  /** Pose from one decoded section state (protocol.js) of frame message seq. */
  pose(state, seq, tSendS) {
    const { worldQuat, worldPos } = this.rig.forward(state.local_quat, state.root_pos_m);
    this.latest = { seq, t_send_s: tSendS, state, worldPos, worldQuat };
    if (this.nodes) this.poseMesh(state);
    else this.poseStick(worldPos, worldQuat);
    const h = this.rig.index(HEAD_JOINT);
    this.label.position.set(worldPos[3 * h], worldPos[3 * h + 1] + LABEL_ABOVE_HEAD_M, worldPos[3 * h + 2]);
  }

  poseMesh(state) {
    const q = state.local_quat;
    this.nodes.forEach((node, j) => node.quaternion.set(q[4 * j + 1], q[4 * j + 2], q[4 * j + 3], q[4 * j]));
    const r = state.root_pos_m;
    this.nodes[0].position.set(r[0], r[1], r[2]);
  }

  poseStick(worldPos) {
    const m = new THREE.Matrix4();
    const p = new THREE.Vector3();
    const a = new THREE.Vector3();
    const dir = new THREE.Vector3();
    const rot = new THREE.Quaternion();
    const s = new THREE.Vector3();
    const parents = this.rig.parents;
    for (let j = 0; j < this.rig.nJoints; j++) {
      p.fromArray(worldPos, 3 * j);
      const r = this.radii[j];
      this.joints.setMatrixAt(j, m.compose(p, rot.identity(), s.set(r, r, r)));
      const par = parents[j];
      if (par < 0) {
        this.bones.setMatrixAt(j, m.makeScale(0, 0, 0));
        continue;
      }
      a.fromArray(worldPos, 3 * par);
      dir.subVectors(p, a);
      const len = dir.length();
      const w = 0.6 * Math.min(this.radii[j], this.radii[par]);
      rot.setFromUnitVectors(UP, len > 1e-9 ? dir.divideScalar(len) : UP);
      this.bones.setMatrixAt(j, m.compose(a.add(p).multiplyScalar(0.5), rot, s.set(w, len, w)));
    }
    this.joints.instanceMatrix.needsUpdate = true;
    this.bones.instanceMatrix.needsUpdate = true;
  }

  /** World positions (metres) of named joints as the scene shows them: the mesh's nodes, or null without a mesh. */
  meshJointPositions(names) {
    if (!this.nodes) return null;
    this.meshRoot.updateMatrixWorld(true);
    const v = new THREE.Vector3();
    return Object.fromEntries(names.map((name) => [name, this.nodes[this.rig.index(name)].getWorldPosition(v).toArray()]));
  }

  dispose() {
    this.disposed = true;
    this.group.removeFromParent();
    this.label.element.remove();
    this.group.traverse((obj) => {
      obj.geometry?.dispose();
      obj.material?.dispose?.();
    });
  }
}
