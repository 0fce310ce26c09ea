// semmap dashboard: plain ES module, no build step, no CDN. Talks to /api/v1 and /api/v1/events.

const $ = (sel) => document.querySelector(sel);
const state = {
  key: localStorage.getItem("semmap.key") || "",
  maps: [], map: null, grid: null, landmarks: [], classes: [], colors: {},
  hidden: new Set(), search: "", selected: null,
  robots: [], trails: {}, goal: null, path: null,
  view: { scale: 40, tx: 40, ty: 400, fitted: false },
  series: [], hover: null, start: null, page: 0, sessionDetections: {},
  drawing: null,  // an operator's box being drawn: { mode: "add" | "reshape", id, start: [x, y], end: [x, y] }
};
// A new box's default heights per class (metres above the floor); the operator can change them.
const HEIGHTS = {
  door: [0, 2.1], rubbish_bin: [0, 0.7], bench: [0, 0.5], fire_extinguisher: [0.2, 0.9],
  fire_hydrant: [0.2, 1.6], evacuation_box: [0.9, 1.3],
};
const PAGE = 100;  // landmark table rows per page: a building's thousands stay quick to draw

// ------------------------------------------------------------------ API
async function api(path, opts = {}) {
  const headers = { ...(opts.headers || {}) };
  if (state.key) headers["Authorization"] = `Bearer ${state.key}`;
  if (opts.json !== undefined) { headers["Content-Type"] = "application/json"; opts.body = JSON.stringify(opts.json); }
  const resp = await fetch(path, { ...opts, headers });
  if (resp.status === 401) { askKey(); throw new Error("an API key is needed"); }
  if (!resp.ok) {
    let msg = `${resp.status}`;
    try { const e = await resp.json(); msg = e.error ? `${e.error.code}: ${e.error.message}` : msg; } catch (_) { /* not JSON */ }
    throw new Error(msg);
  }
  if (resp.status === 204) return null;
  const type = resp.headers.get("content-type") || "";
  return type.includes("json") ? resp.json() : resp.blob();
}

function askKey() {
  const input = $("#api-key");
  input.hidden = false;
  input.onchange = () => { state.key = input.value.trim(); localStorage.setItem("semmap.key", state.key); location.reload(); };
}

function notify(err) { console.warn("semmap:", err.message || err); }

// ------------------------------------------------------------------ maps
async function loadMaps() {
  state.maps = await api("/api/v1/maps");
  const sel = $("#map-select");
  sel.innerHTML = "";
  for (const m of state.maps) {
    const o = document.createElement("option");
    o.value = m.id; o.textContent = m.name;
    sel.appendChild(o);
  }
  const wanted = Number(new URLSearchParams(location.search).get("map")) || (state.map && state.map.id);
  const pick = state.maps.find((m) => m.id === wanted) || state.maps[state.maps.length - 1];
  if (pick && (!state.map || state.map.id !== pick.id)) await selectMap(pick.id);
  if (pick) sel.value = String(pick.id);
}

async function selectMap(id) {
  if (state.drawing) stopDrawing();
  state.map = state.maps.find((m) => m.id === Number(id)) || null;
  state.grid = null; state.selected = null; state.trails = {}; state.view.fitted = false; state.sessionDetections = {};
  state.page = 0;
  $("#details").hidden = true;
  if (!state.map) return;
  await loadGrid();
  await refreshLandmarks();
  fit();
  focusViewer();
}

async function loadGrid() {
  const m = state.map;
  if (!m || !m.has_grid) return;
  const blob = await api(`/api/v1/maps/${m.id}/occupancy.png`);
  const img = new Image();
  img.src = URL.createObjectURL(blob);
  await img.decode();
  if (state.map !== m) { URL.revokeObjectURL(img.src); return; }  // another map was chosen meanwhile
  if (state.grid) URL.revokeObjectURL(state.grid.img.src);
  state.grid = { img, res: m.resolution, ox: m.origin[0], oy: m.origin[1], w: m.width, h: m.height };
}

// A map's grid was replaced (imported again): its new size and origin, then its picture.
async function reloadGrid() {
  const id = state.map && state.map.id;
  state.maps = await api("/api/v1/maps");
  const m = state.maps.find((x) => x.id === id);
  if (!m || !state.map || state.map.id !== id) return;
  state.map = m;
  await loadGrid();
  fit(); draw();
}

// ------------------------------------------------------------------ landmarks
async function refreshLandmarks() {
  if (!state.map) return;
  state.landmarks = await api(`/api/v1/maps/${state.map.id}/landmarks`);
  renderFilters();
  renderTable();
  draw();
  if (state.selected && !state.landmarks.find((l) => l.id === state.selected)) { state.selected = null; $("#details").hidden = true; }
}

let refreshTimer = null;
function scheduleRefresh() {
  if (refreshTimer) return;
  refreshTimer = setTimeout(() => { refreshTimer = null; refreshLandmarks().catch(notify); }, 400);
}

function visible() {
  const q = state.search.toLowerCase();
  return state.landmarks.filter((l) => !state.hidden.has(l.class_name) &&
    (!q || String(l.id) === q || l.class_name.includes(q) || (l.notes || "").toLowerCase().includes(q)));
}

function renderFilters() {
  const box = $("#class-filters");
  const counts = {};
  for (const l of state.landmarks) counts[l.class_name] = (counts[l.class_name] || 0) + 1;
  box.innerHTML = "";
  for (const c of state.classes) {
    const label = document.createElement("label");
    const cb = document.createElement("input");
    cb.type = "checkbox"; cb.checked = !state.hidden.has(c.name); cb.dataset.class = c.name;
    cb.onchange = () => { cb.checked ? state.hidden.delete(c.name) : state.hidden.add(c.name); state.page = 0; renderTable(); draw(); };
    label.append(cb, Object.assign(document.createElement("i"), { style: `background:${c.color}` }), `${c.name} `,
      Object.assign(document.createElement("b"), { textContent: counts[c.name] || 0, className: "count" }));
    box.appendChild(label);
  }
  $("#legend").innerHTML = state.classes.map((c) => `<span><i style="background:${c.color}"></i>${c.name}</span>`).join("");
}

// "seen" as a relative time; the absolute time goes in the cell's title. Stamps far from now (a replayed bag, a
// simulator's clock) are shown as the time of day they carry.
function ago(ns) {
  if (!ns) return "–";
  const s = Date.now() / 1000 - ns / 1e9;
  if (s < 0 || s > 1e8) return new Date(ns / 1e6).toISOString().slice(11, 19);
  return s < 60 ? `${s.toFixed(0)} s ago` : s < 3600 ? `${(s / 60).toFixed(0)} min ago` : `${(s / 3600).toFixed(1)} h ago`;
}
const when = (ns) => (ns ? new Date(ns / 1e6).toISOString().replace("T", " ").slice(0, 23) + " UTC" : "");

function renderTable() {
  const body = $("#landmarks tbody");
  const rows = visible();
  const pages = Math.max(1, Math.ceil(rows.length / PAGE));
  state.page = Math.min(Math.max(0, state.page), pages - 1);
  const first = state.page * PAGE;
  const frag = document.createDocumentFragment();
  for (const l of rows.slice(first, first + PAGE)) {
    const tr = document.createElement("tr");
    tr.dataset.id = l.id;
    if (l.id === state.selected) tr.classList.add("selected");
    if (l.verified) tr.classList.add("verified");
    const f = l.footprint;
    tr.innerHTML = `<td>${l.id}</td><td><i style="display:inline-block;width:9px;height:9px;background:${state.colors[l.class_name]}"></i> ${l.class_name}</td>` +
      `<td>${f.cx.toFixed(2)}, ${f.cy.toFixed(2)}</td><td>${f.length.toFixed(2)} × ${f.width.toFixed(2)} × ${l.height.toFixed(2)}</td>` +
      `<td>${l.confidence.toFixed(2)}</td><td title="${when(l.last_seen_ns)}">${ago(l.last_seen_ns)}</td>`;
    tr.onclick = (ev) => {
      // shift-click: the other landmark of a merge into the selected one
      if (ev.shiftKey && state.selected && state.selected !== l.id) { $("#merge-other").value = l.id; return; }
      select(l.id);
    };
    frag.appendChild(tr);
  }
  body.replaceChildren(frag);
  $("#pager-info").textContent = rows.length ? `${first + 1}–${Math.min(first + PAGE, rows.length)} of ${rows.length}` : "none";
  $("#pager-prev").disabled = state.page === 0;
  $("#pager-next").disabled = state.page >= pages - 1;
  $("#status [data-k=landmarks] b").textContent = state.landmarks.length;
}

function turnPage(step) { state.page += step; renderTable(); }

// Text from the server (notes, actors, reasons) goes into HTML only escaped.
const esc = (v) => String(v).replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" })[c]);

async function select(id) {
  if (state.selected !== id) $("#note").value = "";  // a note is about the landmark it was typed for
  state.selected = id;
  focusViewer();
  const at = visible().findIndex((l) => l.id === id);
  if (at >= 0) state.page = Math.floor(at / PAGE);  // the selected landmark's row is on the page shown
  renderTable(); draw();
  const l = await api(`/api/v1/landmarks/${id}`);
  $("#details").hidden = false;
  $("#details-title").textContent = `${l.class_name} #${l.id}${l.verified ? " (verified)" : ""}`;
  const f = l.footprint;
  const fields = {
    "detected as": l.detected_class, state: l.state, centre: `${f.cx.toFixed(3)}, ${f.cy.toFixed(3)} m`,
    footprint: `${f.length.toFixed(2)} × ${f.width.toFixed(2)} m, yaw ${(f.yaw * 180 / Math.PI).toFixed(0)}°`,
    height: `${l.z_min.toFixed(2)} – ${l.z_max.toFixed(2)} m`, confidence: l.confidence.toFixed(3),
    observations: l.n_observations, "mean score": l.mean_score.toFixed(2), notes: l.notes || "–",
  };
  $("#details-fields").innerHTML = Object.entries(fields).map(([k, v]) => `<dt>${k}</dt><dd data-field="${k}">${esc(v)}</dd>`).join("");
  $("#history").innerHTML = l.history.map((h) => {
    const d = h.detail || {};
    const why = h.kind === "note" ? `“${d.note}”` : h.kind === "notes" ? `notes: “${(d.after || {}).notes || ""}”` : d.reason;
    return `<li>${esc(h.at.slice(0, 19).replace("T", " "))} · ${esc(h.kind)} · ${esc(h.actor)}${why ? " · " + esc(why) : ""}</li>`;
  }).join("");
  $("#merge-other").value = "";
  const sel = $("#relabel");
  sel.innerHTML = state.classes.map((c) => `<option ${c.name === l.class_name ? "selected" : ""}>${c.name}</option>`).join("");
  // The side panel scrolls so the details (pictures and actions) are in view, the table's selected row above them.
  const aside = $("aside"), details = $("#details");
  if (details.offsetTop + details.offsetHeight > aside.scrollTop + aside.clientHeight) {
    aside.scrollTop = Math.max(0, details.offsetTop - aside.offsetTop - 90);
  }
  await loadEvidence(id);
}

// What the robot saw: the landmark's best camera crops (fetched with the key, shown as object URLs).
const evidenceUrls = new Map();  // crop id -> object URL of its JPEG
let evidenceFor = null;
async function loadEvidence(id) {
  const box = $("#evidence");
  if (evidenceFor !== id) {
    for (const u of evidenceUrls.values()) URL.revokeObjectURL(u);
    evidenceUrls.clear();
    box.innerHTML = "";
    evidenceFor = id;
  }
  const crops = await api(`/api/v1/landmarks/${id}/evidence`);
  const want = new Set(crops.map((c) => c.n));
  for (const [n, u] of evidenceUrls) if (!want.has(n)) { URL.revokeObjectURL(u); evidenceUrls.delete(n); }
  for (const c of crops) {
    if (!evidenceUrls.has(c.n)) evidenceUrls.set(c.n, URL.createObjectURL(await api(c.url)));
  }
  if (state.selected !== id || evidenceFor !== id) return;  // another landmark was selected meanwhile
  box.dataset.count = crops.length;
  box.innerHTML = "";
  if (!crops.length) { box.innerHTML = `<span class="none">no pictures yet (they come with colour frames)</span>`; return; }
  for (const c of crops) {
    const fig = document.createElement("figure");
    const img = Object.assign(document.createElement("img"), { src: evidenceUrls.get(c.n), alt: `crop ${c.n}` });
    img.dataset.n = c.n;
    const t = new Date(c.stamp_ns / 1e6).toISOString().slice(11, 19);
    img.title = `${c.robot_id} at ${t}, score ${c.score.toFixed(2)}, weight ${c.weight.toFixed(2)}`;
    const cap = Object.assign(document.createElement("figcaption"), { textContent: `${c.robot_id} · ${c.score.toFixed(2)}` });
    fig.append(img, cap);
    box.appendChild(fig);
  }
}

let evidenceTimer = null;
function scheduleEvidence() {
  if (evidenceTimer || !state.selected) return;
  evidenceTimer = setTimeout(() => {
    evidenceTimer = null;
    if (state.selected) loadEvidence(state.selected).catch(notify);
  }, 1000);
}

// Review by keyboard: the confirmed, unverified landmarks one by one.
function nextUnverified(from = state.selected) {
  const todo = visible().filter((l) => !l.verified && l.state === "confirmed" && l.id !== from);
  const after = todo.find((l) => l.id > (from || 0)) || todo[0];
  if (after) select(after.id).catch(notify);
  return after || null;
}

// Every correction carries the operator's optional note on why (kept in the landmark's history).
async function correct(kind) {
  const id = state.selected;
  if (!id) return;
  const note = $("#note").value.trim() || undefined;
  const q = note ? `?${new URLSearchParams({ note })}` : "";
  try {
    if (kind === "relabel") await api(`/api/v1/landmarks/${id}`, { method: "PATCH", json: { class_name: $("#relabel").value, note } });
    if (kind === "verify") await api(`/api/v1/landmarks/${id}`, { method: "PATCH", json: { verified: true, note } });
    if (kind === "delete") { await api(`/api/v1/landmarks/${id}${q}`, { method: "DELETE" }); state.selected = null; $("#details").hidden = true; focusViewer(); }
    if (kind === "merge") {
      const other = Number($("#merge-other").value);
      if (!other || other === id) throw new Error("give the id of the other landmark (or shift-click its row)");
      await api(`/api/v1/landmarks/${id}/merge`, { method: "POST", json: { other, note } });
    }
    if (kind === "split") {
      const parts = await api(`/api/v1/landmarks/${id}/split${q}`, { method: "POST" });
      state.selected = parts.length ? parts[0].id : null;
      if (!state.selected) $("#details").hidden = true;
    }
    $("#note").value = "";
    await refreshLandmarks();
    if (state.selected) await select(state.selected);
    return true;
  } catch (e) { notify(e); alert(`correction failed: ${e.message}`); return false; }
}

let reviewBusy = false;  // one keyboard correction at a time: a held or doubled key must not act on the next one
function onKey(ev) {
  if (ev.ctrlKey || ev.metaKey || ev.altKey || ev.repeat) return;
  if (state.drawing) {  // while a box is drawn, the review keys do nothing; Escape gives the drawing up
    if (ev.key === "Escape") { ev.preventDefault(); stopDrawing(); }
    return;
  }
  const t = ev.target;
  if (t === $("#relabel") && ev.key === "Enter") {
    ev.preventDefault(); $("#relabel").blur(); correct("relabel").catch(notify); return;
  }
  if (t && (t.tagName === "INPUT" || t.tagName === "SELECT" || t.tagName === "TEXTAREA")) return;
  const key = ev.key.toLowerCase();
  if (key === "n") { ev.preventDefault(); nextUnverified(); return; }
  if (!state.selected) return;
  const id = state.selected;
  if ((key === "v" || key === "d") && reviewBusy) { ev.preventDefault(); return; }
  if (key === "v") {
    ev.preventDefault(); reviewBusy = true;
    correct("verify").then((ok) => { if (ok && state.selected === id) nextUnverified(id); }).finally(() => { reviewBusy = false; });
  }
  if (key === "d") {
    ev.preventDefault(); reviewBusy = true;
    correct("delete").then((ok) => { if (ok) nextUnverified(id); }).finally(() => { reviewBusy = false; });
  }
  if (key === "r") { ev.preventDefault(); $("#relabel").focus(); }
}

// ------------------------------------------------------------------ 2D map
const canvas = $("#map");
const ctx = canvas.getContext("2d");
const toScreen = (x, y) => [state.view.tx + x * state.view.scale, state.view.ty - y * state.view.scale];
window.semmapView = {  // for tests and the console
  toScreen: (x, y) => toScreen(x, y),
  grid: () => (state.grid ? { w: state.grid.w, h: state.grid.h, ox: state.grid.ox, oy: state.grid.oy } : null),
};
const toWorld = (sx, sy) => [(sx - state.view.tx) / state.view.scale, (state.view.ty - sy) / state.view.scale];

function fit() {
  const r = canvas.getBoundingClientRect();
  if (!r.width || !r.height) { state.view.needsFit = true; return; }  // hidden (the 3D tab): fit when shown
  state.view.needsFit = false;
  let x0, y0, x1, y1;
  if (state.grid) {
    const g = state.grid;
    [x0, y0, x1, y1] = [g.ox, g.oy, g.ox + g.w * g.res, g.oy + g.h * g.res];
  } else if (state.landmarks.length) {
    const xs = state.landmarks.map((l) => l.footprint.cx), ys = state.landmarks.map((l) => l.footprint.cy);
    [x0, y0, x1, y1] = [Math.min(...xs) - 2, Math.min(...ys) - 2, Math.max(...xs) + 2, Math.max(...ys) + 2];
  } else return;
  const s = Math.min(r.width / (x1 - x0 || 1), r.height / (y1 - y0 || 1)) * 0.95;
  state.view.scale = s;
  state.view.tx = (r.width - (x1 - x0) * s) / 2 - x0 * s;
  state.view.ty = r.height - (r.height - (y1 - y0) * s) / 2 + y0 * s;
  state.view.fitted = true;
  draw();
}

function corners(f) {
  const c = Math.cos(f.yaw), s = Math.sin(f.yaw), hl = Math.max(f.length, 0.05) / 2, hw = Math.max(f.width, 0.05) / 2;
  return [[-hl, -hw], [hl, -hw], [hl, hw], [-hl, hw]].map(([a, b]) => [f.cx + c * a - s * b, f.cy + s * a + c * b]);
}

function inside(l, x, y) {
  const f = l.footprint, c = Math.cos(f.yaw), s = Math.sin(f.yaw);
  const dx = x - f.cx, dy = y - f.cy;
  const pad = 0.08;
  return Math.abs(dx * c + dy * s) <= Math.max(f.length, 0.05) / 2 + pad && Math.abs(-dx * s + dy * c) <= Math.max(f.width, 0.05) / 2 + pad;
}

function draw() {
  const dpr = window.devicePixelRatio || 1;
  const r = canvas.getBoundingClientRect();
  if (canvas.width !== Math.round(r.width * dpr) || canvas.height !== Math.round(r.height * dpr)) {
    canvas.width = Math.round(r.width * dpr); canvas.height = Math.round(r.height * dpr);
  }
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.fillStyle = "#cfd4da"; ctx.fillRect(0, 0, r.width, r.height);
  if (state.grid) {
    const g = state.grid;
    const [sx, sy] = toScreen(g.ox, g.oy + g.h * g.res);
    ctx.imageSmoothingEnabled = false;
    ctx.drawImage(g.img, sx, sy, g.w * g.res * state.view.scale, g.h * g.res * state.view.scale);
  }
  let drawn = 0;
  for (const l of visible()) {
    const pts = corners(l.footprint).map(([x, y]) => toScreen(x, y));
    ctx.beginPath();
    pts.forEach(([x, y], i) => (i ? ctx.lineTo(x, y) : ctx.moveTo(x, y)));
    ctx.closePath();
    const color = state.colors[l.class_name] || "#000";
    ctx.fillStyle = color + (l.id === state.selected ? "dd" : "88");
    ctx.fill();
    ctx.lineWidth = l.id === state.selected ? 3 : 1.5;
    ctx.strokeStyle = l.id === state.selected ? "#000" : color;
    ctx.stroke();
    // A marker keeps small objects visible when zoomed out.
    const [mx, my] = toScreen(l.footprint.cx, l.footprint.cy);
    ctx.beginPath(); ctx.arc(mx, my, 4, 0, 2 * Math.PI);
    ctx.fillStyle = color; ctx.fill(); ctx.lineWidth = 1; ctx.strokeStyle = "#fff"; ctx.stroke();
    drawn += 1;
  }
  canvas.dataset.footprints = String(drawn);
  const box = drawnFootprint();
  if (box) {
    const pts = corners(box).map(([x, y]) => toScreen(x, y));
    ctx.beginPath();
    pts.forEach(([x, y], i) => (i ? ctx.lineTo(x, y) : ctx.moveTo(x, y)));
    ctx.closePath();
    ctx.setLineDash([6, 4]); ctx.lineWidth = 2; ctx.strokeStyle = "#1565c0"; ctx.stroke(); ctx.setLineDash([]);
  }
  canvas.dataset.goal = state.goal ? "1" : "0";
  if (state.path && state.path.length > 1) {
    ctx.beginPath();
    state.path.forEach(([x, y], i) => { const [sx, sy] = toScreen(x, y); i ? ctx.lineTo(sx, sy) : ctx.moveTo(sx, sy); });
    ctx.strokeStyle = "#00c853"; ctx.lineWidth = 3; ctx.stroke();
  }
  if (state.goal) {
    const p = state.goal.pose.position, q = state.goal.pose.orientation;
    const yaw = 2 * Math.atan2(q.z, q.w);
    drawArrow(p.x, p.y, yaw, "#00c853");
  }
  if (state.start) {
    const [sx, sy] = toScreen(state.start[0], state.start[1]);
    ctx.beginPath(); ctx.arc(sx, sy, 6, 0, 2 * Math.PI);
    ctx.fillStyle = "#7b1fa2"; ctx.fill(); ctx.strokeStyle = "#fff"; ctx.lineWidth = 2; ctx.stroke();
  }
  for (const [rid, trail] of Object.entries(state.trails)) {
    if (trail.length > 1) {
      ctx.beginPath();
      trail.forEach(([x, y], i) => { const [sx, sy] = toScreen(x, y); i ? ctx.lineTo(sx, sy) : ctx.moveTo(sx, sy); });
      ctx.strokeStyle = "rgba(255,160,0,.8)"; ctx.lineWidth = 2; ctx.stroke();
    }
    const last = trail[trail.length - 1];
    if (last) { drawArrow(last[0], last[1], last[2], "#ff8f00"); labelAt(last[0], last[1], rid); }
  }
}

function drawArrow(x, y, yaw, color) {
  const [sx, sy] = toScreen(x, y);
  const s = 12;
  ctx.save(); ctx.translate(sx, sy); ctx.rotate(-yaw);
  ctx.beginPath(); ctx.moveTo(s, 0); ctx.lineTo(-s * 0.6, s * 0.6); ctx.lineTo(-s * 0.6, -s * 0.6); ctx.closePath();
  ctx.fillStyle = color; ctx.fill(); ctx.strokeStyle = "#000"; ctx.lineWidth = 1; ctx.stroke();
  ctx.restore();
}

function labelAt(x, y, text) {
  const [sx, sy] = toScreen(x, y);
  ctx.fillStyle = "#000"; ctx.font = "12px system-ui"; ctx.fillText(text, sx + 10, sy - 10);
}

function hit(ev) {
  const r = canvas.getBoundingClientRect();
  const [x, y] = toWorld(ev.clientX - r.left, ev.clientY - r.top);
  return visible().find((l) => inside(l, x, y)) || null;
}

// ------------------------------------------------------------------ an operator's box
function worldAt(ev) {
  const r = canvas.getBoundingClientRect();
  return toWorld(ev.clientX - r.left, ev.clientY - r.top);
}

function startDrawing(mode) {
  if (!state.map) return;
  const l = mode === "reshape" ? state.landmarks.find((x) => x.id === state.selected) : null;
  if (mode === "reshape" && !l) return;
  state.drawing = { mode, id: l ? l.id : null, mapId: state.map.id, yaw: l ? l.footprint.yaw : 0, start: null, end: null };
  canvas.classList.add("drawing");
  const cls = $("#draw-class");
  cls.innerHTML = state.classes.map((c) => `<option>${c.name}</option>`).join("");
  cls.disabled = Boolean(l);
  if (l) {
    cls.value = l.class_name;
    $("#draw-zmin").value = l.z_min.toFixed(2); $("#draw-zmax").value = l.z_max.toFixed(2);
  } else setHeights();
  $("#draw-ok").textContent = l ? "save box" : "add";
  $("#draw-ok").disabled = true;
  $("#draw-note").value = "";
  $("#draw-what").textContent = l ? `drag the new rectangle of #${l.id}` : "drag a rectangle on the map";
  $("#draw-form").hidden = false;
}

function setHeights() {
  const [z0, z1] = HEIGHTS[$("#draw-class").value] || [0, 1];
  $("#draw-zmin").value = String(z0); $("#draw-zmax").value = String(z1);
}

function stopDrawing() {
  state.drawing = null;
  canvas.classList.remove("drawing");
  $("#draw-form").hidden = true;
  draw();
}

function drawnFootprint() {
  // The rectangle dragged so far: along the map's axes for a new landmark, along the landmark's own for a redrawn
  // box (a door keeps the direction of its wall). The server orders the sides.
  const d = state.drawing;
  if (!d || !d.start || !d.end) return null;
  const yaw = d.yaw || 0, c = Math.cos(yaw), s = Math.sin(yaw);
  const dx = d.end[0] - d.start[0], dy = d.end[1] - d.start[1];
  const a = dx * c + dy * s, b = -dx * s + dy * c;  // the drag in the box's frame
  if (Math.abs(a) < 0.02 || Math.abs(b) < 0.02) return null;
  const cx = d.start[0] + (c * a - s * b) / 2, cy = d.start[1] + (s * a + c * b) / 2;
  return { cx, cy, length: Math.abs(a), width: Math.abs(b), yaw };
}

async function submitDrawing(ev) {
  ev.preventDefault();
  const d = state.drawing, footprint = drawnFootprint();
  if (!d || !footprint) return;
  if (!state.map || state.map.id !== d.mapId) { stopDrawing(); return; }  // drawn on another map
  const z_min = Number($("#draw-zmin").value), z_max = Number($("#draw-zmax").value);
  const note = $("#draw-note").value.trim() || undefined;
  try {
    let id = d.id;
    if (d.mode === "add") {
      const body = { class_name: $("#draw-class").value, footprint, z_min, z_max, note };
      id = (await api(`/api/v1/maps/${encodeURIComponent(state.map.name)}/landmarks`, { method: "POST", json: body })).id;
    } else {
      await api(`/api/v1/landmarks/${id}`, { method: "PATCH", json: { footprint, z_min, z_max, note } });
    }
    stopDrawing();
    $("#draw-note").value = "";
    await refreshLandmarks();
    await select(id);
  } catch (e) { notify(e); alert(`the box was not saved: ${e.message}`); }
}

let drag = null;
canvas.addEventListener("mousedown", (ev) => {
  if (state.drawing && ev.button === 0) {
    const at = worldAt(ev);
    state.drawing.start = at; state.drawing.end = at;
    drag = { drawing: true, moved: true };
    return;
  }
  drag = { x: ev.clientX, y: ev.clientY, moved: false }; canvas.classList.add("dragging");
});
window.addEventListener("mouseup", () => {
  canvas.classList.remove("dragging");
  if (drag && drag.drawing && state.drawing) $("#draw-ok").disabled = !drawnFootprint();
  setTimeout(() => { drag = null; }, 0);
});
canvas.addEventListener("mousemove", (ev) => {
  if (drag && drag.drawing && state.drawing && (ev.buttons & 1)) {
    state.drawing.end = worldAt(ev);
    draw();
    return;
  }
  if (drag && (ev.buttons & 1)) {
    const dx = ev.clientX - drag.x, dy = ev.clientY - drag.y;
    if (Math.abs(dx) + Math.abs(dy) > 2) drag.moved = true;
    state.view.tx += dx; state.view.ty += dy; drag.x = ev.clientX; drag.y = ev.clientY;
    draw();
    return;
  }
  const l = hit(ev);
  const tip = $("#tooltip");
  if (!l) { tip.hidden = true; return; }
  const r = canvas.getBoundingClientRect();
  tip.hidden = false;
  tip.style.left = `${ev.clientX - r.left + 14}px`; tip.style.top = `${ev.clientY - r.top + 10}px`;
  tip.textContent = `#${l.id} ${l.class_name} · ${l.footprint.length.toFixed(2)}×${l.footprint.width.toFixed(2)} m · conf ${l.confidence.toFixed(2)}`;
});
canvas.addEventListener("mouseleave", () => { $("#tooltip").hidden = true; });
canvas.addEventListener("click", (ev) => {
  if (state.drawing || (drag && drag.moved)) return;
  const l = hit(ev);
  if (l) { select(l.id).catch(notify); return; }
  const r = canvas.getBoundingClientRect();
  state.start = toWorld(ev.clientX - r.left, ev.clientY - r.top);
  draw();
});
canvas.addEventListener("wheel", (ev) => {
  ev.preventDefault();
  const r = canvas.getBoundingClientRect();
  const mx = ev.clientX - r.left, my = ev.clientY - r.top;
  const [wx, wy] = toWorld(mx, my);
  const k = Math.exp(-ev.deltaY * 0.0015);
  state.view.scale = Math.min(Math.max(state.view.scale * k, 2), 800);
  state.view.tx = mx - wx * state.view.scale; state.view.ty = my + wy * state.view.scale;
  draw();
}, { passive: false });
window.addEventListener("resize", () => (state.view.fitted ? fit() : draw()));

// ------------------------------------------------------------------ queries
async function ask(text) {
  const box = $("#answer");
  if (!state.map || !text) return;
  const params = new URLSearchParams({ q: text });
  const robot = state.robots.find((r) => r.connected && r.map_id === state.map.id && r.pose);
  if (state.start) { params.set("x", state.start[0].toFixed(3)); params.set("y", state.start[1].toFixed(3)); }
  else if (robot) params.set("robot", robot.id);
  box.hidden = false; box.className = ""; box.textContent = "…";
  try {
    const out = await api(`/api/v1/maps/${state.map.id}/query?${params}`);
    showAnswer(out);
  } catch (e) {
    box.className = "error"; box.textContent = e.message;
    state.goal = null; state.path = null; draw();
  }
}

function showAnswer(out) {
  const box = $("#answer");
  const p = out.parse || {};
  box.innerHTML = "";
  const msg = document.createElement("div");
  msg.textContent = out.message || "";
  const parsed = document.createElement("code");
  parsed.textContent = `intent ${p.intent} · class ${p.class || "–"} · count ${p.count ?? "–"}` +
    (p.reference ? ` · reference ${JSON.stringify(p.reference)}` : "") + (p.corrections && p.corrections.length ? ` · read ${p.corrections.join(", ")}` : "");
  box.append(msg, parsed);
  state.goal = out.goal || null;
  state.path = out.path ? out.path.points : null;
  if (out.landmark) { state.selected = out.landmark.id; renderTable(); }
  draw();
}

// ------------------------------------------------------------------ live status
// Robot status comes pushed with the events (a robot's numbers every 10th frame, and when it leaves); the REST
// poll behind it is slow (every 10 s) and fills in what was missed.
async function refreshRobots() {
  // Rows a recent event brought (a robot on another replica, or newer than this poll) are kept as the events say.
  const fresh = new Map(state.robots.filter((r) => r.event_at && Date.now() - r.event_at < 15000).map((r) => [r.id, r]));
  state.robots = (await api("/api/v1/robots")).map((r) => fresh.get(r.id) || r);
  for (const [id, r] of fresh) if (!state.robots.find((x) => x.id === id)) state.robots.push(r);
  if (state.map) {
    const sessions = await api(`/api/v1/sessions?map_id=${state.map.id}`);
    state.sessionDetections = Object.fromEntries(sessions.map((s) => [s.id, s.detections]));
  }
  for (const r of state.robots) if (r.connected && r.pose && state.map && r.map_id === state.map.id) addPose(r.id, r.pose);
  renderStatus();
}

function onRobotEvent(msg) {
  if (state.map && msg.map_id === state.map.id && msg.session_id) {
    // the stream counts since its connection; the session's stored count may be higher after a reconnect
    state.sessionDetections[msg.session_id] = Math.max(state.sessionDetections[msg.session_id] || 0, msg.detections || 0);
  }
  const r = state.robots.find((x) => x.id === msg.robot_id);
  const fresh = { ...msg, id: msg.robot_id, last_seen_at: new Date().toISOString(), event_at: Date.now() };
  if (r) Object.assign(r, fresh); else state.robots.push(fresh);
  renderStatus();
}

function renderStatus() {
  const mine = state.robots.filter((r) => r.connected && (!state.map || r.map_id === state.map.id));
  const sum = (k) => mine.reduce((a, r) => a + (r[k] || 0), 0);
  const set = (k, v) => { $(`#status [data-k=${k}] b`).textContent = v; };
  set("robots", mine.length);
  set("fps", mine.length ? sum("fps").toFixed(1) : "–");
  set("dropped", sum("frames_dropped"));
  const detections = Object.values(state.sessionDetections).reduce((a, d) => a + (d || 0), 0);
  set("detections", detections);
  set("rer", detections ? (1 - state.landmarks.length / detections).toFixed(3) : "–");
  const lat = mine.find((r) => r.latency_ms && r.latency_ms.p50 !== null);
  set("latency", lat ? `${lat.latency_ms.p50.toFixed(0)} / ${lat.latency_ms.p95.toFixed(0)} ms` : "–");
  const onMap = state.robots.filter((r) => !state.map || r.map_id === state.map.id);
  $("#robots tbody").innerHTML = onMap.map((r) => {
    const seen = r.last_frame_at ? r.last_frame_at * 1e9 : null;
    return `<tr data-robot="${esc(r.id)}"><td>${esc(r.id)}</td><td>${r.connected ? "streaming" : "gone"}</td>` +
      `<td>${r.connected ? (r.fps || 0).toFixed(1) : "–"}</td><td>${r.frames_dropped || 0}</td>` +
      `<td title="${when(seen)}">${ago(seen)}</td></tr>`;
  }).join("") || `<tr><td colspan="5" class="none">no robot on this map yet</td></tr>`;
  const last = state.series[state.series.length - 1];
  if (!last || Date.now() - last.t >= 2000) {
    state.series.push({ t: Date.now(), landmarks: state.landmarks.length, detections });
    if (state.series.length > 180) state.series.shift();
    drawChart();
  }
}

function addPose(rid, pose) {
  const trail = (state.trails[rid] = state.trails[rid] || []);
  const last = trail[trail.length - 1];
  if (!last || Math.hypot(last[0] - pose[0], last[1] - pose[1]) > 0.05 || Math.abs(last[2] - pose[2]) > 0.1) {
    trail.push(pose);
    if (trail.length > 800) trail.shift();
  }
}

// Both lines on one count axis (labelled), against time.
function drawChart() {
  const c = $("#chart"), g = c.getContext("2d");
  const w = (c.width = c.clientWidth), h = c.height;
  g.clearRect(0, 0, w, h);
  const s = state.series;
  if (s.length < 2) return;
  const lines = [["landmarks", "#1565c0"], ["detections", "#ef6c00"]];
  const max = Math.max(1, ...s.map((p) => Math.max(p.landmarks, p.detections)));
  const left = 8 + 7 * String(max).length, top = 6, bottom = h - 26, t0 = s[0].t, span = Math.max(1, s[s.length - 1].t - t0);
  const X = (t) => left + ((t - t0) / span) * (w - left - 4), Y = (v) => bottom - (v / max) * (bottom - top);
  g.strokeStyle = "#c5ccd3"; g.lineWidth = 1; g.beginPath(); g.moveTo(left, top); g.lineTo(left, bottom); g.lineTo(w - 2, bottom); g.stroke();
  g.fillStyle = "#6b7680"; g.font = "10px system-ui";
  g.fillText(String(max), 2, top + 8); g.fillText("0", left - 9, bottom);
  g.fillText(`${((s[s.length - 1].t - t0) / 60000).toFixed(1)} min`, w - 44, bottom + 10);
  lines.forEach(([k, color], i) => {
    g.beginPath();
    s.forEach((p, j) => (j ? g.lineTo(X(p.t), Y(p[k])) : g.moveTo(X(p.t), Y(p[k]))));
    g.strokeStyle = color; g.lineWidth = 1.5; g.stroke();
    g.fillStyle = color; g.font = "11px system-ui"; g.fillText(`${k} ${s[s.length - 1][k]}`, left + i * 120, h - 2);
  });
}

// ------------------------------------------------------------------ events websocket
let backoff = 500;
function connectEvents() {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const q = state.key ? `?api_key=${encodeURIComponent(state.key)}` : "";
  const ws = new WebSocket(`${proto}://${location.host}/api/v1/events${q}`);
  const conn = $("#conn");
  ws.onopen = () => { backoff = 500; conn.textContent = "live"; conn.className = "conn on"; };
  ws.onmessage = (ev) => {
    const msg = JSON.parse(ev.data);
    if (msg.type === "landmark" && state.map && msg.map_id === state.map.id) scheduleRefresh();
    if (msg.type === "landmark" && msg.id === state.selected) scheduleEvidence();
    if (msg.type === "landmark" && state.map && msg.map_id !== state.map.id) loadMaps().catch(notify);
    if (msg.type === "query" && state.map && msg.map_id === state.map.id) {
      state.goal = msg.goal; state.path = msg.path; draw();
    }
    if (msg.type === "robot") onRobotEvent(msg);
    if (msg.type === "grid" && state.map && msg.map_id === state.map.id) reloadGrid().catch(notify);
    if (msg.type === "grid" && (!state.map || msg.map_id !== state.map.id)) loadMaps().catch(notify);  // a new map
    if ((msg.type === "pose" || msg.type === "robot") && msg.pose && state.map && msg.map_id === state.map.id) {
      addPose(msg.robot_id, msg.pose);
      draw();
    }
  };
  ws.onclose = () => {
    conn.textContent = "reconnecting"; conn.className = "conn off";
    setTimeout(connectEvents, backoff);
    backoff = Math.min(backoff * 2, 5000);
  };
  ws.onerror = () => ws.close();
}

// ------------------------------------------------------------------ 3D view
// The 3D view shares the map panel with the 2D map (a tab), so it is as large as the map and its controls fit.
// It loads when first shown, and follows the dashboard: the map and the selected landmark are sent to it.
let viewer = null;  // {url} once the service says the 3D view is on and this key may open it
let focusing = Promise.resolve();  // the focus requests, one after another (the last selection wins)
async function setupViewer() {
  $("#tab-2d").onclick = () => showTab("2d");
  $("#tab-3d").onclick = () => showTab("3d").catch(notify);
  let v;
  try {
    v = await api("/api/v1/viewer");
  } catch (err) {  // a key limited to one map may not open a view of every map: the rest works on
    $("#viewer").hidden = true; $("#viewer-off").hidden = false;
    $("#viewer-off").textContent = `The 3D view is not available to this key (${err.message}).`;
    return;
  }
  if (!v.enabled) { $("#viewer").hidden = true; $("#viewer-off").hidden = false; return; }
  viewer = { url: v.url, loaded: false };  // on this origin, behind the dashboard's key (a token for it)
  $("#viewer-link").href = v.url;
  $("#viewer-link").hidden = false;
  focusViewer();
}

async function showTab(which) {
  const three = which === "3d";
  $("#tab-3d").classList.toggle("on", three); $("#tab-3d").setAttribute("aria-selected", String(three));
  $("#tab-2d").classList.toggle("on", !three); $("#tab-2d").setAttribute("aria-selected", String(!three));
  $("#viewer-pane").hidden = !three;
  for (const el of [$("#map"), $("#legend"), document.querySelector(".hint")]) el.hidden = three;
  if (!three) { if (state.view.needsFit) fit(); draw(); return; }
  if (viewer && !viewer.loaded) {  // a fresh token: the page may have been open longer than a token lives
    const v = await api("/api/v1/viewer");
    if (v.enabled && !viewer.loaded) {
      viewer.loaded = true;
      viewer.url = v.url; $("#viewer-link").href = v.url; $("#viewer").src = v.url;
    }
  }
}

function focusViewer() {
  if (!viewer || !state.map) return;
  const body = { map: String(state.map.id), landmark_id: state.selected };
  focusing = focusing.then(() => api("/api/v1/viewer/focus", { method: "PUT", json: body })).catch(notify);
}

// ------------------------------------------------------------------ start
async function main() {
  state.classes = await api("/api/v1/classes");
  for (const c of state.classes) state.colors[c.name] = c.color;
  $("#search").oninput = (ev) => { state.search = ev.target.value.trim(); state.page = 0; renderTable(); draw(); };
  $("#pager-prev").onclick = () => turnPage(-1);
  $("#pager-next").onclick = () => turnPage(1);
  $("#btn-merge").onclick = () => correct("merge");
  $("#btn-split").onclick = () => correct("split");
  $("#btn-draw").onclick = () => startDrawing("add");
  $("#btn-redraw").onclick = () => startDrawing("reshape");
  $("#draw-form").onsubmit = submitDrawing;
  $("#draw-cancel").onclick = stopDrawing;
  $("#draw-class").onchange = setHeights;
  $("#map-select").onchange = (ev) => { selectMap(ev.target.value).catch(notify); };
  $("#btn-relabel").onclick = () => correct("relabel");
  $("#btn-verify").onclick = () => correct("verify");
  $("#btn-delete").onclick = () => correct("delete");
  $("#btn-next").onclick = () => { nextUnverified(); };
  document.addEventListener("keydown", onKey);
  $("#query-form").onsubmit = (ev) => { ev.preventDefault(); ask($("#query").value.trim()); };
  await loadMaps();
  await setupViewer();
  connectEvents();
  await refreshRobots();
  setInterval(() => refreshRobots().catch(notify), 10000);
  setInterval(() => { if (!state.map) loadMaps().catch(notify); }, 3000);
  document.body.dataset.ready = "1";
}

main().catch((e) => { notify(e); document.body.dataset.ready = "error"; });
