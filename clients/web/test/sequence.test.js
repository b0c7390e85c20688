// A stream decoded the way the viewer decodes it: a keyframe, then deltas, of a real solved
// recording, encoded by the Python codec. The fixture (written by tests/test_web_decoder.py)
// holds each frame message (delta chain), the keyframe of the same frame, and the world
// joint positions the Python client computes from its own decode; the JS decoder and FK
// must give the same positions, and the keyframe the same integer state as the delta chain.

import assert from 'node:assert/strict';
import { readFileSync } from 'node:fs';
import { test } from 'node:test';

import { Rig } from '../src/kinematics.js';
import { ClientDecoder } from '../src/protocol.js';

const FIXTURE = process.env.AVATAR_WEB_FIXTURE;
const SAME_M = 1e-9; // same decode, same FK formulas: only float rounding differs

const bytes = (b64) => new Uint8Array(Buffer.from(b64, 'base64'));

test('a keyframe-then-deltas stream gives the Python client\'s world positions', { skip: FIXTURE ? false
  : 'AVATAR_WEB_FIXTURE is not set: tests/test_web_decoder.py (pytest) writes the fixture and runs these tests' }, () => {
  const fx = JSON.parse(readFileSync(FIXTURE, 'utf8'));
  const viaDeltas = new ClientDecoder();
  const hello = viaDeltas.decode(bytes(fx.hello));
  const rig = new Rig(hello.avatars[0]);
  let deltas = 0;
  let worstServer = 0;
  for (const f of fx.frames) {
    const msg = viaDeltas.decode(bytes(f.message));
    assert.deepEqual(msg.resync, []);
    const [s] = msg.avatars;
    assert.equal(s.frame, f.frame);
    if (s.back > 0) deltas += 1;
    const { worldPos } = rig.forward(s.local_quat, s.root_pos_m);
    f.world_positions_m.forEach((p, j) => {
      for (let i = 0; i < 3; i++) {
        assert.ok(Math.abs(worldPos[3 * j + i] - p[i]) <= SAME_M, `frame ${f.frame} joint ${rig.names[j]}: ${worldPos[3 * j + i]} vs ${p[i]}`);
      }
    });
    f.server_world_positions_m.forEach((p, j) => {
      const d = Math.hypot(worldPos[3 * j] - p[0], worldPos[3 * j + 1] - p[1], worldPos[3 * j + 2] - p[2]);
      worstServer = Math.max(worstServer, d);
    });
    const viaKey = new ClientDecoder();
    viaKey.decode(bytes(fx.hello));
    const [k] = viaKey.decode(bytes(f.key)).avatars;
    assert.equal(k.back, 0);
    assert.deepEqual(Array.from(k.lattice), Array.from(s.lattice), `frame ${f.frame}: keyframe and delta chain differ`);
    assert.deepEqual(k.root_lattice, s.root_lattice);
  }
  assert.ok(deltas >= fx.frames.length - 1, 'the stream is a keyframe and deltas');
  assert.ok(worstServer > 0 && worstServer <= fx.error_bound_m, `worst error against the server's solve ${worstServer} m`);
});

test('FK puts each joint at its rest offset in the rest pose', () => {
  const info = { joints: ['root', 'a', 'b'], parents: [-1, 0, 1], offsets_m: [[1, 2, 3], [0, 1, 0], [0, 0, 2]] };
  const rig = new Rig(info);
  const rest = new Float64Array([1, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0]);
  assert.deepEqual(Array.from(rig.forward(rest, [1, 2, 3]).worldPos), [1, 2, 3, 1, 3, 3, 1, 3, 5]);
  // a quarter turn about +Y at the root: +Z goes to +X
  const h = Math.SQRT1_2;
  const turned = new Float64Array([h, 0, h, 0, 1, 0, 0, 0, 1, 0, 0, 0]);
  const p = rig.forward(turned, [0, 0, 0]).worldPos;
  [0, 0, 0, 0, 1, 0, 2, 1, 0].forEach((v, i) => assert.ok(Math.abs(p[i] - v) < 1e-12, `${i}: ${p[i]}`));
  assert.equal(rig.index('b'), 2);
  assert.throws(() => rig.index('nope'), RangeError);
  assert.throws(() => new Rig({ joints: ['a', 'b'], parents: [-1, 1], offsets_m: [[0, 0, 0], [0, 0, 0]] }), RangeError);
});
