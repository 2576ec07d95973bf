// The live map: nodes of the active map, and every live session's filtered pose with its 95 %
// covariance ellipse, raw S-BEV measurement, trail and matched node. Data arrive by server-sent
// events; drawing happens once per animation frame at most, so 20 sessions stay smooth.
"use strict";

const params = new URLSearchParams(location.search);
const apiKey = params.get("key");
const keyQuery = apiKey ? "key=" + encodeURIComponent(apiKey) : "";
const COLORS = ["#2563eb", "#db2777", "#059669", "#7c3aed", "#ea580c", "#0891b2", "#65a30d", "#9333ea",
  "#dc2626", "#0d9488", "#ca8a04", "#4f46e5"];

const canvas = document.getElementById("map");
const ctx = canvas.getContext("2d");
const state = { nodes: [], sessions: [], selected: null, mapVersion: null, dirty: true, colors: new Map() };
window.sbevLive = state;  // for tests and the curious

function withKey(url) { return keyQuery ? url + (url.includes("?") ? "&" : "?") + keyQuery : url; }

async function loadMap() {
  const r = await fetch("/v1/map", { headers: apiKey ? { "X-API-Key": apiKey } : {} });
  if (!r.ok) { setStatus("down", "map: " + r.status); return; }
  const m = await r.json();
  state.nodes = m.nodes;
  state.mapVersion = m.map_version;
  state.dirty = true;
}

function setStatus(kind, text) {
  const el = document.getElementById("status");
  el.className = "status " + kind;
  el.textContent = text;
}

function colorOf(tag) {
  if (!state.colors.has(tag)) state.colors.set(tag, COLORS[state.colors.size % COLORS.length]);
  return state.colors.get(tag);
}

// map frame (x right, y up) -> canvas pixels, fitted to the nodes with a margin
function transform() {
  const w = canvas.clientWidth, h = canvas.clientHeight;
  const pts = state.nodes.length ? state.nodes : [[0, 0]];
  let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
  for (const p of pts) { x0 = Math.min(x0, p[0]); x1 = Math.max(x1, p[0]); y0 = Math.min(y0, p[1]); y1 = Math.max(y1, p[1]); }
  const pad = 40, span = Math.max(x1 - x0, y1 - y0, 20);
  const s = Math.min((w - 2 * pad) / Math.max(x1 - x0, 1e-6), (h - 2 * pad) / Math.max(y1 - y0, 1e-6), (Math.min(w, h) - 2 * pad) / span * 4);
  const cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
  return { s, f: (x, y) => [w / 2 + (x - cx) * s, h / 2 - (y - cy) * s] };
}

function ellipse(t, pose, cov) {
  // 95 % region of the 2-D position: chi2(2) = 5.991
  const a = cov[0][0], b = cov[0][1], d = cov[1][1];
  const tr = (a + d) / 2, det = Math.sqrt(Math.max(((a - d) / 2) ** 2 + b * b, 0));
  const l1 = tr + det, l2 = Math.max(tr - det, 0);
  const ang = Math.atan2(l1 - a, b || 1e-12);
  const k = Math.sqrt(5.991);
  const [px, py] = t.f(pose.x, pose.y);
  ctx.beginPath();
  ctx.ellipse(px, py, Math.max(k * Math.sqrt(l1) * t.s, 2), Math.max(k * Math.sqrt(l2) * t.s, 2), -ang, 0, 2 * Math.PI);
  ctx.fill();
  ctx.stroke();
}

function cross(x, y, r) {
  ctx.beginPath();
  ctx.moveTo(x - r, y - r); ctx.lineTo(x + r, y + r);
  ctx.moveTo(x - r, y + r); ctx.lineTo(x + r, y - r);
  ctx.stroke();
}

function draw() {
  const dpr = window.devicePixelRatio || 1;
  if (canvas.width !== canvas.clientWidth * dpr || canvas.height !== canvas.clientHeight * dpr) {
    canvas.width = canvas.clientWidth * dpr; canvas.height = canvas.clientHeight * dpr;
  }
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.clearRect(0, 0, canvas.clientWidth, canvas.clientHeight);
  const t = transform();
  // the route through the nodes, then the nodes with their heading
  ctx.strokeStyle = "#d1d5db"; ctx.lineWidth = 2; ctx.beginPath();
  state.nodes.forEach((n, i) => { const [x, y] = t.f(n[0], n[1]); i ? ctx.lineTo(x, y) : ctx.moveTo(x, y); });
  ctx.stroke();
  const matched = new Set(state.sessions.map((s) => s.node).filter((n) => n !== null && n !== undefined));
  for (let i = 0; i < state.nodes.length; i++) {
    const n = state.nodes[i]; const [x, y] = t.f(n[0], n[1]);
    ctx.fillStyle = matched.has(i) ? "#f59e0b" : "#9ca3af";
    ctx.beginPath(); ctx.arc(x, y, matched.has(i) ? 5 : 3.5, 0, 2 * Math.PI); ctx.fill();
    ctx.strokeStyle = "#9ca3af"; ctx.lineWidth = 1; ctx.beginPath();
    ctx.moveTo(x, y); ctx.lineTo(x + 9 * Math.cos(n[2]), y - 9 * Math.sin(n[2])); ctx.stroke();
  }
  canvas.dataset.nodes = String(state.nodes.length);
  for (const s of state.sessions) {
    const c = colorOf(s.tag);
    ctx.strokeStyle = c; ctx.lineWidth = s.tag === state.selected ? 3 : 2;
    ctx.beginPath();
    s.trail.forEach((p, i) => { const [x, y] = t.f(p[0], p[1]); i ? ctx.lineTo(x, y) : ctx.moveTo(x, y); });
    ctx.stroke();
    if (s.pose) {
      const [x, y] = t.f(s.pose.x, s.pose.y);
      if (s.node !== null && s.node !== undefined && state.nodes[s.node]) {  // to the matched node
        const n = state.nodes[s.node]; const [nx, ny] = t.f(n[0], n[1]);
        ctx.setLineDash([4, 4]); ctx.lineWidth = 1; ctx.beginPath(); ctx.moveTo(x, y); ctx.lineTo(nx, ny); ctx.stroke(); ctx.setLineDash([]);
      }
      if (s.covariance) { ctx.fillStyle = c + "22"; ctx.lineWidth = 1; ellipse(t, s.pose, s.covariance); }
      ctx.fillStyle = c; ctx.beginPath(); ctx.arc(x, y, 5, 0, 2 * Math.PI); ctx.fill();
      ctx.lineWidth = 3; ctx.beginPath(); ctx.moveTo(x, y);
      ctx.lineTo(x + 16 * Math.cos(s.pose.theta), y - 16 * Math.sin(s.pose.theta)); ctx.stroke();
    }
    if (s.measurement) {
      const [mx, my] = t.f(s.measurement.pose.x, s.measurement.pose.y);
      ctx.strokeStyle = s.measurement.accepted ? "#111827" : "#dc2626"; ctx.lineWidth = 2; cross(mx, my, 5);
    }
  }
  state.dirty = false;
}

function renderList() {
  const ul = document.getElementById("sessions");
  document.getElementById("nosessions").hidden = state.sessions.length > 0;
  const seen = new Set();
  for (const s of state.sessions) {
    seen.add(s.tag);
    let li = ul.querySelector(`li[data-tag="${s.tag}"]`);
    if (!li) {
      li = document.createElement("li");
      li.dataset.tag = s.tag;
      li.innerHTML = '<span class="swatch"></span><span class="name"></span><span class="meta"></span>';
      li.onclick = () => { state.selected = s.tag; renderDetail(); state.dirty = true; };
      ul.appendChild(li);
    }
    li.querySelector(".swatch").style.background = colorOf(s.tag);
    li.querySelector(".name").textContent = s.vehicle_id;
    li.querySelector(".meta").textContent = `${s.frames} frames · node ${s.node ?? "–"}`;
    li.classList.toggle("selected", s.tag === state.selected);
    if (s.pose) { li.dataset.x = s.pose.x.toFixed(2); li.dataset.y = s.pose.y.toFixed(2); }
    li.dataset.frames = String(s.frames);
  }
  for (const li of [...ul.children]) if (!seen.has(li.dataset.tag)) li.remove();
  if (!state.selected && state.sessions.length) state.selected = state.sessions[0].tag;
  document.getElementById("summary").textContent =
    `map version ${state.mapVersion ?? "–"} · ${state.nodes.length} nodes · ${state.sessions.length} live sessions`;
}

let lastImages = 0;
function renderDetail() {
  const s = state.sessions.find((x) => x.tag === state.selected);
  const box = document.getElementById("detail");
  box.hidden = !s;
  if (!s) return;
  document.getElementById("detail-title").textContent = s.vehicle_id;
  const now = Date.now();
  if (now - lastImages > 500) {  // two image refreshes a second are plenty
    lastImages = now;
    if (s.has_sbev) document.getElementById("sbev").src = withKey(`/v1/live/sessions/${s.tag}/sbev.png?t=${now}`);
    if (s.node !== null && s.node !== undefined) {
      document.getElementById("avg").src = withKey(`/v1/live/nodes/${s.node}/average.png`);
      document.getElementById("avg-caption").textContent = `node ${s.node} (average)`;
    }
  }
  const fmt = (v, d = 2) => (v === null || v === undefined ? "–" : Number(v).toFixed(d));
  const sd = s.covariance ? Math.sqrt(Math.max(s.covariance[0][0], s.covariance[1][1])) : null;
  const rows = [
    ["pose x, y", s.pose ? `${fmt(s.pose.x)} m, ${fmt(s.pose.y)} m` : "–"],
    ["heading", s.pose ? `${fmt((s.pose.theta * 180) / Math.PI, 1)}°` : "–"],
    ["position σ (max)", sd === null ? "–" : `${fmt(sd)} m`],
    ["node", s.node ?? "–"],
    ["measurement", s.measurement ? (s.measurement.accepted ? "accepted" : "gated out") : "–"],
    ["frames / gated", `${s.frames} / ${s.gated}`],
    ["map version", s.map_version],
  ];
  document.getElementById("detail-values").innerHTML = rows.map(([k, v]) => `<dt>${k}</dt><dd>${v}</dd>`).join("");
}

function frame() {
  if (state.dirty) draw();
  requestAnimationFrame(frame);
}

function connect() {
  const es = new EventSource(withKey("/v1/live/stream"));
  es.onopen = () => setStatus("live", "live");
  es.onerror = () => setStatus("down", "reconnecting…");
  es.onmessage = (ev) => {
    const snap = JSON.parse(ev.data);
    if (snap.map_version !== state.mapVersion) loadMap();
    state.sessions = snap.sessions;
    state.dirty = true;
    renderList();
    renderDetail();
  };
}

window.addEventListener("resize", () => { state.dirty = true; });
loadMap().then(() => { connect(); requestAnimationFrame(frame); });
