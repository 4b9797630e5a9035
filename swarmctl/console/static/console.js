// swarmctl operator console: the page's entry module (docs/console.md is the protocol).
import { MapView } from "./map.js";
import { VehicleTable, ACTIONS } from "./table.js";
import { EventLog } from "./events.js";
import { ReplayPlayer } from "./replay.js";
import { Trail } from "./trail.js";
import { takeToken, sendCommand } from "./commands.js";
import { PHASE_COLOURS } from "./phases.js";

const $ = (id) => document.getElementById(id);
const READ_ONLY_TITLE = "read-only: open the URL with the token printed by swarmctl fly";
const TABLE_PERIOD_MS = 250; // table and figures at most 4 Hz (smooth at 250 vehicles)

const state = {
  hello: null,
  mode: null,
  ids: [],
  vehicles: new Map(), // id -> vehicle (snapshot fields, plus north_m/east_m)
  trails: new Map(), // id -> Trail (live)
  snapshot: null,
  snapshots: 0,
  motions: 0,
  frameTime: null, // time_s of the newest snapshot or motion frame (live)
  lastFrame: null, // "snapshot" or "motion": which the page drew last (live)
  connected: false,
  token: takeToken(),
  tokenRefused: false,
  lastAck: null,
  lastError: null,
  player: null,
  shownEvents: 0,
  tableDirty: false,
  mapDirty: true,
};

// draw and table-update durations (ms), the last 120 of each: how smooth the page is
const perf = { draw: [], table: [] };
// animation frames: one asked for (pending), one running, the time of the last (drawing, below)
const frames = { asked: false, inFrame: false, last: performance.now() };
function timed(list, fn) {
  const t0 = performance.now();
  fn();
  list.push(performance.now() - t0);
  if (list.length > 120) list.shift();
}
function summary(list) {
  const n = list.length;
  return { n, mean_ms: n ? list.reduce((a, b) => a + b, 0) / n : null, max_ms: n ? Math.max(...list) : null };
}

const map = new MapView($("map"), () => redraw());
const table = new VehicleTable($("vehicles"), (action, vehicle) => command(action, vehicle), $("table-pane"));
const log = new EventLog($("events"));

// --- read-only view for tests and the curious -------------------------------------------
function vehiclesView() {
  const out = {};
  for (const [id, v] of state.vehicles) {
    out[id] = {
      north_m: v.north_m, east_m: v.east_m, altitude_m: v.altitude_m ?? null, phase: v.phase ?? null,
      system_id: v.system_id ?? null, armed: v.armed ?? null, mode: v.mode ?? null,
    };
  }
  return out;
}

Object.defineProperty(window, "swarmConsole", {
  value: Object.freeze({
    get mode() { return state.mode; },
    get ids() { return state.ids.slice(); },
    get connected() { return state.connected; },
    get readOnly() { return !authorised(); },
    get snapshots() { return state.snapshots; },
    get motions() { return state.motions; },
    get lastFrame() { return state.lastFrame; },
    get time_s() { return state.player ? state.player.t : state.frameTime; },
    get frame() { return state.player ? state.player.k + 1 : state.snapshots; },
    get frames() { return state.player ? state.player.T : null; },
    get playing() { return state.player ? state.player.playing : false; },
    get vehicles() { return vehiclesView(); },
    get scale() { return map.scale; },
    get perf() { return { draw: summary(perf.draw), table: summary(perf.table) }; },
    get lastAck() { return state.lastAck && { ...state.lastAck }; },
    get lastError() { return state.lastError && { ...state.lastError }; },
    get events() { return log.count; },
    screen(id) {
      const v = state.vehicles.get(id);
      return v ? map.toScreen(v.north_m, v.east_m) : null;
    },
  }),
  writable: false,
  configurable: false,
});

// --- status, figures, legend -------------------------------------------------------------
function setStatus(kind, text) {
  const el = $("status");
  el.dataset.state = kind;
  el.textContent = text;
}

function fmt(x, digits, unit = "") {
  return Number.isFinite(x) ? `${x.toFixed(digits)}${unit}` : "–";
}

function clock(s) {
  if (!Number.isFinite(s)) return "–";
  const tenths = Math.round(s * 10);
  const m = Math.floor(tenths / 600);
  return `${m}:${((tenths - 600 * m) / 10).toFixed(1).padStart(4, "0")}`;
}

const FIGURES = [
  ["phase", "flight phase"], ["time", "time"], ["elapsed", "elapsed"], ["vehicles", "airborne / all"],
  ["compactness", "compactness"], ["min_separation", "min separation"], ["waypoint", "waypoint"],
  ["target", "target N, E"], ["bad_packets", "bad packets"],
];
const figureCells = {};

function buildFigures() {
  const dl = $("figures");
  dl.textContent = "";
  for (const [key, label] of FIGURES) {
    const dt = document.createElement("dt");
    dt.textContent = label;
    const dd = document.createElement("dd");
    dd.dataset.figure = key;
    dd.textContent = "–";
    dl.append(dt, dd);
    figureCells[key] = dd;
  }
}

function setFigure(key, text) {
  const dd = figureCells[key];
  if (dd && dd.textContent !== text) dd.textContent = text;
}

const AIRBORNE = new Set(["taking_off", "entering", "flocking", "stale", "rejoining", "holding",
  "landing", "returning", "active"]);

function waypointText(index, count) {
  if (!Number.isInteger(index) || !Number.isInteger(count)) return "–";
  if (index >= count) return `done (${count})`;
  const wp = state.hello && state.hello.waypoints[index];
  return `${index + 1} / ${count}${wp && wp.name ? ` ${wp.name}` : ""}`;
}

// in a replay: above the ground when the altitude is recorded, else flocking (the trace's flag)
const isAirborne = (v) => {
  if (!state.player) return AIRBORNE.has(v.phase);
  return Number.isFinite(v.altitude_m) ? v.altitude_m > 0.3 : !!v.active;
};

function updateFigures() {
  let airborne = 0;
  for (const v of state.vehicles.values()) if (isAirborne(v)) airborne += 1;
  setFigure("vehicles", `${airborne} / ${state.ids.length}`);
  if (state.player) {
    const p = state.player;
    const tgt = p.target();
    setFigure("phase", p.playing ? `replay ×${p.speed}` : "replay, paused");
    setFigure("time", fmt(p.t, 1, " s"));
    setFigure("elapsed", clock(p.t - (p.T ? p.times[0] : 0)));
    setFigure("target", tgt ? `${tgt[0].toFixed(1)}, ${tgt[1].toFixed(1)} m` : "–");
    setFigure("min_separation", fmt(minSeparation(), 2, " m"));
    setFigure("compactness", "–");
    setFigure("waypoint", "–");
    setFigure("bad_packets", "–");
    return;
  }
  const s = state.snapshot;
  if (!s) return;
  setFigure("phase", s.phase ?? "–");
  setFigure("time", fmt(s.time_s, 1, " s"));
  setFigure("elapsed", clock(s.elapsed_s));
  setFigure("compactness", fmt(s.compactness_m, 2, " m"));
  setFigure("min_separation", fmt(s.min_separation_m, 2, " m"));
  setFigure("waypoint", waypointText(s.waypoint_index, s.waypoint_count));
  setFigure("target", s.target_ne_m ? `${s.target_ne_m[0].toFixed(1)}, ${s.target_ne_m[1].toFixed(1)} m` : "–");
  setFigure("bad_packets", Number.isFinite(s.bad_packets) ? String(s.bad_packets) : "–");
}

// closest pair (2-D) of the airborne vehicles: replay has no server figure for it
function minSeparation() {
  const pts = [];
  for (const v of state.vehicles.values()) if (isAirborne(v) && Number.isFinite(v.north_m)) pts.push(v);
  let best = Infinity;
  for (let i = 0; i < pts.length; i += 1) {
    for (let j = i + 1; j < pts.length; j += 1) {
      const d = Math.hypot(pts[i].north_m - pts[j].north_m, pts[i].east_m - pts[j].east_m);
      if (d < best) best = d;
    }
  }
  return best;
}

function buildLegend() {
  const seen = new Set();
  const el = $("legend");
  el.textContent = "";
  let names = Object.keys(PHASE_COLOURS).filter((p) => p !== "active" && p !== "inactive");
  if (state.player) {
    names = state.player.data.phase
      ? ["preflight", "taking_off", "flocking", "holding", "landing", "returning", "landed", "failed", "active"]
      : ["active", "inactive"];
  }
  for (const name of names) {
    const colour = PHASE_COLOURS[name];
    if (seen.has(name)) continue;
    seen.add(name);
    const item = document.createElement("span");
    const sw = document.createElement("i");
    sw.style.background = colour;
    item.append(sw, document.createTextNode(name.replace("_", " ")));
    el.append(item);
  }
}

// --- commands ----------------------------------------------------------------------------
function offered(action) {
  const c = state.hello && state.hello.commands;
  return !!(c && c.actions && c.actions.includes(action));
}

// a token is needed unless the server says otherwise (hello.commands.token_required false)
const authorised = () => !!state.token || (state.hello && state.hello.commands && state.hello.commands.token_required === false);

function commandTitle(action) {
  if (!state.hello || !state.hello.commands) return "replay: commands are disabled";
  if (!offered(action)) return `${action}: not offered by this server`;
  if (!authorised()) return READ_ONLY_TITLE;
  return "";
}

function refreshCommandButtons() {
  const can = (action) => authorised() && offered(action) && state.mode === "live";
  for (const action of ACTIONS) {
    const b = $(`${action}-all`);
    b.disabled = !can(action);
    b.title = can(action) ? `${b.textContent}: every vehicle` : commandTitle(action);
  }
  table.setCommandState(can, commandTitle);
  const note = $("cmd-note");
  if (state.mode !== "live") note.textContent = "(replay: disabled)";
  else if (!authorised()) note.textContent = "(read-only)";
  else if (state.tokenRefused) note.textContent = "(token refused)";
  else note.textContent = "";
  document.body.classList.toggle("read-only", !authorised() || state.mode !== "live");
  document.body.classList.toggle("replay", state.mode === "replay");
}

const nowS = () => (state.snapshot ? state.snapshot.time_s : undefined);

async function command(action, vehicle) {
  const who = vehicle ?? "all";
  const reply = await sendCommand(state.token, action, vehicle);
  const body = reply.body || {};
  if (reply.status === 200 && body.ok) {
    state.lastAck = body.ack ?? { action, vehicle: vehicle ?? null, id: reply.id };
    state.lastError = null;
    state.tokenRefused = false;
    log.add({ time_s: nowS(), level: "command", text: `web command ${action} ${who}: accepted (id ${state.lastAck.id ?? reply.id})` }, true);
  } else {
    state.lastError = { status: reply.status, code: body.code ?? null, error: body.error ?? null, action, vehicle: vehicle ?? null };
    state.tokenRefused = reply.status === 401;
    log.add({
      time_s: nowS(),
      level: "warning",
      text: `web command ${action} ${who}: refused (${reply.status || "no reply"} ${body.code ?? ""})${body.error ? `: ${body.error}` : ""}`,
    }, true);
  }
  refreshCommandButtons();
}

for (const action of ACTIONS) {
  $(`${action}-all`).addEventListener("click", (ev) => {
    if (!ev.currentTarget.disabled) command(action, null);
  });
}

// --- the hello: fixed layers, rows ---------------------------------------------------------
function applyHello(hello) {
  const same = state.hello && JSON.stringify(state.hello.vehicle_ids) === JSON.stringify(hello.vehicle_ids)
    && state.hello.mode === hello.mode;
  state.hello = hello;
  state.mode = hello.mode;
  $("mission").textContent = hello.mission ?? "";
  $("mode").textContent = hello.mode;
  document.title = `swarmctl ${hello.mission ?? ""} (${hello.mode})`;
  map.setWorld(hello);
  if (!same) {
    state.ids = hello.vehicle_ids.slice();
    state.vehicles.clear();
    state.trails.clear();
    for (const id of state.ids) state.trails.set(id, new Trail());
    table.setVehicles(state.ids);
  }
  map.showLabels = $("labels").checked;
  buildLegend();
  refreshCommandButtons();
  redraw();
}

function fitMap() {
  const pts = [];
  for (const v of state.vehicles.values()) if (Number.isFinite(v.north_m)) pts.push([v.north_m, v.east_m]);
  map.fit(pts);
}

function refit() {
  map.userMoved = false;
  if (state.player) map.fit(state.player.extent());
  else fitMap();
}
$("fit").addEventListener("click", refit);
$("map").addEventListener("dblclick", refit);
$("labels").addEventListener("change", (ev) => { map.showLabels = ev.target.checked; redraw(); });
$("trail").addEventListener("change", () => { redraw(); });

const trailSeconds = () => Number($("trail").value);

// --- live ----------------------------------------------------------------------------------
function applySnapshot(s) {
  state.snapshot = s;
  state.snapshots += 1;
  state.frameTime = s.time_s;
  state.lastFrame = "snapshot";
  const firstVehicles = state.vehicles.size === 0;
  for (const v of s.vehicles) {
    const p = v.position_ned_m || [NaN, NaN, NaN];
    const entry = { ...v, north_m: p[0], east_m: p[1] };
    state.vehicles.set(v.vehicle_id, entry);
    let trail = state.trails.get(v.vehicle_id);
    if (!trail) { trail = new Trail(); state.trails.set(v.vehicle_id, trail); }
    if (Number.isFinite(p[0]) && Number.isFinite(p[1]) && Number.isFinite(s.time_s)) trail.push(s.time_s, p[0], p[1]);
  }
  if (firstVehicles && !map.userMoved) fitMap();
  state.tableDirty = true;
  redraw();
}

// A motion frame (binary, between snapshots; docs/console.md): a 16-byte head, float64
// time_s, uint32 count, uint32 version; then per vehicle, in hello.vehicle_ids order, six
// float32: north, east, down (m), v_north, v_east, v_down (m/s); NaN where unknown.
const MOTION_VERSION = 1;
const MOVING_M_S = 0.2; // below this ground speed a vehicle has no heading (as the server)

function applyMotion(buf) {
  if (buf.byteLength < 16 || state.vehicles.size === 0) return; // a snapshot brings the rest first
  const head = new DataView(buf, 0, 16);
  const time = head.getFloat64(0, true), n = head.getUint32(8, true);
  if (head.getUint32(12, true) !== MOTION_VERSION || buf.byteLength !== 16 + 24 * n) return;
  const body = new Float32Array(buf, 16, 6 * n);
  for (let i = 0; i < n && i < state.ids.length; i += 1) {
    const v = state.vehicles.get(state.ids[i]);
    if (!v) continue;
    const k = 6 * i, north = body[k], east = body[k + 1], down = body[k + 2];
    const vn = body[k + 3], ve = body[k + 4], vd = body[k + 5];
    if (Number.isFinite(north) && Number.isFinite(east) && Number.isFinite(down)) {
      v.position_ned_m = [north, east, down];
      v.north_m = north;
      v.east_m = east;
      v.altitude_m = -down;
      const trail = state.trails.get(state.ids[i]);
      if (trail && Number.isFinite(time)) trail.push(time, north, east);
    }
    if (Number.isFinite(vn) && Number.isFinite(ve) && Number.isFinite(vd)) {
      v.velocity_ned_m_s = [vn, ve, vd];
      v.speed_m_s = Math.hypot(vn, ve, vd);
      v.heading_deg = Math.hypot(vn, ve) < MOVING_M_S ? null
        : Math.round(((Math.atan2(ve, vn) * 180) / Math.PI + 360) % 360 * 10) / 10;
    }
  }
  state.motions += 1;
  state.lastFrame = "motion";
  if (Number.isFinite(time)) state.frameTime = time;
  state.tableDirty = true;
  redraw();
}

let ws = null;
let backoffMs = 500;
let lastMessage = 0;

function connect() {
  const url = `${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`;
  setStatus("connecting", "connecting…");
  try { ws = new WebSocket(url); } catch (err) { scheduleReconnect(); return; }
  ws.binaryType = "arraybuffer";
  ws.addEventListener("open", () => {
    state.connected = true;
    backoffMs = 500;
    lastMessage = performance.now();
    setStatus("live", "connected");
    loadState(); // the events from before this connection
  });
  ws.addEventListener("message", (ev) => {
    lastMessage = performance.now();
    if (ev.data instanceof ArrayBuffer) { applyMotion(ev.data); return; }
    let msg;
    try { msg = JSON.parse(ev.data); } catch { return; }
    if (msg.type === "hello") applyHello(msg);
    else if (msg.type === "snapshot") applySnapshot(msg);
    else if (msg.type === "event") log.add(msg);
  });
  ws.addEventListener("close", () => {
    const was = state.connected;
    state.connected = false;
    ws = null;
    if (was) log.add({ time_s: nowS(), level: "warning", text: "connection to the console server lost" }, true);
    scheduleReconnect();
  });
}

function scheduleReconnect() {
  const wait = backoffMs;
  backoffMs = Math.min(10000, backoffMs * 2);
  setStatus("lost", `connection lost; retrying in ${(wait / 1000).toFixed(1)} s`);
  setTimeout(connect, wait);
}

async function loadState() {
  try {
    const r = await fetch("/api/state", { cache: "no-store" });
    if (!r.ok) return;
    const doc = await r.json();
    if (doc.hello && !state.hello) applyHello(doc.hello);
    for (const ev of doc.events || []) log.add(ev);
    if (doc.snapshot && !state.snapshot) applySnapshot(doc.snapshot);
  } catch { /* the socket will tell */ }
}

setInterval(() => {
  if (state.mode === "live" && state.connected && performance.now() - lastMessage > 3000) {
    setStatus("quiet", `connected; no data for ${((performance.now() - lastMessage) / 1000).toFixed(0)} s`);
  } else if (state.mode === "live" && state.connected && $("status").dataset.state === "quiet") {
    setStatus("live", "connected");
  }
}, 1000);

// --- replay --------------------------------------------------------------------------------
function replayVehicles() {
  const p = state.player;
  for (const v of p.vehicles()) state.vehicles.set(v.vehicle_id, v);
  const count = p.eventCount();
  // the recording is the whole log: nothing to de-duplicate
  if (count > state.shownEvents) for (let i = state.shownEvents; i < count; i += 1) log.add(p.events[i], true);
  else if (count < state.shownEvents) log.show(p.events.slice(0, count));
  state.shownEvents = count;
  $("slider").value = String(p.k);
  $("frame").textContent = `${p.T ? p.k + 1 : 0} / ${p.T}`;
  $("replay-time").textContent = `${fmt(p.t - (p.T ? p.times[0] : 0), 1, " s")} of ${fmt(p.duration, 1, " s")}`;
  $("play").textContent = p.playing ? "Pause" : "Play";
  state.tableDirty = true;
  redraw();
}

async function startReplay() {
  setStatus("loading", "loading the recorded flight…");
  let data;
  try {
    const r = await fetch("/api/replay", { cache: "no-store" });
    if (!r.ok) throw new Error(`HTTP ${r.status}`);
    data = await r.json();
  } catch (err) {
    setStatus("error", `cannot load the replay: ${err.message}`);
    return;
  }
  const p = new ReplayPlayer(data, state.ids);
  state.player = p;
  buildLegend();
  $("replay-controls").hidden = false;
  const slider = $("slider");
  slider.max = String(Math.max(0, p.T - 1));
  slider.addEventListener("input", () => { p.seek(Number(slider.value)); replayVehicles(); });
  $("play").addEventListener("click", () => { if (p.playing) p.pause(); else p.play(); replayVehicles(); });
  const speed = $("speed");
  p.speed = Number(speed.value);
  speed.addEventListener("change", () => { p.speed = Number(speed.value); });
  document.addEventListener("keydown", (ev) => {
    // (a focused control handles its own keys: space on the Play button is its click)
    if (ev.target instanceof HTMLInputElement || ev.target instanceof HTMLSelectElement
      || ev.target instanceof HTMLButtonElement) return;
    if (ev.key === " ") { ev.preventDefault(); $("play").click(); }
    else if (ev.key === "ArrowRight") { p.seek(p.k + 1); replayVehicles(); }
    else if (ev.key === "ArrowLeft") { p.seek(p.k - 1); replayVehicles(); }
  });
  p.seek(0);
  replayVehicles();
  if (!map.userMoved) map.fit(p.extent());
  setStatus("replay", `replay: ${p.T} frames, ${fmt(p.duration, 1, " s")}`);
}

// --- drawing -------------------------------------------------------------------------------
// An animation frame is asked for only when the map has news (a frame, pan, zoom) or a
// replay plays: an idle page asks for none, so the browser's compositor sleeps (a 60 Hz
// frame loop with nothing to draw kept a headless Chromium at 9 % of a CPU).

function redraw() {
  state.mapDirty = true;
  askFrame();
}

function askFrame() {
  if (frames.asked) return;
  frames.asked = true;
  // asked from an idle page: a replay's next step counts from now, not from the last frame
  if (!frames.inFrame) frames.last = performance.now();
  requestAnimationFrame(frame);
}

function scene() {
  const vehicles = state.ids.map((id) => {
    const v = state.vehicles.get(id);
    return v ? { id, ...v } : { id, north_m: NaN, east_m: NaN };
  });
  const seconds = trailSeconds();
  if (state.player) {
    const p = state.player;
    return {
      vehicles, target_ne_m: p.target(), sensed_ne_m: null, waypoint_index: null,
      trail: seconds > 0 ? (i, fn) => p.trail(i, seconds, fn) : null,
    };
  }
  const s = state.snapshot;
  const now = state.frameTime ?? 0;
  return {
    vehicles,
    target_ne_m: s ? s.target_ne_m : null,
    sensed_ne_m: s ? s.sensed_points_ne_m : null,
    waypoint_index: s ? s.waypoint_index : null,
    trail: seconds > 0 ? (i, fn) => { const t = state.trails.get(state.ids[i]); if (t) t.forEachRecent(now, seconds, fn); } : null,
  };
}

function frame(now) {
  frames.asked = false;
  frames.inFrame = true;
  const dt = Math.max(0, Math.min(0.25, (now - frames.last) / 1000));
  frames.last = now;
  try {
    if (state.player && state.player.playing) {
      state.player.advance(dt);
      replayVehicles();  // asks for the next frame
    }
    if (state.mapDirty && state.hello) {
      state.mapDirty = false;
      timed(perf.draw, () => map.draw(scene()));
    }
  } finally {
    frames.inFrame = false;
  }
}

setInterval(() => {
  if (!state.tableDirty) return;
  state.tableDirty = false;
  timed(perf.table, () => {
    table.update(state.vehicles);
    updateFigures();
  });
}, TABLE_PERIOD_MS);

// --- start -----------------------------------------------------------------------------------
async function main() {
  buildFigures();
  refreshCommandButtons();
  askFrame();
  let wait = 500;
  for (;;) {
    try {
      const r = await fetch("/api/hello", { cache: "no-store" });
      if (r.ok) { applyHello(await r.json()); break; }
    } catch { /* server not up yet */ }
    setStatus("lost", `no console server; retrying in ${(wait / 1000).toFixed(1)} s`);
    await new Promise((res) => setTimeout(res, wait));
    wait = Math.min(10000, wait * 2);
  }
  if (state.mode === "replay") startReplay();
  else connect();
}

main();
