// The connection's logic with a stand-in WebSocket class (the real one is exercised in
// chromium by tests/test_web_viewer.py): subscribe after the hello, subscribe again on a
// resync, a fresh decoder per connection, reconnect with growing backoff, the clock offset.

import assert from 'node:assert/strict';
import { test } from 'node:test';

import { Connection } from '../src/connection.js';
import { parseClientMessage } from '../src/protocol.js';
import { vector } from './helpers.js';

class FakeSocket {
  static made = [];

  constructor(url) {
    this.url = url;
    this.sent = [];
    FakeSocket.made.push(this);
  }

  send(bytes) { this.sent.push(parseClientMessage(bytes)); }
  close(code = 1000, reason = '') { this.onclose?.({ code, reason }); }
  receive(name) { this.onmessage({ data: vector(name).data.slice().buffer }); }
}

test('hello, subscribe, frames, resync, and a fresh start after the socket closes', async () => {
  FakeSocket.made = [];
  const seen = [];
  const states = [];
  const conn = new Connection('ws://daemon/', {
    hello: (m) => seen.push(m.type), frame: (m) => seen.push(`frame ${m.seq}`), event: (m) => seen.push(m.event_name),
    error: (m) => seen.push(m.code_name), status: (s) => states.push(s),
  }, { WebSocketImpl: FakeSocket, backoff: { first: 0.01, factor: 2, max: 0.04 } });
  conn.start();
  const ws = FakeSocket.made[0];
  assert.equal(ws.url, 'ws://daemon/');
  assert.equal(ws.binaryType, 'arraybuffer');
  assert.equal(conn.connected, false);
  ws.receive('hello');
  assert.equal(conn.connected, true);
  assert.deepEqual(ws.sent, [{ type: 'subscribe', protocol: 1 }]);
  ws.receive('frame_key');
  ws.receive('frame_delta');
  ws.receive('event_source_lost');
  ws.receive('error_bad_field');
  assert.deepEqual(seen, ['hello', 'frame 900', 'frame 901', 'source_lost', 'bad_field']);
  assert.ok(conn.clockOffsetS !== null && conn.toLocalS(1000.5) === 1000.5 + conn.clockOffsetS);
  assert.equal(conn.stats.resyncs, 0);
  ws.onmessage({ data: new Uint8Array([0xc1]).buffer }); // garbage: counted, dropped
  assert.equal(conn.stats.decodeErrors, 1);

  ws.close(1006, 'gone');
  assert.equal(conn.connected, false);
  await new Promise((r) => setTimeout(r, 60));
  const ws2 = FakeSocket.made[1];
  assert.ok(ws2, 'reconnected');
  ws2.receive('hello');
  ws2.receive('frame_delta'); // its base was on the old connection: resync
  assert.equal(conn.stats.resyncs, 1);
  assert.deepEqual(ws2.sent, [{ type: 'subscribe', protocol: 1 }, { type: 'subscribe', protocol: 1 }]);
  assert.deepEqual(states.slice(0, 4), ['connecting', 'open', 'closed', 'connecting']);
  conn.stop();
  assert.equal(FakeSocket.made.length, 2);
});

test('the backoff grows to its cap while nothing answers, and resets on a hello', async () => {
  FakeSocket.made = [];
  const conn = new Connection('ws://daemon/', {}, { WebSocketImpl: FakeSocket, backoff: { first: 0.01, factor: 2, max: 0.04 } });
  conn.start();
  for (let i = 0; i < 4; i++) {
    FakeSocket.made.at(-1).close(1006);
    await new Promise((r) => setTimeout(r, 80));
  }
  assert.equal(conn.retryS, 0.04);
  FakeSocket.made.at(-1).receive('hello');
  assert.equal(conn.retryS, 0.01);
  assert.equal(conn.stats.connects, 5);
  conn.stop();
});
