// Dashboard: polls the REST API for nodes and health, listens to the WebSocket for poses,
// and draws a top view. No framework: the page must stay fast with hundreds of nodes.
"use strict";
const token = new URLSearchParams(location.search).get("token");
const headers = token ? { Authorization: "Bearer " + token } : {};
const robots = new Map();   // robot -> {last pose, trail [[x, y], ...]}
let nodes = [];
let nodePositions = [];     // [{id, x, y}] from the cameras or the node map
let poseCount = 0, lastCount = 0;
const colours = ["#d62728", "#1f77b4", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2"];

async function getJSON(path) {
  const r = await fetch(path, { headers });
  if (!r.ok) return null;
  return r.json();
}

function bounds() {
  const pts = nodePositions.map(n => [n.x, n.y]);
  for (const r of robots.values()) for (const p of r.trail) pts.push(p);
  if (pts.length === 0) return [0, 0, 5, 5];
  let [x0, y0, x1, y1] = [Infinity, Infinity, -Infinity, -Infinity];
  for (const [x, y] of pts) { x0 = Math.min(x0, x); y0 = Math.min(y0, y); x1 = Math.max(x1, x); y1 = Math.max(y1, y); }
  const pad = 0.3 + 0.05 * Math.max(x1 - x0, y1 - y0);
  return [x0 - pad, y0 - pad, x1 + pad, y1 + pad];
}

function draw() {
  const c = document.getElementById("room"), g = c.getContext("2d");
  const [x0, y0, x1, y1] = bounds();
  const s = Math.min(c.width / (x1 - x0), c.height / (y1 - y0));
  const X = x => (x - x0) * s, Y = y => c.height - (y - y0) * s;
  g.clearRect(0, 0, c.width, c.height);
  g.fillStyle = "#555";
  for (const n of nodePositions) {
    g.fillRect(X(n.x) - 4, Y(n.y) - 4, 8, 8);
    g.fillText(String(n.id), X(n.x) + 6, Y(n.y) - 6);
  }
  for (const [id, r] of robots) {
    const col = colours[(id - 1) % colours.length];
    g.strokeStyle = col; g.beginPath();
    r.trail.forEach(([x, y], i) => i ? g.lineTo(X(x), Y(y)) : g.moveTo(X(x), Y(y)));
    g.stroke();
    const [x, y] = r.trail[r.trail.length - 1];
    g.fillStyle = col; g.beginPath(); g.arc(X(x), Y(y), 6, 0, 2 * Math.PI); g.fill();
  }
}

function fmt(v, d = 3) { return typeof v === "number" ? v.toFixed(d) : (v ?? ""); }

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
  const where = new Map(nodePositions.map(p => [Number(p.id), p]));
  for (const n of nodes) {
    const p = where.get(n.node);
    nb.insertAdjacentHTML("beforeend",
      `<tr data-node="${n.node}"><td>${n.node}</td><td>${fmt(n.last_seen, 1)}</td><td>${n.reports ?? ""}</td>` +
      `<td>${n.synced ? "yes" : "no"}</td><td>${fmt(n.rate_ppm, 0)}</td>` +
      `<td>${p ? fmt(p.x, 2) : ""}</td><td>${p ? fmt(p.y, 2) : ""}</td></tr>`);
  }
}

function onPose(p) {
  poseCount++;
  let r = robots.get(p.robot);
  if (!r) { r = { trail: [] }; robots.set(p.robot, r); }
  r.pose = p;
  const pos = p.tracked || p.position;
  r.trail.push([pos[0], pos[1]]);
  if (r.trail.length > 400) r.trail.shift();
}

function connect() {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const ws = new WebSocket(`${proto}://${location.host}/api/v1/ws` + (token ? `?token=${encodeURIComponent(token)}` : ""));
  const badge = document.getElementById("link");
  ws.onopen = () => { badge.textContent = "live"; badge.className = "badge on"; };
  ws.onclose = () => { badge.textContent = "reconnecting"; badge.className = "badge off"; setTimeout(connect, 2000); };
  ws.onmessage = ev => { const e = JSON.parse(ev.data); if (e.type === "pose") onPose(e); };
}

async function poll() {
  nodes = (await getJSON("/api/v1/nodes")) || nodes;
  // CAMERAS.json (docs/cameras.md): a list of cameras, camera id = node id.
  const cams = await getJSON("/api/v1/cameras");
  if (cams && Array.isArray(cams.cameras)) {
    nodePositions = cams.cameras.filter(c => c.center).map(c => ({ id: c.id, x: c.center[0], y: c.center[1] }));
  } else {
    const nm = await getJSON("/api/v1/nodemap");
    if (nm) nodePositions = nm.nodes.map(n => ({ id: n.id, x: n.position[0], y: n.position[1] }));
  }
  const h = await getJSON("/api/v1/health");
  if (h) document.getElementById("health").textContent = JSON.stringify(h, null, 1);
  document.getElementById("rate").textContent = `${poseCount - lastCount} poses in the last 2 s`;
  lastCount = poseCount;
}

async function start() {
  // Each robot's last minute from the history, so a page opened late shows the trail at once.
  for (const r of (await getJSON("/api/v1/robots")) || []) {
    const past = await getJSON(`/api/v1/robots/${r.robot}/poses?since=${r.t - 60}&limit=400`);
    for (const p of past && past.length ? past : [r]) onPose(p);
  }
  lastCount = poseCount;  // history is not "live" rate
  connect();
  await poll();
  setInterval(poll, 2000);
  setInterval(() => { draw(); renderTables(); }, 200);
  draw(); renderTables();
}
start();
