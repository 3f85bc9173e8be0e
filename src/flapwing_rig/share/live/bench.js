// flapwing bench page: a Foxglove WebSocket client (protocol foxglove.sdk.v1 / foxglove.websocket.v1)
// of the `live` node. It subscribes to the node's JSON page channel (decimated, batched samples
// and the latest states) and calls the rig/stop service (std_srvs/Trigger, CDR). Drawn on canvases.
// window.flapwing.counts maps each ROS topic name to the number of samples this page received.
'use strict';

const WINDOW_S = 10.0;        // strip charts: last 10 s
const CYCLES_SHOWN = 3;       // overlay: the last 3 flapping cycles
const MAX_CYCLES = 40;        // per-cycle mean thrust: the last 40 cycles

const fw = {
  counts: {},                 // topic -> samples received
  batches: 0,                 // page batches received
  frames: 0,                  // redraws
  plots: {},                  // plot name -> points drawn in the last redraw
  state: {},
  latest: {},
  connected: false,
  lastStop: null,
  stopSentAt: null,
};
window.flapwing = fw;

const series = {};            // topic -> {t: [], fields...}
const cycles = { sim: new Map(), rig: new Map() };   // cycle_index -> mean thrust
let cfg = null;
let ws = null;
let pageChannel = null;
let stopService = null;
let nextCallId = 1;
const pendingCalls = new Map();
let dirty = true;

function topicName(rel) { return (cfg.namespace === '/' ? '' : cfg.namespace) + '/' + rel; }

function appendBatch(batch) {
  fw.batches += 1;
  for (const [topic, s] of Object.entries(batch.topics || {})) {
    fw.counts[topic] = (fw.counts[topic] || 0) + s.n;
    const dst = series[topic] || (series[topic] = { t: [] });
    for (const [k, v] of Object.entries(s)) {
      if (k === 'n') continue;
      const arr = dst[k] || (dst[k] = []);
      for (const x of v) arr.push(x);
    }
    // Drop what is older than the strip window.
    const tEnd = dst.t[dst.t.length - 1];
    let cut = 0;
    while (cut < dst.t.length && dst.t[cut] < tEnd - WINDOW_S) cut++;
    if (cut > 0) for (const k of Object.keys(dst)) dst[k].splice(0, cut);
  }
  for (const [topic, msg] of Object.entries(batch.latest || {})) {
    if (!fw.latest[topic] || fw.latest[topic].stamp !== msg.stamp) {
      fw.counts[topic] = (fw.counts[topic] || 0) + 1;
    }
    fw.latest[topic] = msg;
    for (const which of ['sim', 'rig']) {
      if (topic === topicName(which + '/cycle') && msg.cycle_index !== undefined) {
        cycles[which].set(msg.cycle_index, msg.mean_thrust);
        while (cycles[which].size > MAX_CYCLES) cycles[which].delete(cycles[which].keys().next().value);
      }
    }
  }
  if (batch.state) {
    fw.state = batch.state;
    if (batch.state.diagnostics) {
      const diagTopic = '/diagnostics';
      fw.counts[diagTopic] = fw.counts[diagTopic] || 0;
      const stamp = JSON.stringify(batch.state.diagnostics);
      if (stamp !== fw._lastDiag) { fw.counts[diagTopic] += 1; fw._lastDiag = stamp; }
    }
  }
  dirty = true;
}

// ------------------------------------------------------------------------- protocol
function connect() {
  ws = new WebSocket(`ws://${location.hostname}:${cfg.ws_port}`,
                     ['foxglove.sdk.v1', 'foxglove.websocket.v1']);
  ws.binaryType = 'arraybuffer';
  ws.onopen = () => { fw.connected = true; setConn('connected'); };
  ws.onclose = () => {
    fw.connected = false; pageChannel = null; stopService = null;
    setConn('disconnected, retrying…'); setTimeout(connect, 1000);
  };
  ws.onmessage = (ev) => {
    if (typeof ev.data === 'string') onJson(JSON.parse(ev.data)); else onBinary(ev.data);
  };
}

function onJson(msg) {
  if (msg.op === 'advertise') {
    for (const ch of msg.channels) {
      if (ch.topic === cfg.page_channel && pageChannel === null) {
        pageChannel = ch.id;
        ws.send(JSON.stringify({ op: 'subscribe', subscriptions: [{ id: 1, channelId: ch.id }] }));
      }
    }
  } else if (msg.op === 'advertiseServices') {
    for (const s of msg.services) if (s.name === cfg.stop_service) stopService = s.id;
  } else if (msg.op === 'serviceCallFailure') {
    const done = pendingCalls.get(msg.callId);
    if (done) { pendingCalls.delete(msg.callId); done(false, msg.message); }
  } else if (msg.op === 'status' && pageChannel !== null &&
             String(msg.message).startsWith('Unknown channel ID')) {
    // The server refused a subscribe that overtook its own advertise (a foxglove-sdk race
    // when a channel appears while we are connected): ask again shortly.
    const id = pageChannel;
    setTimeout(() => ws.send(JSON.stringify(
      { op: 'subscribe', subscriptions: [{ id: 1, channelId: id }] })), 100);
  } else if (msg.op === 'serverInfo') {
    setConn(`connected to ${msg.name}`);
  }
}

const decoder = new TextDecoder();
function onBinary(buf) {
  const view = new DataView(buf);
  const op = view.getUint8(0);
  if (op === 1) {                               // message data
    const sub = view.getUint32(1, true);
    if (sub !== 1) return;
    appendBatch(JSON.parse(decoder.decode(new Uint8Array(buf, 13))));
  } else if (op === 3) {                        // service call response
    const callId = view.getUint32(5, true);
    const encLen = view.getUint32(9, true);
    const payload = new DataView(buf, 13 + encLen);
    const done = pendingCalls.get(callId);
    if (!done) return;
    pendingCalls.delete(callId);
    // std_srvs/Trigger response, little-endian CDR: 4-byte header, bool, pad, uint32 len, chars.
    const success = payload.getUint8(4) !== 0;
    const len = payload.getUint32(8, true);
    const text = decoder.decode(new Uint8Array(buf, 13 + encLen + 12, Math.max(0, len - 1)));
    done(success, text);
  }
}

function callStop() {
  if (!ws || ws.readyState !== 1 || stopService === null) {
    showStop(false, 'not connected to the rig/stop service');
    return;
  }
  const callId = nextCallId++;
  const enc = new TextEncoder().encode('cdr');
  const payload = new Uint8Array([0, 1, 0, 0, 0]);   // empty Trigger request (CDR LE)
  const buf = new ArrayBuffer(13 + enc.length + payload.length);
  const view = new DataView(buf);
  view.setUint8(0, 2);
  view.setUint32(1, stopService, true);
  view.setUint32(5, callId, true);
  view.setUint32(9, enc.length, true);
  new Uint8Array(buf, 13, enc.length).set(enc);
  new Uint8Array(buf, 13 + enc.length).set(payload);
  const t0 = performance.now();
  fw.stopSentAt = Date.now() / 1000;   // epoch [s], for tests and the log
  pendingCalls.set(callId, (ok, text) => showStop(ok, text, performance.now() - t0));
  ws.send(buf);
}

function showStop(ok, text, ms) {
  fw.lastStop = { ok, text, ms };
  const el = document.getElementById('stopresult');
  el.textContent = (ok ? 'STOP: ' : 'STOP failed: ') + text + (ms ? ` (${ms.toFixed(0)} ms)` : '');
  el.style.color = ok ? '#1b5e20' : '#b71c1c';
}

function setConn(text) { document.getElementById('conn').textContent = text; }

// ------------------------------------------------------------------------- drawing
function setupCanvas(id) {
  const c = document.getElementById(id);
  const dpr = window.devicePixelRatio || 1;
  const w = c.clientWidth, h = c.clientHeight;
  if (c.width !== Math.round(w * dpr)) { c.width = Math.round(w * dpr); c.height = Math.round(h * dpr); }
  const g = c.getContext('2d');
  g.setTransform(dpr, 0, 0, dpr, 0, 0);
  g.clearRect(0, 0, w, h);
  return { g, w, h };
}

// lines: [{x: [], y: [], color}], xr: [lo, hi]; returns number of points drawn.
function plot(id, lines, xr, xlabel) {
  const { g, w, h } = setupCanvas(id);
  const L = 48, R = 8, T = 6, B = 20;
  let lo = Infinity, hi = -Infinity;
  for (const ln of lines) {
    ln.inRange = 0;
    for (let i = 0; i < ln.y.length; i++) {
      const y = ln.y[i];
      if (y === null || ln.x[i] < xr[0] || ln.x[i] > xr[1]) continue;
      ln.inRange++;
      if (y < lo) lo = y; if (y > hi) hi = y;
    }
  }
  if (!isFinite(lo)) { lo = -1; hi = 1; }
  if (hi - lo < 1e-9) { hi += 0.5; lo -= 0.5; }
  const pad = 0.05 * (hi - lo); lo -= pad; hi += pad;
  const X = (x) => L + (x - xr[0]) / (xr[1] - xr[0]) * (w - L - R);
  const Y = (y) => T + (hi - y) / (hi - lo) * (h - T - B);
  g.strokeStyle = '#ccc'; g.fillStyle = '#555'; g.font = '10px sans-serif'; g.lineWidth = 1;
  for (let k = 0; k <= 4; k++) {
    const v = lo + k * (hi - lo) / 4, y = Y(v);
    g.beginPath(); g.moveTo(L, y); g.lineTo(w - R, y); g.stroke();
    g.fillText(v.toPrecision(3), 2, y + 3);
  }
  for (let k = 0; k <= 4; k++) {
    const v = xr[0] + k * (xr[1] - xr[0]) / 4;
    g.fillText(v.toFixed(1), X(v) - 8, h - 6);
  }
  g.fillText(xlabel, w - R - 90, h - 6);
  let n = 0;
  for (const ln of lines) {
    g.strokeStyle = ln.color; g.lineWidth = 1.5; g.beginPath();
    let pen = false;
    // At most ~2 points per pixel column: the page stays light at 2 kHz sources.
    const step = Math.max(1, Math.floor(ln.inRange / (2 * (w - L - R))));
    for (let i = 0; i < ln.x.length; i += step) {
      const x = ln.x[i], y = ln.y[i];
      if (y === null || x < xr[0] || x > xr[1] || (i > 0 && x < ln.x[i - step])) { pen = false; if (y === null || x < xr[0] || x > xr[1]) continue; }
      if (pen) g.lineTo(X(x), Y(y)); else { g.moveTo(X(x), Y(y)); pen = true; }
      n++;
    }
    g.stroke();
  }
  return n;
}

// Phase reference of one source ('rig' or 'sim'): its latest cycle end (the cycle topic's stamp)
// and frequency. Each source is drawn against its own cycle boundaries (the rig's from its
// tachometer), so with the simulator following the rig (make demo) the two overlay in phase.
function phaseRef(which) {
  const other = which === 'rig' ? 'sim' : 'rig';
  for (const src of [which, other]) {
    const c = fw.latest[topicName(src + '/cycle')];
    if (c && c.frequency > 0) return { t0: c.stamp, f: c.frequency };
  }
  const w = series[topicName(which + '/wrench')];
  return { t0: w && w.t.length ? w.t[w.t.length - 1] : 0, f: 1.0 };
}

function cycleLines(field) {
  // The reference cycle end is moved on by whole cycles to the series' latest sample, so a
  // reference a few cycles old still aligns the phase and the last cycles are shown.
  const out = [];
  for (const [which, color] of [['rig', '#c62828'], ['sim', '#1565c0']]) {
    const s = series[topicName(which + '/wrench')];
    if (!s || !s.t.length) continue;
    const ref = phaseRef(which);
    const k = Math.floor((s.t[s.t.length - 1] - ref.t0) * ref.f);
    const t0 = ref.t0 + k / ref.f;
    out.push({ x: s.t.map((t) => (t - t0) * ref.f), y: s[field], color });
  }
  return out;
}

function stripLines(specs) {
  let tEnd = -Infinity;
  for (const [rel] of specs) {
    const s = series[topicName(rel)];
    if (s && s.t.length) tEnd = Math.max(tEnd, s.t[s.t.length - 1]);
  }
  const out = [];
  for (const [rel, field, color] of specs) {
    const s = series[topicName(rel)];
    if (!s || !s[field]) continue;
    out.push({ x: s.t.map((t) => t - tEnd), y: s[field], color });
  }
  return out;
}

function cycleBars() {
  // x: cycles ago (0 = the latest cycle of that source).
  const lines = [];
  for (const [which, color] of [['rig', '#c62828'], ['sim', '#1565c0']]) {
    const keys = [...cycles[which].keys()];
    if (!keys.length) continue;
    const last = Math.max(...keys);
    lines.push({ x: keys.map((k) => k - last), y: keys.map((k) => cycles[which].get(k)), color });
  }
  return { lines, xr: [-MAX_CYCLES, 0] };
}

function table(id, rows) {
  const el = document.getElementById(id);
  el.innerHTML = rows.map(([k, v]) => `<tr><td>${k}</td><td class="v">${v}</td></tr>`).join('');
}

function fmt(v) {
  if (v === null || v === undefined) return '–';
  if (typeof v === 'number') return Number.isInteger(v) ? String(v) : v.toPrecision(4);
  return String(v);
}

function redraw() {
  if (dirty && cfg) {
    dirty = false;
    fw.frames += 1;
    fw.plots.thrust = plot('thrust', cycleLines('thrust'), [-CYCLES_SHOWN, 1], 'cycles');
    fw.plots.lift = plot('lift', cycleLines('lift'), [-CYCLES_SHOWN, 1], 'cycles');
    fw.plots.freq = plot('freq', stripLines([['rig/flap_state', 'frequency', '#2e7d32'],
      ['rig/flap_state', 'motor_voltage', '#6a1b9a']]), [-WINDOW_S, 0], 'time [s]');
    fw.plots.power = plot('power', stripLines([['rig/power', 'current', '#ef6c00'],
      ['rig/power', 'electrical', '#5d4037']]), [-WINDOW_S, 0], 'time [s]');
    const cb = cycleBars();
    fw.plots.cycles = plot('cycles', cb.lines, cb.xr, 'cycles ago');
    const d = (fw.state.diagnostics || {});
    const dev = (d.device || {}).values || {}, mot = (d.motor || {}).values || {};
    const rc = fw.latest[topicName('rig/cycle')] || {}, sc = fw.latest[topicName('sim/cycle')] || {};
    table('rig', [
      ['lifecycle state', fmt(fw.state.rig_lifecycle)],
      ['link', fmt(dev.link)], ['motor running', fmt(mot.running)],
      ['mode / value', `${fmt(mot.mode)} ${fmt(mot.value)}`],
      ['trip reason', fmt(mot.trip_reason)], ['watchdog timeout [s]', fmt(mot.watchdog_timeout_s)],
      ['command age [s]', fmt(mot.command_age_s)],
      ['frames received / lost', `${fmt(dev.frames_received)} / ${fmt(dev.frames_lost)}`],
      ['seq gaps / rejected', `${fmt(dev.seq_gaps)} / ${fmt(dev.rejected_total)}`],
      ['reconnects / losses', `${fmt(dev.reconnects)} / ${fmt(dev.losses)}`],
      ['mean thrust meas / sim [N]', `${fmt(rc.mean_thrust)} / ${fmt(sc.mean_thrust)}`],
      ['frequency meas / sim [Hz]', `${fmt(rc.frequency)} / ${fmt(sc.frequency)}`],
    ]);
    const rep = fw.latest[topicName('estimator/report')];
    table('report', rep ? Object.entries(rep).filter(([k]) => k !== 'stamp').map(([k, v]) => [k, fmt(v)])
                        : [['status', 'no report yet']]);
    table('counts', Object.entries(fw.counts).sort().map(([k, v]) => [k, String(v)]));
  }
  requestAnimationFrame(redraw);
}

async function start() {
  cfg = await (await fetch('config.json')).json();
  document.getElementById('stop').addEventListener('click', callStop);
  connect();
  requestAnimationFrame(redraw);
}
start();
