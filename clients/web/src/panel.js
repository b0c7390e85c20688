// The page's DOM around the 3-D view: the connection line, one row per avatar (rate,
// latency, posture, stale sensors), a line for server errors, and the replay control
// (shown only while some avatar is served from a replay). No three.js, no sockets:
// main.js feeds it numbers and gets the user's replay actions back through onReplay.

const REPLAY_RATES = [0.25, 0.5, 1, 2, 4, 8];
const SENSOR_BADGES = [['head', 'H'], ['pelvis', 'P'], ['left_hand', 'L'], ['right_hand', 'R']];
const ALL = 'all';

function el(tag, props = {}, ...children) {
  const e = document.createElement(tag);
  Object.assign(e, props);
  e.append(...children);
  return e;
}

function fmtMs(s) {
  return s === null || s === undefined || !Number.isFinite(s) ? '–' : (1000 * s).toFixed(s < 0.1 ? 1 : 0);
}

function fmtTime(s) {
  const m = Math.floor(s / 60);
  return `${m}:${(s - 60 * m).toFixed(1).padStart(4, '0')}`;
}

export class Panel {
  /** doc: the document holding index.html's elements; onReplay(avatarIds, action, {positionS, rate}). */
  constructor(doc, { onReplay }) {
    this.status = doc.getElementById('status');
    this.statusText = doc.getElementById('status-text');
    this.server = doc.getElementById('server');
    this.rows = doc.getElementById('avatar-rows');
    this.totals = doc.getElementById('totals');
    this.errors = doc.getElementById('errors');
    this.onReplay = onReplay;
    this.rowById = new Map();
    this.buildReplay(doc);
  }

  setStatus(state, text) {
    this.status.dataset.state = state;
    this.statusText.textContent = text;
  }

  setServer(text) {
    this.server.textContent = text;
  }

  /** avatars: [{id, name, color}] in display order. */
  setAvatars(avatars) {
    this.rows.replaceChildren();
    this.rowById.clear();
    for (const a of avatars) {
      const sensors = new Map(SENSOR_BADGES.map(([name, text]) => [name, el('span', { className: 'sensor', textContent: text })]));
      const cells = {
        rate: el('td', { className: 'num' }), e2e: el('td', { className: 'num' }), pipeline: el('td', { className: 'num' }),
        posture: el('td'), stale: el('td', { className: 'sensors' }, ...sensors.values()), sensors,
      };
      const swatch = el('span', { className: 'swatch' });
      swatch.style.background = a.color;
      const tr = el('tr', {}, el('td', { className: 'name' }, swatch, a.name), cells.rate, cells.e2e, cells.pipeline, cells.posture,
        cells.stale);
      tr.dataset.avatar = String(a.id);
      this.rows.append(tr);
      this.rowById.set(a.id, cells);
    }
  }

  /** row: {rateHz, e2eS, pipelineS, posture, stale: [sensor names], lost: bool}. */
  updateRow(id, row) {
    const c = this.rowById.get(id);
    if (!c) return;
    c.rate.textContent = row.rateHz === null ? '–' : row.rateHz.toFixed(0);
    c.e2e.textContent = fmtMs(row.e2eS);
    c.pipeline.textContent = fmtMs(row.pipelineS);
    c.posture.textContent = row.posture ?? '–';
    for (const [name, badge] of c.sensors) {
      const stale = row.stale.includes(name);
      badge.classList.toggle('warn', stale);
      badge.title = `${name.replace('_', ' ')} sensor: ${stale ? 'stale (not valid, or its newest sample 100 ms or more old)' : 'ok'}`;
    }
  }

  setTotals(text) {
    this.totals.textContent = text;
  }

  showError(text) {
    this.errors.textContent = text;
    this.errors.hidden = !text;
    clearTimeout(this.errorTimer);
    if (text) this.errorTimer = setTimeout(() => { this.errors.hidden = true; }, 8000);
  }

  // --- replay control ------------------------------------------------------------------------

  buildReplay(doc) {
    this.replayBox = doc.getElementById('replay');
    this.replayTarget = doc.getElementById('replay-avatar');
    this.playButton = doc.getElementById('replay-play');
    this.seek = doc.getElementById('replay-seek');
    this.timeText = doc.getElementById('replay-time');
    this.rateSelect = doc.getElementById('replay-rate');
    for (const r of REPLAY_RATES) this.rateSelect.append(el('option', { value: String(r), textContent: `${r}×` }));
    this.replayAvatars = [];
    this.dragging = false;
    this.playButton.addEventListener('click', () => {
      this.onReplay(this.targets(), this.playButton.dataset.paused === 'true' ? 'play' : 'pause', {});
    });
    this.seek.addEventListener('pointerdown', () => { this.dragging = true; });
    this.seek.addEventListener('input', () => {
      this.dragging = true;
      this.timeText.textContent = `${fmtTime(Number(this.seek.value))} / ${fmtTime(Number(this.seek.max))}`;
    });
    this.seek.addEventListener('change', () => {
      this.dragging = false;
      this.onReplay(this.targets(), 'seek', { positionS: Number(this.seek.value) });
    });
    this.rateSelect.addEventListener('change', () => {
      this.onReplay(this.targets(), 'rate', { rate: Number(this.rateSelect.value) });
    });
  }

  targets() {
    const v = this.replayTarget.value;
    return v === ALL ? this.replayAvatars.map((a) => a.id) : [Number(v)];
  }

  /** The avatars served from a replay ([{id, name}]); none hides the control. */
  setReplayAvatars(avatars) {
    const keep = this.replayTarget.value;
    this.replayAvatars = avatars;
    this.replayBox.hidden = avatars.length === 0;
    const options = avatars.map((a) => el('option', { value: String(a.id), textContent: a.name }));
    if (avatars.length > 1) options.unshift(el('option', { value: ALL, textContent: 'all replays' }));
    this.replayTarget.replaceChildren(...options);
    this.replayTarget.hidden = avatars.length < 2;
    if ([...this.replayTarget.options].some((o) => o.value === keep)) this.replayTarget.value = keep;
  }

  /** The shown replay's state now: {position_s, duration_s, rate, paused} (position extrapolated). */
  updateReplay(state) {
    if (!state) return;
    this.playButton.dataset.paused = String(state.paused);
    this.playButton.textContent = state.paused ? '▶' : '❚❚';
    this.playButton.title = state.paused ? 'play' : 'pause';
    this.seek.max = String(state.duration_s);
    if (!this.dragging) {
      this.seek.value = String(state.position_s);
      this.timeText.textContent = `${fmtTime(state.position_s)} / ${fmtTime(state.duration_s)}`;
    }
    if (document.activeElement !== this.rateSelect) {
      const r = String(state.rate);
      if (![...this.rateSelect.options].some((o) => o.value === r)) this.rateSelect.append(el('option', { value: r, textContent: `${r}×` }));
      this.rateSelect.value = r;
    }
  }

  /** The avatar id whose state the control shows (the first replay when "all" is chosen). */
  shownReplayAvatar() {
    const t = this.targets();
    return t.length ? t[0] : null;
  }
}
