// marl_drive viewer: replays recorded episodes (GET /api/episode/NAME, a binary bundle) or a
// running env (GET /api/live, server-sent events) on a canvas. Plain JS, no dependencies.
"use strict";

const KIND_COLOURS = ["#4682ff", "#e62828", "#aa50dc", "#e6c828"]; // background, ego, social, bubble
const SIGNAL_COLOURS = { r: "#e00000", R: "#e00000", y: "#f0d000", Y: "#f0d000", g: "#00a000", G: "#00e000",
                         s: "#ff8000", u: "#ff8000", o: "#808080", O: "#808080" };
const ROAD = "#5f5f5f", MARKING = "#c8c8c8", GROUND = "#1e1e1e";
const MIN_VEHICLE_PX = 4; // a vehicle is drawn at least this many pixels long and wide
const TYPES = { float32: Float32Array, int32: Int32Array, int16: Int16Array, int8: Int8Array, uint8: Uint8Array };

const $ = (id) => document.getElementById(id);
const canvas = $("view"), ctx = canvas.getContext("2d");

const viewer = {
  episode: null,        // the shown episode (see fromBundle / LiveEpisode)
  name: null,           // its file name, or "live"
  frame: 0,
  playing: false,
  speed: 1,
  follow: -1,           // ego slot the camera follows, -1: none
  view: { scale: 1, cx: 0, cy: 0 },  // pixels per metre, world point at the canvas centre
  drawn: -1,            // the frame last drawn (tests wait on it)
  episodes: [],
};
window.viewer = viewer;

// -- episodes -----------------------------------------------------------------------------
function parseBundle(buf) {
  const head = new Uint8Array(buf, 0, 4);
  if (String.fromCharCode(...head) !== "MDRP") throw new Error("not a marl_drive recording bundle");
  const length = new DataView(buf).getUint32(4, true);
  const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 8, length)));
  const base = 8 + length, a = {};
  for (const [name, f] of Object.entries(header.fields)) {
    const count = f.shape.reduce((p, q) => p * q, 1);
    a[name] = new TYPES[f.dtype](buf, base + f.offset, count);
    a[name].shape = f.shape;
  }
  return { meta: header.meta, ids: header.vehicle_ids, a };
}

function staticPart(a) {
  return {
    bounds: a.map_bounds, laneOffsets: a.map_lane_offsets, laneXY: a.map_lane_xy, laneWidth: a.map_lane_width,
    laneInternal: a.map_lane_internal, junctionOffsets: a.map_junction_offsets, junctionXY: a.map_junction_xy,
    tlXY: a.map_tl_xy, tlHeading: a.map_tl_heading, tlLink: a.map_tl_link,
    routeOffsets: a.route_offsets, routeXY: a.route_xy,
  };
}

function fromBundle({ meta, ids, a }) {
  const T = a.time.length, N = meta.n_agents, E = meta.events.length, L = a.tl_state.shape[1] || 0;
  const cols = ["veh_x", "veh_y", "veh_heading", "veh_length", "veh_width", "veh_kind", "veh_slot", "veh_id"];
  return {
    meta, ids, N, E, live: false, map: staticPart(a),
    get frames() { return T; },
    time: (t) => a.time[t],
    vehicles(t) {
      const lo = a.veh_offsets[t], hi = a.veh_offsets[t + 1], v = { n: hi - lo };
      for (const c of cols) v[c.slice(4)] = a[c].subarray(lo, hi);
      return v;
    },
    signals: (t) => a.tl_state.subarray(t * L, (t + 1) * L),
    event: (t, i, e) => a.ego_events[(t * N + i) * E + e] !== 0,
    route: (t, i) => a.ego_route[t * N + i],
    reward: (t, i) => a.ego_reward[t * N + i],
  };
}

// A running env's frames as they arrive (server-sent events): the same interface.
class LiveEpisode {
  constructor(meta, fields) {
    this.meta = meta; this.ids = []; this.N = meta.n_agents; this.E = meta.events.length; this.live = true;
    const a = {};
    for (const [k, v] of Object.entries(fields)) a[k] = Float32Array.from(v.flat ? v.flat() : v);
    this.map = staticPart(a);
    this.rows = [];
  }
  get frames() { return this.rows.length; }
  push(f) {
    const v = { n: f.x.length };
    for (const k of ["x", "y", "heading", "length", "width", "kind", "slot"]) v[k] = Float32Array.from(f[k]);
    this.rows.push({ v, time: f.time, tl: Uint8Array.from(f.tl), events: f.events, route: f.route, reward: f.reward });
  }
  time(t) { return this.rows[t].time; }
  vehicles(t) { return this.rows[t].v; }
  signals(t) { return this.rows[t].tl; }
  event(t, i, e) { return this.rows[t].events[i][e] !== 0; }
  route(t, i) { return this.rows[t].route[i]; }
  reward(t, i) { return this.rows[t].reward[i]; }
}

// -- camera -----------------------------------------------------------------------------
function resize() {
  const w = canvas.clientWidth, h = canvas.clientHeight;
  if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
}

function fit() {
  const ep = viewer.episode;
  if (!ep) return;
  resize();
  const [x0, y0, x1, y1] = ep.map.bounds;
  const s = 0.95 * Math.min(canvas.width / Math.max(x1 - x0, 1), canvas.height / Math.max(y1 - y0, 1));
  viewer.view = { scale: s, cx: (x0 + x1) / 2, cy: (y0 + y1) / 2 };
}

function worldToScreen(x, y) {
  const { scale, cx, cy } = viewer.view;
  return [canvas.width / 2 + (x - cx) * scale, canvas.height / 2 - (y - cy) * scale];
}
viewer.worldToScreen = worldToScreen;

function egoRow(v, slot) {
  for (let r = 0; r < v.n; r++) if (v.kind[r] === 1 && v.slot[r] === slot) return r;
  return -1;
}

// -- drawing ----------------------------------------------------------------------------
function polyline(xy, lo, hi) {
  ctx.beginPath();
  ctx.moveTo(xy[2 * lo], xy[2 * lo + 1]);
  for (let p = lo + 1; p < hi; p++) ctx.lineTo(xy[2 * p], xy[2 * p + 1]);
}

function laneBorders(m) { // lane edges of the normal lanes, computed once per episode
  if (m.borders) return m.borders;
  m.borders = [];
  for (let l = 0; l < m.laneWidth.length; l++) {
    if (m.laneInternal[l]) continue;
    const lo = m.laneOffsets[l], hi = m.laneOffsets[l + 1], w = m.laneWidth[l] / 2;
    for (const side of [1, -1]) {
      const pts = [];
      for (let p = lo; p < hi; p++) {
        const a = Math.max(p - 1, lo), b = Math.min(p + 1, hi - 1);
        let dx = m.laneXY[2 * b] - m.laneXY[2 * a], dy = m.laneXY[2 * b + 1] - m.laneXY[2 * a + 1];
        const d = Math.hypot(dx, dy) || 1;
        pts.push(m.laneXY[2 * p] - side * w * dy / d, m.laneXY[2 * p + 1] + side * w * dx / d);
      }
      m.borders.push(pts);
    }
  }
  return m.borders;
}

function draw() {
  const ep = viewer.episode;
  resize();
  ctx.setTransform(1, 0, 0, 1, 0, 0);
  ctx.fillStyle = GROUND;
  ctx.fillRect(0, 0, canvas.width, canvas.height);
  if (!ep || ep.frames === 0) return;
  const t = Math.min(viewer.frame, ep.frames - 1), v = ep.vehicles(t), m = ep.map;
  if (viewer.follow >= 0) {
    const r = egoRow(v, viewer.follow);
    if (r >= 0) { viewer.view.cx = v.x[r]; viewer.view.cy = v.y[r]; }
  }
  const { scale: s, cx, cy } = viewer.view;
  ctx.setTransform(s, 0, 0, -s, canvas.width / 2 - cx * s, canvas.height / 2 + cy * s); // world metres
  ctx.fillStyle = ROAD;
  for (let j = 0; j + 1 < m.junctionOffsets.length; j++) {
    polyline(m.junctionXY, m.junctionOffsets[j], m.junctionOffsets[j + 1]);
    ctx.closePath();
    ctx.fill();
  }
  ctx.strokeStyle = ROAD;
  ctx.lineJoin = "round";
  for (let l = 0; l < m.laneWidth.length; l++) {
    ctx.lineWidth = m.laneWidth[l];
    polyline(m.laneXY, m.laneOffsets[l], m.laneOffsets[l + 1]);
    ctx.stroke();
  }
  ctx.strokeStyle = MARKING;
  ctx.lineWidth = Math.max(0.15, 1 / s);
  for (const pts of laneBorders(m)) { polyline(pts, 0, pts.length / 2); ctx.stroke(); }
  const shown = viewer.follow >= 0 ? [viewer.follow] : [];
  ctx.strokeStyle = "rgba(60, 200, 90, 0.55)";
  ctx.lineWidth = Math.max(1.0, 2 / s);
  for (const i of shown) {
    const r = ep.route(t, i);
    if (r >= 0 && r + 1 < m.routeOffsets.length) { polyline(m.routeXY, m.routeOffsets[r], m.routeOffsets[r + 1]); ctx.stroke(); }
  }
  const sig = ep.signals(t);
  for (let k = 0; k < m.tlLink.length; k++) {
    ctx.fillStyle = SIGNAL_COLOURS[String.fromCharCode(sig[m.tlLink[k]])] || "#808080";
    ctx.beginPath();
    ctx.arc(m.tlXY[2 * k], m.tlXY[2 * k + 1], Math.max(0.7, 2 / s), 0, 2 * Math.PI);
    ctx.fill();
  }
  const minSize = MIN_VEHICLE_PX / s;
  for (let r = 0; r < v.n; r++) {
    const L = Math.max(v.length[r], minSize), W = Math.max(v.width[r], minSize), h = v.heading[r];
    const c = Math.cos(h), d = Math.sin(h);
    const [px, py] = worldToScreen(v.x[r], v.y[r]);
    ctx.setTransform(s * c, -s * d, -s * d, -s * c, px, py); // vehicle frame: x forward, y left
    ctx.fillStyle = KIND_COLOURS[v.kind[r]] || "#ffffff";
    ctx.fillRect(-L / 2, -W / 2, L, W);
    if (v.kind[r] === 1 && viewer.follow === v.slot[r]) {
      ctx.strokeStyle = "#ffffff"; ctx.lineWidth = 2 / s; ctx.strokeRect(-L / 2, -W / 2, L, W);
    }
  }
  ctx.setTransform(1, 0, 0, 1, 0, 0);
  ctx.font = "bold 12px system-ui, sans-serif";
  ctx.textAlign = "center";
  for (let r = 0; r < v.n; r++) {
    if (v.kind[r] !== 1) continue;
    const [px, py] = worldToScreen(v.x[r], v.y[r]);
    // on the box when it is large enough, else just above it
    const lift = Math.max(v.width[r], minSize) * s >= 12 ? -4 : Math.max(v.length[r], minSize) * s / 2 + 4;
    ctx.fillStyle = "#000"; ctx.fillText(String(v.slot[r]), px + 1, py - lift + 1);
    ctx.fillStyle = "#fff"; ctx.fillText(String(v.slot[r]), px, py - lift);
  }
  viewer.drawn = t;
  $("status").textContent = `frame ${t} / ${ep.frames - 1} · t = ${ep.time(t).toFixed(1)} s · ${v.n} vehicles` +
    (ep.live ? " · live" : "");
  $("scrub").max = String(ep.frames - 1);
  $("scrub").value = String(t);
  for (const c of document.querySelectorAll(".track .cursor")) c.style.left = pct(t, ep.frames);
}

// -- timeline ---------------------------------------------------------------------------
function pct(t, T) { return `${(100 * t / Math.max(T - 1, 1)).toFixed(3)}%`; }

function timeline() {
  const ep = viewer.episode, box = $("timeline");
  box.textContent = "";
  if (!ep) return;
  const T = ep.frames, names = ep.meta.events;
  for (let i = 0; i < ep.N; i++) {
    const lane = document.createElement("div"), label = document.createElement("span"), track = document.createElement("div");
    lane.className = "lane"; label.className = "label"; track.className = "track";
    label.textContent = `ego ${i}`;
    const cursor = document.createElement("div");
    cursor.className = "cursor";
    track.appendChild(cursor);
    for (let e = 0; e < ep.E; e++) {
      for (let t = 0; t < T; t++) {
        if (!ep.event(t, i, e) || (t > 0 && ep.event(t - 1, i, e))) continue; // where the event starts
        const b = document.createElement("button");
        b.type = "button";
        b.className = `event ev-${names[e]}`;
        b.dataset.step = String(t); b.dataset.slot = String(i); b.dataset.event = names[e];
        b.title = `ego ${i}: ${names[e]} at step ${t}`;
        b.style.left = pct(t, T);
        b.addEventListener("click", () => { viewer.playing = false; setFollow(i); setFrame(t); });
        track.appendChild(b);
      }
    }
    lane.append(label, track);
    box.appendChild(lane);
  }
}

// -- controls ---------------------------------------------------------------------------
function setFrame(t) {
  const ep = viewer.episode;
  if (!ep) return;
  viewer.frame = Math.max(0, Math.min(ep.frames - 1, Math.round(t)));
  draw();
}
viewer.setFrame = setFrame;

function setFollow(slot) {
  viewer.follow = slot;
  $("follow").value = String(slot);
  if (slot >= 0 && viewer.view.scale < 4) viewer.view.scale = 8; // a readable scale around the ego
  draw();
}

function setPlaying(on) {
  viewer.playing = on;
  $("play").textContent = on ? "pause" : "play";
}

function showError(message) {
  const box = $("error");
  box.textContent = message;
  box.hidden = !message;
}

function showEpisode(ep, name) {
  viewer.episode = ep; viewer.name = name; viewer.frame = 0; viewer.drawn = -1;
  const follow = $("follow");
  follow.textContent = "";
  for (let i = -1; i < ep.N; i++) {
    const o = document.createElement("option");
    o.value = String(i); o.textContent = i < 0 ? "none" : `ego ${i}`;
    follow.appendChild(o);
  }
  viewer.follow = -1;
  for (const li of document.querySelectorAll("#episodes li")) li.classList.toggle("selected", li.dataset.name === name);
  fit();
  timeline();
  draw();
}

async function loadEpisode(name) {
  stopLive();
  setPlaying(false);
  try {
    const res = await fetch(`/api/episode/${encodeURIComponent(name)}`);
    if (!res.ok) {
      let why = `${res.status} ${res.statusText}`;
      try { why = (await res.json()).error || why; } catch (_) { /* not JSON */ }
      throw new Error(why);
    }
    showEpisode(fromBundle(parseBundle(await res.arrayBuffer())), name);
    showError("");
  } catch (exc) {
    showError(`cannot show ${name}: ${exc.message}`);
  }
}
viewer.load = loadEpisode;

function describe(entry) {
  if (entry.error) return entry.error;
  const counts = Object.entries(entry.outcome).map(([k, n]) => `${n} ${k}`).join(", ");
  return `${entry.scenario} · scene ${entry.scene} · seed ${entry.seed} · ${entry.steps} steps · ${counts}`;
}

async function listEpisodes() {
  const res = await fetch("/api/episodes");
  const body = await res.json();
  viewer.episodes = body.episodes;
  const ul = $("episodes");
  ul.textContent = "";
  for (const entry of body.episodes) {
    const li = document.createElement("li"), name = document.createElement("div"), out = document.createElement("div");
    li.dataset.name = entry.name;
    name.className = "name"; name.textContent = entry.name;
    out.className = "outcome"; out.textContent = describe(entry);
    li.append(name, out);
    if (entry.error) li.classList.add("error");
    else li.addEventListener("click", () => loadEpisode(entry.name));
    if (entry.name === viewer.name) li.classList.add("selected");
    ul.appendChild(li);
  }
  $("live-box").hidden = !body.live;
  return body;
}

// -- live ---------------------------------------------------------------------------------
let source = null;
function stopLive() {
  if (source) { source.close(); source = null; $("live-status").textContent = ""; }
}

function startLive() {
  stopLive();
  source = new EventSource("/api/live");
  let newEvents = false;
  source.addEventListener("episode", (msg) => {
    const { meta, fields } = JSON.parse(msg.data);
    showEpisode(new LiveEpisode(meta, fields), "live");
    setPlaying(true);
    $("live-status").textContent = `${meta.scenario}, seed ${meta.seed}`;
  });
  source.addEventListener("frame", (msg) => {
    const ep = viewer.episode;
    if (!ep || !ep.live) return;
    const f = JSON.parse(msg.data);
    const atEdge = viewer.frame >= ep.frames - 1;
    ep.push(f);
    newEvents = newEvents || f.events.some((row) => row.some((x) => x));
    if (viewer.playing && atEdge) viewer.frame = ep.frames - 1;
    if (newEvents && ep.frames % 10 === 0) { timeline(); newEvents = false; }
    draw();
  });
  source.addEventListener("closed", () => {
    source.close(); source = null;
    $("live-status").textContent = "the env has closed";
    if (viewer.episode && viewer.episode.live) { timeline(); draw(); }
  });
  source.onerror = () => { $("live-status").textContent = "disconnected"; };
}
viewer.startLive = startLive;

// -- events of the page -------------------------------------------------------------------
let last = null, carry = 0;
function tick(now) {
  const ep = viewer.episode;
  if (viewer.playing && ep && last !== null && !ep.live) {
    carry += (now - last) / 1000 * viewer.speed / ep.meta.dt;
    const steps = Math.floor(carry);
    if (steps > 0) {
      carry -= steps;
      if (viewer.frame + steps >= ep.frames - 1) setPlaying(false);
      setFrame(viewer.frame + steps);
    }
  }
  last = now;
  requestAnimationFrame(tick);
}

$("play").addEventListener("click", () => {
  const ep = viewer.episode;
  if (ep && !viewer.playing && viewer.frame >= ep.frames - 1 && !ep.live) setFrame(0);
  setPlaying(!viewer.playing);
});
$("prev").addEventListener("click", () => { setPlaying(false); setFrame(viewer.frame - 1); });
$("next").addEventListener("click", () => { setPlaying(false); setFrame(viewer.frame + 1); });
$("scrub").addEventListener("input", (e) => { setFrame(Number(e.target.value)); });
$("speed").addEventListener("change", (e) => { viewer.speed = Number(e.target.value); });
$("follow").addEventListener("change", (e) => setFollow(Number(e.target.value)));
$("fit").addEventListener("click", () => { setFollow(-1); fit(); draw(); });
$("live-button").addEventListener("click", startLive);
document.addEventListener("keydown", (e) => {
  if (e.target.tagName === "INPUT" || e.target.tagName === "SELECT") return;
  if (e.key === " ") { e.preventDefault(); $("play").click(); }
  else if (e.key === "ArrowLeft") $("prev").click();
  else if (e.key === "ArrowRight") $("next").click();
});
canvas.addEventListener("wheel", (e) => {
  e.preventDefault();
  const rect = canvas.getBoundingClientRect(), mx = e.clientX - rect.left, my = e.clientY - rect.top;
  const v = viewer.view, k = Math.exp(-e.deltaY * 0.0015);
  const wx = v.cx + (mx - canvas.width / 2) / v.scale, wy = v.cy - (my - canvas.height / 2) / v.scale;
  v.scale *= k; // keep the world point under the cursor in place
  v.cx = wx - (mx - canvas.width / 2) / v.scale; v.cy = wy + (my - canvas.height / 2) / v.scale;
  draw();
}, { passive: false });
let drag = null;
canvas.addEventListener("mousedown", (e) => { drag = [e.clientX, e.clientY]; canvas.style.cursor = "grabbing"; });
window.addEventListener("mouseup", () => { drag = null; canvas.style.cursor = "grab"; });
window.addEventListener("mousemove", (e) => {
  if (!drag) return;
  if (viewer.follow >= 0) setFollow(-1);
  viewer.view.cx -= (e.clientX - drag[0]) / viewer.view.scale;
  viewer.view.cy += (e.clientY - drag[1]) / viewer.view.scale;
  drag = [e.clientX, e.clientY];
  draw();
});
window.addEventListener("resize", draw);

(async function start() {
  requestAnimationFrame(tick);
  try {
    const body = await listEpisodes();
    const wanted = new URLSearchParams(location.search).get("episode");
    const first = body.episodes.find((e) => !e.error && (!wanted || e.name === wanted));
    if (first) await loadEpisode(first.name);
    else if (body.live) startLive();
    else if (body.episodes.length) showError("no readable recording: " + body.episodes.map((e) => e.error).join("; "));
    else showError("no recordings here yet");
  } catch (exc) {
    showError(`cannot reach the viewer server: ${exc.message}`);
  }
  setInterval(() => { listEpisodes().catch(() => {}); }, 5000); // new episodes appear in the list
})();
