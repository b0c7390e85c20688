// The msgpack subset (src/msgpack.js): every integer encoding decodes, values round-trip,
// and the writer uses the smallest encodings, as the Python msgpack package does.

import assert from 'node:assert/strict';
import { test } from 'node:test';

import { F64, MsgpackError, pack, unpack } from '../src/msgpack.js';

const b = (...xs) => new Uint8Array(xs);

test('any integer encoding of a value decodes to it', () => {
  const encodings = [b(0x2a), b(0xcc, 0x2a), b(0xcd, 0, 0x2a), b(0xce, 0, 0, 0, 0x2a), b(0xcf, 0, 0, 0, 0, 0, 0, 0, 0x2a),
    b(0xd0, 0x2a), b(0xd1, 0, 0x2a), b(0xd2, 0, 0, 0, 0x2a), b(0xd3, 0, 0, 0, 0, 0, 0, 0, 0x2a)];
  for (const e of encodings) assert.equal(unpack(e), 42);
  assert.equal(unpack(b(0xff)), -1);
  assert.equal(unpack(b(0xd1, 0xff, 0x00)), -256);
  assert.equal(typeof unpack(b(0xcf, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff)), 'bigint');
  assert.equal(unpack(b(0xca, 0x3f, 0xc0, 0, 0)), 1.5);
});

test('the writer uses the smallest encodings and float64 for F64', () => {
  const cases = [[0, '00'], [127, '7f'], [128, 'cc80'], [256, 'cd0100'], [65536, 'ce00010000'], [2 ** 32, 'cf0000000100000000'],
    [-1, 'ff'], [-32, 'e0'], [-33, 'd0df'], [-129, 'd1ff7f'], [-40000, 'd2ffff63c0'], [1.5, 'cb3ff8000000000000'],
    [new F64(30), 'cb403e000000000000'], [null, 'c0'], [true, 'c3'], [false, 'c2'], ['ab', 'a26162'],
    [b(1, 2), 'c4020102'], [[1, [2]], '920191 02'.replace(' ', '')], [{ a: 1 }, '81a16101']];
  for (const [v, want] of cases) assert.equal(Buffer.from(pack(v)).toString('hex'), want, JSON.stringify(v));
  assert.equal(Buffer.from(pack('x'.repeat(40))).subarray(0, 2).toString('hex'), 'd928');
});

test('values round-trip; garbage, ext types and trailing bytes are refused', () => {
  const v = { s: 'héllo', n: [1, -2, 3.25, null, true], bin: b(0, 255), nested: { deep: [[[]]] }, big: 2 ** 40 };
  assert.deepEqual(unpack(pack(v)), v);
  for (const bad of [b(0xc1), b(0xd4, 1, 2), b(0x92, 1), b(0x01, 0x02), b(0x81, 0x01, 0x02), b(0xa2, 0xff, 0xfe)]) {
    assert.throws(() => unpack(bad), MsgpackError, Buffer.from(bad).toString('hex'));
  }
  const proto = unpack(b(0x81, 0xa9, ...Buffer.from('__proto__'), 0x01));
  assert.equal(Object.getPrototypeOf(proto), Object.prototype);
  assert.equal(Object.getOwnPropertyDescriptor(proto, '__proto__').value, 1);
  assert.deepEqual(Object.keys(proto), ['__proto__']);
});
