// The operator console: one WebSocket to upper-hmi (§2.1 requests, telemetry, events), the
// HTTP API for login, programs, the simulator, the builder and users, and the views on top.
import { ArmView } from './view3d.js';
import { Plots } from './plots.js';
import { stepPose } from './pose.js';
import { programControls, programProgress, editorShowsRun } from './program.js';
import { HAND_GUIDE_PARAMS, FORCE_PARAMS, MODE_NAMES, modeArgs, modeControls, currentMode, wrenchSummary } from './force.js';

const DEG = 180 / Math.PI;
const ABNORMAL = new Set(['protective_stop', 'emergency_stop', 'fault', 'collision']);
const CARTESIAN_AXES = ['x', 'y', 'z', 'rx', 'ry', 'rz'];
/** Jog renewal: the master stops the jog unless renewed within JOG_TTL_MS. */
const JOG_TTL_MS = 300;
const JOG_RENEW_MS = 100;

const $ = (id) => document.getElementById(id);
const el = (tag, props = {}, ...children) => {
  const e = document.createElement(tag);
  Object.assign(e, props);
  for (const c of children) e.append(c);
  return e;
};
const fmt = (v, d) => (Number.isFinite(v) ? v.toFixed(d) : '—');

const app = {
  socket: null,
  nextId: 1,
  reconnectDelay: 250,
  pending: new Map(),
  assembly: null,
  dof: 6,
  telemetry: null,
  lastTelemetryAt: 0,
  linkUp: false,
  me: null,
  state: 'disconnected',
  alarms: [],
  alarmSeq: 0,
  lastFaults: '',
  waypoints: [],
  simConfigured: false,
  programKey: null,
  mode: 'position',
  modeShown: null,
  ghostTarget: null,
  builderModules: [],
  catalog: null,
};

// ---- log -------------------------------------------------------------------

function log(text, kind) {
  const li = el('li', { textContent: `${new Date().toLocaleTimeString()}  ${text}` });
  if (kind) li.className = kind;
  const list = $('log');
  list.prepend(li);
  while (list.children.length > 200) list.lastChild.remove();
}

// ---- HTTP API --------------------------------------------------------------

/** A call to upper-hmi's HTTP API: {ok, status, data} where data is JSON or text. */
async function api(method, path, body) {
  const init = { method, credentials: 'same-origin', headers: {} };
  if (body !== undefined) {
    init.headers['content-type'] = 'application/json';
    init.body = JSON.stringify(body);
  }
  let res;
  try {
    res = await fetch(path, init);
  } catch (e) {
    return { ok: false, status: 0, data: `upper-hmi is not reachable (${e.message})` };
  }
  if (res.status === 401 && path !== '/api/me') {
    location.assign('/login');
  }
  const text = await res.text();
  let data = text;
  try { data = text ? JSON.parse(text) : null; } catch { /* text it is */ }
  return { ok: res.ok, status: res.status, data };
}

/** What a failed API call said, for a person. */
function apiError(what, r) {
  const msg = r.data && typeof r.data === 'object' ? (r.data.error?.message || r.data.message || r.data.error || JSON.stringify(r.data)) : r.data;
  return `${what} failed (HTTP ${r.status}): ${String(msg || '').trim() || 'no answer'}`;
}

// ---- WebSocket -------------------------------------------------------------

/** Sends a §2.1 request; resolves with its response (or a local error when offline). */
function send(op, args) {
  return new Promise((resolve) => {
    if (!app.socket || app.socket.readyState !== WebSocket.OPEN) {
      const response = { ok: false, error: { code: 'unavailable', message: 'the console is offline; wait for it to reconnect' } };
      log(`${op} not sent: the console is offline; wait for it to reconnect`, 'err');
      resolve(response);
      return;
    }
    const id = app.nextId++;
    app.pending.set(id, { op, resolve, quiet: op === 'jog' });
    app.socket.send(JSON.stringify({ type: 'request', id, op, args: args || {} }));
  });
}

function connect() {
  const scheme = location.protocol === 'https:' ? 'wss' : 'ws';
  const socket = new WebSocket(`${scheme}://${location.host}/ws`);
  app.socket = socket;
  socket.onopen = () => { app.reconnectDelay = 250; };
  socket.onmessage = (ev) => {
    try {
      onMessage(JSON.parse(ev.data));
    } catch (e) {
      log(`cannot read a console message: ${e}`, 'err');
    }
  };
  socket.onclose = (ev) => {
    jog.stopAll('the console connection closed');
    for (const [id, p] of app.pending) {
      log(`${p.op} #${id}: no answer, the console connection closed; check the state before retrying`, 'err');
      p.resolve({ ok: false, error: { code: 'unavailable', message: 'connection closed' } });
    }
    app.pending.clear();
    setLink(false, ev.code === 1008 ? 'console refused the session: log in again' : 'console offline: reconnecting to upper-hmi…');
    if (ev.code === 1008) { location.assign('/login'); return; }
    setTimeout(connect, app.reconnectDelay);
    app.reconnectDelay = Math.min(app.reconnectDelay * 2, 5000);
  };
}

function onMessage(msg) {
  switch (msg.type) {
    case 'welcome':
      setAssembly(msg.assembly);
      setLink(msg.link.connected, msg.link.detail);
      log(`console connected (${msg.server}); ${msg.link.detail}`);
      break;
    case 'link':
      setAssembly(msg.assembly);
      setLink(msg.connected, msg.detail);
      log(`link ${msg.connected ? 'up' : 'down'}: ${msg.detail}`, msg.connected ? '' : 'alarm');
      if (!msg.connected) raiseAlarm('link', msg.detail);
      break;
    case 'telemetry':
      showTelemetry(msg);
      break;
    case 'response': {
      const p = app.pending.get(msg.id);
      app.pending.delete(msg.id);
      const op = p ? p.op : 'request';
      if (msg.ok) {
        if (!p || !p.quiet) log(`${op} #${msg.id}: ok`);
      } else {
        log(`${op} #${msg.id} failed: ${msg.error.code}: ${msg.error.message}`, 'err');
        if (op === 'jog') jog.stopAll(`jog refused: ${msg.error.message}`);
      }
      if (p) p.resolve(msg);
      break;
    }
    case 'event': {
      const alarm = ABNORMAL.has(msg.kind) || ABNORMAL.has(msg.state);
      log(`${msg.kind}: ${msg.message}`, alarm ? 'alarm' : '');
      $('state-cause').textContent = msg.message;
      $('state-cause').title = msg.message;
      if (alarm) raiseAlarm(msg.kind === 'state' && msg.state ? msg.state : msg.kind, msg.message);
      if (msg.state) setState(msg.state);
      break;
    }
    default:
      log(`unexpected message from the console: ${JSON.stringify(msg).slice(0, 200)}`, 'err');
  }
}

// ---- banner, link, state ---------------------------------------------------

function setLink(connected, detail) {
  app.linkUp = connected;
  const e = $('link');
  e.textContent = detail;
  e.title = detail;
  e.className = connected ? 'link link-up' : 'link link-down';
  document.body.classList.toggle('stale', !connected);
  if (!connected) {
    setState('disconnected');
    jog.stopAll('the master link is down');
  }
  updateControls();
}

function setState(state) {
  if (app.state === state) return;
  app.state = state;
  const e = $('state');
  e.textContent = state;
  e.className = `state state-${state}`;
  const notice = $('notice');
  if (state === 'protective_stop') {
    notice.hidden = false;
    notice.className = 'notice';
    notice.textContent = 'Protective stop: the arm stopped and is held. Clear the cause, acknowledge the alarm, then press Reset. Nothing resumes by itself.';
  } else if (state === 'emergency_stop') {
    notice.hidden = false;
    notice.className = 'notice estopped';
    notice.textContent = 'EMERGENCY STOP: drives quick-stopped, brakes engaged. Release the e-stop, then Reset, then Enable.';
  } else if (state === 'fault') {
    notice.hidden = false;
    notice.className = 'notice';
    notice.textContent = 'Fault: see Alarms for the cause; Reset clears it once the cause is gone.';
  } else {
    notice.hidden = true;
  }
  if (state !== 'enabled' && state !== 'moving') jog.stopAll(null);
  updateControls();
}

// ---- assembly and readouts -------------------------------------------------

function setAssembly(assembly) {
  if (!assembly) return;
  const same = app.assembly && app.assembly.name === assembly.name && app.assembly.dof === assembly.dof;
  app.assembly = assembly;
  app.dof = assembly.dof;
  $('assembly').textContent = `${assembly.name}, ${assembly.dof} joints`;
  if (same) return;
  const names = assembly.joints.map((j, i) => j.name || `J${i + 1}`);
  // Joint rows.
  const rows = $('joint-rows');
  rows.textContent = '';
  names.forEach((name, i) => {
    rows.append(el('tr', { id: `joint-row-${i}` },
      el('th', { scope: 'row', id: `joint-name-${i}`, textContent: name }),
      el('td', { id: `joint-${i}`, className: 'num', textContent: '—' }),
      el('td', { id: `joint-tau-${i}`, className: 'num', textContent: '—' }),
      el('td', { id: `joint-ext-${i}`, className: 'num', textContent: '—' }),
      el('td', { id: `joint-drive-${i}`, textContent: '—' })));
  });
  // MoveJ fields.
  const fields = $('movej-joints');
  fields.textContent = '';
  assembly.joints.forEach((j, i) => {
    const input = el('input', { id: `movej-${i}`, type: 'number', step: 'any', value: '0', required: true });
    if (j.kind !== 'prismatic') {
      input.min = (j.lower * DEG).toFixed(1);
      input.max = (j.upper * DEG).toFixed(1);
    }
    fields.append(el('label', { id: `movej-field-${i}` }, el('span', { id: `movej-label-${i}`, textContent: `${names[i]} (${j.kind === 'prismatic' ? 'mm' : '°'})` }), input));
  });
  jog.build();
  buildForceBars(names);
  plots.setJoints(names);
  loadModel(names);
}

async function loadModel(names) {
  const r = await api('GET', '/api/urdf');
  if (!r.ok || typeof r.data !== 'string' || !r.data.includes('<robot')) {
    $('view-status').textContent = r.status === 404
      ? '3D view: this upper-hmi has no /api/urdf yet'
      : `3D view: ${apiError('GET /api/urdf', r)}`;
    return;
  }
  try {
    view.load(r.data, names);
    if (app.telemetry) view.setJoints(app.telemetry.joints.map((j) => j.q));
  } catch (e) {
    $('view-status').textContent = `3D view: the URDF could not be read: ${e.message}`;
  }
}

/** Sets an element's text only when it changed, so a steady readout costs the browser nothing. */
function setText(id, text) {
  const e = $(id);
  if (e && e.textContent !== text) e.textContent = text;
}

/** Readouts are redrawn at most this often (ms): ten a second is plenty for a person to read; the 3D view and plots see every sample. */
const READOUT_MS = 100;
let lastReadout = 0;

function showTelemetry(t) {
  app.telemetry = t;
  app.lastTelemetryAt = Date.now();
  document.body.classList.remove('stale');
  // A change of state shows the readouts at once, so they agree with the banner.
  const changed = t.state !== app.state;
  setState(t.state);
  const q = t.joints.map((j) => j.q);
  view.setJoints(q);
  const faults = t.faults.length ? t.faults.join('; ') : 'none';
  if (faults !== app.lastFaults) {
    if (t.faults.length) for (const f of t.faults) if (!app.lastFaults.includes(f)) raiseAlarm('fault', f);
    app.lastFaults = faults;
  }
  plots.push(t);
  // The ghost of a move's target disappears once the arm is there.
  if (app.ghostTarget && app.ghostTarget.every((v, i) => Math.abs(v - q[i]) < 0.01) && t.state !== 'moving') {
    app.ghostTarget = null;
    view.setGhost(null);
  }
  // A program or mode that changed state shows at once too, like the banner.
  const progKey = t.program ? `${t.program.state}|${t.program.index}|${t.program.count}|${t.program.name ?? ''}` : '';
  const modeKey = currentMode(t);
  const modeShown = `${modeKey}|${t.force?.setpoint_n ?? ''}`;
  const stepped = progKey !== app.programKey || modeShown !== app.modeShown;
  app.programKey = progKey;
  app.modeShown = modeShown;
  app.mode = modeKey;
  const now = performance.now();
  if (!changed && !stepped && now - lastReadout < READOUT_MS) return;
  lastReadout = now;
  if (stepped) {
    showProgram(t.program);
    showMode(modeKey, t);
    updateControls();
  }
  showFlangeForce(t.force);
  t.joints.forEach((j, i) => {
    const prismatic = app.assembly?.joints[i]?.kind === 'prismatic';
    setText(`joint-${i}`, prismatic ? fmt(j.q * 1000, 1) : fmt(j.q * DEG, 2));
    setText(`joint-tau-${i}`, fmt(j.tau, 2));
    setText(`joint-ext-${i}`, fmt(j.tau_ext, 2));
    setText(`joint-drive-${i}`, j.drive);
  });
  const [x, y, z] = t.tcp.position;
  const [a, b, g] = t.tcp.rpy;
  setText('tcp-x', fmt(x * 1000, 1));
  setText('tcp-y', fmt(y * 1000, 1));
  setText('tcp-z', fmt(z * 1000, 1));
  setText('tcp-a', fmt(a * DEG, 2));
  setText('tcp-b', fmt(b * DEG, 2));
  setText('tcp-g', fmt(g * DEG, 2));
  setText('telemetry-seq', `#${t.seq}`);
  setText('faults', faults);
  if (t.bus) {
    setText('bus-load', `${fmt(t.bus.load * 100, 1)} %`);
    setText('bus-joints', String(t.bus.joints_found));
    setText('bus-cycles', `${t.bus.master_cycles} / ${t.bus.master_misses}`);
    setText('bus-status', `0x${t.bus.status.toString(16).padStart(4, '0')} / 0x${t.bus.fault.toString(16).padStart(4, '0')}`);
  }
  if (!$('panel-force').hidden) updateForceBars(t);
}

// ---- program progress, mode and what the controls allow --------------------

/** Whether this browser's user may command the arm (a console without login may). */
function canOperate() {
  return !app.me || app.me.role !== 'viewer';
}

/** Enables a button or not, saying why not in its tooltip. */
function allow(id, on, why) {
  const b = $(id);
  if (b.disabled === !on && b.title === (on ? '' : why || '')) return;
  b.disabled = !on;
  b.title = on ? '' : why || '';
}

/** Sets each program and mode button's enabled state from the state, the program, the mode and the role. */
function updateControls() {
  const ctx = { canOperate: canOperate(), linkUp: app.linkUp, state: app.state, program: app.telemetry?.program ?? null, waypointCount: app.waypoints.length };
  const p = programControls(ctx);
  allow('btn-program-run', p.run, p.why.run);
  allow('btn-program-pause', p.pause, p.why.pause);
  allow('btn-program-resume', p.resume, p.why.resume);
  allow('btn-program-stop', p.stop, p.why.stop);
  setText('program-controls-why', p.run || p.pause || p.resume ? '' : `Run: ${p.why.run}`);
  const m = modeControls({ ...ctx, mode: app.mode });
  allow('btn-hand-guide', m.handGuide, m.why.handGuide);
  allow('btn-force-mode', m.force, m.why.force);
  allow('btn-position-mode', m.position, m.why.position);
  setText('mode-why', !m.handGuide ? `Hand guide, Force: ${m.why.handGuide}` : '');
}

/** The progress display and the highlighted waypoint, from the telemetry's program part. */
function showProgram(program) {
  const g = programProgress(program);
  setText('program-status', g.text);
  setText('program-run-name', program ? (program.name || '(unnamed)') : '—');
  setText('program-index', g.index === null ? '—' : `${g.index} of ${g.count}`);
  const state = $('program-state');
  state.textContent = g.state || '—';
  state.className = `program-state program-${g.state || 'none'}`;
  $('program-bar').value = g.fraction;
  const msg = $('program-message');
  msg.hidden = !g.message;
  msg.textContent = g.message ? `Ended: ${g.message}` : '';
  highlightWaypoint(program);
}

/** Marks the waypoint the running program moves to, when the editor holds that program. */
function highlightWaypoint(program) {
  const g = programProgress(program);
  const mine = editorShowsRun(program, $('program-name').value.trim(), app.waypoints.length);
  app.waypoints.forEach((_, i) => {
    const row = $(`wp-row-${i}`);
    if (!row) return;
    const on = mine && g.current === i;
    row.classList.toggle('current', on);
    if (on) row.setAttribute('aria-current', 'step');
    else row.removeAttribute('aria-current');
  });
}

/** The mode in the banner and on the force panel. */
function showMode(mode, t) {
  const name = MODE_NAMES[mode] || mode;
  const setpoint = mode === 'force' && Number.isFinite(t?.force?.setpoint_n) ? ` ${fmt(t.force.setpoint_n, 1)} N` : '';
  const banner = $('mode');
  banner.textContent = `${name}${setpoint}`;
  banner.className = `mode mode-${mode}`;
  setText('force-mode', `${name}${setpoint}`);
}

/** The flange wrench readouts. */
function showFlangeForce(force) {
  const w = wrenchSummary(force?.wrench);
  setText('flange-f', w ? fmt(w.force, 1) : '—');
  setText('flange-t', w ? fmt(w.torque, 2) : '—');
  for (const k of ['fx', 'fy', 'fz']) setText(`flange-${k}`, w ? fmt(w[k], 1) : '—');
  for (const k of ['tx', 'ty', 'tz']) setText(`flange-${k}`, w ? fmt(w[k], 2) : '—');
  setText('flange-setpoint', Number.isFinite(force?.setpoint_n) ? fmt(force.setpoint_n, 1) : '—');
}

function currentJoints() {
  if (!app.telemetry) {
    log('no telemetry yet: the current pose is not known', 'err');
    return null;
  }
  return app.telemetry.joints.map((j) => j.q);
}

function showGhost(q) {
  app.ghostTarget = q;
  view.setGhost($('view-ghost').checked ? q : null);
}

// ---- alarms ----------------------------------------------------------------

function raiseAlarm(kind, cause) {
  const alarm = { id: ++app.alarmSeq, time: new Date(), kind, cause, acked: false };
  app.alarms.unshift(alarm);
  const hist = $('alarm-history');
  hist.prepend(el('li', { className: 'alarm', textContent: `${alarm.time.toLocaleTimeString()}  ${kind}: ${cause}` }));
  while (hist.children.length > 500) hist.lastChild.remove();
  renderAlarms();
}

function ack(id) {
  for (const a of app.alarms) if (id === undefined || a.id === id) a.acked = true;
  const acked = app.alarms.filter((a) => a.acked);
  for (const a of acked) {
    $('alarm-history').prepend(el('li', { textContent: `${new Date().toLocaleTimeString()}  acknowledged: ${a.kind}: ${a.cause}` }));
  }
  app.alarms = app.alarms.filter((a) => !a.acked);
  renderAlarms();
}

function renderAlarms() {
  const body = $('alarm-list');
  body.textContent = '';
  for (const a of app.alarms) {
    const btn = el('button', { type: 'button', className: 'small', id: `btn-ack-${a.id}`, textContent: 'Acknowledge' });
    btn.addEventListener('click', () => ack(a.id));
    body.append(el('tr', { className: `alarm-row unacked${a.kind === 'emergency_stop' ? ' estop' : ''}`, id: `alarm-${a.id}` },
      el('td', { textContent: a.time.toLocaleTimeString() }),
      el('td', { className: 'alarm-kind', textContent: a.kind }),
      el('td', { className: 'alarm-cause', textContent: a.cause }),
      el('td', {}, btn)));
  }
  if (!app.alarms.length) body.append(el('tr', {}, el('td', { colSpan: 4, className: 'muted', textContent: 'no active alarms' })));
  const count = $('alarm-count');
  count.textContent = String(app.alarms.length);
  count.hidden = app.alarms.length === 0;
}

async function refreshAudit() {
  const r = await api('GET', '/api/audit?limit=100');
  const list = $('audit-list');
  list.textContent = '';
  if (!r.ok) { list.append(el('li', { className: 'err', textContent: apiError('GET /api/audit', r) })); return; }
  const entries = Array.isArray(r.data) ? r.data : (r.data?.entries || []);
  for (const e of entries) {
    const when = typeof e.time === 'number' ? new Date(e.time * 1000).toLocaleString() : String(e.time || '');
    const what = [e.kind, e.op].filter(Boolean).join(' ');
    const li = el('li', { textContent: `${when}  ${e.user || '(unknown)'}  ${what}  ${e.outcome || (e.ok ? 'ok' : '')}` });
    if (e.ok === false) li.className = 'err';
    list.append(li);
  }
  if (!entries.length) list.append(el('li', { className: 'muted', textContent: 'the audit log is empty' }));
}

// ---- jog -------------------------------------------------------------------

const jog = {
  timer: null,
  held: null,

  frame() { return $('jog-frame').value; },

  build() {
    const host = $('jog-axes');
    host.textContent = '';
    const frame = this.frame();
    const names = frame === 'joint'
      ? (app.assembly ? app.assembly.joints.map((j, i) => j.name || `J${i + 1}`) : [])
      : CARTESIAN_AXES;
    names.forEach((name, axis) => {
      const minus = el('button', { type: 'button', id: `jog-minus-${axis}`, textContent: '−', title: `Jog ${name} negative` });
      const plus = el('button', { type: 'button', id: `jog-plus-${axis}`, textContent: '+', title: `Jog ${name} positive` });
      minus.setAttribute('aria-label', `Jog ${name} negative (hold)`);
      plus.setAttribute('aria-label', `Jog ${name} positive (hold)`);
      for (const [b, dir] of [[minus, -1], [plus, 1]]) this.bind(b, axis, dir);
      host.append(el('div', { className: 'jog-axis' }, el('span', { className: 'name', textContent: name }), minus, plus));
    });
  },

  bind(button, axis, dir) {
    const start = (ev) => {
      ev.preventDefault();
      if (Number($('jog-step').value) > 0) { this.step(axis, dir); return; }
      this.start(button, axis, dir);
    };
    const stop = () => { if (this.held && this.held.button === button) this.stopAll(null); };
    button.addEventListener('pointerdown', (ev) => { if (ev.button === 0) { button.setPointerCapture?.(ev.pointerId); start(ev); } });
    button.addEventListener('pointerup', stop);
    button.addEventListener('pointercancel', stop);
    button.addEventListener('lostpointercapture', stop);
    button.addEventListener('keydown', (ev) => {
      if ((ev.key === ' ' || ev.key === 'Enter') && !ev.repeat) start(ev);
      else if (ev.key === ' ' || ev.key === 'Enter') ev.preventDefault();
    });
    button.addEventListener('keyup', (ev) => { if (ev.key === ' ' || ev.key === 'Enter') stop(); });
    button.addEventListener('blur', stop);
    button.addEventListener('contextmenu', (ev) => ev.preventDefault());
  },

  speed() { return Number($('jog-speed').value) / 100; },

  start(button, axis, dir) {
    this.stopAll(null);
    const frame = this.frame();
    this.held = { button, axis, dir, frame };
    button.classList.add('held');
    const renew = () => send('jog', { frame, axis, speed: dir * this.speed(), ttl_ms: JOG_TTL_MS });
    renew();
    this.timer = setInterval(renew, JOG_RENEW_MS);
  },

  /** Stops a held jog at once (a zero-speed jog); the ttl stops it anyway if this is lost. */
  stopAll(why) {
    if (!this.held) return;
    const { frame, axis, button } = this.held;
    clearInterval(this.timer);
    this.timer = null;
    this.held = null;
    button.classList.remove('held');
    if (app.socket && app.socket.readyState === WebSocket.OPEN) send('jog', { frame, axis, speed: 0, ttl_ms: 1 });
    if (why) log(`jog stopped: ${why}`);
  },

  /** One step: a MoveJ by the step in degrees, or a MoveL by the step in mm or degrees. */
  step(axis, dir) {
    const step = Number($('jog-step').value) * dir;
    const frame = this.frame();
    const speed = Math.max(0.01, this.speed());
    if (frame === 'joint') {
      const q = currentJoints();
      if (!q) return;
      const prismatic = app.assembly?.joints[axis]?.kind === 'prismatic';
      q[axis] += prismatic ? step / 1000 : step / DEG;
      showGhost(q);
      send('move_j', { target: q, speed });
    } else {
      if (!app.telemetry) { log('no telemetry yet: the current pose is not known', 'err'); return; }
      const target = stepPose(app.telemetry.tcp, frame, axis, axis < 3 ? step / 1000 : step / DEG);
      send('move_l', { target, speed: 0.05 * speed / 0.2 });
    }
  },
};

// ---- moves -----------------------------------------------------------------

function readMoveJ() {
  const target = [];
  for (let i = 0; i < app.dof; i++) {
    const input = $(`movej-${i}`);
    const v = Number.parseFloat(input.value);
    const j = app.assembly?.joints[i];
    if (!Number.isFinite(v)) {
      log(`MoveJ not sent: joint ${i + 1} needs a value`, 'err');
      input.focus();
      return null;
    }
    if (j && j.kind !== 'prismatic' && (v < j.lower * DEG - 1e-9 || v > j.upper * DEG + 1e-9)) {
      log(`MoveJ not sent: ${j.name} target ${v}° is outside its limits [${(j.lower * DEG).toFixed(1)}°, ${(j.upper * DEG).toFixed(1)}°]`, 'err');
      input.focus();
      return null;
    }
    target.push(j && j.kind === 'prismatic' ? v / 1000 : v / DEG);
  }
  return target;
}

function readSpeed(id, max) {
  const speed = Number.parseFloat($(id).value);
  if (!(speed > 0 && speed <= max)) {
    log(`not sent: speed must be in (0, ${max}]`, 'err');
    $(id).focus();
    return null;
  }
  return speed;
}

function moveJ(ev) {
  ev.preventDefault();
  const target = readMoveJ();
  const speed = target && readSpeed('movej-speed', 1);
  if (!target || !speed) return;
  showGhost(target);
  send('move_j', { target, speed });
}

function fillMoveJ(q) {
  q.forEach((v, i) => {
    const input = $(`movej-${i}`);
    if (!input) return;
    const prismatic = app.assembly?.joints[i]?.kind === 'prismatic';
    input.value = prismatic ? (v * 1000).toFixed(1) : (v * DEG).toFixed(2);
  });
}

function readPose() {
  const ids = ['x', 'y', 'z', 'a', 'b', 'g'];
  const v = ids.map((k) => Number.parseFloat($(`movel-${k}`).value));
  const bad = v.findIndex((x) => !Number.isFinite(x));
  if (bad >= 0) {
    log(`pose not sent: ${ids[bad]} needs a number`, 'err');
    $(`movel-${ids[bad]}`).focus();
    return null;
  }
  return { position: v.slice(0, 3).map((x) => x / 1000), rpy: v.slice(3).map((x) => x / DEG) };
}

function fillPose(p) {
  const [x, y, z] = p.position;
  const [a, b, g] = p.rpy;
  $('movel-x').value = (x * 1000).toFixed(1);
  $('movel-y').value = (y * 1000).toFixed(1);
  $('movel-z').value = (z * 1000).toFixed(1);
  $('movel-a').value = (a * DEG).toFixed(2);
  $('movel-b').value = (b * DEG).toFixed(2);
  $('movel-g').value = (g * DEG).toFixed(2);
}

function moveL(ev) {
  ev.preventDefault();
  const target = readPose();
  const kind = $('movel-kind').value;
  const speed = target && readSpeed('movel-speed', kind === 'move_p' ? 1 : 2);
  if (!target || !speed) return;
  send(kind, { target, speed });
}

async function ikPreview() {
  const target = readPose();
  if (!target) return;
  const host = $('ik-result');
  host.textContent = 'solving…';
  const r = await send('ik', { target });
  host.textContent = '';
  if (!r.ok) {
    host.append(el('p', { className: 'err', textContent: `no solution: ${r.error.code}: ${r.error.message}` }));
    return;
  }
  const solutions = r.result?.solutions || [];
  host.append(el('p', { textContent: `${solutions.length} solution(s)${r.result?.solver ? ` from the ${r.result.solver} solver` : ''}; nearest the current pose first. Preview one, then move to it.` }));
  const list = el('ol', { id: 'ik-solutions' });
  solutions.forEach((s, k) => {
    const q = s.joints || s.q || s;
    const text = q.map((v) => `${(v * DEG).toFixed(1)}°`).join(', ');
    const flags = s.within_limits === false ? ' (outside joint limits)' : '';
    const pick = el('button', { type: 'button', className: 'small', id: `ik-pick-${k}`, textContent: 'Preview' });
    const move = el('button', { type: 'button', className: 'small', id: `ik-move-${k}`, textContent: 'MoveJ here' });
    move.disabled = s.within_limits === false;
    const li = el('li', { id: `ik-solution-${k}` }, `${text}${flags} `, pick, move);
    pick.addEventListener('click', () => {
      for (const other of list.children) other.classList.remove('picked');
      li.classList.add('picked');
      showGhost(q);
      fillMoveJ(q);
    });
    move.addEventListener('click', () => {
      showGhost(q);
      fillMoveJ(q);
      send('move_j', { target: q, speed: Number.parseFloat($('movej-speed').value) || 0.25 });
    });
    list.append(li);
  });
  host.append(list);
}

// ---- programs --------------------------------------------------------------

function waypointText(w) {
  if (w.move === 'move_j') return w.target.map((v) => (v * DEG).toFixed(2)).join(', ');
  const p = w.target.position.map((v) => (v * 1000).toFixed(1));
  const r = w.target.rpy.map((v) => (v * DEG).toFixed(2));
  return [...p, ...r].join(', ');
}

function parseWaypointText(move, text) {
  const v = text.split(',').map((s) => Number.parseFloat(s.trim()));
  if (v.some((x) => !Number.isFinite(x))) throw new Error('every value must be a number, comma separated');
  if (move === 'move_j') {
    if (v.length !== app.dof) throw new Error(`a MoveJ needs ${app.dof} joint angles in degrees`);
    return v.map((x) => x / DEG);
  }
  if (v.length !== 6) throw new Error('a pose needs x, y, z (mm), α, β, γ (°)');
  return { position: v.slice(0, 3).map((x) => x / 1000), rpy: v.slice(3).map((x) => x / DEG) };
}

function renderWaypoints() {
  const body = $('waypoints');
  body.textContent = '';
  app.waypoints.forEach((w, i) => {
    const move = el('select', { id: `wp-move-${i}` }, ...['move_j', 'move_l', 'move_p'].map((m) => el('option', { value: m, textContent: m, selected: m === w.move })));
    move.setAttribute('aria-label', `waypoint ${i + 1} move`);
    const target = el('input', { id: `wp-target-${i}`, type: 'text', value: waypointText(w) });
    target.setAttribute('aria-label', `waypoint ${i + 1} target (${w.move === 'move_j' ? '°' : 'mm, °'})`);
    const speed = el('input', { id: `wp-speed-${i}`, type: 'number', step: 'any', min: '0.001', value: String(w.speed ?? 0.25) });
    speed.setAttribute('aria-label', `waypoint ${i + 1} speed`);
    const up = el('button', { type: 'button', className: 'small', id: `wp-up-${i}`, textContent: '↑', title: 'Move up' });
    const down = el('button', { type: 'button', className: 'small', id: `wp-down-${i}`, textContent: '↓', title: 'Move down' });
    const del = el('button', { type: 'button', className: 'small', id: `wp-del-${i}`, textContent: '✕', title: 'Delete' });
    up.setAttribute('aria-label', `move waypoint ${i + 1} up`);
    down.setAttribute('aria-label', `move waypoint ${i + 1} down`);
    del.setAttribute('aria-label', `delete waypoint ${i + 1}`);
    const changed = () => {
      try {
        const m = move.value;
        if ((m === 'move_j') !== (w.move === 'move_j')) throw new Error('change the target too: teach the waypoint again for another kind');
        app.waypoints[i] = { move: m, target: parseWaypointText(m, target.value), speed: Number.parseFloat(speed.value) };
        target.setCustomValidity('');
      } catch (e) {
        target.setCustomValidity(e.message);
        log(`waypoint ${i + 1} not changed: ${e.message}`, 'err');
        move.value = w.move;
      }
    };
    move.addEventListener('change', changed);
    target.addEventListener('change', changed);
    speed.addEventListener('change', changed);
    up.addEventListener('click', () => { if (i > 0) { [app.waypoints[i - 1], app.waypoints[i]] = [app.waypoints[i], app.waypoints[i - 1]]; renderWaypoints(); } });
    down.addEventListener('click', () => { if (i < app.waypoints.length - 1) { [app.waypoints[i + 1], app.waypoints[i]] = [app.waypoints[i], app.waypoints[i + 1]]; renderWaypoints(); } });
    del.addEventListener('click', () => { app.waypoints.splice(i, 1); renderWaypoints(); });
    body.append(el('tr', { id: `wp-row-${i}` }, el('td', { textContent: String(i + 1) }), el('td', {}, move), el('td', {}, target), el('td', {}, speed), el('td', {}, up, down, del)));
  });
  if (!app.waypoints.length) body.append(el('tr', {}, el('td', { colSpan: 5, className: 'muted', textContent: 'no waypoints: move the arm and press Teach' })));
  highlightWaypoint(app.telemetry?.program ?? null);
  updateControls();
}

function teach() {
  if (!app.telemetry) { log('cannot teach: no telemetry yet', 'err'); return; }
  const move = $('teach-kind').value;
  const speed = Number.parseFloat($('teach-speed').value);
  if (!(speed > 0)) { log('cannot teach: speed must be positive', 'err'); return; }
  const target = move === 'move_j' ? app.telemetry.joints.map((j) => j.q) : { position: [...app.telemetry.tcp.position], rpy: [...app.telemetry.tcp.rpy] };
  app.waypoints.push({ move, target, speed });
  renderWaypoints();
  log(`taught waypoint ${app.waypoints.length} (${move})`);
}

function programName() {
  const name = $('program-name').value.trim();
  if (!/^[A-Za-z0-9_.-]+$/.test(name)) {
    log('program name: letters, digits, "_", "." and "-" only', 'err');
    $('program-name').focus();
    return null;
  }
  return name;
}

async function refreshPrograms(select) {
  const r = await api('GET', '/api/programs');
  if (!r.ok) { log(apiError('GET /api/programs', r), 'err'); return; }
  const names = (Array.isArray(r.data) ? r.data : (r.data?.programs || [])).map((p) => (typeof p === 'string' ? p : p.name));
  const list = $('program-list');
  list.textContent = '';
  list.append(el('option', { value: '', textContent: names.length ? '— choose —' : 'none saved' }));
  for (const n of names) list.append(el('option', { value: n, textContent: n, selected: n === select }));
}

async function saveProgram() {
  const name = programName();
  if (!name) return;
  if (!app.waypoints.length) { log('nothing to save: teach a waypoint first', 'err'); return; }
  const r = await api('PUT', `/api/programs/${encodeURIComponent(name)}`, { waypoints: app.waypoints });
  if (!r.ok) { log(apiError(`saving program ${name}`, r), 'err'); return; }
  log(`program ${name} saved (${app.waypoints.length} waypoints)`);
  refreshPrograms(name);
}

async function loadProgram() {
  const name = $('program-list').value || programName();
  if (!name) return;
  const r = await api('GET', `/api/programs/${encodeURIComponent(name)}`);
  if (!r.ok) { log(apiError(`loading program ${name}`, r), 'err'); return; }
  app.waypoints = r.data.waypoints || r.data.program?.waypoints || [];
  $('program-name').value = name;
  renderWaypoints();
  log(`program ${name} loaded (${app.waypoints.length} waypoints)`);
}

async function deleteProgram() {
  const name = $('program-list').value || programName();
  if (!name) return;
  if (!confirm(`Delete program ${name}?`)) return;
  const r = await api('DELETE', `/api/programs/${encodeURIComponent(name)}`);
  if (!r.ok) { log(apiError(`deleting program ${name}`, r), 'err'); return; }
  log(`program ${name} deleted`);
  refreshPrograms();
}

async function runProgram() {
  if (!app.waypoints.length) { log('nothing to run: teach or load waypoints first', 'err'); return; }
  const name = $('program-name').value.trim();
  const args = { waypoints: app.waypoints };
  if (name) args.name = name;
  setText('program-status', `${name ? `${name}: ` : ''}sent to the master (${app.waypoints.length} waypoints)…`);
  const r = await send('run_program', args);
  if (!r.ok) setText('program-status', `not run: ${r.error.code}: ${r.error.message}`);
}

/** Pause, Resume or Stop; the progress display follows the telemetry, a refusal is shown there too. */
async function programCommand(op) {
  const r = await send(op);
  if (!r.ok) setText('program-status', `${op} refused: ${r.error.code}: ${r.error.message}`);
}

// ---- force -----------------------------------------------------------------

function buildForceBars(names) {
  const host = $('force-bars');
  host.textContent = '';
  names.forEach((n, i) => host.append(el('div', { className: 'bar' },
    el('span', { textContent: n }),
    el('div', { className: 'track' }, el('div', { className: 'fill', id: `force-fill-${i}` })),
    el('output', { className: 'num', id: `force-value-${i}`, textContent: '—' }))));
}

function updateForceBars(t) {
  let sum = 0;
  t.joints.forEach((j, i) => {
    const fill = $(`force-fill-${i}`);
    if (!fill) return;
    const full = Math.max(1, (app.assembly?.joints[i]?.rated_torque || 10) * 0.2);
    const frac = Math.max(-1, Math.min(1, j.tau_ext / full));
    fill.style.left = `${50 + Math.min(0, frac) * 50}%`;
    fill.style.width = `${Math.abs(frac) * 50}%`;
    $(`force-value-${i}`).textContent = fmt(j.tau_ext, 2);
    sum += j.tau_ext * j.tau_ext;
  });
  $('force-norm').textContent = fmt(Math.sqrt(sum), 2);
}

/** The parameter fields of both modes, labelled with their units and filled with their defaults. */
function buildModeFields() {
  for (const [host, spec] of [['hg-fields', HAND_GUIDE_PARAMS], ['force-fields', FORCE_PARAMS]]) {
    const fields = $(host);
    fields.textContent = '';
    for (const p of spec) {
      const input = el('input', { id: p.id, name: p.key, type: 'number', step: 'any', min: '0', value: String(p.value), inputMode: 'decimal' });
      fields.append(el('label', {}, el('span', { textContent: `${p.label} (${p.unit})` }), input));
    }
  }
}

/** Sends set_mode for `mode` with the panel's parameters; a field that is not a number is named and nothing is sent. */
async function setMode(mode) {
  const spec = mode === 'hand_guide' ? HAND_GUIDE_PARAMS : mode === 'force' ? FORCE_PARAMS : [];
  let args;
  try {
    args = modeArgs(mode, Object.fromEntries(spec.map((p) => [p.key, $(p.id).value])));
    for (const p of spec) $(p.id).setCustomValidity('');
  } catch (e) {
    log(`mode not set: ${e.message}`, 'err');
    setText('mode-why', `not sent: ${e.message}`);
    const bad = spec.find((p) => e.message.startsWith(p.label));
    if (bad) { $(bad.id).setCustomValidity(e.message); $(bad.id).focus(); }
    return;
  }
  const r = await send('set_mode', args);
  if (!r.ok) setText('mode-why', `set_mode ${mode} refused: ${r.error.code}: ${r.error.message}`);
}

// ---- assembly builder ------------------------------------------------------

async function initBuilder() {
  const [cat, asm] = await Promise.all([api('GET', '/api/catalog'), api('GET', '/api/assemblies')]);
  const select = $('builder-module');
  select.textContent = '';
  if (!cat.ok) {
    $('builder-result').textContent = apiError('GET /api/catalog', cat);
  } else {
    app.catalog = cat.data;
    const sizes = Object.keys(cat.data.joints || {}).length ? Object.keys(cat.data.joints) : (cat.data.joint_sizes || []).map((s) => s.name || s);
    const links = Array.isArray(cat.data.links) ? cat.data.links.map((l) => l.name || l) : Object.keys(cat.data.links || cat.data.link || {});
    for (const kind of cat.data.joint_kinds || ['rotary', 'swing']) {
      for (const s of sizes) select.append(el('option', { value: JSON.stringify({ joint: kind, size: s }), textContent: `joint: ${kind} ${s}` }));
    }
    for (const l of links) select.append(el('option', { value: JSON.stringify({ link: l }), textContent: `link: ${l}` }));
  }
  if (asm.ok) {
    const base = $('builder-base');
    const items = Array.isArray(asm.data) ? asm.data : (asm.data?.assemblies || []);
    for (const a of items) {
      const name = typeof a === 'string' ? a : a.name;
      const opt = el('option', { value: name, textContent: name });
      opt.dataset.modules = JSON.stringify(a.assembly?.modules || a.modules || []);
      base.append(opt);
    }
  }
  renderModules();
}

function renderModules() {
  const list = $('builder-modules');
  list.textContent = '';
  app.builderModules.forEach((m, i) => {
    const text = m.joint ? `${m.joint} ${m.size}${m.name ? ` (${m.name})` : ''}` : `link ${m.link}`;
    const extra = ['l_mm', 'h_mm', 'theta_deg', 'beta_deg'].filter((k) => m[k]).map((k) => `${k}=${m[k]}`).join(' ');
    const up = el('button', { type: 'button', className: 'small', id: `builder-up-${i}`, textContent: '↑' });
    const down = el('button', { type: 'button', className: 'small', id: `builder-down-${i}`, textContent: '↓' });
    const del = el('button', { type: 'button', className: 'small', id: `builder-del-${i}`, textContent: '✕' });
    up.setAttribute('aria-label', `move module ${i + 1} up`);
    down.setAttribute('aria-label', `move module ${i + 1} down`);
    del.setAttribute('aria-label', `remove module ${i + 1}`);
    const swap = (a, b) => { if (b < 0 || b >= app.builderModules.length) return; [app.builderModules[a], app.builderModules[b]] = [app.builderModules[b], app.builderModules[a]]; renderModules(); };
    up.addEventListener('click', () => swap(i, i - 1));
    down.addEventListener('click', () => swap(i, i + 1));
    del.addEventListener('click', () => { app.builderModules.splice(i, 1); renderModules(); });
    list.append(el('li', { id: `builder-module-${i}` }, `${text} ${extra}`, up, down, del));
  });
}

function addModule() {
  const v = $('builder-module').value;
  if (!v) { log('no module to add: the catalog did not load', 'err'); return; }
  const m = JSON.parse(v);
  const num = (id) => Number.parseFloat($(id).value) || 0;
  if (num('builder-l')) m.l_mm = num('builder-l');
  if (num('builder-h')) m.h_mm = num('builder-h');
  if (m.link) {
    if (num('builder-theta')) m.theta_deg = num('builder-theta');
    if (num('builder-beta')) m.beta_deg = num('builder-beta');
  } else {
    m.name = `j${app.builderModules.filter((x) => x.joint).length + 1}`;
    m.lower = -180;
    m.upper = 180;
  }
  app.builderModules.push(m);
  renderModules();
}

function builderAssembly() {
  return { name: $('builder-name').value.trim() || 'my-arm', payload_kg: 1.0, modules: app.builderModules };
}

/** Joint angles for the builder's FK (rad), from the degrees field; zeros when empty. */
function builderJoints() {
  const count = app.builderModules.filter((m) => m.joint).length;
  const text = $('builder-q').value.trim();
  const q = text ? text.split(',').map((x) => Number.parseFloat(x) / DEG) : new Array(count).fill(0);
  if (q.length !== count || q.some((v) => !Number.isFinite(v))) {
    $('builder-result').textContent = `FK needs ${count} joint angles in degrees, comma separated`;
    return null;
  }
  return q;
}

/** One builder call; the answer, or null after saying what went wrong. */
async function builderCall(what) {
  if (!app.builderModules.length) { $('builder-result').textContent = 'add modules first (or start from an assembly)'; return null; }
  const assembly = builderAssembly();
  let body = assembly;
  if (what === 'fk' || what === 'ik') {
    const joints = builderJoints();
    if (!joints) return null;
    body = { assembly, joints };
  }
  if (what === 'ik') {
    // IK of the pose FK gives for the angles: every solution that reaches it.
    const fk = await api('POST', '/api/builder/fk', body);
    if (!fk.ok) { $('builder-result').textContent = apiError('FK', fk); return null; }
    body = { assembly, target: { position: fk.data.position, rpy: fk.data.rpy } };
  }
  const r = await api('POST', `/api/builder/${what}`, body);
  if (!r.ok) { $('builder-result').textContent = apiError(`builder ${what}`, r); return null; }
  return r;
}

const poseText = (p) => `x ${(p.position[0] * 1000).toFixed(1)}, y ${(p.position[1] * 1000).toFixed(1)}, z ${(p.position[2] * 1000).toFixed(1)} mm; `
  + `α ${(p.rpy[0] * DEG).toFixed(2)}, β ${(p.rpy[1] * DEG).toFixed(2)}, γ ${(p.rpy[2] * DEG).toFixed(2)}°`;

async function builderAction(what) {
  const r = await builderCall(what === 'view' ? 'urdf' : what);
  if (!r) return;
  const out = $('builder-result');
  if (what === 'view') {
    try {
      builderView.load(typeof r.data === 'string' ? r.data : r.data.urdf, []);
      const q = builderJoints();
      if (q) builderView.setJoints(q);
      out.textContent = `shown in 3D: ${builderView.jointNames.length} joints (drag to orbit)`;
    } catch (e) {
      out.textContent = `the URDF could not be shown: ${e.message}`;
    }
    return;
  }
  if (what === 'export') {
    const text = typeof r.data === 'string' ? r.data : JSON.stringify(r.data, null, 2);
    download(`${builderAssembly().name}.toml`, text, 'application/toml');
    out.textContent = text;
    return;
  }
  if (what === 'check') {
    out.textContent = r.data.valid
      ? `valid: ${r.data.dof} joints (${(r.data.joints || []).map((j) => j.name).join(', ')})`
      : `not valid: ${(r.data.errors || []).join('; ')}`;
    return;
  }
  if (what === 'fk') {
    out.textContent = `flange: ${poseText(r.data)}${r.data.within_limits === false ? ' (outside the joint limits)' : ''}`;
    const q = builderJoints();
    if (q && builderView.robot) builderView.setJoints(q);
    return;
  }
  if (what === 'ik') {
    const sols = r.data.solutions || [];
    out.textContent = `${sols.length} IK solution(s) (${r.data.solver || 'solver'}):\n`
      + sols.map((x, k) => `${k + 1}. ${(x.q || x.joints).map((v) => (v * DEG).toFixed(2)).join(', ')}°${x.within_limits === false ? ' (outside limits)' : ''}`).join('\n');
    return;
  }
  out.textContent = typeof r.data === 'string' ? r.data : JSON.stringify(r.data, null, 2);
}

function download(name, text, type) {
  const a = el('a', { href: URL.createObjectURL(new Blob([text], { type })), download: name });
  document.body.append(a);
  a.click();
  a.remove();
  // The browser reads the blob after the click, later on a loaded machine: free it a minute on.
  setTimeout(() => URL.revokeObjectURL(a.href), 60000);
}

// ---- simulator -------------------------------------------------------------

async function initSim() {
  const r = await api('GET', '/api/sim');
  app.simConfigured = r.ok && (r.data === true || r.data?.configured === true);
  $('tab-sim').hidden = !app.simConfigured;
  if (app.simConfigured) {
    refreshSim();
    setInterval(refreshSim, 2000);
  }
}

async function refreshSim() {
  const r = await api('GET', '/api/sim/state');
  if (!r.ok) { $('sim-state').textContent = apiError('GET /api/sim/state', r); return; }
  const s = r.data;
  view.setObstacles(s.obstacles);
  const list = $('sim-obstacles');
  list.textContent = '';
  for (const o of s.obstacles || []) {
    const del = el('button', { type: 'button', className: 'small', id: `sim-obstacle-del-${o.id}`, textContent: 'Remove' });
    del.addEventListener('click', async () => {
      const d = await api('DELETE', `/api/sim/obstacles/${o.id}`);
      if (!d.ok) log(apiError('removing the obstacle', d), 'err');
      refreshSim();
    });
    const desc = o.obstacle.kind === 'plane' ? `plane through z = ${(o.obstacle.point[2] * 1000).toFixed(0)} mm` : `box at ${o.obstacle.center.map((v) => (v * 1000).toFixed(0)).join(', ')} mm`;
    list.append(el('li', {}, `#${o.id} ${desc} `, del));
  }
  if (!(s.obstacles || []).length) list.append(el('li', { className: 'muted', textContent: 'no obstacles' }));
  const faults = (s.faults || []).map((f) => `${f.kind}${f.joint ? ` on joint ${f.joint}` : ''}${f.rate ? ` (rate ${f.rate})` : ''}`);
  $('sim-state').textContent = `simulated time ${fmt(s.time, 1)} s; faults: ${faults.join(', ') || 'none'}; forces acting: ${(s.forces || []).length}`;
}

async function simPost(path, body, what) {
  const r = await api('POST', path, body);
  if (!r.ok) log(apiError(what, r), 'err');
  else log(`${what}: done`);
  refreshSim();
}

// ---- users -----------------------------------------------------------------

async function refreshUsers() {
  const r = await api('GET', '/api/users');
  const body = $('users-table');
  body.textContent = '';
  if (!r.ok) { body.append(el('tr', {}, el('td', { colSpan: 4, className: 'err', textContent: apiError('GET /api/users', r) }))); return; }
  const users = Array.isArray(r.data) ? r.data : (r.data?.users || []);
  users.forEach((u, i) => {
    const name = u.user || u.name;
    const role = el('select', { id: `user-role-${i}` }, ...['viewer', 'operator', 'admin'].map((x) => el('option', { value: x, textContent: x, selected: x === u.role })));
    role.setAttribute('aria-label', `role of ${name}`);
    const pw = el('input', { id: `user-password-${i}`, type: 'password', autocomplete: 'new-password', placeholder: 'unchanged' });
    pw.setAttribute('aria-label', `new password for ${name}`);
    const save = el('button', { type: 'button', className: 'small', id: `btn-user-save-${i}`, textContent: 'Save' });
    const del = el('button', { type: 'button', className: 'small', id: `btn-user-delete-${i}`, textContent: 'Delete' });
    save.addEventListener('click', async () => {
      const change = { role: role.value };
      if (pw.value) change.password = pw.value;
      const s = await api('PUT', `/api/users/${encodeURIComponent(name)}`, change);
      log(s.ok ? `user ${name} saved` : apiError(`saving user ${name}`, s), s.ok ? '' : 'err');
      refreshUsers();
    });
    del.addEventListener('click', async () => {
      if (!confirm(`Delete user ${name}?`)) return;
      const d = await api('DELETE', `/api/users/${encodeURIComponent(name)}`);
      log(d.ok ? `user ${name} deleted` : apiError(`deleting user ${name}`, d), d.ok ? '' : 'err');
      refreshUsers();
    });
    body.append(el('tr', { id: `user-row-${i}` }, el('td', { textContent: name }), el('td', {}, role), el('td', {}, pw), el('td', {}, save, del)));
  });
}

async function addUser() {
  const user = $('new-user-name').value.trim();
  const password = $('new-user-password').value;
  const role = $('new-user-role').value;
  if (!user || !password) { log('a new user needs a name and a password', 'err'); return; }
  const r = await api('POST', '/api/users', { user, password, role });
  log(r.ok ? `user ${user} added as ${role}` : apiError(`adding user ${user}`, r), r.ok ? '' : 'err');
  if (r.ok) { $('new-user-name').value = ''; $('new-user-password').value = ''; }
  refreshUsers();
}

// ---- tabs ------------------------------------------------------------------

const TABS = ['operate', 'programs', 'force', 'alarms', 'plots', 'builder', 'sim', 'users'];

function showTab(name) {
  for (const t of TABS) {
    const on = t === name;
    $(`tab-${t}`).setAttribute('aria-selected', String(on));
    $(`tab-${t}`).tabIndex = on ? 0 : -1;
    $(`panel-${t}`).hidden = !on;
  }
  plots.show(name === 'plots');
  if (name === 'alarms') refreshAudit();
  if (name === 'programs') refreshPrograms();
  if (name === 'users') refreshUsers();
  if (name === 'builder' && !app.catalog) initBuilder();
  if (name === 'builder') builderView.resize();
  if (name === 'sim') refreshSim();
}

// ---- start -----------------------------------------------------------------

const view = new ArmView($('view3d'), (m) => { $('view-status').textContent = m; });
const builderView = new ArmView($('builder-view'), (m) => { $('builder-result').textContent = m; });
const plots = new Plots($);
// For tests and for anyone curious: what the 3D model shows now.
window.modarmView = { jointValues: () => view.jointValues(), ghostValues: () => view.ghostValues(), frames: () => view.frames };

async function whoAmI() {
  const r = await api('GET', '/api/me');
  if (r.status === 401) {
    location.assign('/login');
    return false;
  }
  if (r.ok && r.data && r.data.user) {
    app.me = r.data;
    $('user').textContent = `${r.data.user} (${r.data.role})`;
    document.body.classList.toggle('viewer', r.data.role === 'viewer');
    $('tab-users').hidden = r.data.role !== 'admin';
    if (r.data.role === 'viewer') {
      log('signed in as a viewer: you see everything; the arm refuses your commands');
    }
    updateControls();
  } else {
    $('user').textContent = 'no login on this console';
    $('btn-logout').hidden = true;
    log(`this upper-hmi has no login (GET /api/me answered ${r.status}): anyone who reaches it may command the arm`, 'err');
  }
  return true;
}

function wire() {
  const on = (id, ev, fn) => $(id).addEventListener(ev, fn);
  on('btn-enable', 'click', () => send('enable'));
  on('btn-disable', 'click', () => send('disable'));
  on('btn-stop', 'click', () => send('stop'));
  on('btn-reset', 'click', () => send('reset'));
  on('btn-alarm-reset', 'click', () => send('reset'));
  on('btn-estop-release', 'click', () => send('estop_release'));
  on('btn-home', 'click', () => send('home'));
  on('btn-estop', 'click', () => send('estop'));
  on('btn-logout', 'click', async () => { await api('POST', '/api/logout'); location.assign('/login'); });
  on('speed-override', 'input', () => { $('speed-override-value').textContent = `${$('speed-override').value} %`; });
  on('speed-override', 'change', () => send('set_speed_override', { value: Number($('speed-override').value) / 100 }));
  on('jog-speed', 'input', () => { $('jog-speed-value').textContent = `${$('jog-speed').value} %`; });
  on('jog-frame', 'change', () => { jog.stopAll(null); jog.build(); });
  on('movej-form', 'submit', moveJ);
  on('movej-form', 'input', () => { const q = readMoveJQuiet(); if (q) showGhost(q); });
  on('btn-movej-current', 'click', () => { const q = currentJoints(); if (q) fillMoveJ(q); });
  on('movel-form', 'submit', moveL);
  on('movel-kind', 'change', () => {
    const p = $('movel-kind').value === 'move_p';
    $('movel-speed-label').textContent = p ? 'Speed (fraction of limit)' : 'Speed (m/s)';
    $('movel-speed').value = p ? '0.25' : '0.05';
  });
  on('btn-movel-current', 'click', () => { if (app.telemetry) fillPose(app.telemetry.tcp); });
  on('btn-ik-preview', 'click', ikPreview);
  on('view-ghost', 'change', () => view.setGhost($('view-ghost').checked ? app.ghostTarget : null));
  on('btn-view-reset', 'click', () => view.resetView());
  // The 3D frame cap is this browser's choice, kept across visits.
  const fps = localStorage.getItem('modarm.viewFps');
  if (fps && [...$('view-fps').options].some((o) => o.value === fps)) $('view-fps').value = fps;
  view.setMaxFps(Number($('view-fps').value));
  on('view-fps', 'change', () => {
    localStorage.setItem('modarm.viewFps', $('view-fps').value);
    view.setMaxFps(Number($('view-fps').value));
  });
  on('btn-teach', 'click', teach);
  on('btn-program-new', 'click', () => { app.waypoints = []; renderWaypoints(); });
  on('btn-program-save', 'click', saveProgram);
  on('btn-program-load', 'click', loadProgram);
  on('btn-program-delete', 'click', deleteProgram);
  on('btn-program-run', 'click', runProgram);
  on('btn-program-pause', 'click', () => programCommand('pause_program'));
  on('btn-program-resume', 'click', () => programCommand('resume_program'));
  on('btn-program-stop', 'click', () => programCommand('stop'));
  on('program-name', 'input', () => highlightWaypoint(app.telemetry?.program ?? null));
  on('btn-hand-guide', 'click', () => setMode('hand_guide'));
  on('btn-force-mode', 'click', () => setMode('force'));
  on('btn-position-mode', 'click', () => setMode('position'));
  on('btn-ack-all', 'click', () => ack());
  on('btn-audit-refresh', 'click', refreshAudit);
  on('btn-plot-pause', 'click', () => {
    const paused = !plots.paused;
    plots.setPaused(paused);
    $('btn-plot-pause').textContent = paused ? 'Resume' : 'Pause';
    $('btn-plot-pause').setAttribute('aria-pressed', String(paused));
  });
  on('btn-plot-csv', 'click', () => download(`modarm-telemetry-${new Date().toISOString().replace(/[:.]/g, '-')}.csv`, plots.csv(), 'text/csv'));
  on('builder-base', 'change', () => {
    const opt = $('builder-base').selectedOptions[0];
    app.builderModules = opt && opt.dataset.modules ? JSON.parse(opt.dataset.modules) : [];
    if (opt && opt.value) $('builder-name').value = `${opt.value}-copy`;
    renderModules();
  });
  on('btn-builder-add', 'click', addModule);
  for (const w of ['check', 'view', 'fk', 'ik', 'export']) on(`btn-builder-${w}`, 'click', () => builderAction(w));
  on('btn-sim-push', 'click', () => {
    const f = ['sim-fx', 'sim-fy', 'sim-fz'].map((id) => Number.parseFloat($(id).value) || 0);
    simPost('/api/sim/force', { link: 'flange', force: f, torque: [0, 0, 0], duration_s: Number.parseFloat($('sim-duration').value) || 1 }, 'push');
  });
  on('btn-sim-table', 'click', () => {
    const z = (Number.parseFloat($('sim-table-z').value) || 0) / 1000;
    simPost('/api/sim/obstacles', { kind: 'plane', point: [0, 0, z], normal: [0, 0, 1], stiffness: 20000, damping: 200 }, 'table placed');
  });
  on('btn-sim-refresh', 'click', refreshSim);
  on('btn-sim-fault', 'click', () => {
    const kind = $('sim-fault-kind').value;
    const body = { joint: Number.parseInt($('sim-fault-joint').value, 10), kind };
    if (kind === 'can_drop' || kind === 'can_corrupt') { body.rate = Number.parseFloat($('sim-fault-rate').value); delete body.joint; }
    simPost('/api/sim/faults', body, `fault ${kind} injected`);
  });
  on('btn-sim-clear-faults', 'click', async () => {
    const r = await api('DELETE', '/api/sim/faults');
    log(r.ok ? 'simulator faults cleared' : apiError('clearing faults', r), r.ok ? '' : 'err');
    refreshSim();
  });
  on('btn-user-add', 'click', addUser);
  for (const t of TABS) on(`tab-${t}`, 'click', () => showTab(t));
  // Arrow keys move between tabs, as in any tab list.
  document.querySelector('.tabs').addEventListener('keydown', (ev) => {
    if (ev.key !== 'ArrowRight' && ev.key !== 'ArrowLeft') return;
    const shown = TABS.filter((t) => !$(`tab-${t}`).hidden);
    const at = shown.findIndex((t) => $(`tab-${t}`) === document.activeElement);
    if (at < 0) return;
    const next = shown[(at + (ev.key === 'ArrowRight' ? 1 : shown.length - 1)) % shown.length];
    showTab(next);
    $(`tab-${next}`).focus();
  });
  // The emergency stop answers Escape from anywhere on the page, inputs included.
  document.addEventListener('keydown', (ev) => {
    if (ev.key === 'Escape') {
      ev.preventDefault();
      jog.stopAll(null);
      send('estop');
    }
  });
  // A held jog stops when the page loses focus or is hidden.
  window.addEventListener('blur', () => jog.stopAll('the window lost focus'));
  document.addEventListener('visibilitychange', () => { if (document.hidden) jog.stopAll('the page was hidden'); });
  // Telemetry is 50 Hz; a second of silence on a live link means the readouts are not the arm's.
  setInterval(() => {
    if (app.linkUp && app.lastTelemetryAt && Date.now() - app.lastTelemetryAt > 1000) {
      document.body.classList.add('stale');
      $('telemetry-seq').textContent = `stale: no telemetry for ${((Date.now() - app.lastTelemetryAt) / 1000).toFixed(0)} s`;
      jog.stopAll('telemetry stopped');
    }
  }, 500);
}

function readMoveJQuiet() {
  const q = [];
  for (let i = 0; i < app.dof; i++) {
    const v = Number.parseFloat($(`movej-${i}`)?.value);
    if (!Number.isFinite(v)) return null;
    q.push(app.assembly?.joints[i]?.kind === 'prismatic' ? v / 1000 : v / DEG);
  }
  return q;
}

buildModeFields();
wire();
renderAlarms();
renderWaypoints();
jog.build();
whoAmI().then((ok) => {
  if (!ok) return;
  connect();
  initSim();
});
