// The colabsfm operator console: the tenant's merged-map graph (live), its maps, the job
// queue, a registration inspector and a WebGL view of merged maps. It calls the server's own
// `/v1` REST API with the key typed at sign-in, sent only in the `authorization` header;
// nothing is fetched from anywhere else.

const $ = (selector) => document.querySelector(selector);
const KEY_SLOT = "colabsfm.key";
const STATUS_COLOURS = {
  tree: "#3ccf7a", loop: "#4fa3ff", rejected: "#ff5c5c", unconfirmed: "#8a96a5",
  contradicted: "#ffa040",
};
// Per-map colours of the 3D view (cycled).
const PALETTE = [
  [0.30, 0.64, 1.00], [1.00, 0.55, 0.20], [0.24, 0.81, 0.48], [0.90, 0.35, 0.80],
  [1.00, 0.85, 0.25], [0.35, 0.90, 0.90], [1.00, 0.40, 0.40], [0.65, 0.55, 1.00],
];

// Most points drawn while the view is being dragged (the whole cloud is drawn on release).
const DRAG_POINTS = 200000;

const state = {
  key: null, graphs: [], maps: [], events: null, refreshing: false, again: false,
  viewer: null, inspected: null, last: "",
  jobs: { filter: null, rows: [], token: "" }, jobsTimer: null,
};

// ------------------------------------------------------------------------------------ API

class ApiError extends Error {
  constructor(status, detail) { super(`${status}: ${detail}`); this.status = status; }
}

async function api(path, init = {}) {
  const headers = { ...(init.headers || {}), authorization: `Bearer ${state.key}` };
  const r = await fetch(`/v1${path}`, { ...init, headers });
  if (!r.ok) {
    let detail = r.statusText;
    try { detail = (await r.json()).detail || detail; } catch (_) { /* not problem JSON */ }
    throw new ApiError(r.status, detail);
  }
  return r;
}

const apiJson = async (path, init) => (await api(path, init)).json();

/** Every map of the tenant, following `next_page_token`. */
async function listMaps() {
  const maps = [];
  let token = "";
  do {
    const q = token ? `?page_token=${encodeURIComponent(token)}` : "";
    const page = await apiJson(`/maps${q}`);
    maps.push(...(page.maps || []));
    token = page.next_page_token || "";
  } while (token);
  return maps;
}

function setStatus(text) { $("#status").textContent = text; }

// ------------------------------------------------------------------------------ sign-in

async function signIn(key) {
  state.key = key;
  try {
    await apiJson("/maps?page_size=1");
  } catch (e) {
    state.key = null;
    throw e;
  }
  sessionStorage.setItem(KEY_SLOT, key);
  $("#sign-in").hidden = true;
  $("#app").hidden = false;
  $("#sign-out").hidden = false;
  await refresh();
  watch();
}

function signOut() {
  sessionStorage.removeItem(KEY_SLOT);
  if (state.events) state.events.abort();
  state.key = null;
  location.reload();
}

// ------------------------------------------------------------------------------- refresh

/** Reads the graph(s) and the maps again and redraws; calls made meanwhile coalesce. */
async function refresh() {
  if (state.refreshing) { state.again = true; return; }
  state.refreshing = true;
  try {
    do {
      state.again = false;
      const [graph, maps] = await Promise.all([apiJson("/graph"), listMaps()]);
      state.graphs = graph.graphs || [];
      state.maps = maps;
      renderGraphs();
      renderMaps();
      renderComponentChoice();
      setStatus(liveStatus());
    } while (state.again);
  } catch (e) {
    setStatus(`error: ${e.message}`);
  } finally {
    state.refreshing = false;
  }
}

// ---------------------------------------------------------------------------- live events

/** Follows `GET /v1/graph/events` (server-sent events, read with fetch so that the key goes
 * in a header) and refreshes on every change; reconnects after a pause when it ends. */
async function watch() {
  const ctrl = new AbortController();
  state.events = ctrl;
  while (!ctrl.signal.aborted) {
    try {
      const r = await api("/graph/events", { signal: ctrl.signal });
      const reader = r.body.getReader();
      const decoder = new TextDecoder();
      let buffer = "";
      for (;;) {
        const { value, done } = await reader.read();
        if (done) break;
        buffer += decoder.decode(value, { stream: true });
        let end;
        while ((end = buffer.indexOf("\n\n")) >= 0) {
          onEvent(buffer.slice(0, end));
          buffer = buffer.slice(end + 2);
        }
      }
    } catch (e) {
      if (ctrl.signal.aborted) return;
      setStatus(`live updates interrupted (${e.message}); reconnecting`);
    }
    await new Promise((ok) => setTimeout(ok, 2000));
  }
}

function onEvent(block) {
  let kind = "";
  const data = [];
  for (const line of block.split("\n")) {
    if (line.startsWith("event:")) kind = line.slice(6).trim();
    else if (line.startsWith("data:")) data.push(line.slice(5).replace(/^ /, ""));
  }
  if (!kind) return; // a keep-alive comment
  if (kind === "snapshot") { state.last = "live"; setStatus(liveStatus()); return; }
  let ev = {};
  try { ev = JSON.parse(data.join("\n")); } catch (_) { /* shown without details */ }
  const what = ev.map_id || ev.registration_id || "";
  state.last = `live · last change: ${kind} ${what} at ${new Date().toLocaleTimeString()}`;
  refresh();
}

function liveStatus() {
  const n = state.graphs.reduce((a, g) => a + (g.nodes || []).length, 0);
  return `${n} map(s)${state.last ? ` · ${state.last}` : ""}`;
}

// --------------------------------------------------------------------------------- graph

function el(name, attrs = {}, text) {
  const svg = ["svg", "g", "line", "circle", "text", "rect", "title"].includes(name);
  const node = svg
    ? document.createElementNS("http://www.w3.org/2000/svg", name)
    : document.createElement(name);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, v);
  if (text !== undefined) node.textContent = text;
  return node;
}

function renderGraphs() {
  const root = $("#graphs");
  root.replaceChildren();
  let nodes = 0, edges = 0, components = 0;
  for (const g of state.graphs) {
    nodes += (g.nodes || []).length;
    edges += (g.edges || []).length;
    components += (g.components || []).length;
    root.append(renderTenant(g));
  }
  const summary = $("#graph-summary");
  summary.dataset.nodes = nodes;
  summary.dataset.edges = edges;
  summary.dataset.components = components;
  summary.textContent = `${state.graphs.length} tenant(s) · ${nodes} map(s) · ` +
    `${components} component(s) · ${edges} edge(s)`;
}

/** One tenant: each component in its own box, its maps on a circle, edges by status. */
function renderTenant(g) {
  const box = el("div", { class: "tenant", "data-tenant": g.tenant_id });
  const comps = [...(g.components || [])].sort((a, b) => b.map_ids.length - a.map_ids.length);
  box.append(el("h2", {}, `tenant ${g.tenant_id}: ${comps.length} component(s)`));
  const names = Object.fromEntries((g.nodes || []).map((n) => [n.map_id, n.name]));
  const cols = 4, cell = 230, pos = {};
  comps.forEach((c, i) => {
    const cx = (i % cols) * cell + cell / 2, cy = Math.floor(i / cols) * cell + cell / 2;
    const r = c.map_ids.length > 1 ? 80 : 0;
    c.map_ids.forEach((m, k) => {
      const a = (2 * Math.PI * k) / c.map_ids.length - Math.PI / 2;
      pos[m] = [cx + r * Math.cos(a), cy + r * Math.sin(a)];
    });
  });
  const rows = Math.max(1, Math.ceil(comps.length / cols));
  const svg = el("svg", {
    viewBox: `0 0 ${cols * cell} ${rows * cell}`, "data-nodes": (g.nodes || []).length,
    "data-edges": (g.edges || []).length,
  });
  comps.forEach((c, i) => {
    const x = (i % cols) * cell, y = Math.floor(i / cols) * cell;
    svg.append(el("rect", { class: "box", x: x + 4, y: y + 4, width: cell - 8, height: cell - 8, rx: 6 }));
    svg.append(el("text", { class: "box-label", x: x + 12, y: y + 20 },
      `${names[c.anchor_map_id] || c.id} (${c.map_ids.length})${c.averaged ? " · averaged" : ""}`));
  });
  for (const e of g.edges || []) {
    const a = pos[e.source_map_id], b = pos[e.target_map_id];
    if (!a || !b) continue;
    const score = (e.quality && e.quality.score) || 0;
    const line = el("line", {
      class: `edge ${e.status}`, x1: a[0], y1: a[1], x2: b[0], y2: b[1],
      stroke: STATUS_COLOURS[e.status] || "#fff", "stroke-width": 1 + 6 * score,
      "stroke-dasharray": e.status === "unconfirmed" ? "4 4" : "none",
      "data-registration": e.registration_id, "data-status": e.status,
    });
    line.append(el("title", {}, `${e.status}: ${e.reason}`));
    line.addEventListener("click", () => inspect(e, names));
    svg.append(line);
  }
  for (const n of g.nodes || []) {
    const p = pos[n.map_id];
    if (!p) continue;
    const node = el("g", { class: "node", "data-map": n.map_id });
    node.append(el("circle", { cx: p[0], cy: p[1], r: 9 }));
    node.append(el("text", { x: p[0] + 12, y: p[1] + 4 }, n.name));
    svg.append(node);
  }
  box.append(svg);
  return box;
}

// ----------------------------------------------------------------------------- inspector

async function inspect(edge, names) {
  state.inspected = edge;
  $("#inspector").hidden = false;
  $("#inspector-id").textContent = edge.registration_id;
  const q = edge.quality || {};
  const fields = [
    ["source → target", `${names[edge.source_map_id] || edge.source_map_id} → ` +
      `${names[edge.target_map_id] || edge.target_map_id}`],
    ["status", edge.status], ["reason", edge.reason],
    ["confidence (score)", fmt(q.score)], ["accepted", String(q.accepted)],
    ["tentative", String(q.tentative)], ["gate", q.reason || "passed"],
    ["inliers", `${q.inliers} of ${q.correspondences} (${fmt(100 * (q.inlier_ratio || 0))} %)`],
    ["estimated overlap", fmt(q.estimated_overlap)], ["cycle support", edge.support],
    ["residual", `${fmt(edge.residual_rotation_deg)}°, translation ${fmt(edge.residual_translation)}, ` +
      `log scale ${fmt(edge.residual_log_scale)}`],
    ["scale", fmt(edge.target_from_source && edge.target_from_source.scale)],
  ];
  try {
    const reg = await apiJson(`/registrations/${encodeURIComponent(edge.registration_id)}`);
    fields.push(["method", `${reg.method} (matcher ${reg.matcher || "none"})`]);
    for (const c of reg.candidates || []) {
      fields.push([`candidate ${c.method}`, `score ${fmt(c.score)}, inliers ${c.inliers}, ` +
        `fitness ${fmt(c.fitness)}${c.kept ? " (kept)" : ""}${c.error ? `, ${c.error}` : ""}`]);
    }
  } catch (e) {
    fields.push(["details", e.message]);
  }
  const dl = $("#inspector-fields");
  dl.replaceChildren();
  for (const [k, v] of fields) dl.append(el("dt", {}, k), el("dd", {}, String(v)));
}

function fmt(x) { return typeof x === "number" ? (Math.abs(x) >= 100 ? x.toFixed(0) : x.toFixed(3)) : "–"; }

async function overlayInspected() {
  const e = state.inspected;
  if (!e) return;
  setView("view3d");
  $("#view3d-info").textContent = "loading both maps…";
  try {
    const [src, tgt] = await Promise.all([
      fetchPly(`/maps/${encodeURIComponent(e.source_map_id)}/points.ply`),
      fetchPly(`/maps/${encodeURIComponent(e.target_map_id)}/points.ply`),
    ]);
    const m = e.target_from_source.matrix;
    const moved = new Float64Array(src.xyz.length);
    for (let i = 0; i < src.count; i++) {
      const x = src.xyz[3 * i], y = src.xyz[3 * i + 1], z = src.xyz[3 * i + 2];
      for (let r = 0; r < 3; r++) moved[3 * i + r] = m[4 * r] * x + m[4 * r + 1] * y + m[4 * r + 2] * z + m[4 * r + 3];
    }
    const xyz = concat(tgt.xyz, moved);
    const colours = new Float32Array(xyz.length);
    for (let i = 0; i < tgt.count + src.count; i++) colours.set(i < tgt.count ? PALETTE[0] : PALETTE[1], 3 * i);
    showScene(xyz, colours, [], `target (blue) ${tgt.count} points, source (orange) ${src.count} ` +
      `points under target_from_source, ${e.status}`);
  } catch (err) {
    $("#view3d-info").textContent = `error: ${err.message}`;
  }
}

function concat(a, b) { const out = new Float64Array(a.length + b.length); out.set(a); out.set(b, a.length); return out; }

// ---------------------------------------------------------------------------------- maps

// A map's device frame in a cell: "up x, y, z" (2 decimals), "metric" when it is; "" for none.
function deviceFrame(f) {
  if (!f || !f.up) return "";
  const up = [f.up.x, f.up.y, f.up.z].map((v) => Number(v || 0).toFixed(2)).join(", ");
  return `up ${up}${f.metric ? " · metric" : ""}`;
}

function renderMaps() {
  const comp = {};
  const edges = {};
  for (const g of state.graphs) {
    for (const n of g.nodes || []) comp[n.map_id] = n.component_id;
    for (const e of g.edges || []) {
      for (const id of [e.source_map_id, e.target_map_id]) edges[id] = (edges[id] || 0) + 1;
    }
  }
  const body = $("#maps-table tbody");
  body.replaceChildren();
  for (const m of state.maps) {
    const tr = el("tr", { "data-map": m.id });
    const labels = Object.entries(m.labels || {}).map(([k, v]) => `${k}=${v}`).join(", ");
    const cells = [m.name, m.id, m.num_points, m.num_viewpoints, m.stored_bytes, labels,
      deviceFrame(m.device_frame), new Date(Number(m.created_at_ms)).toLocaleString(),
      comp[m.id] || "", edges[m.id] || 0];
    cells.forEach((c, i) => {
      const td = el("td");
      if (i === 1 || i === 8) td.append(el("code", {}, String(c))); else td.textContent = String(c);
      if (i === 6) td.className = "device-frame";
      tr.append(td);
    });
    const jobs = el("button", { class: "jobs" }, "Jobs");
    jobs.addEventListener("click", () => { $("#jobs-map").value = m.id; setView("jobs"); });
    const del = el("button", { class: "delete" }, "Delete");
    del.addEventListener("click", () => deleteMap(m));
    const td = el("td");
    td.append(jobs, " ", del);
    tr.append(td);
    body.append(tr);
  }
}

async function deleteMap(m) {
  if (!confirm(`Delete map "${m.name}" (${m.id})? Its registrations go with it; this cannot be undone.`)) return;
  try {
    await api(`/maps/${encodeURIComponent(m.id)}`, { method: "DELETE" });
    setStatus(`deleted ${m.name}`);
    await refresh();
  } catch (e) {
    setStatus(`error: ${e.message}`);
  }
}

// ---------------------------------------------------------------------------------- jobs

const JOBS_PAGE = 50;

/** Reads the job queue under the page's filters, newest first: as many jobs as are shown
 * (at least a page), or with `older` one more page after them; then redraws the table. */
async function refreshJobs(older = false) {
  const filter = new URLSearchParams();
  if ($("#jobs-state").value) filter.set("state", $("#jobs-state").value);
  if ($("#jobs-map").value.trim()) filter.set("map_id", $("#jobs-map").value.trim());
  const key = filter.toString();
  if (key !== state.jobs.filter) state.jobs = { filter: key, rows: [], token: "" };
  const q = new URLSearchParams(filter);
  if (older && state.jobs.token) {
    q.set("page_size", JOBS_PAGE);
    q.set("page_token", state.jobs.token);
  } else {
    q.set("page_size", Math.max(JOBS_PAGE, state.jobs.rows.length));
  }
  try {
    const page = await apiJson(`/jobs?${q}`);
    if (key !== state.jobs.filter) return; // the filters changed meanwhile
    state.jobs.rows = older ? [...state.jobs.rows, ...(page.jobs || [])] : page.jobs || [];
    state.jobs.token = page.next_page_token || "";
    renderJobs();
  } catch (e) {
    $("#jobs-info").textContent = `error: ${e.message}`;
  }
}

function renderJobs() {
  const names = Object.fromEntries(state.maps.map((m) => [m.id, m.name]));
  const edges = {};
  for (const g of state.graphs) {
    const n = Object.fromEntries((g.nodes || []).map((x) => [x.map_id, x.name]));
    for (const e of g.edges || []) edges[e.registration_id] = [e, n];
  }
  const body = $("#jobs-table tbody");
  body.replaceChildren();
  for (const j of state.jobs.rows) {
    const tr = el("tr", { "data-job": j.id, "data-state": j.state });
    const cells = [
      el("code", {}, j.id), j.tenant_id, j.state,
      j.source_map_id ? names[j.source_map_id] || j.source_map_id : "(inline cloud)",
      j.target_map_id ? names[j.target_map_id] || j.target_map_id : "(inline cloud)",
      `${j.attempts} of ${j.max_attempts}`,
      new Date(Number(j.created_at_ms)).toLocaleString(),
      new Date(Number(j.updated_at_ms)).toLocaleTimeString(),
      j.registration_id || "", j.error || "",
    ];
    cells.forEach((c, i) => {
      const td = el("td", i === 2 ? { class: `state-${j.state}` } : {});
      if (i === 8 && c && edges[c]) {
        const b = el("button", { class: "inspect" }, c);
        b.addEventListener("click", () => { setView("graph"); inspect(...edges[c]); });
        td.append(b);
      } else if (c instanceof Node) {
        td.append(c);
      } else {
        td.textContent = String(c);
      }
      tr.append(td);
    });
    body.append(tr);
  }
  $("#jobs-more").hidden = !state.jobs.token;
  const counts = {};
  for (const j of state.jobs.rows) counts[j.state] = (counts[j.state] || 0) + 1;
  const summary = Object.entries(counts).map(([k, v]) => `${v} ${k}`).join(", ");
  $("#jobs-info").textContent = `${state.jobs.rows.length} job(s) shown${summary ? `: ${summary}` : ""}` +
    ` · updated ${new Date().toLocaleTimeString()}`;
}

// ------------------------------------------------------------------------------ 3D view

function renderComponentChoice() {
  const select = $("#component-select");
  const current = select.value;
  select.replaceChildren();
  for (const g of state.graphs) {
    const names = Object.fromEntries((g.nodes || []).map((n) => [n.map_id, n.name]));
    for (const c of g.components || []) {
      const label = `${names[c.anchor_map_id] || c.id}: ${c.map_ids.length} map(s)`;
      select.append(el("option", { value: c.id, "data-tenant": g.tenant_id }, label));
    }
  }
  if ([...select.options].some((o) => o.value === current)) select.value = current;
}

/** A binary little-endian PLY's vertices: xyz (Float64Array), the optional `map_index`
 * (Uint32Array) and viewpoints `vx vy vz` (Float64Array), plus the header comments. */
function parsePly(buffer) {
  const bytes = new Uint8Array(buffer);
  const head = new TextDecoder().decode(bytes.subarray(0, Math.min(bytes.length, 1 << 20)));
  const end = head.indexOf("end_header\n");
  if (!head.startsWith("ply\n") || end < 0) throw new Error("not a PLY file");
  const sizes = { char: 1, uchar: 1, int8: 1, uint8: 1, short: 2, ushort: 2, int16: 2, uint16: 2,
    int: 4, uint: 4, int32: 4, uint32: 4, float: 4, float32: 4, double: 8, float64: 8 };
  let count = 0, inVertex = false, stride = 0;
  const props = {}, comments = [];
  for (const line of head.slice(0, end).split("\n")) {
    const w = line.trim().split(/\s+/);
    if (w[0] === "format" && w[1] !== "binary_little_endian") throw new Error(`PLY format ${w[1]} is not read here`);
    if (w[0] === "comment") comments.push(line.slice(8));
    if (w[0] === "element") { inVertex = w[1] === "vertex"; if (inVertex) count = Number(w[2]); }
    if (w[0] === "property" && inVertex) {
      if (!(w[1] in sizes)) throw new Error(`PLY property type ${w[1]} is not read here`);
      props[w[2]] = { offset: stride, type: w[1] };
      stride += sizes[w[1]];
    }
  }
  const view = new DataView(buffer, end + "end_header\n".length);
  if (view.byteLength < count * stride) throw new Error("PLY data is shorter than its header says");
  const read = (p, base) => {
    const o = base + p.offset;
    switch (p.type) {
      case "double": case "float64": return view.getFloat64(o, true);
      case "float": case "float32": return view.getFloat32(o, true);
      case "uint": case "uint32": return view.getUint32(o, true);
      case "int": case "int32": return view.getInt32(o, true);
      default: return view.getUint8(o);
    }
  };
  const xyz = new Float64Array(3 * count);
  const mapIndex = props.map_index ? new Uint32Array(count) : null;
  const vp = props.vx ? new Float64Array(3 * count) : null;
  for (let i = 0; i < count; i++) {
    const base = i * stride;
    xyz[3 * i] = read(props.x, base); xyz[3 * i + 1] = read(props.y, base); xyz[3 * i + 2] = read(props.z, base);
    if (mapIndex) mapIndex[i] = read(props.map_index, base);
    if (vp) { vp[3 * i] = read(props.vx, base); vp[3 * i + 1] = read(props.vy, base); vp[3 * i + 2] = read(props.vz, base); }
  }
  return { count, xyz, mapIndex, vp, comments };
}

async function fetchPly(path) { return parsePly(await (await api(path)).arrayBuffer()); }

async function showComponent() {
  const select = $("#component-select");
  const id = select.value;
  if (!id) return;
  const tenant = select.selectedOptions[0].dataset.tenant;
  const g = state.graphs.find((x) => x.tenant_id === tenant);
  $("#view3d-info").textContent = "loading…";
  try {
    const ply = await fetchPly(`/graph/components/${encodeURIComponent(id)}/merged.ply`);
    const colours = new Float32Array(3 * ply.count);
    for (let i = 0; i < ply.count; i++) colours.set(PALETTE[(ply.mapIndex ? ply.mapIndex[i] : 0) % PALETTE.length], 3 * i);
    // Camera centres: the distinct viewpoints (at most 20 000).
    const cams = [];
    if (ply.vp) {
      const seen = new Set();
      for (let i = 0; i < ply.count && cams.length < 60000; i++) {
        const k = `${ply.vp[3 * i]},${ply.vp[3 * i + 1]},${ply.vp[3 * i + 2]}`;
        if (seen.has(k)) continue;
        seen.add(k);
        cams.push(ply.vp[3 * i], ply.vp[3 * i + 1], ply.vp[3 * i + 2]);
      }
    }
    const frames = ((g && g.nodes) || []).filter((n) => n.component_id === id).map((n) => n.component_from_map.matrix);
    const xyz = concat(ply.xyz, Float64Array.from(cams));
    const all = new Float32Array(xyz.length);
    all.set(colours);
    all.fill(1, colours.length);
    const maps = ply.mapIndex ? new Set(ply.mapIndex).size : 1;
    showScene(xyz, all, frames, `${ply.count} points of ${maps} map(s), ${cams.length / 3} camera centre(s)`);
  } catch (e) {
    $("#view3d-info").textContent = `error: ${e.message}`;
  }
}

/** Draws points (xyz, colours) centred and scaled to about the unit sphere, with each map frame's
 * axes (row-major 4×4 `component_from_map` matrices). */
function showScene(xyz, colours, frames, info) {
  const n = xyz.length / 3;
  // Robust framing (SfM maps have far outliers): the per-axis median of at most 20 000 sampled
  // points as the centre, the 90th percentile of their distances from it as the unit.
  const step = Math.max(1, Math.floor(n / 20000));
  const sample = [];
  for (let i = 0; i < n; i += step) sample.push(i);
  const median = (v) => { v.sort((a, b) => a - b); return v[Math.floor(v.length / 2)] || 0; };
  const centre = [0, 1, 2].map((k) => median(sample.map((i) => xyz[3 * i + k])));
  const dist = sample.map((i) => Math.hypot(...[0, 1, 2].map((k) => xyz[3 * i + k] - centre[k])));
  dist.sort((a, b) => a - b);
  const radius = Math.max(1e-12, dist[Math.floor(0.9 * (dist.length - 1))] || 0);
  const points = new Float32Array(3 * n);
  for (let i = 0; i < n; i++) for (let k = 0; k < 3; k++) points[3 * i + k] = (xyz[3 * i + k] - centre[k]) / radius;
  const lines = [], lineColours = [];
  for (const m of frames) {
    const o = [m[3], m[7], m[11]].map((v, k) => (v - centre[k]) / radius);
    for (let axis = 0; axis < 3; axis++) {
      const d = [m[axis], m[4 + axis], m[8 + axis]];
      const len = Math.hypot(...d) || 1;
      lines.push(...o, ...o.map((v, k) => v + (0.15 * d[k]) / len));
      const c = [0, 0, 0]; c[axis] = 1;
      lineColours.push(...c, ...c);
    }
  }
  if (!state.viewer) state.viewer = new Viewer($("#canvas"));
  state.viewer.set(points, colours, Float32Array.from(lines), Float32Array.from(lineColours));
  $("#view3d-info").textContent = info;
  $("#canvas").dataset.points = n;
}

class Viewer {
  constructor(canvas) {
    this.canvas = canvas;
    const gl = canvas.getContext("webgl", { preserveDrawingBuffer: true, antialias: false });
    if (!gl) throw new Error("this browser has no WebGL");
    this.gl = gl;
    const shader = (type, src) => {
      const s = gl.createShader(type);
      gl.shaderSource(s, src);
      gl.compileShader(s);
      if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
      return s;
    };
    const prog = gl.createProgram();
    gl.attachShader(prog, shader(gl.VERTEX_SHADER,
      "attribute vec3 p; attribute vec3 c; uniform mat4 m; uniform float s; varying vec3 v;" +
      "void main() { gl_Position = m * vec4(p, 1.0); gl_PointSize = s; v = c; }"));
    gl.attachShader(prog, shader(gl.FRAGMENT_SHADER,
      "precision mediump float; varying vec3 v; void main() { gl_FragColor = vec4(v, 1.0); }"));
    gl.linkProgram(prog);
    if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(prog));
    this.prog = prog;
    this.loc = { p: gl.getAttribLocation(prog, "p"), c: gl.getAttribLocation(prog, "c"),
      m: gl.getUniformLocation(prog, "m"), s: gl.getUniformLocation(prog, "s") };
    this.buffers = { p: gl.createBuffer(), c: gl.createBuffer(), lp: gl.createBuffer(), lc: gl.createBuffer(),
      sp: gl.createBuffer(), sc: gl.createBuffer() };
    this.yaw = 0.7; this.pitch = 0.5; this.distance = 3;
    let drag = null;
    canvas.addEventListener("mousedown", (e) => { drag = [e.clientX, e.clientY]; });
    window.addEventListener("mouseup", () => { if (drag) { drag = null; this.draw(); } });
    window.addEventListener("mousemove", (e) => {
      if (!drag) return;
      this.yaw += (e.clientX - drag[0]) * 0.01;
      this.pitch = Math.max(-1.5, Math.min(1.5, this.pitch + (e.clientY - drag[1]) * 0.01));
      drag = [e.clientX, e.clientY];
      this.draw(true);
    });
    canvas.addEventListener("wheel", (e) => {
      e.preventDefault();
      this.distance = Math.max(0.2, Math.min(50, this.distance * Math.exp(e.deltaY * 0.001)));
      this.draw();
    }, { passive: false });
  }

  set(points, colours, lines, lineColours) {
    const gl = this.gl;
    const upload = (buffer, data) => { gl.bindBuffer(gl.ARRAY_BUFFER, buffer); gl.bufferData(gl.ARRAY_BUFFER, data, gl.STATIC_DRAW); };
    upload(this.buffers.p, points); upload(this.buffers.c, colours);
    upload(this.buffers.lp, lines); upload(this.buffers.lc, lineColours);
    this.count = points.length / 3; this.lineCount = lines.length / 3;
    // While dragging, every k-th point only (at most DRAG_POINTS), the whole cloud again on release.
    const k = Math.max(1, Math.ceil(this.count / DRAG_POINTS));
    const m = Math.ceil(this.count / k);
    const sp = new Float32Array(3 * m), sc = new Float32Array(3 * m);
    for (let i = 0, j = 0; i < this.count; i += k, j++) {
      sp.set(points.subarray(3 * i, 3 * i + 3), 3 * j);
      sc.set(colours.subarray(3 * i, 3 * i + 3), 3 * j);
    }
    upload(this.buffers.sp, sp); upload(this.buffers.sc, sc);
    this.dragCount = m;
    this.draw();
  }

  /** The column-major projection · view matrix of the orbit camera. */
  matrix() {
    const aspect = this.canvas.width / this.canvas.height, f = 1 / Math.tan(0.5 * 0.8);
    const near = 0.01, far = 100;
    const P = [f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) / (near - far), -1, 0, 0, (2 * far * near) / (near - far), 0];
    const cy = Math.cos(this.yaw), sy = Math.sin(this.yaw), cp = Math.cos(this.pitch), sp = Math.sin(this.pitch);
    // View = translate(0, 0, -distance) · rotX(pitch) · rotY(yaw), column-major.
    const V = [cy, sp * sy, -cp * sy, 0, 0, cp, sp, 0, sy, -sp * cy, cp * cy, 0, 0, 0, -this.distance, 1];
    const out = new Array(16).fill(0);
    for (let c = 0; c < 4; c++) for (let r = 0; r < 4; r++) for (let k = 0; k < 4; k++) out[4 * c + r] += P[4 * k + r] * V[4 * c + k];
    return new Float32Array(out);
  }

  /** Draws the scene; `moving`: the decimated cloud (orbiting). */
  draw(moving = false) {
    const gl = this.gl;
    gl.viewport(0, 0, this.canvas.width, this.canvas.height);
    gl.clearColor(0, 0, 0, 1);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    gl.enable(gl.DEPTH_TEST);
    gl.useProgram(this.prog);
    gl.uniformMatrix4fv(this.loc.m, false, this.matrix());
    const bind = (p, c) => {
      gl.bindBuffer(gl.ARRAY_BUFFER, p); gl.enableVertexAttribArray(this.loc.p);
      gl.vertexAttribPointer(this.loc.p, 3, gl.FLOAT, false, 0, 0);
      gl.bindBuffer(gl.ARRAY_BUFFER, c); gl.enableVertexAttribArray(this.loc.c);
      gl.vertexAttribPointer(this.loc.c, 3, gl.FLOAT, false, 0, 0);
    };
    if (moving) bind(this.buffers.sp, this.buffers.sc); else bind(this.buffers.p, this.buffers.c);
    gl.uniform1f(this.loc.s, 2.5);
    gl.drawArrays(gl.POINTS, 0, (moving ? this.dragCount : this.count) || 0);
    if (this.lineCount) {
      bind(this.buffers.lp, this.buffers.lc);
      gl.drawArrays(gl.LINES, 0, this.lineCount);
    }
    this.canvas.dataset.rendered = String((Number(this.canvas.dataset.rendered) || 0) + 1);
  }
}

// --------------------------------------------------------------------------------- views

function setView(name) {
  for (const b of document.querySelectorAll("nav button")) b.classList.toggle("active", b.dataset.view === name);
  for (const v of document.querySelectorAll(".view")) v.hidden = v.id !== `view-${name}`;
  clearInterval(state.jobsTimer);
  if (name === "jobs") {
    refreshJobs();
    state.jobsTimer = setInterval(() => refreshJobs(), 2000);
  }
}

window.addEventListener("DOMContentLoaded", () => {
  $("#sign-in-form").addEventListener("submit", async (e) => {
    e.preventDefault();
    $("#sign-in-error").textContent = "";
    try {
      await signIn($("#key").value.trim());
      $("#key").value = "";
    } catch (err) {
      $("#sign-in-error").textContent = err.status === 401 ? "That key is unknown, revoked or expired." : err.message;
    }
  });
  $("#sign-out").addEventListener("click", signOut);
  for (const b of document.querySelectorAll("nav button")) b.addEventListener("click", () => setView(b.dataset.view));
  $("#component-show").addEventListener("click", showComponent);
  $("#jobs-state").addEventListener("change", () => refreshJobs());
  $("#jobs-map").addEventListener("change", () => refreshJobs());
  $("#jobs-more").addEventListener("click", () => refreshJobs(true));
  $("#inspector-close").addEventListener("click", () => { $("#inspector").hidden = true; });
  $("#inspector-overlay").addEventListener("click", overlayInspected);
  const saved = sessionStorage.getItem(KEY_SLOT);
  if (saved) signIn(saved).catch(() => sessionStorage.removeItem(KEY_SLOT));
});
