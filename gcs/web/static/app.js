// The live view: server-sent frames from the daemon drawn on canvases (no libraries).
// Frame layout: gcs/web/frames.py. vehicles: [sysid, alive, mode, x, y, z, vx, vy, tx, ty, tz]
// (ENU m, m/s; t*: target); edges: [src, dst, delay_ms, stale]; links: [sysid, age_ms,
// loss_pct, refused, reboots, stale]; metrics: [t, formation_m, velocity_mps, altitude_m].
"use strict";

const TRAIL_POINTS = 150;
const HISTORY_MAX = 4000;
const COLOURS = { ef: "#1565c0", ev: "#2e7d32", ez: "#8e24aa", conv: "#c62828" };
const view = {
  frames: 0, last: null, history: [], trails: new Map(), conv: 0.5,
  box: null, drawPending: false,
};
window.gcsView = view; // for the browser test and for curious operators

const $ = (id) => document.getElementById(id);
const fmt = (x, k = 2) => (x === null || x === undefined ? "-" : Number(x).toFixed(k));

// -- data -------------------------------------------------------------------------------
function connect() {
  const es = new EventSource("/api/stream");
  es.addEventListener("hello", (e) => {
    const h = JSON.parse(e.data);
    view.history = h.history || [];
    view.conv = h.convergence_m;
  });
  es.addEventListener("frame", (e) => onFrame(JSON.parse(e.data)));
  es.onopen = () => { $("conn").textContent = "live"; $("conn").className = "conn live"; };
  es.onerror = () => { $("conn").textContent = "reconnecting..."; $("conn").className = "conn"; };
}

function onFrame(f) {
  view.frames += 1;
  view.last = f;
  const m = f.metrics;
  const h = view.history;
  if (m && m[0] !== null && (!h.length || m[0] > h[h.length - 1][0])) h.push(m);
  if (h.length > HISTORY_MAX) view.history = h.filter((_, i) => i % 2 === 0);
  const seen = new Set();
  for (const v of f.vehicles) {
    if (v[3] === null) continue;
    seen.add(v[0]);
    let tr = view.trails.get(v[0]);
    if (!tr) view.trails.set(v[0], (tr = []));
    const p = tr[tr.length - 1];
    if (!p || Math.hypot(p[0] - v[3], p[1] - v[4]) > 0.05) tr.push([v[3], v[4]]);
    if (tr.length > TRAIL_POINTS) tr.shift();
  }
  for (const k of view.trails.keys()) if (!seen.has(k)) view.trails.delete(k);
  facts(f);
  tables(f);
  if (!view.drawPending) {
    view.drawPending = true;
    requestAnimationFrame(() => { view.drawPending = false; draw(); });
  }
}

function facts(f) {
  $("mission").textContent = f.mission;
  $("phase").textContent = f.flying ? `flying, phase ${f.phase_index}` : (f.stopped_by ? `stopped (${f.stopped_by})` : "connecting");
  $("topology").textContent = f.topology || "-";
  $("mtime").textContent = f.mission_time_s === null ? "-" : `${fmt(f.mission_time_s, 1)} s`;
  $("online").textContent = `${f.online}/${f.n} online` + (f.stride > 1 ? ` (every ${f.stride}th drawn)` : "") +
    (f.stale_links ? `, ${f.stale_links} stale` : "");
  $("modes").textContent = Object.entries(f.modes).map(([k, n]) => `${k} ${n}`).join(", ");
  $("hold-badge").hidden = !f.hold;
}

function row(cells, cls) {
  const tr = document.createElement("tr");
  if (cls) tr.className = cls;
  for (const c of cells) {
    const td = document.createElement("td");
    td.textContent = c;
    tr.appendChild(td);
  }
  return tr;
}

function tables(f) {
  const lb = $("links").tBodies[0];
  lb.replaceChildren(...f.links.map((l) => row([l[0], fmt(l[1], 0), fmt(l[2], 1), l[3], l[4]], l[5] ? "stale" : "")));
  const counters = { ...f.refused, skipped_ticks: f.skipped_ticks, offboard_losses: f.offboard_losses };
  $("counters").tBodies[0].replaceChildren(...Object.entries(counters).map(([k, v]) => row([k.replaceAll("_", " "), v])));
  const ol = $("events");
  ol.replaceChildren(...f.events.slice().reverse().map((e) => {
    const li = document.createElement("li");
    li.className = e.kind;
    li.textContent = `${e.t === null ? "T-" : "T+" + fmt(e.t, 1)}  ${e.kind}: ${e.text}`;
    return li;
  }));
}

// -- drawing ----------------------------------------------------------------------------
function canvas(id) {
  const c = $(id);
  const ctx = c.getContext("2d");
  ctx.setTransform(1, 0, 0, 1, 0, 0);
  ctx.clearRect(0, 0, c.width, c.height);
  ctx.font = "11px system-ui, sans-serif";
  return [c, ctx];
}

function niceStep(span, n) {
  const raw = span / Math.max(1, n);
  const p = 10 ** Math.floor(Math.log10(raw));
  return [1, 2, 5, 10].map((k) => k * p).find((s) => s >= raw) || p * 10;
}

function fleetBox(f) {
  let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity, z0 = Infinity, z1 = -Infinity;
  const add = (x, y, z) => {
    if (x === null || y === null) return;
    x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, y); y1 = Math.max(y1, y);
    if (z !== null) { z0 = Math.min(z0, z); z1 = Math.max(z1, z); }
  };
  for (const v of f.vehicles) { add(v[3], v[4], v[5]); add(v[8], v[9], v[10]); }
  if (f.leader) add(...f.leader);
  if (!isFinite(x0)) return null;
  const pad = Math.max(5, 0.08 * Math.max(x1 - x0, y1 - y0));
  const want = { x0: x0 - pad, x1: x1 + pad, y0: y0 - pad, y1: y1 + pad, z0: z0 - 2, z1: z1 + 2 };
  const b = view.box;
  if (!b) return (view.box = want);
  // ease towards the fleet, but never leave a vehicle outside
  for (const k of Object.keys(want)) {
    const grow = k.endsWith("0") ? want[k] < b[k] : want[k] > b[k];
    b[k] = grow ? want[k] : b[k] + 0.15 * (want[k] - b[k]);
  }
  return b;
}

function modeColour(v) {
  if (!v[1]) return "#9e9e9e";
  return v[2] === "OFFBOARD" ? "#1565c0" : v[2] === "HOLD" ? "#ef6c00" : "#546e7a";
}

function drawTop(f, b) {
  const [c, ctx] = canvas("top");
  if (!b) { ctx.fillText("no position yet", 10, 20); return null; }
  const s = Math.min(c.width / (b.x1 - b.x0), c.height / (b.y1 - b.y0));
  const ox = (c.width - s * (b.x1 - b.x0)) / 2, oy = (c.height - s * (b.y1 - b.y0)) / 2;
  const X = (x) => ox + s * (x - b.x0), Y = (y) => c.height - oy - s * (y - b.y0);
  const step = niceStep(Math.max(b.x1 - b.x0, b.y1 - b.y0), 8);
  ctx.strokeStyle = "#eceff1"; ctx.fillStyle = "#90a4ae"; ctx.lineWidth = 1;
  for (let x = Math.ceil(b.x0 / step) * step; x <= b.x1; x += step) {
    ctx.beginPath(); ctx.moveTo(X(x), 0); ctx.lineTo(X(x), c.height); ctx.stroke();
    ctx.fillText(`${Math.round(x)} m E`, X(x) + 2, c.height - 4);
  }
  for (let y = Math.ceil(b.y0 / step) * step; y <= b.y1; y += step) {
    ctx.beginPath(); ctx.moveTo(0, Y(y)); ctx.lineTo(c.width, Y(y)); ctx.stroke();
    ctx.fillText(`${Math.round(y)} m N`, 2, Y(y) - 2);
  }
  const big = f.vehicles.length > 60;
  ctx.strokeStyle = "rgba(96,125,139,0.35)";
  for (const tr of view.trails.values()) {
    if (tr.length < 2) continue;
    ctx.beginPath(); ctx.moveTo(X(tr[0][0]), Y(tr[0][1]));
    for (const p of tr) ctx.lineTo(X(p[0]), Y(p[1]));
    ctx.stroke();
  }
  const r = big ? 2.5 : 6;
  ctx.strokeStyle = "#43a047"; ctx.setLineDash([3, 3]);
  for (const v of f.vehicles) {
    if (v[8] === null) continue;
    ctx.beginPath(); ctx.arc(X(v[8]), Y(v[9]), r + 2, 0, 2 * Math.PI); ctx.stroke();
  }
  ctx.setLineDash([]);
  if (f.leader) {
    const [lx, ly] = [X(f.leader[0]), Y(f.leader[1])];
    ctx.strokeStyle = "#2e7d32"; ctx.lineWidth = 2;
    ctx.beginPath(); ctx.moveTo(lx - 7, ly); ctx.lineTo(lx + 7, ly); ctx.moveTo(lx, ly - 7); ctx.lineTo(lx, ly + 7); ctx.stroke();
    ctx.fillStyle = "#2e7d32"; ctx.fillText("virtual leader", lx + 8, ly - 6);
    ctx.lineWidth = 1;
  }
  for (const v of f.vehicles) {
    if (v[3] === null) continue;
    const [x, y] = [X(v[3]), Y(v[4])];
    ctx.strokeStyle = "#37474f";
    ctx.beginPath(); ctx.moveTo(x, y); ctx.lineTo(X(v[3] + 2 * v[6]), Y(v[4] + 2 * v[7])); ctx.stroke();
    ctx.fillStyle = modeColour(v);
    ctx.beginPath(); ctx.arc(x, y, r, 0, 2 * Math.PI); ctx.fill();
    if (!big) { ctx.fillStyle = "#263238"; ctx.fillText(String(v[0]), x + r + 2, y + 4); }
  }
  ctx.fillStyle = "#263238";
  ctx.fillText("blue OFFBOARD, orange HOLD, grey lost; green circles: targets", 8, 14);
  return X;
}

function drawAlt(f, b, X) {
  const [c, ctx] = canvas("alt");
  if (!b || !X) return;
  const Z = (z) => c.height - 8 - (c.height - 16) * (z - b.z0) / Math.max(1e-6, b.z1 - b.z0);
  ctx.fillStyle = "#90a4ae";
  ctx.fillText(`${fmt(b.z1, 1)} m`, 2, 12); ctx.fillText(`${fmt(b.z0, 1)} m`, 2, c.height - 2);
  if (f.leader) {
    ctx.strokeStyle = "#43a047"; ctx.setLineDash([4, 4]);
    ctx.beginPath(); ctx.moveTo(0, Z(f.leader[2])); ctx.lineTo(c.width, Z(f.leader[2])); ctx.stroke();
    ctx.setLineDash([]);
  }
  for (const v of f.vehicles) {
    if (v[3] === null) continue;
    ctx.fillStyle = modeColour(v);
    ctx.fillRect(X(v[3]) - 2, Z(v[5]) - 2, 4, 4);
    if (v[10] !== null) { ctx.fillStyle = "#43a047"; ctx.fillRect(X(v[8]) - 1, Z(v[10]) - 1, 2, 2); }
  }
}

function drawErrors() {
  const [c, ctx] = canvas("errors");
  const h = view.history;
  const L = 44, R = 8, T = 8, B = 22;
  let lo = Math.log10(Math.min(0.5 * view.conv, 1e-2)), hi = Math.log10(Math.max(2 * view.conv, 1));
  for (const p of h) for (let k = 1; k < 4; k++) if (p[k] > 0) { lo = Math.min(lo, Math.log10(p[k])); hi = Math.max(hi, Math.log10(p[k])); }
  lo = Math.floor(lo); hi = Math.ceil(hi);
  const t0 = h.length ? h[0][0] : 0, t1 = h.length ? Math.max(h[h.length - 1][0], t0 + 1) : 1;
  const X = (t) => L + (c.width - L - R) * (t - t0) / (t1 - t0);
  const Y = (e) => T + (c.height - T - B) * (hi - Math.log10(Math.max(e, 10 ** lo))) / (hi - lo);
  ctx.strokeStyle = "#eceff1"; ctx.fillStyle = "#78909c";
  for (let d = lo; d <= hi; d++) {
    ctx.beginPath(); ctx.moveTo(L, Y(10 ** d)); ctx.lineTo(c.width - R, Y(10 ** d)); ctx.stroke();
    ctx.fillText(`1e${d}`, 4, Y(10 ** d) + 4);
  }
  const ts = niceStep(t1 - t0, 6);
  for (let t = Math.ceil(t0 / ts) * ts; t <= t1; t += ts) ctx.fillText(`${fmt(t, ts < 1 ? 1 : 0)} s`, X(t) - 8, c.height - 6);
  ctx.strokeStyle = COLOURS.conv; ctx.setLineDash([5, 4]);
  ctx.beginPath(); ctx.moveTo(L, Y(view.conv)); ctx.lineTo(c.width - R, Y(view.conv)); ctx.stroke();
  ctx.setLineDash([]);
  ctx.fillStyle = COLOURS.conv; ctx.fillText(`converged < ${view.conv} m`, c.width - R - 110, Y(view.conv) - 4);
  [["ef", 1, "formation"], ["ev", 2, "velocity"], ["ez", 3, "altitude"]].forEach(([key, k, label], j) => {
    ctx.strokeStyle = COLOURS[key]; ctx.lineWidth = 1.5;
    ctx.beginPath();
    let started = false;
    for (const p of h) {
      if (p[k] === null) continue;
      if (!started) { ctx.moveTo(X(p[0]), Y(p[k])); started = true; } else ctx.lineTo(X(p[0]), Y(p[k]));
    }
    ctx.stroke(); ctx.lineWidth = 1;
    ctx.fillStyle = COLOURS[key]; ctx.fillText(label, L + 8 + 70 * j, T + 12);
  });
}

function drawGraph(f) {
  const [c, ctx] = canvas("graph");
  const vs = f.vehicles.filter((v) => v[3] !== null || v[8] !== null);
  if (!vs.length) { ctx.fillText("no vehicles yet", 10, 20); return; }
  const pos = new Map();
  if (vs.length <= 40) { // a ring, in fleet order: readable edge labels
    const R = Math.min(c.width, c.height) / 2 - 30;
    vs.forEach((v, i) => {
      const a = -Math.PI / 2 + 2 * Math.PI * i / vs.length;
      pos.set(v[0], [c.width / 2 + R * Math.cos(a), c.height / 2 + R * Math.sin(a)]);
    });
  } else { // large fleets: at their targets (or positions), scaled to the canvas
    let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
    const at = (v) => (v[8] !== null ? [v[8], v[9]] : [v[3], v[4]]);
    for (const v of vs) { const [x, y] = at(v); x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, y); y1 = Math.max(y1, y); }
    const s = Math.min((c.width - 20) / Math.max(1e-6, x1 - x0), (c.height - 20) / Math.max(1e-6, y1 - y0));
    for (const v of vs) { const [x, y] = at(v); pos.set(v[0], [10 + s * (x - x0), c.height - 10 - s * (y - y0)]); }
  }
  const label = f.edges.length <= 40;
  for (const e of f.edges) {
    const a = pos.get(e[0]), b = pos.get(e[1]);
    if (!a || !b) continue;
    ctx.strokeStyle = e[3] ? "#c62828" : "rgba(69,90,100,0.55)";
    ctx.lineWidth = e[3] ? 2 : 1;
    const [dx, dy] = [b[0] - a[0], b[1] - a[1]];
    const d = Math.hypot(dx, dy) || 1;
    const [ex, ey] = [b[0] - 9 * dx / d, b[1] - 9 * dy / d];
    ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(ex, ey); ctx.stroke();
    ctx.beginPath(); ctx.moveTo(ex, ey);
    ctx.lineTo(ex - 6 * dx / d + 3 * dy / d, ey - 6 * dy / d - 3 * dx / d);
    ctx.lineTo(ex - 6 * dx / d - 3 * dy / d, ey - 6 * dy / d + 3 * dx / d);
    ctx.closePath(); ctx.fillStyle = ctx.strokeStyle; ctx.fill();
    if (label && e[2] !== null) {
      ctx.fillStyle = e[3] ? "#c62828" : "#455a64";
      ctx.fillText(`${Math.round(e[2])}`, a[0] + 0.4 * dx + 4 * dy / d, a[1] + 0.4 * dy - 4 * dx / d);
    }
  }
  ctx.lineWidth = 1;
  const r = vs.length > 60 ? 2 : 9;
  for (const v of vs) {
    const [x, y] = pos.get(v[0]);
    ctx.fillStyle = modeColour(v);
    ctx.beginPath(); ctx.arc(x, y, r, 0, 2 * Math.PI); ctx.fill();
    if (r > 4) { ctx.fillStyle = "#fff"; ctx.fillText(String(v[0]), x - 3.5 * String(v[0]).length, y + 4); }
  }
  ctx.fillStyle = "#263238";
  ctx.fillText(`${f.edges_total} live edges${f.edges.length < f.edges_total ? `, ${f.edges.length} drawn` : ""}`, 8, 14);
}

function draw() {
  const f = view.last;
  if (!f) return;
  const b = fleetBox(f);
  const X = drawTop(f, b);
  drawAlt(f, b, X);
  drawErrors();
  drawGraph(f);
}

// -- operator actions ------------------------------------------------------------------
function say(text, bad) {
  const o = $("action-msg");
  o.textContent = text;
  o.className = bad ? "bad" : "";
}

async function act(path, body) {
  const headers = {};
  const token = $("token").value.trim();
  if (token) headers.Authorization = `Bearer ${token}`;
  let resp;
  try {
    resp = await fetch(path, { method: "POST", headers, body });
  } catch (err) {
    say(`the daemon did not answer: ${err}`, true);
    return null;
  }
  let data = {};
  try { data = await resp.json(); } catch (_) { /* an empty or non-JSON answer */ }
  if (resp.status === 401) say("refused: operator token required (401)", true);
  return { status: resp.status, data };
}

async function hold() {
  const r = await act("/api/hold");
  if (r && r.status === 200) say("HOLD commanded to every vehicle (their modes: in the header)");
  else if (r && r.status !== 401) say(`HOLD refused (${r.status}): ${r.data.error || ""}`, true);
}

async function resume() {
  const r = await act("/api/resume");
  if (r && r.status === 200) say("resumed: vehicles re-engage OFFBOARD");
  else if (r && r.status !== 401) say(`resume refused (${r.status}): ${r.data.error || ""}`, true);
}

async function upload() {
  const file = $("mission-file").files[0];
  const list = $("upload-errors");
  list.replaceChildren();
  if (!file) { say("choose a mission file first", true); return; }
  const name = file.name.replace(/[^A-Za-z0-9_.-]/g, "_").slice(0, 64) || "upload.yaml";
  const r = await act(`/api/mission?name=${encodeURIComponent(name)}`, await file.text());
  if (!r) return;
  if (r.status === 200) { say(`accepted: ${r.data.mission}`); return; }
  if (r.status === 401) return;
  say(`upload refused (${r.status})${r.data.reason ? ": " + r.data.reason : ""}`, true);
  const errors = r.data.errors || [r.data.error || "unknown error"];
  list.replaceChildren(...errors.map((e) => { const li = document.createElement("li"); li.textContent = e; return li; }));
}

window.addEventListener("DOMContentLoaded", () => {
  const tok = $("token");
  tok.value = sessionStorage.getItem("gcs-token") || "";
  tok.addEventListener("change", () => sessionStorage.setItem("gcs-token", tok.value.trim()));
  $("hold").addEventListener("click", hold);
  $("resume").addEventListener("click", resume);
  $("upload").addEventListener("click", upload);
  connect();
});
