// The part of msgpack (https://github.com/msgpack/msgpack/blob/master/spec.md) that
// protocol/SPEC.md uses: nil, booleans, integers, floats, str, bin, arrays and maps with
// string keys. No ext types. Pure: bytes in, values out.
//
// Decoding: integers and floats both become JS numbers; a 64-bit integer outside
// +-(2^53 - 1) becomes a BigInt (the protocol's validators refuse it with a clear
// message instead of silently rounding it). str -> string, bin -> Uint8Array (a view
// into the message), map -> plain object (own properties, key order kept).
//
// Encoding writes what the Python server and client write: integers in their smallest
// encoding, strings as str, Uint8Array as bin, and floats as float64 -- a JS number is
// written as an integer unless wrapped in F64 (msgpack cannot tell 30 from 30.0 otherwise).

export class MsgpackError extends Error {}

/** A number to be written as a float64 (0xcb) even when it is integral, e.g. rate_hz 30.0. */
export class F64 {
  constructor(value) {
    this.value = Number(value);
  }
}

const utf8Decoder = new TextDecoder('utf-8', { fatal: true });
const utf8Encoder = new TextEncoder();

function setOwn(obj, key, value) {
  // defineProperty, not obj[key] = value: a "__proto__" key stays a plain own property
  Object.defineProperty(obj, key, { value, enumerable: true, writable: true, configurable: true });
}

class Reader {
  constructor(bytes) {
    this.bytes = bytes;
    this.view = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
    this.pos = 0;
  }

  need(n) {
    if (this.pos + n > this.bytes.length) throw new MsgpackError('msgpack data ends early');
    const at = this.pos;
    this.pos += n;
    return at;
  }

  u8() { return this.view.getUint8(this.need(1)); }
  u16() { return this.view.getUint16(this.need(2)); }
  u32() { return this.view.getUint32(this.need(4)); }

  int64(signed) {
    const at = this.need(8);
    const big = signed ? this.view.getBigInt64(at) : this.view.getBigUint64(at);
    const max = BigInt(Number.MAX_SAFE_INTEGER);
    return big <= max && big >= -max ? Number(big) : big;
  }

  str(n) {
    const at = this.need(n);
    try {
      return utf8Decoder.decode(this.bytes.subarray(at, at + n));
    } catch {
      throw new MsgpackError('msgpack str is not valid UTF-8');
    }
  }

  bin(n) {
    const at = this.need(n);
    return this.bytes.subarray(at, at + n);
  }

  array(n, depth) {
    const out = new Array(n);
    for (let i = 0; i < n; i++) out[i] = this.value(depth);
    return out;
  }

  map(n, depth) {
    const out = {};
    for (let i = 0; i < n; i++) {
      const key = this.value(depth);
      if (typeof key !== 'string') throw new MsgpackError('msgpack map keys must be strings in this protocol');
      setOwn(out, key, this.value(depth));
    }
    return out;
  }

  value(depth = 0) {
    if (depth > 64) throw new MsgpackError('msgpack nesting deeper than 64');
    const b = this.u8();
    if (b <= 0x7f) return b;
    if (b >= 0xe0) return b - 0x100;
    if ((b & 0xe0) === 0xa0) return this.str(b & 0x1f);
    if ((b & 0xf0) === 0x90) return this.array(b & 0x0f, depth + 1);
    if ((b & 0xf0) === 0x80) return this.map(b & 0x0f, depth + 1);
    const v = this.view;
    switch (b) {
      case 0xc0: return null;
      case 0xc2: return false;
      case 0xc3: return true;
      case 0xc4: return this.bin(this.u8());
      case 0xc5: return this.bin(this.u16());
      case 0xc6: return this.bin(this.u32());
      case 0xca: return v.getFloat32(this.need(4));
      case 0xcb: return v.getFloat64(this.need(8));
      case 0xcc: return this.u8();
      case 0xcd: return this.u16();
      case 0xce: return this.u32();
      case 0xcf: return this.int64(false);
      case 0xd0: return v.getInt8(this.need(1));
      case 0xd1: return v.getInt16(this.need(2));
      case 0xd2: return v.getInt32(this.need(4));
      case 0xd3: return this.int64(true);
      case 0xd9: return this.str(this.u8());
      case 0xda: return this.str(this.u16());
      case 0xdb: return this.str(this.u32());
      case 0xdc: return this.array(this.u16(), depth + 1);
      case 0xdd: return this.array(this.u32(), depth + 1);
      case 0xde: return this.map(this.u16(), depth + 1);
      case 0xdf: return this.map(this.u32(), depth + 1);
      case 0xc7: case 0xc8: case 0xc9: case 0xd4: case 0xd5: case 0xd6: case 0xd7: case 0xd8:
        throw new MsgpackError(`msgpack ext type (0x${b.toString(16)}) is not used by this protocol`);
      default:
        throw new MsgpackError(`0x${b.toString(16)} is not a msgpack type byte`);
    }
  }
}

/** Decode exactly one msgpack object from a Uint8Array (or ArrayBuffer); trailing bytes are an error. */
export function unpack(data) {
  const bytes = data instanceof Uint8Array ? data : new Uint8Array(data);
  const r = new Reader(bytes);
  const out = r.value();
  if (r.pos !== bytes.length) throw new MsgpackError(`${bytes.length - r.pos} bytes after the msgpack object`);
  return out;
}

class Writer {
  constructor() {
    this.buf = new Uint8Array(256);
    this.view = new DataView(this.buf.buffer);
    this.pos = 0;
  }

  room(n) {
    if (this.pos + n <= this.buf.length) return;
    const bigger = new Uint8Array(Math.max(this.buf.length * 2, this.pos + n));
    bigger.set(this.buf);
    this.buf = bigger;
    this.view = new DataView(bigger.buffer);
  }

  u8(b) { this.room(1); this.buf[this.pos++] = b; }
  u16(x) { this.room(2); this.view.setUint16(this.pos, x); this.pos += 2; }
  u32(x) { this.room(4); this.view.setUint32(this.pos, x); this.pos += 4; }
  raw(bytes) { this.room(bytes.length); this.buf.set(bytes, this.pos); this.pos += bytes.length; }

  float64(x) {
    this.u8(0xcb);
    this.room(8);
    this.view.setFloat64(this.pos, x);
    this.pos += 8;
  }

  int(x) {
    if (!Number.isSafeInteger(x)) throw new MsgpackError(`cannot write ${x} as a msgpack integer`);
    if (x >= 0) {
      if (x <= 0x7f) this.u8(x);
      else if (x <= 0xff) { this.u8(0xcc); this.u8(x); }
      else if (x <= 0xffff) { this.u8(0xcd); this.u16(x); }
      else if (x <= 0xffffffff) { this.u8(0xce); this.u32(x); }
      else { this.u8(0xcf); this.room(8); this.view.setBigUint64(this.pos, BigInt(x)); this.pos += 8; }
    } else if (x >= -32) this.u8(x + 0x100);
    else if (x >= -0x80) { this.u8(0xd0); this.room(1); this.view.setInt8(this.pos++, x); }
    else if (x >= -0x8000) { this.u8(0xd1); this.room(2); this.view.setInt16(this.pos, x); this.pos += 2; }
    else if (x >= -0x80000000) { this.u8(0xd2); this.room(4); this.view.setInt32(this.pos, x); this.pos += 4; }
    else { this.u8(0xd3); this.room(8); this.view.setBigInt64(this.pos, BigInt(x)); this.pos += 8; }
  }

  header(n, fix, limitFix, c16, c32) {
    if (n < limitFix) this.u8(fix | n);
    else if (n <= 0xffff) { this.u8(c16); this.u16(n); }
    else { this.u8(c32); this.u32(n); }
  }

  value(v) {
    if (v === null || v === undefined) this.u8(0xc0);
    else if (v === true) this.u8(0xc3);
    else if (v === false) this.u8(0xc2);
    else if (v instanceof F64) this.float64(v.value);
    else if (typeof v === 'number') {
      if (Number.isInteger(v)) this.int(v);
      else this.float64(v);
    } else if (typeof v === 'string') {
      const b = utf8Encoder.encode(v);
      if (b.length < 32) this.u8(0xa0 | b.length);
      else if (b.length <= 0xff) { this.u8(0xd9); this.u8(b.length); }
      else if (b.length <= 0xffff) { this.u8(0xda); this.u16(b.length); }
      else { this.u8(0xdb); this.u32(b.length); }
      this.raw(b);
    } else if (v instanceof Uint8Array) {
      if (v.length <= 0xff) { this.u8(0xc4); this.u8(v.length); }
      else if (v.length <= 0xffff) { this.u8(0xc5); this.u16(v.length); }
      else { this.u8(0xc6); this.u32(v.length); }
      this.raw(v);
    } else if (Array.isArray(v)) {
      this.header(v.length, 0x90, 16, 0xdc, 0xdd);
      for (const x of v) this.value(x);
    } else if (typeof v === 'object') {
      const keys = Object.keys(v).filter((k) => v[k] !== undefined);
      this.header(keys.length, 0x80, 16, 0xde, 0xdf);
      for (const k of keys) {
        this.value(k);
        this.value(v[k]);
      }
    } else throw new MsgpackError(`cannot write a ${typeof v} as msgpack`);
  }
}

/** Encode a value (see the module comment for how each JS type is written) to a Uint8Array. */
export function pack(value) {
  const w = new Writer();
  w.value(value);
  return w.buf.slice(0, w.pos);
}
