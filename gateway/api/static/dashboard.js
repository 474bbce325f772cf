// Dashboard: polls the REST API for nodes, cameras, the node map and health, listens to the
// WebSocket for poses and groups, and draws the room from above and from the side, the node
// map, and small charts of latency and t^u. No framework and nothing loaded from elsewhere:
// the page must work on a gateway without internet and stay fast with hundreds of nodes.
//
// Geometry drawn (docs/report.md "Dashboard"): cameras at their CAMERAS.json centres, their
// fields of view as the wedge between the rays through the middles of the image's left and
// right edges (top and bottom from the side), K and R of CAMERAS.json without distortion; the
// room outline is the rectangle through the camera centres (cameras stand in the corners).
// Each canvas publishes its world-to-pixel mapping in data-x0, data-y0, data-scale,
// data-margin (pixel = margin + (x - x0) * scale, from the bottom for y).
"use strict";
const token = new URLSearchParams(location.search).get("token");
const headers = token ? { Authorization: "Bearer " + token } : {};
const robots = new Map();   // robot -> {pose, trail [[x, y, z], ...]}
let nodes = [];
let cameras = [];           // CAMERAS.json entries
let nodemap = null;         // NODEMAP.json
let truth = new Map();      // robot -> [[x, y, z], ...] from a truth file the user picked
const latencies = [], spreads = [];
let poseCount = 0, lastCount = 0;
const colours = ["#d62728", "#1f77b4", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2"];
const CAMERA = "#555555", OUTLINE = "#1d2b3a", TRUTH = "#888888", MARGIN = 36;
const FOV_REACH_M = 1.5;

async function getJSON(path) {
  const r = await fetch(path, { headers });
  if (!r.ok) return null;
  return r.json();
}

function fmt(v, d = 3) { return typeof v === "number" ? v.toFixed(d) : (v ?? ""); }
function esc(s) { return String(s).replace(/[&<>"]/g, c => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;" })[c]); }
const robotColour = id => colours[(id - 1) % colours.length];

// --- camera geometry -------------------------------------------------------------------
function ray(cam, u, v) {
  // World direction of pixel (u, v): R^T K^-1 [u v 1] (no distortion), unit length.
  const K = cam.K, R = cam.R;
  const yn = (v - K[1][2]) / K[1][1];
  const xn = (u - K[0][2] - K[0][1] * yn) / K[0][0];
  const h = [xn, yn, 1];
  const d = [0, 1, 2].map(j => h[0] * R[0][j] + h[1] * R[1][j] + h[2] * R[2][j]);
  const n = Math.hypot(...d);
  return d.map(c => c / n);
}

function imageSize(cam) {
  return cam.image_size || [2 * cam.K[0][2], 2 * cam.K[1][2]];
}

function roomOutline() {
  // The rectangle through the camera centres: [x0, y0, x1, y1], or null with under 2 cameras.
  if (cameras.length < 2) return null;
  const xs = cameras.map(c => c.center[0]), ys = cameras.map(c => c.center[1]);
  const o = [Math.min(...xs), Math.min(...ys), Math.max(...xs), Math.max(...ys)];
  return o[2] - o[0] > 0.1 && o[3] - o[1] > 0.1 ? o : null;
}

// --- views -----------------------------------------------------------------------------
function nodePositions() {
  if (cameras.length) return cameras.map(c => ({ id: c.id, x: c.center[0], y: c.center[1] }));
  if (nodemap) return nodemap.nodes.filter(n => n.position).map(n => ({ id: n.id, x: n.position[0], y: n.position[1] }));
  return [];
}

function bounds() {
  const pts = nodePositions().map(n => [n.x, n.y]);
  for (const r of robots.values()) for (const p of r.trail) pts.push(p);
  for (const tr of truth.values()) for (const p of tr) pts.push(p);
  if (pts.length === 0) return [0, 0, 5, 5];
  let [x0, y0, x1, y1] = [Infinity, Infinity, -Infinity, -Infinity];
  for (const [x, y] of pts) { x0 = Math.min(x0, x); y0 = Math.min(y0, y); x1 = Math.max(x1, x); y1 = Math.max(y1, y); }
  const pad = 0.3 + 0.05 * Math.max(x1 - x0, y1 - y0);
  return [x0 - pad, y0 - pad, x1 + pad, y1 + pad];
}

function niceStep(span, ticks) {
  const raw = span / ticks, p = Math.pow(10, Math.floor(Math.log10(raw)));
  for (const m of [1, 2, 5, 10]) if (m * p >= raw) return m * p;
  return 10 * p;
}

function frame(c, x0, y0, x1, y1) {
  // A mapping with equal scale on both axes, published on the canvas element.
  const s = Math.min((c.width - 2 * MARGIN) / (x1 - x0), (c.height - 2 * MARGIN) / (y1 - y0));
  c.dataset.x0 = x0; c.dataset.y0 = y0; c.dataset.scale = s; c.dataset.margin = MARGIN;
  return { s, X: x => MARGIN + (x - x0) * s, Y: y => c.height - MARGIN - (y - y0) * s, x0, y0, x1, y1 };
}

function axes(g, c, f, xlabel, ylabel) {
  const xr = (c.width - 2 * MARGIN) / f.s + f.x0, yr = (c.height - 2 * MARGIN) / f.s + f.y0;
  const step = niceStep(Math.max(xr - f.x0, yr - f.y0), 8);
  g.font = "11px system-ui, sans-serif"; g.lineWidth = 1;
  for (let x = Math.ceil(f.x0 / step) * step; x <= xr + 1e-9; x += step) {
    g.strokeStyle = "#eef0f3"; g.beginPath(); g.moveTo(f.X(x), MARGIN); g.lineTo(f.X(x), c.height - MARGIN); g.stroke();
    g.fillStyle = "#444"; g.fillText(x.toFixed(step < 1 ? 1 : 0), f.X(x) - 8, c.height - MARGIN + 14);
  }
  for (let y = Math.ceil(f.y0 / step) * step; y <= yr + 1e-9; y += step) {
    g.strokeStyle = "#eef0f3"; g.beginPath(); g.moveTo(MARGIN, f.Y(y)); g.lineTo(c.width - MARGIN, f.Y(y)); g.stroke();
    g.fillStyle = "#444"; g.fillText(y.toFixed(step < 1 ? 1 : 0), 4, f.Y(y) + 4);
  }
  g.strokeStyle = "#99a"; g.strokeRect(MARGIN, MARGIN, c.width - 2 * MARGIN, c.height - 2 * MARGIN);
  g.fillStyle = "#444";
  g.fillText(xlabel, c.width - MARGIN - 30, c.height - 4);
  g.fillText(ylabel, 4, MARGIN - 8);
  // Scale bar: one metre, bottom right inside the frame.
  const bx = c.width - MARGIN - 10 - f.s, by = c.height - MARGIN - 12;
  g.strokeStyle = "#222"; g.lineWidth = 2;
  g.beginPath(); g.moveTo(bx, by); g.lineTo(bx + f.s, by); g.moveTo(bx, by - 4); g.lineTo(bx, by + 4);
  g.moveTo(bx + f.s, by - 4); g.lineTo(bx + f.s, by + 4); g.stroke();
  g.fillStyle = "#222"; g.fillText("1 m", bx + f.s / 2 - 8, by - 6);
}

function wedge(g, f, cx, cy, a, b, colour) {
  g.fillStyle = colour; g.globalAlpha = 0.12;
  g.beginPath(); g.moveTo(f.X(cx), f.Y(cy)); g.lineTo(f.X(a[0]), f.Y(a[1])); g.lineTo(f.X(b[0]), f.Y(b[1]));
  g.closePath(); g.fill(); g.globalAlpha = 1;
}

function ellipse(g, f, x, y, cov, colour) {
  // 2-sigma ellipse of a 2x2 covariance (m^2).
  const [a, b, d] = [cov[0][0], cov[0][1], cov[1][1]];
  const tr = (a + d) / 2, det = Math.sqrt(Math.max(0, ((a - d) / 2) ** 2 + b * b));
  const l1 = tr + det, l2 = Math.max(0, tr - det), ang = Math.atan2(l1 - a, b || 1e-12);
  g.strokeStyle = colour; g.lineWidth = 1; g.beginPath();
  g.ellipse(f.X(x), f.Y(y), 2 * Math.sqrt(l1) * f.s, 2 * Math.sqrt(l2) * f.s, -ang, 0, 2 * Math.PI);
  g.stroke();
}

function drawTop() {
  const c = document.getElementById("room"), g = c.getContext("2d");
  const f = frame(c, ...bounds());
  g.clearRect(0, 0, c.width, c.height);
  axes(g, c, f, "x (m)", "y (m)");
  for (const cam of cameras) {
    const [w, h] = imageSize(cam), C = cam.center;
    const l = ray(cam, 0, h / 2), r = ray(cam, w, h / 2);
    wedge(g, f, C[0], C[1], [C[0] + FOV_REACH_M * l[0], C[1] + FOV_REACH_M * l[1]],
      [C[0] + FOV_REACH_M * r[0], C[1] + FOV_REACH_M * r[1]], CAMERA);
  }
  const o = roomOutline();
  if (o) {
    g.strokeStyle = OUTLINE; g.lineWidth = 3;
    g.strokeRect(f.X(o[0]), f.Y(o[3]), (o[2] - o[0]) * f.s, (o[3] - o[1]) * f.s);
  }
  g.setLineDash([5, 4]); g.strokeStyle = TRUTH; g.lineWidth = 1.5;
  for (const tr of truth.values()) {
    g.beginPath(); tr.forEach(([x, y], i) => i ? g.lineTo(f.X(x), f.Y(y)) : g.moveTo(f.X(x), f.Y(y))); g.stroke();
  }
  g.setLineDash([]);
  for (const [id, r] of robots) {
    g.strokeStyle = robotColour(id); g.lineWidth = 1; g.beginPath();
    r.trail.forEach(([x, y], i) => i ? g.lineTo(f.X(x), f.Y(y)) : g.moveTo(f.X(x), f.Y(y)));
    g.stroke();
  }
  g.font = "11px system-ui, sans-serif";
  for (const cam of cameras) {
    const C = cam.center, d = cam.viewing_direction;
    g.strokeStyle = CAMERA; g.lineWidth = 2; g.beginPath();
    g.moveTo(f.X(C[0]), f.Y(C[1])); g.lineTo(f.X(C[0] + 0.5 * d[0]), f.Y(C[1] + 0.5 * d[1])); g.stroke();
  }
  g.fillStyle = CAMERA;
  for (const n of nodePositions()) {
    g.fillRect(Math.round(f.X(n.x)) - 4, Math.round(f.Y(n.y)) - 4, 8, 8);
    g.fillText(String(n.id), f.X(n.x) + 6, f.Y(n.y) - 6);
  }
  for (const [id, r] of robots) {
    const [x, y] = r.trail[r.trail.length - 1], col = robotColour(id);
    const cov = r.pose.covariance;
    if (Array.isArray(cov)) ellipse(g, f, x, y, cov, col);
    g.fillStyle = col; g.beginPath(); g.arc(f.X(x), f.Y(y), 6, 0, 2 * Math.PI); g.fill();
    g.fillText(`robot ${id}`, f.X(x) + 8, f.Y(y) + 12);
  }
}

function drawSide() {
  const c = document.getElementById("side"), g = c.getContext("2d");
  const [x0, , x1] = bounds();
  let z1 = 1;
  for (const cam of cameras) z1 = Math.max(z1, cam.center[2]);
  for (const r of robots.values()) for (const p of r.trail) z1 = Math.max(z1, p[2]);
  const f = frame(c, x0, -0.1, x1, z1 + 0.3);
  g.clearRect(0, 0, c.width, c.height);
  axes(g, c, f, "x (m)", "z (m)");
  g.strokeStyle = OUTLINE; g.lineWidth = 2; g.beginPath(); g.moveTo(f.X(x0), f.Y(0)); g.lineTo(f.X(x1), f.Y(0)); g.stroke();
  for (const cam of cameras) {
    const [w, h] = imageSize(cam), C = cam.center;
    const t = ray(cam, w / 2, 0), b = ray(cam, w / 2, h);
    wedge(g, f, C[0], C[2], [C[0] + FOV_REACH_M * t[0], C[2] + FOV_REACH_M * t[2]],
      [C[0] + FOV_REACH_M * b[0], C[2] + FOV_REACH_M * b[2]], CAMERA);
    g.fillStyle = CAMERA; g.fillRect(Math.round(f.X(C[0])) - 4, Math.round(f.Y(C[2])) - 4, 8, 8);
  }
  for (const [id, r] of robots) {
    g.fillStyle = robotColour(id); g.globalAlpha = 0.35;
    for (const p of r.trail) g.fillRect(f.X(p[0]) - 1, f.Y(p[2]) - 1, 2, 2);
    g.globalAlpha = 1;
    const p = r.trail[r.trail.length - 1];
    g.beginPath(); g.arc(f.X(p[0]), f.Y(p[2]), 5, 0, 2 * Math.PI); g.fill();
  }
}

function drawChart(id, values, unit) {
  const c = document.getElementById(id), g = c.getContext("2d");
  g.clearRect(0, 0, c.width, c.height);
  g.font = "11px system-ui, sans-serif"; g.fillStyle = "#444";
  if (!values.length) { g.fillText("no data yet", 10, c.height / 2); return; }
  const max = Math.max(...values, 1e-9), m = 18;
  g.strokeStyle = "#eef0f3"; g.strokeRect(m, 4, c.width - m - 4, c.height - m);
  g.strokeStyle = "#1f77b4"; g.lineWidth = 1.5; g.beginPath();
  values.forEach((v, i) => {
    const x = m + (i / Math.max(values.length - 1, 1)) * (c.width - m - 6);
    const y = c.height - m - (v / max) * (c.height - m - 8);
    i ? g.lineTo(x, y) : g.moveTo(x, y);
  });
  g.stroke();
  g.fillText(`max ${max.toFixed(2)} ${unit}`, m + 4, 16);
  g.fillText(`last ${values[values.length - 1].toFixed(2)} ${unit}`, c.width - 110, c.height - 4);
}

function drawNodemap() {
  const view = document.getElementById("nodemap-view");
  if (!nodemap) { view.hidden = true; return; }
  view.hidden = false;
  const placed = nodemap.nodes.filter(n => n.position);
  document.getElementById("nodemap-info").textContent =
    `(${nodemap.method}, ${nodemap.frame} frame): ${placed.length} of ${nodemap.nodes.length} placed, ` +
    `${nodemap.nodes.filter(n => n.good).length} good`;
  const svg = document.getElementById("nodemap-svg");
  if (svg.dataset.drawn === JSON.stringify([nodemap.method, nodemap.nodes.length, placed.map(n => n.position)])) return;
  svg.dataset.drawn = JSON.stringify([nodemap.method, nodemap.nodes.length, placed.map(n => n.position)]);
  if (!placed.length) { svg.innerHTML = ""; return; }
  let [x0, y0, x1, y1] = [Infinity, Infinity, -Infinity, -Infinity];
  for (const n of placed) { const [x, y] = n.position; x0 = Math.min(x0, x); y0 = Math.min(y0, y); x1 = Math.max(x1, x); y1 = Math.max(y1, y); }
  const span = Math.max(x1 - x0, y1 - y0, 0.5), pad = 0.08 * span, r = 0.012 * span;
  // World coordinates in the SVG: x right, y up (the group flips y); viewBox in flipped units.
  svg.setAttribute("viewBox", `${x0 - pad} ${-(y1 + pad)} ${x1 - x0 + 2 * pad} ${y1 - y0 + 2 * pad}`);
  svg.setAttribute("preserveAspectRatio", "xMidYMid meet");
  const parts = [`<g id="nodemap-world" transform="scale(1,-1)">`];
  for (const n of placed) {
    const [x, y] = n.position, col = n.good ? "#2ca02c" : "#d62728";
    if (n.heading !== null && n.heading !== undefined) {
      const L = 3 * r;
      parts.push(`<line x1="${x}" y1="${y}" x2="${x + L * Math.cos(n.heading)}" y2="${y + L * Math.sin(n.heading)}" stroke="${col}" stroke-width="${r / 3}"/>`);
    }
    const res = n.residual_m === null || n.residual_m === undefined ? "–" : `${n.residual_m.toFixed(3)} m`;
    parts.push(`<circle class="node ${n.good ? "good" : "bad"}" data-node="${n.id}" cx="${x}" cy="${y}" r="${r}" fill="${col}"><title>node ${n.id}, ${n.good ? "good" : "bad"}, residual ${res}</title></circle>`);
  }
  parts.push("</g>");
  svg.innerHTML = parts.join("");
}

function nodeState(n) {
  const age = n.age_s ?? Infinity;
  if (age > 10) return ["bad", "lost"];
  if (!n.synced) return ["warn", "unsynced"];
  if (age > 3) return ["warn", "quiet"];
  return ["ok", "ok"];
}

function renderTables() {
  const rb = document.querySelector("#robots tbody");
  rb.innerHTML = "";
  for (const [id, r] of [...robots].sort((a, b) => a[0] - b[0])) {
    const p = r.pose, pos = p.tracked || p.position;
    rb.insertAdjacentHTML("beforeend",
      `<tr data-robot="${id}"><td>${id}</td><td>${fmt(p.t, 1)}</td><td>${fmt(pos[0])}</td><td>${fmt(pos[1])}</td>` +
      `<td>${fmt(pos[2])}</td><td>${(p.views || []).join(" ")}</td><td>${fmt(p.reproj_rms_px, 2)}</td>` +
      `<td>${fmt(p.latency_s, 1)}</td><td>${p.accepted === false ? "jump" : ""}</td></tr>`);
  }
  const nb = document.querySelector("#nodes tbody");
  nb.innerHTML = "";
  const where = new Map(nodePositions().map(p => [Number(p.id), p]));
  for (const n of nodes) {
    const p = where.get(n.node), [cls, label] = nodeState(n);
    const beacons = n.beacons_sent ? `${n.beacons_delivered ?? 0}/${n.beacons_sent}` : "";
    nb.insertAdjacentHTML("beforeend",
      `<tr data-node="${n.node}" class="state-${cls}"><td>${n.node}</td><td>${fmt(n.last_seen, 1)}</td><td>${n.reports ?? ""}</td>` +
      `<td>${n.synced ? "yes" : "no"}</td><td>${fmt(n.rate_ppm, 0)}</td>` +
      `<td>${p ? fmt(p.x, 2) : ""}</td><td>${p ? fmt(p.y, 2) : ""}</td><td>${fmt(n.age_s, 1)}</td>` +
      `<td>${fmt(n.offset_ms, 2)}</td><td>${fmt(n.jitter_ms, 2)}</td><td>${beacons}</td>` +
      `<td>${n.duplicates ?? ""}</td><td>${label}</td></tr>`);
  }
}

function flatten(obj, prefix, out) {
  for (const [k, v] of Object.entries(obj)) {
    const key = prefix ? `${prefix} ${k}` : k;
    if (v && typeof v === "object" && !Array.isArray(v)) flatten(v, key, out);
    else out.push([key.replace(/_/g, " "), Array.isArray(v) ? (v.length ? v.join("; ") : "none") : v]);
  }
  return out;
}

function renderHealth(h) {
  // One section per part of the health record; the top-level numbers under "service".
  const sections = [["service", Object.entries(h).filter(([, v]) => v === null || typeof v !== "object")
    .map(([k, v]) => [k.replace(/_/g, " "), v])]];
  for (const [k, v] of Object.entries(h)) if (v && typeof v === "object") sections.push([k, flatten(v, "", [])]);
  const cell = v => v === null || v === undefined ? "–" : typeof v === "number" ? (Number.isInteger(v) ? v : v.toFixed(3)) : esc(v);
  document.getElementById("health").innerHTML = sections.map(([name, rows]) =>
    `<section data-part="${esc(name)}"><h3>${esc(name)}</h3><table>` +
    rows.map(([k, v]) => `<tr><td>${esc(k)}</td><td class="${k === "status" ? (v === "ok" ? "state-ok" : "state-warn") : ""}">${cell(v)}</td></tr>`).join("") +
    `</table></section>`).join("");
}

function onPose(p) {
  if (!p.provisional) poseCount++;  // provisional poses: revised by the closed group's
  let r = robots.get(p.robot);
  if (!r) { r = { trail: [] }; robots.set(p.robot, r); }
  const revises = r.pose && r.pose.index === p.index && r.trail.length > 0;
  r.pose = p;
  const pos = p.tracked || p.position;
  if (revises) r.trail[r.trail.length - 1] = [pos[0], pos[1], pos[2]];
  else r.trail.push([pos[0], pos[1], pos[2]]);
  if (r.trail.length > 400) r.trail.shift();
  if (!p.provisional && typeof p.latency_s === "number") { latencies.push(p.latency_s); if (latencies.length > 120) latencies.shift(); }
}

function onGroup(g) {
  if (g.late || !g.views || g.views.length < 2) return;
  spreads.push(g.t_u_ms); if (spreads.length > 120) spreads.shift();
}

function connect() {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const ws = new WebSocket(`${proto}://${location.host}/api/v1/ws` + (token ? `?token=${encodeURIComponent(token)}` : ""));
  const badge = document.getElementById("link");
  ws.onopen = () => { badge.textContent = "live"; badge.className = "badge on"; };
  ws.onclose = () => { badge.textContent = "reconnecting"; badge.className = "badge off"; setTimeout(connect, 2000); };
  ws.onmessage = ev => {
    const e = JSON.parse(ev.data);
    if (e.type === "pose") onPose(e);
    else if (e.type === "group") onGroup(e);
    else if (e.type === "nodemap") { const { type, ...nm } = e; nodemap = nm; }
  };
}

async function poll() {
  nodes = (await getJSON("/api/v1/nodes")) || nodes;
  // CAMERAS.json (docs/cameras.md): a list of cameras, camera id = node id.
  const cams = await getJSON("/api/v1/cameras");
  if (cams && Array.isArray(cams.cameras)) cameras = cams.cameras.filter(c => c.center && c.K && c.R);
  nodemap = (await getJSON("/api/v1/nodemap")) || nodemap;
  const h = await getJSON("/api/v1/health");
  if (h) renderHealth(h);
  document.getElementById("rate").textContent = `${poseCount - lastCount} poses in the last 2 s`;
  lastCount = poseCount;
}

function readTruth(text) {
  // An emulator truth file (docs/emulator.md "Ground truth"): robot samples every 10 ms.
  const out = new Map(), seen = new Map();
  for (const line of text.split("\n")) {
    if (!line.includes('"robot"')) continue;
    let rec;
    try { rec = JSON.parse(line); } catch { continue; }
    if (rec.type !== "robot") continue;
    const k = seen.get(rec.robot) || 0;
    seen.set(rec.robot, k + 1);
    if (k % 5) continue;  // every 5th sample: 50 ms is plenty for a path
    if (!out.has(rec.robot)) out.set(rec.robot, []);
    out.get(rec.robot).push(rec.position);
  }
  return out;
}

function draw() { drawTop(); drawSide(); drawNodemap(); drawChart("latency", latencies, "s"); drawChart("tu", spreads, "ms"); }

async function start() {
  document.getElementById("truthfile").addEventListener("change", async ev => {
    const file = ev.target.files[0];
    if (!file) return;
    truth = readTruth(await file.text());
    document.getElementById("truthinfo").textContent =
      `truth of ${truth.size} robot(s) from ${file.name} (the path only: its clock is the emulator's)`;
  });
  // Each robot's last minute from the history, so a page opened late shows the trail at once.
  for (const r of (await getJSON("/api/v1/robots")) || []) {
    // newest first (the API's order): the freshest 400, replayed oldest first
    const past = await getJSON(`/api/v1/robots/${r.robot}/poses?since=${r.t - 60}&limit=400`);
    for (const p of past && past.length ? past.reverse() : [r]) onPose(p);
  }
  lastCount = poseCount;  // history is not "live" rate
  connect();
  await poll();
  setInterval(poll, 2000);
  setInterval(() => { draw(); renderTables(); }, 200);
  draw(); renderTables();
}
start();
