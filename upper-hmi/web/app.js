// The console's behaviour: one WebSocket to upper-hmi, readouts from telemetry, commands as §2.1 requests.
"use strict";

const MAX_JOINTS = 8;
const DEG = 180 / Math.PI;
const ABNORMAL = new Set(["protective_stop", "emergency_stop", "fault"]);

let socket = null;
let nextId = 1;
let reconnectDelay = 250;
let dof = 6;
let lastJoints = null;
/** When the last telemetry arrived (ms), to notice a master that went quiet on a live link. */
let lastTelemetryAt = 0;
let linkUp = false;
/** Joint limits in degrees from the assembly, for checking a MoveJ before it is sent. */
let limits = [];
/** Requests sent and not yet answered: id → op, so the log can name what was answered. */
const pending = new Map();

const $ = (id) => document.getElementById(id);

function log(text, kind) {
  const li = document.createElement("li");
  if (kind) li.className = kind;
  li.textContent = `${new Date().toLocaleTimeString()}  ${text}`;
  const list = $("log");
  list.prepend(li);
  while (list.children.length > 200) list.lastChild.remove();
}

function setLink(connected, detail) {
  linkUp = connected;
  const el = $("link");
  el.textContent = detail;
  el.title = detail;
  el.className = connected ? "link link-up" : "link link-down";
  // Readouts from a lost link are history, not the arm's state: grey them out.
  document.body.classList.toggle("stale", !connected);
  if (!connected) setState("disconnected");
}

function setState(state) {
  const el = $("state");
  if (el.textContent === state) return;
  el.textContent = state;
  el.className = `state state-${state}`;
}

function setAssembly(assembly) {
  if (!assembly) return;
  dof = Math.min(assembly.dof, MAX_JOINTS);
  $("assembly").textContent = `${assembly.name}, ${assembly.dof} joints`;
  limits = assembly.joints.map((j) => (j.kind === "prismatic" ? null : { name: j.name, lower: j.lower * DEG, upper: j.upper * DEG }));
  for (let i = 0; i < MAX_JOINTS; i++) {
    const shown = i < dof;
    $(`joint-row-${i}`).hidden = !shown;
    $(`movej-field-${i}`).hidden = !shown;
    $(`movej-${i}`).required = shown;
    if (shown) {
      const j = assembly.joints[i];
      const name = j ? j.name : `J${i + 1}`;
      $(`joint-name-${i}`).textContent = name;
      $(`movej-label-${i}`).textContent = `${name} (°)`;
      if (j && j.kind !== "prismatic") {
        $(`movej-${i}`).min = (j.lower * DEG).toFixed(1);
        $(`movej-${i}`).max = (j.upper * DEG).toFixed(1);
      }
    }
  }
}

function showTelemetry(t) {
  lastTelemetryAt = Date.now();
  document.body.classList.remove("stale");
  setState(t.state);
  lastJoints = t.joints.map((j) => j.q);
  t.joints.forEach((j, i) => {
    if (i >= MAX_JOINTS) return;
    $(`joint-${i}`).textContent = (j.q * DEG).toFixed(2);
    $(`joint-tau-${i}`).textContent = j.tau.toFixed(2);
    $(`joint-drive-${i}`).textContent = j.drive;
  });
  const [x, y, z] = t.tcp.position;
  const [a, b, g] = t.tcp.rpy;
  $("tcp-x").textContent = (x * 1000).toFixed(1);
  $("tcp-y").textContent = (y * 1000).toFixed(1);
  $("tcp-z").textContent = (z * 1000).toFixed(1);
  $("tcp-a").textContent = (a * DEG).toFixed(2);
  $("tcp-b").textContent = (b * DEG).toFixed(2);
  $("tcp-g").textContent = (g * DEG).toFixed(2);
  $("telemetry-seq").textContent = `#${t.seq}`;
  $("faults").textContent = t.faults.length ? t.faults.join("; ") : "none";
}

function onMessage(msg) {
  switch (msg.type) {
    case "welcome":
      setAssembly(msg.assembly);
      setLink(msg.link.connected, msg.link.detail);
      log(`console connected (${msg.server}); ${msg.link.detail}`);
      break;
    case "link":
      setAssembly(msg.assembly);
      setLink(msg.connected, msg.detail);
      log(`link ${msg.connected ? "up" : "down"}: ${msg.detail}`, msg.connected ? "" : "alarm");
      break;
    case "telemetry":
      showTelemetry(msg);
      break;
    case "response": {
      const op = pending.get(msg.id) || "request";
      pending.delete(msg.id);
      if (msg.ok) log(`${op} #${msg.id}: ok`);
      else log(`${op} #${msg.id} failed: ${msg.error.code}: ${msg.error.message}`, "err");
      break;
    }
    case "event": {
      const alarm = ABNORMAL.has(msg.kind) || ABNORMAL.has(msg.state);
      log(`${msg.kind}: ${msg.message}`, alarm ? "alarm" : "");
      if (msg.state) setState(msg.state);
      break;
    }
    default:
      log(`unexpected message from the console: ${JSON.stringify(msg).slice(0, 200)}`, "err");
  }
}

function send(op, args) {
  if (!socket || socket.readyState !== WebSocket.OPEN) {
    log(`${op} not sent: the console is offline; wait for it to reconnect`, "err");
    return;
  }
  const id = nextId++;
  pending.set(id, op);
  socket.send(JSON.stringify({ type: "request", id, op, args: args || {} }));
}

function connect() {
  const scheme = location.protocol === "https:" ? "wss" : "ws";
  socket = new WebSocket(`${scheme}://${location.host}/ws`);
  socket.onopen = () => { reconnectDelay = 250; };
  socket.onmessage = (ev) => {
    try {
      onMessage(JSON.parse(ev.data));
    } catch (e) {
      log(`cannot read a console message: ${e}`, "err");
    }
  };
  socket.onclose = () => {
    // Requests in flight on this socket will never be answered here.
    for (const [id, op] of pending) log(`${op} #${id}: no answer, the console connection closed; check the state before retrying`, "err");
    pending.clear();
    setLink(false, "console offline: reconnecting to upper-hmi…");
    setTimeout(connect, reconnectDelay);
    reconnectDelay = Math.min(reconnectDelay * 2, 5000);
  };
}

function moveJ(ev) {
  ev.preventDefault();
  const target = [];
  for (let i = 0; i < dof; i++) {
    const deg = Number.parseFloat($(`movej-${i}`).value);
    if (!Number.isFinite(deg)) {
      log(`MoveJ not sent: joint ${i + 1} needs an angle in degrees`, "err");
      $(`movej-${i}`).focus();
      return;
    }
    const lim = limits[i];
    if (lim && (deg < lim.lower || deg > lim.upper)) {
      log(`MoveJ not sent: ${lim.name} target ${deg}° is outside its limits [${lim.lower.toFixed(1)}°, ${lim.upper.toFixed(1)}°]`, "err");
      $(`movej-${i}`).focus();
      return;
    }
    target.push(deg / DEG);
  }
  const speed = Number.parseFloat($("movej-speed").value);
  if (!(speed > 0 && speed <= 1)) {
    log("MoveJ not sent: speed must be a fraction in (0, 1]", "err");
    $("movej-speed").focus();
    return;
  }
  send("move_j", { target, speed });
}

function copyCurrent() {
  if (!lastJoints) {
    log("no telemetry yet: nothing to copy", "err");
    return;
  }
  lastJoints.slice(0, MAX_JOINTS).forEach((q, i) => { $(`movej-${i}`).value = (q * DEG).toFixed(2); });
}

function estop() {
  send("estop");
}

document.addEventListener("DOMContentLoaded", () => {
  $("btn-enable").addEventListener("click", () => send("enable"));
  $("btn-disable").addEventListener("click", () => send("disable"));
  $("btn-stop").addEventListener("click", () => send("stop"));
  $("btn-reset").addEventListener("click", () => send("reset"));
  $("btn-estop-release").addEventListener("click", () => send("estop_release"));
  $("btn-estop").addEventListener("click", estop);
  $("btn-movej-current").addEventListener("click", copyCurrent);
  $("movej-form").addEventListener("submit", moveJ);
  // The emergency stop answers Escape from anywhere on the page, inputs included.
  document.addEventListener("keydown", (ev) => {
    if (ev.key === "Escape") {
      ev.preventDefault();
      estop();
    }
  });
  // Telemetry is 50 Hz; a second of silence on a live link means the readouts are not the arm's.
  setInterval(() => {
    if (linkUp && lastTelemetryAt && Date.now() - lastTelemetryAt > 1000) {
      document.body.classList.add("stale");
      $("telemetry-seq").textContent = `stale: no telemetry for ${((Date.now() - lastTelemetryAt) / 1000).toFixed(0)} s`;
    }
  }, 500);
  connect();
});
