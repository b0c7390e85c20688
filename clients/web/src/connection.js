// One live connection to the daemon's websocket, re-opened with backoff whenever it closes.
// No DOM and no three.js: it decodes every message in order (deltas need every frame) and
// hands out hellos, frames, events and errors to the listener given to the constructor.
//
// Every (re)connection starts over: a new decoder, the hello read again, a subscribe to
// all avatars (SPEC 9: including ones that join later). A delta without its base (SPEC
// 6.4) makes it subscribe again, which brings keyframes.
//
// Clocks: the server's timestamps are on its own clock (SPEC 1). clockOffsetS is the
// smallest (local receipt time - t_send_s) seen on this connection, so that
// receipt - clockOffsetS is a receipt time on the server's clock, taking the fastest
// transit seen as zero: exact on one host, an under-estimate by that transit elsewhere.

import { ClientDecoder, ProtocolError, subscribe } from './protocol.js';

export const BACKOFF_S = Object.freeze({ first: 0.25, factor: 2, max: 5 });

/** Local monotonic seconds (performance.now), the clock receipt times use. */
export const nowS = () => performance.now() / 1000;

export class Connection {
  /**
   * url: ws:// or wss:// URL of the daemon; listener: {hello(msg), frame(msg, tRecvS),
   * event(msg), error(msg), status(state)} (any may be missing); state is "connecting",
   * "open" (hello read) or "closed". WebSocketImpl: the WebSocket class (tests may pass another).
   */
  constructor(url, listener, { WebSocketImpl = globalThis.WebSocket, backoff = BACKOFF_S } = {}) {
    this.url = url;
    this.listener = listener;
    this.WebSocketImpl = WebSocketImpl;
    this.backoff = backoff;
    this.ws = null;
    this.decoder = null;
    this.state = 'closed';
    this.retryS = backoff.first;
    this.nextRetryAtS = null;
    this.clockOffsetS = null;
    this.stopped = false;
    this.stats = { connects: 0, hellos: 0, messages: 0, bytes: 0, frames: 0, events: 0, errors: 0, decodeErrors: 0, resyncs: 0 };
    this.lastClose = null;
  }

  get connected() {
    return this.state === 'open';
  }

  start() {
    this.stopped = false;
    this.open();
  }

  stop() {
    this.stopped = true;
    clearTimeout(this.timer);
    if (this.ws) this.ws.close(1000, 'viewer closed');
  }

  /** Send a client message's bytes (protocol.js encoders); false when not connected. */
  send(bytes) {
    if (!this.connected) return false;
    this.ws.send(bytes);
    return true;
  }

  setState(state) {
    this.state = state;
    this.listener.status?.(state);
  }

  open() {
    clearTimeout(this.timer);
    this.nextRetryAtS = null;
    this.decoder = new ClientDecoder();
    this.clockOffsetS = null;
    this.setState('connecting');
    let ws;
    try {
      ws = new this.WebSocketImpl(this.url);
    } catch (e) {
      this.lastClose = { code: null, reason: String(e) };
      this.retry();
      return;
    }
    ws.binaryType = 'arraybuffer';
    this.ws = ws;
    this.stats.connects += 1;
    ws.onmessage = (ev) => this.onMessage(ev.data, nowS());
    ws.onclose = (ev) => {
      if (this.ws !== ws) return;
      this.ws = null;
      this.lastClose = { code: ev.code, reason: ev.reason };
      this.setState('closed');
      if (!this.stopped) this.retry();
    };
    ws.onerror = () => {}; // a close event follows
  }

  retry() {
    const delay = this.retryS * (0.8 + 0.4 * Math.random()); // jitter: clients of one daemon spread out
    this.retryS = Math.min(this.retryS * this.backoff.factor, this.backoff.max);
    this.nextRetryAtS = nowS() + delay;
    this.timer = setTimeout(() => this.open(), delay * 1000);
  }

  onMessage(data, tRecvS) {
    this.stats.messages += 1;
    if (typeof data === 'string') {
      this.stats.decodeErrors += 1;
      return;
    }
    this.stats.bytes += data.byteLength;
    let msg;
    try {
      msg = this.decoder.decode(new Uint8Array(data));
    } catch (e) {
      if (!(e instanceof ProtocolError)) throw e;
      this.stats.decodeErrors += 1;
      console.warn('undecodable server message dropped:', e.message);
      return;
    }
    switch (msg.type) {
      case 'hello':
        this.stats.hellos += 1;
        this.retryS = this.backoff.first;
        this.ws.send(subscribe());
        this.setState('open');
        this.listener.hello?.(msg, tRecvS);
        break;
      case 'frame': {
        this.stats.frames += 1;
        const offset = tRecvS - msg.t_send_s;
        if (this.clockOffsetS === null || offset < this.clockOffsetS) this.clockOffsetS = offset;
        if (msg.resync.length) {
          this.stats.resyncs += 1;
          this.ws.send(subscribe());
        }
        this.listener.frame?.(msg, tRecvS);
        break;
      }
      case 'event':
        this.stats.events += 1;
        this.listener.event?.(msg, tRecvS);
        break;
      default:
        this.stats.errors += 1;
        this.listener.error?.(msg, tRecvS);
    }
  }

  /** A server-clock time (e.g. t_sensor_s) as local seconds (nowS), or null before the first frame. */
  toLocalS(serverS) {
    return this.clockOffsetS === null ? null : serverS + this.clockOffsetS;
  }
}

/** The daemon's websocket URL for a page served by it (same host and port). */
export function websocketUrl(location) {
  return `${location.protocol === 'https:' ? 'wss:' : 'ws:'}//${location.host}/`;
}
