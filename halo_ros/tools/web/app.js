// HALO live page: listens to /events (server-sent events, one per new state) and draws each
// state; the buttons POST /command/<name> with the token (X-Halo-Token). No external assets.
"use strict";
const $ = (id) => document.getElementById(id);
// What a test or a curious user reads: the latest state, how many new states were drawn, and
// the top view's last world -> canvas transform (top: s px per m about the centre cx, cy m).
window.halo = { state: null, updates: 0, failures: 0, renderMs: 0, top: null };

function takeTokenFromUrl() {
  // #token=... (the address the node logs at start-up): into the token field, out of the bar.
  const m = location.hash.match(/token=([^&]+)/);
  if (m) {
    $("token").value = decodeURIComponent(m[1]);
    history.replaceState(null, "", location.pathname);  // keep it out of the address bar
  }
}
takeTokenFromUrl();
window.addEventListener("hashchange", takeTokenFromUrl);  // pasted into an open page

const fmt = (v, d) => (v === null || v === undefined || Number.isNaN(v)) ? "-" : v.toFixed(d);

function view(canvas, pts, minSpan) {
  // Equal-axis world -> canvas transform fitting pts (x right, y up).
  let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
  for (const [x, y] of pts) { x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, y); y1 = Math.max(y1, y); }
  if (!Number.isFinite(x0)) { x0 = -1; x1 = 1; y0 = -1; y1 = 1; }
  const span = Math.max(minSpan, x1 - x0, y1 - y0) * 1.15;
  const cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
  const s = Math.min(canvas.width, canvas.height) / span;
  return { s, cx, cy, f: ([x, y]) => [canvas.width / 2 + (x - cx) * s, canvas.height / 2 - (y - cy) * s] };
}

function poly(ctx, v, pts, close) {
  ctx.beginPath();
  pts.forEach((p, i) => { const [u, w] = v.f(p); if (i) ctx.lineTo(u, w); else ctx.moveTo(u, w); });
  if (close) ctx.closePath();
}

function drawTop(st) {
  const c = $("top"), ctx = c.getContext("2d");
  ctx.clearRect(0, 0, c.width, c.height);
  const r = st.robot;
  const focus = [];
  if (r) focus.push(...r.joints);
  if (st.target) focus.push(st.target.position);
  if (st.object) focus.push(...st.object);
  const v = view(c, focus, 3.0);
  window.halo.top = { s: v.s, cx: v.cx, cy: v.cy };
  // 0.5 m grid
  ctx.strokeStyle = "#eee"; ctx.lineWidth = 1;
  const step = 0.5 * v.s, [ox, oy] = v.f([0, 0]);
  for (let u = ox % step; u < c.width; u += step) { ctx.beginPath(); ctx.moveTo(u, 0); ctx.lineTo(u, c.height); ctx.stroke(); }
  for (let w = oy % step; w < c.height; w += step) { ctx.beginPath(); ctx.moveTo(0, w); ctx.lineTo(c.width, w); ctx.stroke(); }
  if (st.path.length > 1) { ctx.strokeStyle = "#a4c"; ctx.lineWidth = 1.5; poly(ctx, v, st.path, false); ctx.stroke(); }
  if (st.object) { ctx.fillStyle = "rgba(220,30,30,0.15)"; ctx.strokeStyle = "#d22"; ctx.lineWidth = 2; poly(ctx, v, st.object, true); ctx.fill(); ctx.stroke(); }
  if (st.grasp_form) { ctx.setLineDash([6, 4]); ctx.strokeStyle = "#f90"; ctx.lineWidth = 2; poly(ctx, v, st.grasp_form, false); ctx.stroke(); ctx.setLineDash([]); }
  if (st.target) {
    const [u, w] = v.f(st.target.position), y = st.target.yaw;
    ctx.strokeStyle = "#1a1"; ctx.lineWidth = 2;
    ctx.beginPath(); ctx.moveTo(u - 8, w); ctx.lineTo(u + 8, w); ctx.moveTo(u, w - 8); ctx.lineTo(u, w + 8); ctx.stroke();
    ctx.beginPath(); ctx.moveTo(u, w); ctx.lineTo(u + 0.3 * v.s * Math.cos(y), w - 0.3 * v.s * Math.sin(y)); ctx.stroke();
  }
  if (!r) return;
  ctx.strokeStyle = "rgba(90,140,230,0.6)"; ctx.lineWidth = 1;
  for (const p of r.rotors) { const [u, w] = v.f(p); ctx.beginPath(); ctx.arc(u, w, st.guard_radius * v.s, 0, 2 * Math.PI); ctx.stroke(); }
  ctx.strokeStyle = "#333"; ctx.lineWidth = 4; poly(ctx, v, r.joints, false); ctx.stroke();
  r.rotors.forEach((p, i) => {
    const [u, w] = v.f(p); ctx.fillStyle = r.rotor_colours[i];
    ctx.beginPath(); ctx.arc(u, w, 7, 0, 2 * Math.PI); ctx.fill(); ctx.strokeStyle = "#222"; ctx.lineWidth = 1; ctx.stroke();
  });
  r.grippers.forEach((g, i) => { const [u, w] = v.f(g); ctx.fillStyle = r.gripper_colours[i]; ctx.fillRect(u - 4, w - 4, 8, 8); });
  const [u, w] = v.f(r.cog); ctx.fillStyle = "#03c"; ctx.beginPath(); ctx.arc(u, w, 5, 0, 2 * Math.PI); ctx.fill();
}

function plot(id, t, series, colours, yMax) {
  const c = $(id), ctx = c.getContext("2d");
  ctx.clearRect(0, 0, c.width, c.height);
  if (!t.length) return;
  const tEnd = t[t.length - 1], span = 30;
  let top = yMax;
  if (top === undefined) { top = 1e-3; for (const s of series) for (const v of s) if (v !== null && v > top) top = v; top *= 1.1; }
  const X = (tt) => c.width * (1 - (tEnd - tt) / span), Y = (v) => c.height - 4 - (c.height - 8) * v / top;
  series.forEach((s, k) => {
    ctx.strokeStyle = colours[k % colours.length]; ctx.lineWidth = 1.2; ctx.beginPath();
    let pen = false;
    s.forEach((v, i) => { if (v === null) { pen = false; return; } if (pen) ctx.lineTo(X(t[i]), Y(v)); else ctx.moveTo(X(t[i]), Y(v)); pen = true; });
    ctx.stroke();
  });
  ctx.fillStyle = "#666"; ctx.font = "11px sans-serif"; ctx.fillText(top.toPrecision(3), 3, 11);
}

const THRUST_LINES = ["#e41a1c", "#377eb8", "#4daf4a", "#984ea3", "#ff7f00", "#a65628", "#f781bf", "#555"];

function render(st) {
  $("phase").textContent = st.phase || "(none)";
  $("time").textContent = fmt(st.t, 1);
  const r = st.robot;
  $("position").textContent = r ? `x ${fmt(r.position[0], 3)}  y ${fmt(r.position[1], 3)}  z ${fmt(r.position[2], 3)}` : "-";
  $("err-pos").textContent = st.errors ? fmt(st.errors.position, 3) : "-";
  $("err-att").textContent = st.errors ? fmt(st.errors.attitude * 180 / Math.PI, 2) : "-";
  drawTop(st);
  const h = st.history;
  plot("plot-pos", h.t, [h.position_error], ["#c22"]);
  plot("plot-att", h.t, [h.attitude_error.map((v) => v === null ? null : v * 180 / Math.PI)], ["#26c"]);
  const cols = h.thrusts.length ? h.thrusts[0].map((_, i) => h.thrusts.map((row) => row[i])) : [];
  plot("plot-thr", h.t, cols, THRUST_LINES, st.thrust_max);
  const body = $("health").tBodies[0];
  body.replaceChildren(...st.health.map((s) => {
    const tr = document.createElement("tr");
    tr.className = s.stale ? "stale" : s.level;
    for (const text of [s.stale ? "STALE" : s.level, s.name, s.message]) {
      const td = document.createElement("td"); td.textContent = text; tr.appendChild(td);
    }
    return tr;
  }));
}

function show(st) {
  const fresh = !window.halo.state || st.seq !== window.halo.state.seq;
  window.halo.state = st;
  if (!fresh) return;
  const t0 = performance.now();
  render(st);
  window.halo.updates += 1;
  window.halo.renderMs = performance.now() - t0;
}

function listen() {
  // One event per new state on one open connection (the browser reconnects by itself).
  const events = new EventSource("/events");
  events.onmessage = (e) => { show(JSON.parse(e.data)); $("conn").textContent = "live"; $("conn").className = ""; };
  events.onerror = () => { window.halo.failures += 1; $("conn").textContent = "no connection"; $("conn").className = "warn"; };
}

async function command(name) {
  const out = $("result");
  const headers = {};
  const token = $("token").value.trim();
  if (token) headers["X-Halo-Token"] = token;
  out.textContent = `${name}: ...`; out.className = "";
  try {
    const resp = await fetch(`/command/${name}`, { method: "POST", headers });
    const body = await resp.json();
    out.textContent = `${resp.status} ${body.message}`;
    out.className = resp.ok && body.ok ? "" : "refused";
  } catch (e) {
    out.textContent = `${name}: no answer (${e})`; out.className = "refused";
  }
}

for (const b of document.querySelectorAll("#buttons button")) b.addEventListener("click", () => command(b.dataset.cmd));
listen();
