// The viewer page: connects to the daemon that served it, shows every avatar live and
// exposes a small read-only hook for tests and the console, window.avatarViewer.
//
// URL parameters: token=... (the daemon's control token, for the replay control),
// ws=ws://host:port/ (another daemon than the page's own), aa=0 (no antialiasing), scale=0.5 (pixel ratio).

import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';

import { AvatarView, sameSkeleton } from './avatar_view.js';
import { Connection, nowS, websocketUrl } from './connection.js';
import { Panel } from './panel.js';
import { ErrorCode, EventKind, SENSOR_NAMES, replay } from './protocol.js';
import { Stage } from './stage.js';

const COLORS = ['#4fc3f7', '#ffb74d', '#81c784', '#f06292', '#ba68c8', '#fff176', '#4db6ac', '#e57373'];
const STALE_AGE_MS = 100; // as the Python client: not valid, or the newest sample this old
const WINDOW_S = 1.0; // rate and latency are over the last second of frames
const PANEL_PERIOD_MS = 250;
const FIT_WAIT_S = 1.5; // the first camera fit waits at most this long for every avatar's first frame
const MESH_RETRIES_S = [1, 2, 4, 8, 15]; // a failed body.glb load (not a 404) is tried again after these, then every 15 s
export const TEST_JOINTS = ['l_radiocarpal', 'r_radiocarpal', 'l_elbow', 'r_elbow', 'l_knee', 'r_knee', 'skullbase'];

const params = new URLSearchParams(window.location.search);
const token = params.get('token') ?? '';
const url = params.get('ws') ?? websocketUrl(window.location);

const panel = new Panel(document, { onReplay: sendReplay });
let stage = null;
try {
  stage = new Stage(document.getElementById('scene'), {
    antialias: params.get('aa') !== '0', ...(params.has('scale') ? { pixelRatio: Number(params.get('scale')) } : {}),
  });
} catch (e) {
  document.getElementById('scene').append(Object.assign(document.createElement('p'), {
    className: 'no-webgl', textContent: `No 3-D view (${e.message}); the panel below still shows the live data.`,
  }));
}
const loader = new GLTFLoader();
const panelBox = document.getElementById('panel');
const replayBox = document.getElementById('replay');
const keepClear = () => {
  const r = panelBox.getBoundingClientRect();
  const bar = replayBox.hidden ? 0 : window.innerHeight - replayBox.getBoundingClientRect().top;
  stage?.setInsets(r.right, r.bottom, bar);
};
new ResizeObserver(keepClear).observe(panelBox);
new ResizeObserver(keepClear).observe(replayBox);

/** Per avatar: the view, receipt times and latencies of the last second, and its replay state. */
const avatars = new Map(); // id -> {view, color, recv: [t], e2e: [s], pipeline: [s], frames, lost: Set, replay, replayAtS}
let hello = null;
let helloAtS = null;
let fitted = false;

const conn = new Connection(url, {
  hello: onHello, frame: onFrame, event: onEvent, error: onError,
  status: () => updateStatus(),
});

function colorFor(index) {
  return COLORS[index % COLORS.length];
}

function addAvatar(info, index, old) {
  const color = old?.color ?? colorFor(index);
  const view = new AvatarView(info, color);
  stage?.avatars.add(view.group);
  const entry = {
    view, color, recv: [], e2e: [], pipeline: [], frames: 0, firstRecvS: null, lost: new Set(), replay: null, replayAtS: null,
  };
  avatars.set(info.id, entry);
  loadMesh(view);
  return entry;
}

/** The avatar's body mesh; until it loads (or when the daemon has none: 404) a stick figure. */
function loadMesh(view, attempt = 0) {
  clearTimeout(view.retryTimer); // one chain of attempts per avatar
  view.loadMesh(loader, `avatars/${view.info.id}/body.glb`).then((ok) => {
    if (ok !== false || view.disposed) return; // loaded, or abandoned for a newer attempt
    console.info(`showing ${view.info.name} as a stick figure: ${view.meshError}`);
    // a daemon restarting, or still building the mesh (a slow first build can outlast the
    // HTTP request), answers later: try again with backoff; a 404 will not change
    if (!/\b404\b/.test(view.meshError)) {
      clearTimeout(view.retryTimer);
      view.retryTimer = setTimeout(() => loadMesh(view, attempt + 1),
        1000 * MESH_RETRIES_S[Math.min(attempt, MESH_RETRIES_S.length - 1)]);
    }
  });
}

function removeAvatar(id) {
  avatars.get(id)?.view.dispose();
  avatars.delete(id);
}

/** An avatar's replay state (SPEC 5) as of server time tServerS (the hello's or the event's t_s). */
function setReplay(entry, state, tServerS) {
  entry.replay = state ?? null;
  entry.replayAtS = tServerS;
}

function refreshAvatarList() {
  panel.setAvatars([...avatars.entries()].map(([id, a]) => ({ id, name: a.view.info.name, color: a.color })));
  refreshReplayList(true);
}

let replayList = '';
/** The replay control's avatars: those served from a replay (rebuilt only when that set changes). */
function refreshReplayList(force = false) {
  const list = [...avatars.entries()].filter(([, a]) => a.replay).map(([id, a]) => ({ id, name: a.view.info.name }));
  const key = JSON.stringify(list);
  if (force || key !== replayList) panel.setReplayAvatars(list);
  replayList = key;
}

function onHello(msg, tRecvS) {
  hello = msg;
  helloAtS = tRecvS;
  panel.setServer(msg.server);
  const ids = new Set(msg.avatars.map((a) => a.id));
  for (const id of [...avatars.keys()]) if (!ids.has(id)) removeAvatar(id);
  msg.avatars.forEach((info, i) => {
    let entry = avatars.get(info.id);
    if (entry && !sameSkeleton(entry.view.info, info)) {
      removeAvatar(info.id);
      entry = undefined;
    }
    if (entry && !entry.view.nodes) { // kept from the last connection, still without its mesh:
      entry.view.abortMeshLoad(); // a request to the old connection may never be answered
      loadMesh(entry.view);
    }
    entry = entry ?? addAvatar(info, i);
    entry.view.info = info;
    entry.lost.clear();
    entry.firstRecvS = null;
    setReplay(entry, info.replay, msg.t_s);
  });
  refreshAvatarList();
}

function trim(times, values, t) {
  while (times.length && times[0] < t - WINDOW_S) {
    times.shift();
    for (const v of values) v.shift();
  }
}

function onFrame(msg, tRecvS) {
  for (const s of msg.avatars) {
    const a = avatars.get(s.avatar);
    if (!a) continue;
    a.view.pose(s, msg.seq, msg.t_send_s);
    a.frames += 1;
    a.firstRecvS ??= tRecvS;
    a.recv.push(tRecvS);
    a.pipeline.push(msg.t_send_s - s.t_sensor_s);
    a.e2e.push(tRecvS - conn.clockOffsetS - s.t_sensor_s);
    trim(a.recv, [a.pipeline, a.e2e], tRecvS);
  }
  if (!fitted && stage && avatars.size) {
    const posed = posedJoints();
    if (posed.length === avatars.size || (posed.length && tRecvS - helloAtS > FIT_WAIT_S)) {
      stage.fit(posed);
      fitted = true;
    }
  }
}

/** The newest world joint positions of every avatar that has had a frame. */
function posedJoints() {
  return [...avatars.values()].filter((a) => a.view.latest).map((a) => a.view.latest.worldPos);
}

function frameAll() {
  if (!stage) return;
  stage.fit(posedJoints());
  stage.following = true;
}

function onEvent(ev) {
  switch (ev.event) {
    case EventKind.AVATAR_JOINED:
      removeAvatar(ev.avatar);
      addAvatar(ev.info, avatars.size);
      setReplay(avatars.get(ev.avatar), ev.info.replay, ev.t_s);
      break;
    case EventKind.AVATAR_LEFT:
      removeAvatar(ev.avatar);
      break;
    case EventKind.SKELETON_CHANGED: {
      const old = avatars.get(ev.avatar);
      removeAvatar(ev.avatar);
      const entry = addAvatar(ev.info, avatars.size, old);
      if (old?.replay) setReplay(entry, old.replay, old.replayAtS);
      break;
    }
    case EventKind.SOURCE_LOST:
      avatars.get(ev.avatar)?.lost.add(SENSOR_NAMES[ev.sensor]);
      break;
    case EventKind.SOURCE_BACK:
      avatars.get(ev.avatar)?.lost.delete(SENSOR_NAMES[ev.sensor]);
      break;
    case EventKind.REPLAY_STATE:
      if (avatars.has(ev.avatar)) setReplay(avatars.get(ev.avatar), ev.replay, ev.t_s);
      break;
    default:
      return;
  }
  if ([EventKind.AVATAR_JOINED, EventKind.AVATAR_LEFT, EventKind.SKELETON_CHANGED].includes(ev.event)) refreshAvatarList();
  else if (ev.event === EventKind.REPLAY_STATE) refreshReplayList();
}

function onError(err) {
  let text = `server error ${err.code} (${err.code_name})${err.fatal ? ', fatal' : ''}: ${err.message}`;
  if (err.code === ErrorCode.UNAUTHORIZED) { // the page's only control messages are the replay control's
    text += token ? ' - the token in the page address is not the daemon\'s' : ' - open the page with ?token=<the daemon\'s control token>';
  }
  panel.showError(text);
}

function sendReplay(ids, action, { positionS, rate } = {}) {
  for (const id of ids) {
    if (!conn.send(replay(token, id, action, { positionS, rate }))) {
      panel.showError('not connected: the replay command was not sent');
      return;
    }
  }
}

/**
 * A replay state moved on to now (SPEC 5): position_s + (t - t0) * rate while playing, t the
 * server's time now (from the clock offset). It stops at duration_s: when a looping replay
 * starts over the server says so with a replay_state event.
 */
function replayNow(a, tLocalS = nowS()) {
  const r = a.replay;
  if (!r) return null;
  const tServer = conn.clockOffsetS === null ? a.replayAtS : tLocalS - conn.clockOffsetS;
  const p = r.paused ? r.position_s : r.position_s + Math.max(0, tServer - a.replayAtS) * r.rate;
  return { ...r, position_s: Math.min(Math.max(p, 0), r.duration_s) };
}

function median(xs) {
  if (!xs.length) return null;
  const s = [...xs].sort((x, y) => x - y);
  return s[s.length >> 1];
}

function avatarRow(a, t) {
  trim(a.recv, [a.pipeline, a.e2e], t);
  const s = a.view.latest?.state;
  const n = a.recv.length;
  const stale = s ? SENSOR_NAMES.filter((name, i) => !s.sensor_valid[i] || s.sensor_age_ms[i] >= STALE_AGE_MS || a.lost.has(name)) : [];
  return {
    // frames in the last second (or since the first one, on a fresh connection)
    rateHz: a.firstRecvS === null ? null : n / Math.min(WINDOW_S, Math.max(t - a.firstRecvS, 0.25)),
    e2eS: median(a.e2e), pipelineS: median(a.pipeline),
    posture: s ? (s.posture === 0 ? s.posture_name : `${s.posture_name} (${s.kneel_style_name})`).replaceAll('_', ' ') : null,
    stale,
  };
}

function updateStatus() {
  if (conn.connected) panel.setStatus('open', `live · ${url}`);
  else if (conn.state === 'connecting') panel.setStatus('connecting', `connecting to ${url} …`);
  else {
    const wait = conn.nextRetryAtS === null ? 0 : Math.max(0, conn.nextRetryAtS - nowS());
    panel.setStatus('closed', `disconnected${conn.lastClose?.code ? ` (${conn.lastClose.code})` : ''} · retrying in ${wait.toFixed(1)} s`);
  }
}

let lastTotals = { t: nowS(), bytes: 0 };
setInterval(() => {
  const t = nowS();
  for (const [id, a] of avatars) panel.updateRow(id, avatarRow(a, t));
  const kbps = (conn.stats.bytes - lastTotals.bytes) / 1024 / Math.max(t - lastTotals.t, 1e-3);
  lastTotals = { t, bytes: conn.stats.bytes };
  panel.setTotals(`${conn.stats.frames} frames · ${kbps.toFixed(1)} KiB/s · ${stage ? `${stage.frames} renders` : 'no 3-D view'}`
    + (conn.stats.decodeErrors ? ` · ${conn.stats.decodeErrors} undecodable` : ''));
  const shown = avatars.get(panel.shownReplayAvatar());
  if (shown) panel.updateReplay(replayNow(shown, t));
  updateStatus();
}, PANEL_PERIOD_MS);

if (stage) stage.subject = posedJoints;
document.addEventListener('keydown', (e) => {
  if ((e.key === 'f' || e.key === 'F') && e.target === document.body) frameAll();
});

// --- the test hook -----------------------------------------------------------------------------

window.avatarViewer = Object.freeze({
  get connected() { return conn.connected; },
  get state() { return conn.state; },
  /** Connection counters: connects, hellos (one per (re)connection), frames, bytes, decodeErrors, resyncs, ... */
  get stats() { return { ...conn.stats }; },
  get renders() { return stage ? stage.frames : 0; },
  get fps() { return stage ? stage.fps : 0; },
  get renderMs() { return stage ? stage.renderMs : null; },
  get hasWebGL() { return stage !== null; },
  /** [{id, name, frames, mesh (body.glb loaded), meshError, replay (extrapolated to now or null)}] */
  avatars() {
    return [...avatars.entries()].map(([id, a]) => ({
      id, name: a.view.info.name, frames: a.frames, mesh: a.view.nodes !== null, meshError: a.view.meshError, replay: replayNow(a),
    }));
  },
  /**
   * World positions (metres) of named joints in the newest frame of an avatar: decoded (the
   * page's FK) and, once body.glb is loaded, as the posed mesh's nodes put them; with the
   * frame's seq, the avatar's frame number and its t_sensor_s. null before a frame.
   */
  worldPositions(avatarId, names = TEST_JOINTS) {
    const a = avatars.get(avatarId);
    const l = a?.view.latest;
    if (!l) return null;
    const rig = a.view.rig;
    return {
      avatar: avatarId, seq: l.seq, frame: l.state.frame, t_sensor_s: l.state.t_sensor_s, t_send_s: l.t_send_s,
      positions: Object.fromEntries(names.map((n) => { const j = rig.index(n); return [n, Array.from(l.worldPos.subarray(3 * j, 3 * j + 3))]; })),
      mesh: a.view.meshJointPositions(names),
    };
  },
  /** The panel's numbers for an avatar: rateHz, e2eS, pipelineS, posture, stale. */
  row(avatarId) {
    const a = avatars.get(avatarId);
    return a ? avatarRow(a, nowS()) : null;
  },
  get hello() { return hello; },
  /** Frame every avatar and follow them again (the F key). */
  fit: frameAll,
});

conn.start();
