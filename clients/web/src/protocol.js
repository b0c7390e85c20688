// avatar-server wire protocol, version 1 (protocol/SPEC.md), in JavaScript. Pure: bytes
// in, values out; no clock, no sockets, no DOM. The Python codec (avatar_server/wire/)
// is the reference; both pass protocol/vectors/ (clients/web/test/vectors.test.js).
//
// Decoded messages are plain objects whose fields carry the spec's names (t_sensor_s,
// root_pos_m, ...), so they read like the JSON twins of protocol/vectors/:
//   hello  {type: "hello", protocol, server, t_s, quantization: {rot_bits, root_step_m},
//           max_client_message, avatars: [info]}
//   info   {id, name, joints, parents, offsets_m, replay?}   (replay: see REPLAY_KEYS)
//   frame  {type: "frame", seq, t_send_s, avatars: [section state], resync: [avatar ids]}
//   event  {type: "event", event, event_name, avatar, t_s, info?, sensor?, replay?}
//   error  {type: "error", code, code_name, message, request?, fatal}
// A section state holds the wire fields, the decoded values (root_pos_m [3] metres,
// local_quat: Float64Array of J * 4, (w, x, y, z) per joint) and the integer
// reconstruction (lattice: Int32Array of J * 4, (k, v0, v1, v2) per joint; root_lattice).
//
// Quaternions are (w, x, y, z), scalar first, everywhere in this module.

import { F64, MsgpackError, pack, unpack } from './msgpack.js';

export const PROTOCOL_VERSION = 1;

export const MsgType = Object.freeze({
  HELLO: 0, FRAME: 1, EVENT: 2, ERROR: 3,
  SUBSCRIBE: 16, SET_RATE: 17, CONTEXT: 18, CALIBRATE: 19, REPLAY: 20,
});

export const ErrorCode = Object.freeze({
  MALFORMED: 1, UNKNOWN_TYPE: 2, BAD_FIELD: 3, TOO_LARGE: 4, UNAUTHORIZED: 5,
  UNSUPPORTED_VERSION: 6, UNKNOWN_AVATAR: 7, NOT_AVAILABLE: 8, INTERNAL: 9,
});
const ERROR_NAMES = Object.fromEntries(Object.entries(ErrorCode).map(([k, v]) => [v, k.toLowerCase()]));

/** The name of an error code ("bad_field"), or "unknown" for a code this decoder does not know (SPEC 8). */
export function errorName(code) {
  return ERROR_NAMES[code] ?? 'unknown';
}

export const EventKind = Object.freeze({
  AVATAR_JOINED: 0, AVATAR_LEFT: 1, SKELETON_CHANGED: 2, CALIBRATION_CHANGED: 3,
  SOURCE_LOST: 4, SOURCE_BACK: 5, REPLAY_STATE: 6,
});
const EVENT_NAMES = Object.fromEntries(Object.entries(EventKind).map(([k, v]) => [v, k.toLowerCase()]));
const EVENTS_WITH_INFO = new Set([EventKind.AVATAR_JOINED, EventKind.SKELETON_CHANGED]);
const EVENTS_WITH_SENSOR = new Set([EventKind.SOURCE_LOST, EventKind.SOURCE_BACK]);

export const POSTURE_NAMES = Object.freeze(['standing', 'knee_bending', 'knee_on_ground']);
export const KNEEL_STYLE_NAMES = Object.freeze(['medical', 'firing']);
export const SENSOR_NAMES = Object.freeze(['head', 'pelvis', 'left_hand', 'right_hand']);
/** The four keys of a replay state map (hello avatar info "replay", event replay_state). */
export const REPLAY_KEYS = Object.freeze(['position_s', 'duration_s', 'rate', 'paused']);
export const REPLAY_ACTIONS = Object.freeze(['play', 'pause', 'seek', 'rate']);
export const MAX_REPLAY_RATE = 16;
const REPLAY_FIELD = { seek: 'position_s', rate: 'rate' }; // the one field an action needs; play and pause take none

export const MAX_CLIENT_MESSAGE = 65536;
export const MAX_TOKEN_BYTES = 256;
export const MAX_SUBSCRIBE_AVATARS = 4096;
export const MAX_RATE_HZ = 1000;
const ABSOLUTE_CODE = 15; // delta blob: an absolute lattice point follows
const N_SENSORS = 4;
const U32_MAX = 0xffffffff;
const INV_SQRT2 = 1.0 / Math.sqrt(2.0);

/** A protocol violation; code is an ErrorCode (what the server would answer, or why a message was refused). */
export class ProtocolError extends Error {
  constructor(code, message) {
    super(message);
    this.name = 'ProtocolError';
    this.code = code;
  }

  get codeName() {
    return errorName(this.code);
  }
}

// --- field checks (each failure is a ProtocolError with the given code) ---------------------------

function fail(code, message) {
  throw new ProtocolError(code, message);
}

function isMap(v) {
  return v !== null && typeof v === 'object' && !Array.isArray(v) && !(v instanceof Uint8Array);
}

function checkInt(v, name, lo, hi, code) {
  if (typeof v === 'bigint') fail(code, `${name}: ${v} is beyond what this decoder holds exactly (2^53)`);
  if (!Number.isInteger(v) || v < lo || v > hi) fail(code, `${name} must be an integer in [${lo}, ${hi}], not ${v}`);
  return v;
}

function checkNum(v, name, code) {
  if (typeof v !== 'number' || !Number.isFinite(v)) fail(code, `${name} must be a finite number, not ${v}`);
  return v;
}

function utf8Length(s) {
  return new TextEncoder().encode(s).length;
}

function checkStr(v, name, maxBytes, code) {
  if (typeof v !== 'string' || utf8Length(v) > maxBytes) fail(code, `${name} must be a string of at most ${maxBytes} bytes`);
  return v;
}

function checkBool(v, name, code) {
  if (typeof v !== 'boolean') fail(code, `${name} must be true or false, not ${v}`);
  return v;
}

function checkList(v, name, maxLen, code) {
  if (!Array.isArray(v) || v.length > maxLen) fail(code, `${name} must be an array of at most ${maxLen} items`);
  return v;
}

function checkMap(v, name, required, optional, strict, code) {
  if (!isMap(v)) fail(code, `${name} must be a map`);
  const missing = required.filter((k) => !Object.hasOwn(v, k));
  if (missing.length) fail(code, `${name} is missing ${JSON.stringify(missing.sort())}`);
  if (strict) {
    const unknown = Object.keys(v).filter((k) => !required.includes(k) && !optional.includes(k));
    if (unknown.length) fail(code, `${name} has unknown field(s) ${JSON.stringify(unknown.sort())}`);
  }
  return v;
}

function unpackOrFail(data, what) {
  if (typeof data === 'string') fail(ErrorCode.MALFORMED, `${what}: a text message; the protocol is binary`);
  try {
    return unpack(data);
  } catch (e) {
    if (e instanceof MsgpackError) fail(ErrorCode.MALFORMED, `${what}: not a single msgpack object (${e.message})`);
    throw e;
  }
}

function split(obj, what) {
  if (!Array.isArray(obj) || obj.length === 0 || !Number.isInteger(obj[0])) {
    fail(ErrorCode.MALFORMED, `${what}: a message is an array [type, ...]`);
  }
  return obj[0];
}

// --- quantization (SPEC 4) ------------------------------------------------------------------------

/** The hello's quantization: rot_bits b (8..15) and root_step_m r (1e-6..0.01 m). */
export class Quantization {
  constructor(rotBits = 14, rootStepM = 1e-4) {
    if (!Number.isInteger(rotBits) || rotBits < 8 || rotBits > 15) throw new RangeError(`rot_bits must be in 8..15, not ${rotBits}`);
    if (!(rootStepM >= 1e-6 && rootStepM <= 0.01)) throw new RangeError(`root_step_m must be in [1e-6, 0.01] m, not ${rootStepM}`);
    this.rot_bits = rotBits;
    this.root_step_m = rootStepM;
    this.v_max = (1 << (rotBits - 1)) - 1; // V
    this.step = INV_SQRT2 / this.v_max; // s
  }

  toJSON() {
    return { rot_bits: this.rot_bits, root_step_m: this.root_step_m };
  }
}

/**
 * Lattice points -> unit quaternions (SPEC 4.1). lattice: J * 4 ints (k, v0, v1, v2);
 * returns a Float64Array of J * 4, (w, x, y, z) per joint.
 */
export function quatsFromLattice(lattice, q) {
  const n = lattice.length / 4;
  const out = new Float64Array(lattice.length);
  const s = q.step;
  const c = [0, 0, 0, 0];
  for (let j = 0; j < n; j++) {
    const k = lattice[4 * j];
    const c0 = lattice[4 * j + 1] * s;
    const c1 = lattice[4 * j + 2] * s;
    const c2 = lattice[4 * j + 3] * s;
    const big = Math.sqrt(Math.max(0, 1 - (c0 * c0 + c1 * c1 + c2 * c2)));
    let m = 0;
    const small = [c0, c1, c2];
    for (let i = 0; i < 4; i++) c[i] = i === k ? big : small[m++];
    const norm = Math.sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2] + c[3] * c[3]);
    for (let i = 0; i < 4; i++) out[4 * j + i] = c[i] / norm;
  }
  return out;
}

/** Reads unsigned and two's-complement fields most significant bit first (SPEC 1). */
export class BitReader {
  constructor(bytes, what) {
    this.bytes = bytes;
    this.bit = 0;
    this.what = what;
  }

  get bitsLeft() {
    return 8 * this.bytes.length - this.bit;
  }

  read(width) {
    if (width > this.bitsLeft) fail(ErrorCode.MALFORMED, `${this.what}: the bit stream ends early`);
    let v = 0;
    while (width > 0) {
      const byte = this.bytes[this.bit >> 3];
      const used = this.bit & 7;
      const take = Math.min(8 - used, width);
      const bits = (byte >> (8 - used - take)) & ((1 << take) - 1);
      v = v * (1 << take) + bits; // not <<: widths of up to 32 bits stay positive
      this.bit += take;
      width -= take;
    }
    return v;
  }

  readSigned(width) {
    const v = this.read(width);
    return v >= 2 ** (width - 1) ? v - 2 ** width : v;
  }
}

function keyBlobBytes(nJoints, q) {
  return Math.ceil((nJoints * (2 + 3 * q.rot_bits)) / 8);
}

function checkLattice(lattice, q, where) {
  for (let j = 0; j < lattice.length; j += 4) {
    const k = lattice[j];
    if (k < 0 || k > 3 || Math.abs(lattice[j + 1]) > q.v_max || Math.abs(lattice[j + 2]) > q.v_max
        || Math.abs(lattice[j + 3]) > q.v_max) {
      fail(ErrorCode.MALFORMED, `${where}: a joint rotation is off the lattice (index or component out of range)`);
    }
  }
}

function readKeyPoints(blob, n, q, where) {
  if (blob.length !== keyBlobBytes(n, q)) {
    fail(ErrorCode.MALFORMED, `${where}: a keyframe blob for ${n} joints is ${keyBlobBytes(n, q)} bytes, not ${blob.length}`);
  }
  const br = new BitReader(blob, where);
  const b = q.rot_bits;
  const vm = q.v_max;
  const lattice = new Int32Array(4 * n);
  for (let j = 0; j < n; j++) {
    lattice[4 * j] = br.read(2);
    for (let i = 1; i < 4; i++) lattice[4 * j + i] = br.read(b) - vm;
  }
  return lattice;
}

function applyDelta(blob, base, q, where) {
  const n = base.length / 4;
  const br = new BitReader(blob, where);
  const changed = [];
  for (let j = 0; j < n; j++) if (br.read(1)) changed.push(j);
  const b = q.rot_bits;
  const vm = q.v_max;
  const lattice = Int32Array.from(base);
  const changes = [];
  for (const j of changed) {
    const code = br.read(4);
    if (code === ABSOLUTE_CODE) {
      const point = [br.read(2), br.read(b) - vm, br.read(b) - vm, br.read(b) - vm];
      lattice.set(point, 4 * j);
      changes.push({ joint: j, point });
    } else {
      const w = code + 1;
      const dv = [br.readSigned(w), br.readSigned(w), br.readSigned(w)];
      for (let i = 0; i < 3; i++) lattice[4 * j + 1 + i] = base[4 * j + 1 + i] + dv[i];
      changes.push({ joint: j, dv });
    }
  }
  if (br.bitsLeft >= 8) fail(ErrorCode.MALFORMED, `${where}: ${br.bitsLeft >> 3} stray bytes after the delta`);
  return { lattice, changed, changes };
}

// --- server messages --------------------------------------------------------------------------------

function parseReplayState(v, where) {
  const bad = ErrorCode.MALFORMED;
  const m = checkMap(v, where, REPLAY_KEYS, [], false, bad);
  return {
    position_s: checkNum(m.position_s, `${where}.position_s`, bad),
    duration_s: checkNum(m.duration_s, `${where}.duration_s`, bad),
    rate: checkNum(m.rate, `${where}.rate`, bad),
    paused: checkBool(m.paused, `${where}.paused`, bad),
  };
}

function parseInfo(v, where) {
  const bad = ErrorCode.MALFORMED;
  const m = checkMap(v, where, ['id', 'name', 'joints', 'parents', 'offsets_m'], [], false, bad);
  const id = checkInt(m.id, `${where}.id`, 0, U32_MAX, bad);
  const name = checkStr(m.name, `${where}.name`, 1024, bad);
  const joints = checkList(m.joints, `${where}.joints`, 1024, bad).map((s) => checkStr(s, `${where}.joints[]`, 256, bad));
  const n = joints.length;
  if (n === 0) fail(bad, `${where}: an avatar needs at least one joint`);
  const parents = checkList(m.parents, `${where}.parents`, n, bad);
  const offsets = checkList(m.offsets_m, `${where}.offsets_m`, n, bad);
  if (parents.length !== n || offsets.length !== n) fail(bad, `${where}: joints, parents and offsets_m must have the same length`);
  const par = parents.map((p, j) => checkInt(p, `${where}.parents[${j}]`, -1, j - 1, bad));
  if (par[0] !== -1) fail(bad, `${where}: joint 0 must be the root (parent -1)`);
  const offs = offsets.map((o) => {
    checkList(o, `${where}.offsets_m[]`, 3, bad);
    if (o.length !== 3) fail(bad, `${where}: each offset is [x, y, z]`);
    return o.map((x) => checkNum(x, `${where}.offsets_m[]`, bad));
  });
  const info = { id, name, joints, parents: par, offsets_m: offs };
  if (m.replay !== undefined && m.replay !== null) info.replay = parseReplayState(m.replay, `${where}.replay`);
  return info;
}

/**
 * Decodes the server's messages on one connection and keeps what they imply (SPEC 5-8):
 * hello (null until it arrives), avatars (Map id -> info, from the hello and the joined /
 * left / skeleton_changed events) and each avatar's integer reconstruction. A malformed
 * message throws ProtocolError and changes no state. A delta whose base this decoder
 * does not hold is dropped and its avatar listed in the frame's resync (subscribe again).
 */
export class ClientDecoder {
  constructor() {
    this.hello = null;
    this.quantization = null;
    this.avatars = new Map();
    this.tracks = new Map(); // avatar id -> {frame, lattice, root}
  }

  decode(data) {
    const obj = unpackOrFail(data, 'server message');
    const typ = split(obj, 'server message');
    if (typ === MsgType.FRAME) return this.frame(obj);
    if (typ !== MsgType.HELLO && typ !== MsgType.EVENT && typ !== MsgType.ERROR) {
      fail(ErrorCode.UNKNOWN_TYPE, `unknown server message type ${typ}`);
    }
    if (obj.length !== 2) fail(ErrorCode.MALFORMED, 'expected [type, {fields}]');
    if (typ === MsgType.HELLO) return this.helloMessage(obj[1]);
    if (typ === MsgType.EVENT) return this.event(obj[1]);
    return this.error(obj[1]);
  }

  helloMessage(body) {
    const bad = ErrorCode.MALFORMED;
    const m = checkMap(body, 'hello', ['protocol', 'server', 't_s', 'quantization', 'max_client_message', 'avatars'], [], false, bad);
    const version = checkInt(m.protocol, 'hello.protocol', 0, 2 ** 31, bad);
    if (version !== PROTOCOL_VERSION) {
      fail(ErrorCode.UNSUPPORTED_VERSION, `the server speaks protocol ${version}; this decoder speaks ${PROTOCOL_VERSION}`);
    }
    const qm = checkMap(m.quantization, 'hello.quantization', ['rot_bits', 'root_step_m'], [], false, bad);
    let q;
    try {
      q = new Quantization(checkInt(qm.rot_bits, 'rot_bits', 8, 15, bad), checkNum(qm.root_step_m, 'root_step_m', bad));
    } catch (e) {
      if (e instanceof RangeError) fail(bad, `hello.quantization: ${e.message}`);
      throw e;
    }
    const avatars = checkList(m.avatars, 'hello.avatars', 4096, bad).map((a, i) => parseInfo(a, `hello.avatars[${i}]`));
    const hello = {
      type: 'hello', protocol: version, server: checkStr(m.server, 'hello.server', 1024, bad),
      t_s: checkNum(m.t_s, 'hello.t_s', bad), quantization: q.toJSON(),
      max_client_message: checkInt(m.max_client_message, 'hello.max_client_message', 0, 2 ** 31, bad), avatars,
    };
    this.hello = hello;
    this.quantization = q;
    this.avatars = new Map(avatars.map((a) => [a.id, a]));
    this.tracks.clear();
    return hello;
  }

  event(body) {
    const bad = ErrorCode.MALFORMED;
    const m = checkMap(body, 'event', ['event', 'avatar', 't_s'], [], false, bad);
    const kind = checkInt(m.event, 'event.event', 0, 2 ** 31, bad);
    const avatar = checkInt(m.avatar, 'event.avatar', 0, U32_MAX, bad);
    // a kind this decoder does not know is kept as a number ("unknown"), like an unknown error code
    const ev = { type: 'event', event: kind, event_name: EVENT_NAMES[kind] ?? 'unknown', avatar, t_s: checkNum(m.t_s, 'event.t_s', bad) };
    if (EVENTS_WITH_INFO.has(kind)) {
      if (m.info === undefined) fail(bad, `event ${ev.event_name} needs info`);
      ev.info = parseInfo(m.info, 'event.info');
      if (ev.info.id !== avatar) fail(bad, 'event.info.id differs from event.avatar');
    }
    if (EVENTS_WITH_SENSOR.has(kind)) {
      if (m.sensor === undefined) fail(bad, `event ${ev.event_name} needs sensor`);
      ev.sensor = checkInt(m.sensor, 'event.sensor', 0, N_SENSORS - 1, bad);
    }
    if (kind === EventKind.REPLAY_STATE) {
      if (m.replay === undefined) fail(bad, 'event replay_state needs replay');
      ev.replay = parseReplayState(m.replay, 'event.replay');
    }
    if (ev.info !== undefined) {
      const old = this.avatars.get(avatar);
      if (old?.replay !== undefined && ev.info.replay === undefined) ev.info.replay = old.replay;
      this.avatars.set(avatar, ev.info);
      this.tracks.delete(avatar);
    } else if (kind === EventKind.AVATAR_LEFT) {
      this.avatars.delete(avatar);
      this.tracks.delete(avatar);
    } else if (kind === EventKind.REPLAY_STATE && this.avatars.has(avatar)) {
      this.avatars.get(avatar).replay = ev.replay;
    }
    return ev;
  }

  error(body) {
    const bad = ErrorCode.MALFORMED;
    const m = checkMap(body, 'error', ['code', 'message', 'fatal'], [], false, bad);
    const code = checkInt(m.code, 'error.code', 0, 2 ** 31, bad);
    const err = { type: 'error', code, code_name: errorName(code), message: checkStr(m.message, 'error.message', 65536, bad) };
    if (m.request !== undefined && m.request !== null) err.request = checkInt(m.request, 'error.request', 0, 255, bad);
    err.fatal = checkBool(m.fatal, 'fatal', bad);
    return err;
  }

  frame(obj) {
    const bad = ErrorCode.MALFORMED;
    if (this.hello === null) fail(bad, 'a frame message before the hello');
    if (obj.length !== 4) fail(bad, 'a frame message is [1, seq, t_send_s, [sections]]');
    const seq = checkInt(obj[1], 'frame.seq', 0, Number.MAX_SAFE_INTEGER, bad);
    const tSend = checkNum(obj[2], 'frame.t_send_s', bad);
    const sections = checkList(obj[3], 'frame.sections', 1 << 16, bad);
    // decode everything first, commit after: a malformed message changes nothing
    const pending = new Map();
    const avatars = [];
    const resync = [];
    sections.forEach((sec, i) => {
      const got = this.section(sec, `frame.sections[${i}]`, pending);
      if (typeof got === 'number') {
        resync.push(got);
        return;
      }
      pending.set(got.state.avatar, got.track);
      avatars.push(got.state);
    });
    for (const aid of resync) this.tracks.delete(aid);
    for (const [aid, track] of pending) this.tracks.set(aid, track);
    return { type: 'frame', seq, t_send_s: tSend, avatars, resync };
  }

  section(sec, where, pending) {
    const bad = ErrorCode.MALFORMED;
    if (!Array.isArray(sec) || sec.length !== 9) fail(bad, `${where}: a section is an array of 9`);
    const aid = checkInt(sec[0], `${where}.avatar`, 0, U32_MAX, bad);
    const info = this.avatars.get(aid);
    if (info === undefined) fail(ErrorCode.UNKNOWN_AVATAR, `${where}: avatar ${aid} was never announced`);
    if (pending.has(aid)) fail(bad, `${where}: avatar ${aid} twice in one message`);
    const frame = checkInt(sec[1], `${where}.frame`, 0, Number.MAX_SAFE_INTEGER, bad);
    const back = checkInt(sec[2], `${where}.back`, 0, frame, bad);
    const tSensor = checkNum(sec[3], `${where}.t_sensor_s`, bad);
    const solveUs = checkInt(sec[4], `${where}.solve_us`, -Number.MAX_SAFE_INTEGER, Number.MAX_SAFE_INTEGER, bad);
    const flags = checkInt(sec[5], `${where}.flags`, 0, 127, bad);
    if ((flags & 3) === 3) fail(bad, `${where}: posture 3 is not defined`);
    const ages = sec[6];
    if (!(ages instanceof Uint8Array) || ages.length !== N_SENSORS) fail(bad, `${where}.ages must be bin of ${N_SENSORS} bytes`);
    const rootW = checkList(sec[7], `${where}.root`, 3, bad);
    if (rootW.length !== 3) fail(bad, `${where}.root must be 3 integers`);
    rootW.forEach((v) => checkInt(v, `${where}.root[]`, -Number.MAX_SAFE_INTEGER, Number.MAX_SAFE_INTEGER, bad));
    const blob = sec[8];
    if (!(blob instanceof Uint8Array)) fail(bad, `${where}.joints must be bin`);
    const q = this.quantization;
    const n = info.joints.length;
    let lattice;
    let root;
    let changes = null;
    if (back === 0) {
      lattice = readKeyPoints(blob, n, q, where);
      root = rootW.slice();
    } else {
      const base = this.tracks.get(aid);
      if (base === undefined || base.frame !== frame - back) return aid;
      ({ lattice, changes } = applyDelta(blob, base.lattice, q, where));
      root = [base.root[0] + rootW[0], base.root[1] + rootW[1], base.root[2] + rootW[2]];
    }
    checkLattice(lattice, q, where);
    const posture = flags & 3;
    const kneelStyle = (flags >> 2) & 1;
    const state = {
      avatar: aid, frame, back, t_sensor_s: tSensor, solve_us: solveUs, t_solve_s: tSensor + solveUs * 1e-6,
      posture, posture_name: POSTURE_NAMES[posture], kneel_style: kneelStyle, kneel_style_name: KNEEL_STYLE_NAMES[kneelStyle],
      sensor_valid: [0, 1, 2, 3].map((i) => Boolean((flags >> (3 + i)) & 1)), sensor_age_ms: Array.from(ages),
      root: rootW, root_lattice: root, root_pos_m: root.map((v) => v * q.root_step_m), joints_blob: blob,
      lattice, changes, local_quat: quatsFromLattice(lattice, q),
    };
    return { state, track: { frame, lattice, root } };
  }
}

// --- client messages (SPEC 9) ---------------------------------------------------------------------
// A client message is an object {type: "subscribe" | "set_rate" | "context" | "calibrate" | "replay", ...}
// with the wire's field names (the JSON twin's shape); optional fields left undefined are not sent.

function optionalFloat(v) {
  return v === null || v === undefined ? undefined : new F64(v);
}

/** The bytes of one client message (see the shapes above); floats go out as float64 like the Python encoder's. */
export function encodeClientMessage(msg) {
  switch (msg.type) {
    case 'subscribe':
      return pack([MsgType.SUBSCRIBE, { protocol: msg.protocol ?? PROTOCOL_VERSION, avatars: msg.avatars ?? undefined, rate_hz: optionalFloat(msg.rate_hz) }]);
    case 'set_rate':
      return pack([MsgType.SET_RATE, { rate_hz: msg.rate_hz === undefined || msg.rate_hz === null ? null : new F64(msg.rate_hz) }]);
    case 'context':
      return pack([MsgType.CONTEXT, { token: msg.token, avatar: msg.avatar, casualty_nearby: msg.casualty_nearby, weapon_drawn: msg.weapon_drawn }]);
    case 'calibrate':
      return pack([MsgType.CALIBRATE, { token: msg.token, avatar: msg.avatar }]);
    case 'replay':
      return pack([MsgType.REPLAY, {
        token: msg.token, avatar: msg.avatar, action: msg.action,
        position_s: optionalFloat(msg.position_s), rate: optionalFloat(msg.rate),
      }]);
    default:
      throw new TypeError(`not a client message type: ${msg.type}`);
  }
}

export const subscribe = (avatars = undefined, rateHz = undefined) => encodeClientMessage({ type: 'subscribe', avatars, rate_hz: rateHz });
export const setRate = (rateHz) => encodeClientMessage({ type: 'set_rate', rate_hz: rateHz });
export const context = (token, avatar, { casualtyNearby, weaponDrawn } = {}) => encodeClientMessage({
  type: 'context', token, avatar, casualty_nearby: casualtyNearby, weapon_drawn: weaponDrawn,
});
export const calibrate = (token, avatar) => encodeClientMessage({ type: 'calibrate', token, avatar });
/** A replay control message: action "play" | "pause" | "seek" (positionS, s) | "rate" (rate, 0 < rate <= 16). */
export const replay = (token, avatar, action, { positionS, rate } = {}) => encodeClientMessage({
  type: 'replay', token, avatar, action, position_s: positionS, rate,
});

const CLIENT_FIELDS = {
  [MsgType.SUBSCRIBE]: ['subscribe', ['protocol'], ['avatars', 'rate_hz']],
  [MsgType.SET_RATE]: ['set_rate', ['rate_hz'], []],
  [MsgType.CONTEXT]: ['context', ['avatar'], ['token', 'casualty_nearby', 'weapon_drawn']],
  [MsgType.CALIBRATE]: ['calibrate', ['avatar'], ['token']],
  [MsgType.REPLAY]: ['replay', ['avatar', 'action'], ['token', 'position_s', 'rate']],
};

function parseRate(v) {
  if (v === null || v === undefined) return v;
  const r = checkNum(v, 'rate_hz', ErrorCode.BAD_FIELD);
  if (!(r > 0 && r <= MAX_RATE_HZ)) fail(ErrorCode.BAD_FIELD, `rate_hz must be in (0, ${MAX_RATE_HZ}], not ${r}`);
  return r;
}

/**
 * Check and decode one client message as a server does (SPEC 9); any fault throws
 * ProtocolError with the code the server answers. Only the token's presence and type
 * are checked (the server compares it with its config).
 */
export function parseClientMessage(data, maxSize = MAX_CLIENT_MESSAGE) {
  const badField = ErrorCode.BAD_FIELD;
  if (typeof data === 'string') fail(ErrorCode.MALFORMED, 'client messages are binary websocket frames, not text');
  const bytes = data instanceof Uint8Array ? data : new Uint8Array(data);
  if (bytes.length > maxSize) fail(ErrorCode.TOO_LARGE, `client message of ${bytes.length} bytes is over ${maxSize}`);
  const obj = unpackOrFail(bytes, 'client message');
  const typ = split(obj, 'client message');
  const spec = CLIENT_FIELDS[typ];
  if (spec === undefined) fail(ErrorCode.UNKNOWN_TYPE, `unknown client message type ${typ}`);
  const [name, required, optional] = spec;
  if (obj.length !== 2) fail(ErrorCode.MALFORMED, `${name}: expected [type, {fields}]`);
  const body = checkMap(obj[1], name, required, optional, true, badField);
  if (typ === MsgType.SUBSCRIBE) {
    const version = checkInt(body.protocol, 'protocol', 0, 2 ** 31, badField);
    if (version !== PROTOCOL_VERSION) fail(ErrorCode.UNSUPPORTED_VERSION, `this server speaks protocol ${PROTOCOL_VERSION}, not ${version}`);
    const msg = { type: name, protocol: version };
    if (body.avatars !== undefined && body.avatars !== null) {
      msg.avatars = checkList(body.avatars, 'avatars', MAX_SUBSCRIBE_AVATARS, badField)
        .map((a) => checkInt(a, 'avatars[]', 0, U32_MAX, badField));
    }
    const rate = parseRate(body.rate_hz);
    if (rate !== undefined && rate !== null) msg.rate_hz = rate;
    return msg;
  }
  if (typ === MsgType.SET_RATE) return { type: name, rate_hz: parseRate(body.rate_hz) };
  const avatar = checkInt(body.avatar, 'avatar', 0, U32_MAX, badField);
  if (body.token === undefined || body.token === null) fail(ErrorCode.UNAUTHORIZED, "control messages need the token from the server's config");
  const token = checkStr(body.token, 'token', MAX_TOKEN_BYTES, badField);
  const msg = { type: name, token, avatar };
  if (typ === MsgType.CONTEXT) {
    for (const k of ['casualty_nearby', 'weapon_drawn']) {
      if (body[k] !== undefined && body[k] !== null) msg[k] = checkBool(body[k], k, badField);
    }
  } else if (typ === MsgType.REPLAY) {
    msg.action = checkStr(body.action, 'action', 16, badField);
    if (!REPLAY_ACTIONS.includes(msg.action)) fail(badField, `replay action must be one of ${REPLAY_ACTIONS.join(', ')}, not ${msg.action}`);
    const need = REPLAY_FIELD[msg.action];
    for (const name of ['position_s', 'rate']) {
      if (name === need && (body[name] === undefined || body[name] === null)) fail(badField, `replay ${msg.action} needs ${name}`);
      if (name !== need && Object.hasOwn(body, name)) fail(badField, `replay ${msg.action} takes no ${name}`);
    }
    if (need !== undefined) msg[need] = checkNum(body[need], need, badField);
    if (need === 'rate' && !(msg.rate > 0 && msg.rate <= MAX_REPLAY_RATE)) fail(badField, `rate must be in (0, ${MAX_REPLAY_RATE}], not ${msg.rate}`);
  }
  return msg;
}
