// utm4d live traffic view: plain JavaScript + SVG, no dependencies, works offline.
// Live: WebSocket /ws/view (frames hello | plan | event | snapshot, see docs/webui.md).
// Replay: /?replay=<set>|latest loads GET /replay/<set> and plays it with a time slider.
"use strict";

const NS = "http://www.w3.org/2000/svg";
const COLORS = ["#4dabf7", "#f783ac", "#69db7c", "#ffa94d", "#b197fc", "#3bc9db", "#ffd43b", "#ff8787"];
const params = new URLSearchParams(location.search);
const TOKEN = params.get("token");
const REPLAY = params.get("replay");
const TOP = { w: 800, h: 600, pad: 40 };
const SIDE = { w: 800, h: 150, pad: 22 };

const S = {
  delta: null, tau: null, period: null,
  plans: {},      // id -> {revision, priority, epoch, waypoints, previous, changed}
  drones: [],     // ViewDrone list of the last snapshot
  trails: {},     // id -> [[t, x, y, z]]
  pairs: [], conflicts: [],
  events: [], seen: new Set(),
  colors: {}, bounds: null, time: null, lastSnapshot: 0, snapshots: 0,
};

// ------------------------------------------------------------------------------------------
// helpers

function el(tag, attrs, parent) {
  const e = document.createElementNS(NS, tag);
  for (const k in attrs || {}) e.setAttribute(k, attrs[k]);
  if (parent) parent.appendChild(e);
  return e;
}
function clear(node) { while (node.firstChild) node.removeChild(node.firstChild); }
function color(id) {
  if (!(id in S.colors)) S.colors[id] = COLORS[Object.keys(S.colors).length % COLORS.length];
  return S.colors[id];
}
function fmt(v, d) { return v === null || v === undefined ? "–" : Number(v).toFixed(d === undefined ? 1 : d); }
function clock(t) {
  const d = new Date(t * 1000);
  return d.toISOString().substr(11, 10);
}
function esc(s) { return String(s).replace(/[&<>"]/g, c => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;" }[c])); }
function authHeaders() { return TOKEN ? { Authorization: "Bearer " + TOKEN } : {}; }
function interp(wp, t) { // wp [[x,y,z,t]] -> [x,y,z] at t (clamped)
  if (!wp.length) return null;
  if (t <= wp[0][3]) return wp[0].slice(0, 3);
  for (let i = 1; i < wp.length; i++) {
    if (t <= wp[i][3]) {
      const a = wp[i - 1], b = wp[i], f = (t - a[3]) / Math.max(b[3] - a[3], 1e-9);
      return [a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), a[2] + f * (b[2] - a[2])];
    }
  }
  return wp[wp.length - 1].slice(0, 3);
}

// ------------------------------------------------------------------------------------------
// coordinates: equal-aspect fit of every plan and position (bounds only grow: no jitter)

function grow(x, y, z) {
  const b = S.bounds || (S.bounds = { x0: x, x1: x, y0: y, y1: y, z0: z, z1: z, dirty: true });
  if (x < b.x0 || x > b.x1 || y < b.y0 || y > b.y1 || z < b.z0 || z > b.z1) {
    b.x0 = Math.min(b.x0, x); b.x1 = Math.max(b.x1, x); b.y0 = Math.min(b.y0, y); b.y1 = Math.max(b.y1, y);
    b.z0 = Math.min(b.z0, z); b.z1 = Math.max(b.z1, z); b.dirty = true;
  }
}
function view() {
  const b = S.bounds || { x0: -50, x1: 50, y0: -50, y1: 50, z0: 0, z1: 20 };
  const m = Math.max(5, 0.08 * Math.max(b.x1 - b.x0, b.y1 - b.y0));
  const x0 = b.x0 - m, x1 = b.x1 + m, y0 = b.y0 - m, y1 = b.y1 + m;
  const k = Math.min((TOP.w - 2 * TOP.pad) / Math.max(x1 - x0, 1), (TOP.h - 2 * TOP.pad) / Math.max(y1 - y0, 1));
  const cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
  const z1 = Math.max(b.z1 + 2, 5), z0 = Math.min(b.z0, 0);
  const kz = (SIDE.h - 2 * SIDE.pad) / Math.max(z1 - z0, 1);
  return {
    k, x0, x1, y0, y1, z0, z1,
    X: x => TOP.w / 2 + (x - cx) * k,
    Y: y => TOP.h / 2 - (y - cy) * k,
    Z: z => SIDE.h - SIDE.pad - (z - z0) * kz,
  };
}
function niceStep(span) {
  const raw = span / 8, p = Math.pow(10, Math.floor(Math.log10(raw)));
  for (const f of [1, 2, 5, 10]) if (f * p >= raw) return f * p;
  return 10 * p;
}

// ------------------------------------------------------------------------------------------
// static layers: grid, scale bar, north arrow, plans, conflict markers

function drawGrid(v) {
  const g = document.getElementById("grid"); clear(g);
  const step = niceStep(Math.max((TOP.w / v.k), (TOP.h / v.k)));
  const xa = (TOP.w / 2 - 0) / v.k, ya = (TOP.h / 2) / v.k;
  const cx = (v.x0 + v.x1) / 2, cy = (v.y0 + v.y1) / 2;
  for (let x = Math.ceil((cx - xa) / step) * step; x <= cx + xa; x += step) {
    el("line", { class: "gridline", x1: v.X(x), x2: v.X(x), y1: 0, y2: TOP.h }, g);
    el("text", { class: "gridlabel", x: v.X(x) + 2, y: TOP.h - 4 }, g).textContent = `${Math.round(x)} m E`;
  }
  for (let y = Math.ceil((cy - ya) / step) * step; y <= cy + ya; y += step) {
    el("line", { class: "gridline", x1: 0, x2: TOP.w, y1: v.Y(y), y2: v.Y(y) }, g);
    el("text", { class: "gridlabel", x: 3, y: v.Y(y) - 2 }, g).textContent = `${Math.round(y)} m N`;
  }
  // scale bar (one grid step) and north arrow
  const sx = 20, sy = 24, len = step * v.k;
  el("line", { class: "scalebar", x1: sx, x2: sx + len, y1: sy, y2: sy }, g);
  el("line", { class: "scalebar", x1: sx, x2: sx, y1: sy - 4, y2: sy + 4 }, g);
  el("line", { class: "scalebar", x1: sx + len, x2: sx + len, y1: sy - 4, y2: sy + 4 }, g);
  el("text", { x: sx + len / 2 - 14, y: sy - 7 }, g).textContent = `${step} m`;
  const nx = TOP.w - 30, ny = 50;
  el("path", { d: `M${nx},${ny - 28} L${nx - 8},${ny} L${nx},${ny - 6} L${nx + 8},${ny} Z`, fill: "#d8dee6" }, g);
  el("text", { x: nx - 4, y: ny + 14, "font-weight": "bold" }, g).textContent = "N";
  const defs = el("defs", {}, g);
  const mk = el("marker", { id: "arrow", viewBox: "0 0 10 10", refX: 9, refY: 5, markerWidth: 6, markerHeight: 6, orient: "auto" }, defs);
  el("path", { d: "M0,0 L10,5 L0,10 Z", fill: "#ffd666" }, mk);
  // side view grid: altitude against east
  const sg = document.getElementById("sgrid"); clear(sg);
  const zstep = niceStep((v.z1 - v.z0) * 1.6);
  for (let z = Math.ceil(v.z0 / zstep) * zstep; z <= v.z1; z += zstep) {
    el("line", { class: "gridline", x1: 0, x2: SIDE.w, y1: v.Z(z), y2: v.Z(z) }, sg);
    el("text", { class: "gridlabel", x: 3, y: v.Z(z) - 2 }, sg).textContent = `${Math.round(z)} m up`;
  }
  el("text", { class: "gridlabel", x: SIDE.w - 150, y: 12 }, sg).textContent = "side view: altitude vs east";
}

function polyline(parent, pts, cls, stroke, X, Y) {
  return el("polyline", { class: cls, stroke, points: pts.map(p => `${X(p).toFixed(1)},${Y(p).toFixed(1)}`).join(" ") }, parent);
}

function drawPlans(v) {
  const g = document.getElementById("plans"); clear(g);
  const sg = document.getElementById("splans"); clear(sg);
  const X = p => v.X(p[0]), Y = p => v.Y(p[1]), SX = p => v.X(p[0]), SZ = p => v.Z(p[2]);
  for (const id of Object.keys(S.plans).sort()) {
    const p = S.plans[id], c = color(id), wp = p.waypoints;
    if (p.previous) polyline(g, p.previous, "ghost", c, X, Y).setAttribute("data-ghost", id);
    for (let i = 0; i + 1 < wp.length; i++) {
      if (p.changed && p.changed[i]) polyline(g, [wp[i], wp[i + 1]], "changed", "", X, Y).setAttribute("data-changed", id);
    }
    const line = polyline(g, wp, "plan", c, X, Y);
    line.setAttribute("data-plan", id); line.setAttribute("data-revision", p.revision);
    wp.forEach((w, i) => {
      const tip = `${id} revision ${p.revision}, waypoint ${i}\nt = ${fmt(w[3] - p.epoch, 1)} s (${clock(w[3])} UTC)\n` +
        `E ${fmt(w[0])} m, N ${fmt(w[1])} m, up ${fmt(w[2])} m` + (p.changed && (p.changed[i] || p.changed[i - 1]) ? "\nchanged by this revision" : "");
      el("circle", { class: "wp", cx: X(w), cy: Y(w), r: 3.2, fill: c, "data-tip": tip }, g);
    });
    if (p.previous) polyline(sg, p.previous, "ghost", c, SX, SZ);
    polyline(sg, wp, "plan", c, SX, SZ);
  }
}

function drawMarkers(v) {
  const g = document.getElementById("markers"); clear(g);
  for (const c of S.conflicts) {
    const ids = Object.keys(c.markers || {});
    const st = c.status === "resolved" || c.status === "cleared" ? "resolved" : "";
    const how = (c.moves || []).map(m => `${m.drone} moved ${m.direction} (max ${fmt(m.deviation)} m, revision ${m.revision})`).join("\n");
    const tip = `conflict ${c.id}: ${c.drones.join(" – ")} ${c.status}\npredicted ${fmt(c.distance, 2)} m at ${clock(c.time)} UTC (δ ${S.delta} m)` + (how ? "\n" + how : "");
    if (ids.length === 2) {
      const a = c.markers[ids[0]], b = c.markers[ids[1]];
      el("line", { class: "clink " + st, x1: v.X(a[0]), y1: v.Y(a[1]), x2: v.X(b[0]), y2: v.Y(b[1]) }, g);
    }
    for (const id of ids) {
      const p = c.markers[id], x = v.X(p[0]), y = v.Y(p[1]), r = 6;
      const m = el("g", { "data-conflict": c.id, "data-tip": tip }, g);
      el("line", { class: "cmark " + st, x1: x - r, y1: y - r, x2: x + r, y2: y + r }, m);
      el("line", { class: "cmark " + st, x1: x - r, y1: y + r, x2: x + r, y2: y - r }, m);
      el("circle", { cx: x, cy: y, r: r + 3, fill: "transparent" }, m);
    }
    for (const mv of c.moves || []) { // arrow: where the moved drone's plan went at its largest displacement
      const plan = S.plans[mv.drone];
      if (!plan || !plan.previous) continue;
      const from = interp(plan.previous, mv.time), to = interp(plan.waypoints, mv.time);
      if (from && to) el("line", { class: "move", x1: v.X(from[0]), y1: v.Y(from[1]), x2: v.X(to[0]), y2: v.Y(to[1]), "data-tip": tip }, g);
    }
  }
}

// UAS geographical zones (GET /zones, hub frame): red prohibited, amber notices, dashed when not
// applying now
function drawZones(v) {
  const g = document.getElementById("zones"); if (!g) return; clear(g);
  for (const z of (S.zones && S.zones.volumes) || []) {
    if (z.restriction === "NO_RESTRICTION") continue;
    const cls = "zone" + (z.restriction === "PROHIBITED" ? "" : " notice") + (z.active ? "" : " inactive");
    const tip = `zone ${z.zone}${z.name ? " (" + z.name + ")" : ""}: ${z.restriction}${z.active ? "" : ", not applying now"}\n` +
      `from ${z.z_lo === null ? "the surface" : fmt(z.z_lo) + " m"} to ${z.z_hi === null ? "unlimited" : fmt(z.z_hi) + " m"} (ENU z)`;
    el("polygon", { class: cls, "data-zone": z.zone, "data-tip": tip,
                    points: z.outline.map(p => `${v.X(p[0]).toFixed(1)},${v.Y(p[1]).toFixed(1)}`).join(" ") }, g);
  }
}
async function loadZones() {
  try {
    const r = await fetch("/zones", { headers: authHeaders() });
    if (r.ok) {
      const z = await r.json();
      const key = JSON.stringify([z.version, z.volumes.map(v => v.active)]);
      if (key !== S.zonesKey) { S.zones = z; S.zonesKey = key; drawZones(view()); }
    }
  } catch (e) { /* the hub is away: the page reconnects */ }
}

function redrawStatic() {
  for (const id in S.plans) for (const w of S.plans[id].waypoints) grow(w[0], w[1], w[2]);
  const v = view();
  drawGrid(v); drawZones(v); drawPlans(v); drawMarkers(v);
  if (S.bounds) S.bounds.dirty = false;
  return v;
}

// ------------------------------------------------------------------------------------------
// dynamic layers: drones, trails, panels

function drawDrones() {
  for (const d of S.drones) if (d.position) grow(d.position[0], d.position[1], d.position[2]);
  let v = view();
  if (S.bounds && S.bounds.dirty) v = redrawStatic();
  const below = new Set();
  for (const p of S.pairs) if (p.below) { below.add(p.drones[0]); below.add(p.drones[1]); }
  const tg = document.getElementById("trails"); clear(tg);
  for (const id in S.trails) {
    const tr = S.trails[id];
    if (tr.length > 1) polyline(tg, tr.map(p => [p[1], p[2], p[3]]), "trail", color(id), p => v.X(p[0]), p => v.Y(p[1]));
  }
  const g = document.getElementById("drones-layer"); clear(g);
  const sg = document.getElementById("sdrones"); clear(sg);
  for (const d of S.drones) {
    if (!d.position) continue;
    const x = v.X(d.position[0]), y = v.Y(d.position[1]), c = color(d.id);
    const grp = el("g", {
      class: `drone ${d.state}` + (below.has(d.id) ? " below" : ""), "data-id": d.id, "data-state": d.state,
      "data-x": d.position[0].toFixed(2), "data-y": d.position[1].toFixed(2), "data-z": d.position[2].toFixed(2),
      "data-tip": `${d.id} (priority ${d.priority}) ${d.state}\nrevision ${d.revision} (flying ${d.revision_in_use ?? "–"})\n` +
        `E ${fmt(d.position[0])} N ${fmt(d.position[1])} up ${fmt(d.position[2])} m\nschedule offset ${fmt(d.schedule_offset, 2)} s, off plan ${fmt(d.deviation, 2)} m`,
    }, g);
    if (S.delta) el("circle", { class: "safety", cx: x, cy: y, r: Math.max(S.delta / 2 * v.k, 2), stroke: c }, grp);
    const h = d.heading === null || d.heading === undefined ? null : d.heading;
    if (h !== null) {
      el("path", { class: "body", d: "M0,-11 L7,7 L0,3 L-7,7 Z", fill: c, transform: `translate(${x.toFixed(1)},${y.toFixed(1)}) rotate(${h.toFixed(1)})` }, grp);
    } else {
      el("circle", { class: "body", cx: x, cy: y, r: 6, fill: c }, grp);
    }
    el("text", { x: x + 10, y: y - 8 }, grp).textContent = `${d.id} p${d.priority} ${d.state}`;
    el("circle", { cx: v.X(d.position[0]), cy: v.Z(d.position[2]), r: 4, fill: c, "data-side": d.id }, sg);
  }
}

function drawPanels() {
  const tb = document.querySelector("#drones tbody"); tb.innerHTML = "";
  for (const d of S.drones) {
    const tr = document.createElement("tr");
    tr.className = "drone"; tr.dataset.id = d.id; tr.dataset.state = d.state;
    tr.innerHTML = `<td><span style="color:${color(d.id)}">■</span> ${esc(d.id)}</td><td>${d.priority}</td>` +
      `<td class="state-${d.state}">${d.state}</td><td>${d.revision}</td><td>${fmt(d.schedule_offset, 2)}</td><td>${fmt(d.deviation, 2)}</td>`;
    tb.appendChild(tr);
  }
  const pl = document.getElementById("pairs"); pl.innerHTML = "";
  let alarm = false;
  const full = Math.max(3 * (S.delta || 10), ...S.pairs.map(p => Math.min(p.distance, 10 * (S.delta || 10))));
  for (const p of S.pairs) {
    alarm = alarm || p.below;
    const li = document.createElement("li");
    li.className = p.below ? "below" : ""; li.dataset.pair = p.drones.join("-");
    li.innerHTML = `<span>${esc(p.drones.join("–"))}</span><span class="bar"><i style="width:${Math.min(100, 100 * p.distance / full)}%"></i>` +
      `<b style="left:${100 * (S.delta || 0) / full}%"></b></span><span>${fmt(p.distance)} m</span><small>min ${fmt(p.min_distance)}</small>`;
    pl.appendChild(li);
  }
  document.getElementById("alarm").hidden = !alarm;
  document.getElementById("delta").textContent = S.delta ? `δ = ${S.delta} m` : "";
  const cl = document.getElementById("conflicts"); cl.innerHTML = "";
  for (const c of S.conflicts) {
    const li = document.createElement("li");
    li.className = c.status; li.dataset.conflict = c.id;
    const how = (c.moves || []).map(m => `${esc(m.drone)} moved ${esc(m.direction)} (max ${fmt(m.deviation)} m, rev ${m.revision})`).join("; ");
    li.innerHTML = `#${c.id} ${esc(c.drones.join("–"))} <span class="st">${c.status}</span><br>` +
      `<small>predicted ${fmt(c.distance, 2)} m at ${clock(c.time)}${how ? "<br>" + how : ""}</small>`;
    cl.appendChild(li);
  }
}

function drawEvents() {
  const ol = document.getElementById("events"); ol.innerHTML = "";
  const shown = S.time === null ? S.events : S.events.filter(e => e.time <= S.time + 1e-6);
  for (const e of shown.slice(-300).reverse()) {
    const li = document.createElement("li");
    li.dataset.kind = e.kind; li.dataset.seq = e.seq;
    li.innerHTML = `<time>${clock(e.time)}</time>${esc(e.text)}`;
    ol.appendChild(li);
  }
}

function render() {
  drawDrones(); drawPanels(); drawEvents();
  document.getElementById("clock").textContent = S.lastSnapshot ? clock(S.lastSnapshot) + " UTC" : "";
}

// ------------------------------------------------------------------------------------------
// live mode

function onFrame(f) {
  if (f.v !== 1) return;
  if (f.type === "hello") {
    S.delta = f.safety_distance; S.tau = f.tau; S.period = f.period;
    S.trails = f.trails || {};
  } else if (f.type === "plan") {
    S.plans[f.drone] = f; color(f.drone);
    redrawStatic();
  } else if (f.type === "event") {
    if (S.seen.has(f.seq)) return;
    S.seen.add(f.seq); S.events.push(f); S.events.sort((a, b) => a.seq - b.seq);
    if (f.kind === "drone_finished") listSets(); // a finished run can be replayed
    if (S.events.length > 1000) S.events.splice(0, S.events.length - 1000);
    drawEvents();
  } else if (f.type === "snapshot") {
    S.snapshots++; S.lastSnapshot = f.time; S.drones = f.drones; S.pairs = f.pairs;
    const before = JSON.stringify(S.conflicts.map(c => [c.id, c.status, c.moves.length]));
    S.conflicts = f.conflicts;
    for (const d of f.drones) {
      if (!d.position) continue;
      const tr = S.trails[d.id] || (S.trails[d.id] = []);
      tr.push([f.time, d.position[0], d.position[1], d.position[2]]);
      while (tr.length && tr[0][0] < f.time - 30) tr.shift();
    }
    if (JSON.stringify(S.conflicts.map(c => [c.id, c.status, c.moves.length])) !== before) drawMarkers(view());
    render();
  }
}

function connect(delay) {
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  const ws = new WebSocket(`${proto}//${location.host}/ws/view` + (TOKEN ? `?token=${encodeURIComponent(TOKEN)}` : ""));
  const link = document.getElementById("link");
  ws.onopen = () => { link.textContent = "live"; link.className = "link up"; delay = 500; };
  ws.onmessage = m => onFrame(JSON.parse(m.data));
  ws.onclose = () => {
    link.textContent = "reconnecting…"; link.className = "link down";
    setTimeout(() => connect(Math.min(delay * 2, 5000)), delay);
  };
}

// ------------------------------------------------------------------------------------------
// replay mode: the journal of a finished run, played with a slider

const R = { data: null, t0: 0, t1: 1, playing: false, timer: null, mins: {} };

function replayEvents(data) {
  const ev = [];
  let seq = 0;
  const push = (time, kind, drones, text) => ev.push({ seq: ++seq, time, kind, drones, text });
  for (const id in data.drones) {
    for (const p of data.drones[id].plans) {
      if (p.source === "register") push(p.recorded, "drone_registered", [id], `${id} registered: revision ${p.revision}`);
      else {
        const refs = (p.reason && p.reason.conflicts) || [];
        push(p.recorded, "revision_sent", [id], `revision ${p.revision} sent to ${id}` +
          (refs.length ? " (" + refs.map(c => `conflict ${c.conflict_id} with ${c.other}`).join(", ") + ")" : ""));
        if (p.acked) push(p.acked, "revision_acked", [id], `${id} acked revision ${p.revision}`);
      }
    }
    const tel = data.drones[id].telemetry;
    if (tel.length) push(tel[tel.length - 1][0], "drone_finished", [id], `${id}: last telemetry`);
  }
  for (const c of data.conflicts) {
    push(c.detected, "conflict_found", [c.drone_a, c.drone_b], `conflict ${c.id} found: ${c.drone_a} and ${c.drone_b} predicted ${fmt(c.distance, 2)} m apart`);
    if (c.status !== "open") push(c.updated, "conflict_" + c.status, [c.drone_a, c.drone_b], `conflict ${c.id} (${c.drone_a}, ${c.drone_b}) ${c.status}`);
  }
  ev.sort((a, b) => a.time - b.time);
  ev.forEach((e, i) => { e.seq = i + 1; });
  return ev;
}

function replayAt(t) {
  const data = R.data;
  S.time = t; S.lastSnapshot = t;
  const drones = [];
  for (const id of Object.keys(data.drones).sort()) {
    const dr = data.drones[id];
    const plans = dr.plans.filter(p => p.recorded <= t + 1e-6);
    const cur = plans.length ? plans[plans.length - 1] : dr.plans[0];
    const prev = plans.length > 1 ? plans[plans.length - 2] : null;
    const old = S.plans[id];
    if (!old || old.revision !== cur.revision || old.recorded !== cur.recorded) {
      let changed = cur.waypoints.slice(1).map(() => false);
      if (prev) {
        const moved = cur.waypoints.map(w => { const q = interp(prev.waypoints, w[3]); return Math.hypot(w[0] - q[0], w[1] - q[1], w[2] - q[2]) > 0.05; });
        changed = changed.map((_, i) => moved[i] || moved[i + 1]);
      }
      S.plans[id] = { drone: id, revision: cur.revision, recorded: cur.recorded, priority: dr.priority, epoch: cur.epoch,
        waypoints: cur.waypoints, previous: prev ? prev.waypoints : null, changed };
      S.bounds && (S.bounds.dirty = true);
    }
    const tel = dr.telemetry;
    let state = "registered", pos = null, vel = null, rev = null, off = null;
    if (tel.length && t >= tel[0][0]) {
      let i = tel.findIndex(r => r[0] > t);
      if (i < 0) { const r = tel[tel.length - 1]; pos = r.slice(1, 4); vel = r.slice(4, 7); off = r[7]; rev = r[8]; state = t - r[0] > 2 ? "finished" : "flying"; }
      else {
        const a = tel[i - 1], b = tel[i], f = (t - a[0]) / Math.max(b[0] - a[0], 1e-9);
        pos = [1, 2, 3].map(k => a[k] + f * (b[k] - a[k])); vel = a.slice(4, 7); off = a[7]; rev = a[8];
        state = b[0] - a[0] > 3 ? "lost" : "flying";
      }
    }
    const heading = vel && Math.hypot(vel[0], vel[1]) > 0.2 ? (Math.atan2(vel[0], vel[1]) * 180 / Math.PI + 360) % 360 : null;
    const dev = pos ? Math.hypot(...pos.map((v, k) => v - interp(cur.waypoints, t - (off || 0))[k])) : null;
    drones.push({ id, priority: dr.priority, state, connected: true, revision: cur.revision, revision_in_use: rev,
      position: pos, velocity: vel, heading, schedule_offset: off, deviation: dev, telemetry_time: t });
  }
  S.drones = drones;
  S.pairs = [];
  const live = drones.filter(d => d.position && d.state === "flying");
  for (let i = 0; i < live.length; i++) for (let j = i + 1; j < live.length; j++) {
    const a = live[i], b = live[j], key = [a.id, b.id].sort().join("-");
    const dist = Math.hypot(...a.position.map((v, k) => v - b.position[k]));
    R.mins[key] = Math.min(R.mins[key] ?? Infinity, dist);
    S.pairs.push({ drones: [a.id, b.id].sort(), distance: dist, min_distance: R.mins[key], below: dist < S.delta });
  }
  S.conflicts = data.conflicts.filter(c => c.detected <= t).map(c => {
    const moves = [];
    const markers = {};
    for (const id of [c.drone_a, c.drone_b]) {
      const dr = data.drones[id];
      const at = dr.plans.filter(p => p.recorded <= c.detected + 1e-6);
      const plan = at.length ? at[at.length - 1] : dr.plans[0];
      markers[id] = interp(plan.waypoints, c.time);
    }
    for (const r of (c.resolution && c.resolution.revisions) || []) {
      if (r.issued_at > t) continue;
      const dr = data.drones[r.drone], idx = dr.plans.findIndex(p => p.source === "revision" && p.revision === r.revision);
      if (idx < 1) continue;
      const a = dr.plans[idx - 1].waypoints, b = dr.plans[idx].waypoints;
      let best = { d: -1 };
      for (const w of b) { const q = interp(a, w[3]); const d = Math.hypot(w[0] - q[0], w[1] - q[1], w[2] - q[2]); if (d > best.d) best = { d, e: w[0] - q[0], n: w[1] - q[1], u: w[2] - q[2], t: w[3] }; }
      const names = ["north", "north-east", "east", "south-east", "south", "south-west", "west", "north-west"];
      const brg = (Math.atan2(best.e, best.n) * 180 / Math.PI + 360) % 360;
      moves.push({ drone: r.drone, revision: r.revision, deviation: best.d, bearing: brg, climb: best.u, time: best.t,
        direction: `${names[Math.floor((brg + 22.5) / 45) % 8]} ${fmt(Math.hypot(best.e, best.n))} m` + (Math.abs(best.u) >= 0.05 ? `, ${fmt(Math.abs(best.u))} m ${best.u > 0 ? "up" : "down"}` : "") });
    }
    const status = c.updated <= t ? c.status : "open";
    return { id: c.id, drones: [c.drone_a, c.drone_b], detected: c.detected, time: c.time, distance: c.distance, status, markers, moves };
  });
  S.trails = {};
  for (const id in data.drones) S.trails[id] = data.drones[id].telemetry.filter(r => r[0] <= t && r[0] >= t - 30).map(r => r.slice(0, 4));
  redrawStatic();
  render();
  document.getElementById("rtime").textContent = `${clock(t)} UTC (+${fmt(t - R.t0)} s of ${fmt(R.t1 - R.t0)} s)`;
  document.getElementById("slider").value = t - R.t0;
}

async function startReplay(set) {
  document.getElementById("mode").textContent = `replay ${set}`;
  document.getElementById("replaybar").hidden = false;
  const link = document.getElementById("link");
  const res = await fetch(`/replay/${encodeURIComponent(set)}`, { headers: authHeaders() });
  if (!res.ok) { link.textContent = `replay ${set}: ${res.status} ${(await res.json()).detail || ""}`; return; }
  const data = await res.json();
  R.data = data; S.delta = data.safety_distance;
  link.textContent = `journal flight set ${data.set.id}: ${data.set.drones.join(", ")}`; link.className = "link up";
  const times = [];
  for (const id in data.drones) { const tel = data.drones[id].telemetry; if (tel.length) times.push(tel[0][0], tel[tel.length - 1][0]); }
  for (const id in data.drones) color(id);
  R.t0 = times.length ? Math.min(...times) : data.set.start;
  R.t1 = times.length ? Math.max(...times) : data.set.end;
  S.events = replayEvents(data);
  const slider = document.getElementById("slider");
  slider.max = (R.t1 - R.t0).toFixed(1);
  slider.oninput = () => { R.mins = {}; replayAt(R.t0 + Number(slider.value)); };
  const play = document.getElementById("play");
  play.onclick = () => {
    R.playing = !R.playing; play.textContent = R.playing ? "❚❚" : "▶";
    clearInterval(R.timer);
    if (R.playing) R.timer = setInterval(() => {
      const t = Math.min(S.time + 0.1 * Number(document.getElementById("speed").value), R.t1);
      replayAt(t);
      if (t >= R.t1) play.onclick();
    }, 100);
  };
  replayAt(params.has("t") ? R.t0 + Number(params.get("t")) : R.t0);
  if (params.get("play") !== "0") play.onclick();
}

async function listSets() {
  try {
    const res = await fetch("/replay", { headers: authHeaders() });
    if (!res.ok) return;
    const sel = document.getElementById("sets");
    if (sel === document.activeElement) return; // do not rebuild it under the user's hand
    const sets = (await res.json()).sets;
    while (sel.options.length > 1) sel.remove(1);
    sets.forEach((s, i) => {
      const o = document.createElement("option");
      o.value = s.id; o.textContent = `#${s.id} ${clock(s.start)} ${s.drones.join(",")}`;
      if (String(s.id) === REPLAY || (REPLAY === "latest" && i === sets.length - 1)) o.selected = true;
      sel.appendChild(o);
    });
    sel.onchange = () => {
      const q = new URLSearchParams(location.search);
      if (sel.value) q.set("replay", sel.value); else q.delete("replay");
      location.search = q.toString();
    };
  } catch (e) { /* no journal: no replay list */ }
}

// ------------------------------------------------------------------------------------------
// tooltips (waypoint times, conflicts, drones)

document.addEventListener("mousemove", ev => {
  const tip = document.getElementById("tip");
  const t = ev.target.closest ? ev.target.closest("[data-tip]") : null;
  if (!t) { tip.hidden = true; return; }
  tip.textContent = t.getAttribute("data-tip"); tip.hidden = false;
  tip.style.left = ev.clientX + 14 + "px"; tip.style.top = ev.clientY + 10 + "px";
});

redrawStatic();
listSets();
if (REPLAY) startReplay(REPLAY); else { connect(500); loadZones(); setInterval(loadZones, 5000); }
