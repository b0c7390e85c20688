// Every golden vector of protocol/vectors/: server messages decode to their JSON twins,
// client messages parse to theirs and encode back to the same bytes, and the reject
// vectors are refused with their documented code.

import assert from 'node:assert/strict';
import { test } from 'node:test';

import { ClientDecoder, ProtocolError, encodeClientMessage, parseClientMessage } from '../src/protocol.js';
import { assertTwinEqual, hex, sessionDecoder, toTwin, vector, vectorNames } from './helpers.js';

function assertRefused(fn, code) {
  assert.throws(fn, (e) => {
    assert.ok(e instanceof ProtocolError, `expected a ProtocolError, got ${e}`);
    assert.equal(e.code, code, e.message);
    return true;
  });
}

test('the vector set is there and complete', () => {
  const names = vectorNames();
  for (const needed of ['hello', 'frame_key', 'frame_delta', 'frame_mixed', 'frame_resync', 'event_avatar_joined',
    'error_bad_field', 'client_subscribe_all', 'client_set_rate', 'client_context', 'client_calibrate']) {
    assert.ok(names.includes(needed), needed);
  }
});

for (const name of vectorNames()) {
  test(`vector ${name}`, () => {
    const { data, meta } = vector(name);
    if (meta.direction === 'client') {
      if (meta.reject) {
        assertRefused(() => parseClientMessage(data), meta.reject.code);
        return;
      }
      assertTwinEqual(parseClientMessage(data), meta.message);
      assert.equal(hex(encodeClientMessage(meta.message)), hex(data), 'encoded back to the same bytes');
      return;
    }
    const dec = sessionDecoder(meta.after);
    if (meta.reject) {
      assertRefused(() => dec.decode(data), meta.reject.code);
      return;
    }
    assertTwinEqual(toTwin(dec.decode(data), dec), meta.message);
  });
}

test('a malformed frame changes no state, and a delta without its base asks for a resync', () => {
  const dec = sessionDecoder(['hello', 'frame_key']);
  const before = Array.from(dec.tracks.get(1).lattice);
  const { data } = vector('reject_frame_truncated');
  assertRefused(() => dec.decode(data), 1);
  assert.deepEqual(Array.from(dec.tracks.get(1).lattice), before);
  const fresh = sessionDecoder(['hello']);
  const got = fresh.decode(vector('frame_delta').data);
  assert.deepEqual(got.avatars, []);
  assert.deepEqual(got.resync, [1, 2]);
});

test('damaged vectors decode or throw ProtocolError, and a throw leaves the state alone', () => {
  let seed = 12345;
  const rand = (n) => {
    seed = (seed * 1103515245 + 12345) % 2147483648;
    return seed % n;
  };
  let refused = 0;
  for (const name of ['frame_key', 'frame_delta', 'frame_mixed', 'hello', 'event_avatar_joined', 'event_skeleton_changed']) {
    const { data, meta } = vector(name);
    for (let trial = 0; trial < 150; trial++) {
      const raw = Array.from(data);
      const pos = rand(raw.length);
      const op = rand(3);
      if (op === 0) raw[pos] ^= 1 << rand(8);
      else if (op === 1) raw.length = pos;
      else raw.splice(pos, 0, ...Array.from({ length: 1 + rand(4) }, () => rand(256)));
      const dec = sessionDecoder(meta.after);
      const before = new Map([...dec.tracks].map(([k, t]) => [k, [t.frame, Array.from(t.lattice)]]));
      try {
        dec.decode(new Uint8Array(raw));
      } catch (e) {
        assert.ok(e instanceof ProtocolError, `${name}: ${e}`);
        refused += 1;
        assert.deepEqual(new Map([...dec.tracks].map(([k, t]) => [k, [t.frame, Array.from(t.lattice)]])), before);
      }
    }
  }
  assert.ok(refused > 100, `only ${refused} damaged messages were refused`);
});

test('a text message and a frame before the hello are refused as malformed', () => {
  assertRefused(() => new ClientDecoder().decode('hello'), 1);
  assertRefused(() => new ClientDecoder().decode(vector('frame_key').data), 1);
});
