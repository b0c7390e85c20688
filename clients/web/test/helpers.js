// Shared by the node tests: the golden vectors, the JSON twin of a decoded message (the
// shape avatar_server/wire/twin.py gives), and a deep comparison with the vectors' float
// tolerance (protocol/SPEC.md section 12: floats within 1e-9, everything else exact).

import assert from 'node:assert/strict';
import { readFileSync, readdirSync } from 'node:fs';
import { dirname, join } from 'node:path';
import { fileURLToPath } from 'node:url';

import { ClientDecoder } from '../src/protocol.js';

export const VECTORS = join(dirname(fileURLToPath(import.meta.url)), '..', '..', '..', 'protocol', 'vectors');
export const FLOAT_TOLERANCE = 1e-9;

export function vectorNames() {
  return readdirSync(VECTORS).filter((f) => f.endsWith('.bin')).map((f) => f.slice(0, -4)).sort();
}

export function vector(name) {
  return {
    data: new Uint8Array(readFileSync(join(VECTORS, `${name}.bin`))),
    meta: JSON.parse(readFileSync(join(VECTORS, `${name}.json`), 'utf8')),
  };
}

/** A decoder that has decoded the named vectors, in order (a vector's "after" list). */
export function sessionDecoder(names) {
  const dec = new ClientDecoder();
  for (const n of names) dec.decode(vector(n).data);
  return dec;
}

export function hex(bytes) {
  return Array.from(bytes, (b) => b.toString(16).padStart(2, '0')).join('');
}

function infoTwin(a) {
  const out = { id: a.id, name: a.name, joints: a.joints, parents: a.parents, offsets_m: a.offsets_m };
  if (a.replay !== undefined) out.replay = a.replay;
  return out;
}

function sectionTwin(s, info) {
  const out = {
    avatar: s.avatar, frame: s.frame, back: s.back, t_sensor_s: s.t_sensor_s, solve_us: s.solve_us,
    t_solve_s: s.t_solve_s, posture: s.posture, posture_name: s.posture_name, kneel_style: s.kneel_style,
    kneel_style_name: s.kneel_style_name, sensor_valid: s.sensor_valid, sensor_age_ms: s.sensor_age_ms,
    root: s.root, root_pos_m: s.root_pos_m, joints_hex: hex(s.joints_blob),
  };
  const n = s.lattice.length / 4;
  if (s.back === 0) {
    out.points = Array.from({ length: n }, (_, j) => Array.from(s.lattice.subarray(4 * j, 4 * j + 4)));
  } else {
    out.changes = s.changes.map((c) => ({ joint: c.joint, name: info ? info.joints[c.joint] : null, ...('dv' in c ? { dv: c.dv } : { point: c.point }) }));
  }
  out.local_quat_wxyz = Array.from({ length: n }, (_, j) => Array.from(s.local_quat.subarray(4 * j, 4 * j + 4)));
  return out;
}

/** The JSON twin of a decoded server message; dec names the joints of delta changes. */
export function toTwin(msg, dec) {
  switch (msg.type) {
    case 'hello':
      return { ...msg, avatars: msg.avatars.map(infoTwin) };
    case 'frame':
      return { type: 'frame', seq: msg.seq, t_send_s: msg.t_send_s, resync: msg.resync,
               avatars: msg.avatars.map((s) => sectionTwin(s, dec.avatars.get(s.avatar))) };
    case 'event':
      return msg.info === undefined ? msg : { ...msg, info: infoTwin(msg.info) };
    default:
      return msg;
  }
}

/** assert that got equals want, numbers that are not both integers within FLOAT_TOLERANCE. */
export function assertTwinEqual(got, want, path = '$') {
  if (typeof want === 'number' && typeof got === 'number') {
    if (Number.isInteger(want) && Number.isInteger(got)) assert.equal(got, want, path);
    else assert.ok(Math.abs(got - want) <= FLOAT_TOLERANCE, `${path}: ${got} != ${want}`);
    return;
  }
  if (Array.isArray(want)) {
    assert.ok(Array.isArray(got), `${path}: expected an array, got ${JSON.stringify(got)}`);
    assert.equal(got.length, want.length, `${path}: length`);
    want.forEach((w, i) => assertTwinEqual(got[i], w, `${path}[${i}]`));
    return;
  }
  if (want !== null && typeof want === 'object') {
    assert.ok(got !== null && typeof got === 'object' && !Array.isArray(got), `${path}: expected an object`);
    assert.deepEqual(Object.keys(got).sort(), Object.keys(want).sort(), `${path}: keys`);
    for (const k of Object.keys(want)) assertTwinEqual(got[k], want[k], `${path}.${k}`);
    return;
  }
  assert.equal(got, want, path);
}
