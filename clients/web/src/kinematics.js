// Forward kinematics from the skeleton a hello announces (protocol/SPEC.md section 1).
// Pure: arrays in, arrays out. Quaternions are (w, x, y, z) and act on column vectors:
//   world_rot[j] = world_rot[parent[j]] * local_rot[j]   (the root's local rotation is its world rotation)
//   world_pos[j] = world_pos[parent[j]] + world_rot[parent[j]] * offset[j]
//   world_pos[root] = root_pos
// The same formulas, in the same order, as the Python client (avatar_client/kinematics.py).

/** a * b for quaternions (w, x, y, z) at offsets ia, ib of arrays a, b, written at io of out: rotate by b, then a. */
export function quatMultiplyInto(out, io, a, ia, b, ib) {
  const aw = a[ia], ax = a[ia + 1], ay = a[ia + 2], az = a[ia + 3];
  const bw = b[ib], bx = b[ib + 1], by = b[ib + 2], bz = b[ib + 3];
  out[io] = aw * bw - ax * bx - ay * by - az * bz;
  out[io + 1] = aw * bx + ax * bw + ay * bz - az * by;
  out[io + 2] = aw * by - ax * bz + ay * bw + az * bx;
  out[io + 3] = aw * bz + ax * by - ay * bx + az * bw;
}

/** Rotate the vector v[iv..iv+2] by the unit quaternion q[iq..iq+3] (w, x, y, z); the result at out[io..]. */
export function quatRotateInto(out, io, q, iq, v, iv) {
  const w = q[iq], ux = q[iq + 1], uy = q[iq + 2], uz = q[iq + 3];
  const vx = v[iv], vy = v[iv + 1], vz = v[iv + 2];
  // t = 2 u x v; v' = v + w t + u x t
  const tx = 2 * (uy * vz - uz * vy);
  const ty = 2 * (uz * vx - ux * vz);
  const tz = 2 * (ux * vy - uy * vx);
  out[io] = vx + w * tx + (uy * tz - uz * ty);
  out[io + 1] = vy + w * ty + (uz * tx - ux * tz);
  out[io + 2] = vz + w * tz + (ux * ty - uy * tx);
}

/**
 * A skeleton as FK needs it, from a hello's (or an event's) avatar info: parents (-1 for
 * joint 0, the root; parents[j] < j otherwise), offsets_m (each joint's rest offset from its
 * parent in the parent's frame, metres) and the joint names.
 */
export class Rig {
  constructor(info) {
    const n = info.joints.length;
    if (n === 0 || info.parents[0] !== -1) throw new RangeError('joint 0 must be the root (parent -1)');
    for (let j = 1; j < n; j++) {
      if (!(info.parents[j] >= 0 && info.parents[j] < j)) throw new RangeError('every joint but the root needs a parent with a smaller index');
    }
    this.names = info.joints.slice();
    this.parents = Int32Array.from(info.parents);
    this.offsets = new Float64Array(3 * n);
    info.offsets_m.forEach((o, j) => this.offsets.set(o, 3 * j));
    this.byName = new Map(this.names.map((name, j) => [name, j]));
  }

  get nJoints() {
    return this.parents.length;
  }

  /** The wire index of a joint name (e.g. "l_radiocarpal"); throws for an unknown name. */
  index(name) {
    const j = this.byName.get(name);
    if (j === undefined) throw new RangeError(`no joint ${name} in this skeleton`);
    return j;
  }

  /**
   * World rotations (Float64Array J * 4, (w, x, y, z)) and positions (Float64Array J * 3, metres)
   * from local rotations (J * 4, (w, x, y, z)) and the root's world position [x, y, z].
   */
  forward(localQuat, rootPos) {
    const n = this.nJoints;
    if (localQuat.length !== 4 * n) throw new RangeError(`local rotations must be ${n} * 4 numbers, not ${localQuat.length}`);
    const wq = new Float64Array(4 * n);
    const wp = new Float64Array(3 * n);
    for (let i = 0; i < 4; i++) wq[i] = localQuat[i];
    for (let i = 0; i < 3; i++) wp[i] = rootPos[i];
    const tmp = new Float64Array(3);
    for (let j = 1; j < n; j++) {
      const p = this.parents[j];
      quatMultiplyInto(wq, 4 * j, wq, 4 * p, localQuat, 4 * j);
      quatRotateInto(tmp, 0, wq, 4 * p, this.offsets, 3 * j);
      for (let i = 0; i < 3; i++) wp[3 * j + i] = wp[3 * p + i] + tmp[i];
    }
    return { worldQuat: wq, worldPos: wp };
  }
}
