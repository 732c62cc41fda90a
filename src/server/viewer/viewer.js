// The PhaseShift viewer: a client of the public /v1 API, nothing else. It lists the sites, draws
// a site's geometry in site metres (y up), shows its routing evidence, replays its recording in
// windows of GET /v1/sites/{id}/recording with the signal states as a timeline, asks
// POST /v1/predict for a chosen agent at the replay's moment and draws the fan (coloured by each
// sample's log-likelihood) beside the recorded truth, and lists jobs with their progress.
"use strict";

const SVG = "http://www.w3.org/2000/svg";
const DT = 0.1; // the recordings' and the model's step, seconds
const HISTORY = 30; // history samples sent with a prediction (the API needs at least 21)
const WINDOW_S = 60; // the recording window asked for: the server's maximum
const JOBS_EVERY_MS = 2000;

const $ = (id) => document.getElementById(id);
const query = new URLSearchParams(location.search);
const view = {
  site: null, // the chosen SiteRecord
  window: null, // the loaded RecordingWindow
  t: 0, // the replay's moment, seconds on the recording's clock
  playing: false,
  lastFrame: 0,
  loading: null, // the window request in flight
};

// ------------------------------------------------------------------ the API

/** Calls the API; resolves to the parsed JSON, rejects with the answer's error message. */
async function api(path, options = {}) {
  const headers = { ...(options.headers || {}) };
  const key = $("key").value.trim();
  if (key) headers["X-API-Key"] = key;
  if (options.body) headers["content-type"] = "application/json";
  const response = await fetch(path, { ...options, headers });
  const text = await response.text();
  let body = null;
  try {
    body = text ? JSON.parse(text) : null;
  } catch (_) {
    body = null;
  }
  if (!response.ok) {
    const e = body && body.error;
    const detail = e ? `${e.code}${e.field ? ` (${e.field})` : ""}: ${e.message}` : text;
    throw new Error(`${response.status} ${detail}`);
  }
  return body;
}

function status(text, isError = false) {
  const s = $("status");
  s.textContent = text;
  s.className = isError ? "error" : "";
}

// ------------------------------------------------------------------ SVG helpers

function el(tag, attrs = {}, parent = null) {
  const e = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (parent) parent.appendChild(e);
  return e;
}

function clear(node) {
  while (node.firstChild) node.removeChild(node.firstChild);
}

/** A site-frame point (metres, y north) in SVG user units (y down). */
const pt = (x, y) => `${x.toFixed(2)},${(-y).toFixed(2)}`;
const pathOf = (points) => points.map((p, i) => `${i ? "L" : "M"}${pt(p[0], p[1])}`).join(" ");

// ------------------------------------------------------------------ sites

async function loadSites() {
  const sites = await api("/v1/sites");
  const list = $("sites");
  clear(list);
  for (const site of sites) {
    const li = document.createElement("li");
    const b = document.createElement("button");
    b.type = "button";
    b.dataset.site = site.id;
    b.textContent = `${site.id} · ${site.status}${site.has_recording ? " · tracks" : ""}`;
    b.addEventListener("click", () => chooseSite(site.id).catch((e) => status(e.message, true)));
    li.appendChild(b);
    list.appendChild(li);
  }
  status(`${sites.length} site(s)`);
  const wanted = query.get("site") || (sites[0] && sites[0].id);
  if (wanted) await chooseSite(wanted);
}

async function chooseSite(id) {
  const site = await api(`/v1/sites/${encodeURIComponent(id)}`);
  view.site = site;
  view.window = null;
  view.playing = false;
  $("play").textContent = "play";
  for (const b of document.querySelectorAll("#sites button")) b.classList.toggle("chosen", b.dataset.site === id);
  $("site-title").textContent = `${site.id} (${site.source}, ${site.status})`;
  clear($("fan"));
  clear($("truth"));
  drawGeometry(site.geometry);
  await Promise.all([loadRouting(id), loadJobs(), startReplay(site)]);
}

// ------------------------------------------------------------------ geometry

function bounds(geometry) {
  const xs = [];
  const ys = [];
  const add = (p) => {
    xs.push(p[0]);
    ys.push(p[1]);
  };
  for (const m of geometry.movements) m.polyline.forEach(add);
  for (const z of geometry.zones || []) z.polygon.forEach(add);
  for (const s of geometry.stop_lines || []) s.segment.forEach(add);
  if (!xs.length) return { x0: -50, y0: -50, x1: 50, y1: 50 };
  return { x0: Math.min(...xs), y0: Math.min(...ys), x1: Math.max(...xs), y1: Math.max(...ys) };
}

/** Draws zones, movement paths, stop lines (coloured by their signal group's state during
 * replay), zone and signal-group labels, and a scale bar, one SVG unit per metre. */
function drawGeometry(geometry) {
  for (const g of ["zones", "movements", "stop-lines", "labels", "agents", "scale"]) clear($(g));
  const svg = $("map");
  if (!geometry) {
    svg.setAttribute("viewBox", "-50 -50 100 100");
    $("legend").textContent = "no geometry yet";
    return;
  }
  const b = bounds(geometry);
  const pad = 0.06 * Math.max(b.x1 - b.x0, b.y1 - b.y0, 20);
  svg.setAttribute("viewBox", `${b.x0 - pad} ${-b.y1 - pad} ${b.x1 - b.x0 + 2 * pad} ${b.y1 - b.y0 + 2 * pad}`);
  const unit = (b.x1 - b.x0 + 2 * pad) / 900; // about one screen pixel, for labels and markers
  view.unit = unit;
  for (const z of geometry.zones || []) {
    el("polygon", { class: "zone", points: z.polygon.map((p) => pt(p[0], p[1])).join(" "), "vector-effect": "non-scaling-stroke" }, $("zones"));
    const c = z.polygon.reduce((a, p) => [a[0] + p[0] / z.polygon.length, a[1] + p[1] / z.polygon.length], [0, 0]);
    label(c, z.id, unit);
  }
  for (const m of geometry.movements) {
    const p = el("path", { class: "movement", d: pathOf(m.polyline), "vector-effect": "non-scaling-stroke", "data-id": m.id }, $("movements"));
    el("title", {}, p).textContent = `${m.id}: ${m.entry_zone} → ${m.exit_zone}, ${m.turn}, support ${m.support}`;
  }
  (geometry.stop_lines || []).forEach((s, i) => {
    const [a, c] = s.segment;
    const line = el("line", { class: "stop-line sig-unknown", x1: a[0], y1: -a[1], x2: c[0], y2: -c[1], "vector-effect": "non-scaling-stroke", "data-group": s.signal_group || "", "data-index": i }, $("stop-lines"));
    el("title", {}, line).textContent = `stop line of ${s.movement_ids.join(", ")}; signal group ${s.signal_group || "unknown"}`;
    if (s.signal_group) label([(a[0] + c[0]) / 2, (a[1] + c[1]) / 2], `SG ${s.signal_group}`, unit);
  });
  drawScale(b, pad, unit);
  const groups = new Set((geometry.stop_lines || []).map((s) => s.signal_group).filter(Boolean));
  $("legend").textContent = `${geometry.movements.length} movement(s), ${(geometry.stop_lines || []).length} stop line(s), ` +
    `${(geometry.zones || []).length} zone(s), ${groups.size} signal group(s); grid: site metres, north up`;
}

function label(p, text, unit) {
  const t = el("text", { class: "label", x: p[0], y: -p[1], "font-size": 11 * unit, "stroke-width": 3 * unit, "text-anchor": "middle" }, $("labels"));
  t.textContent = text;
}

function drawScale(b, pad, unit) {
  const span = b.x1 - b.x0;
  const metres = [5, 10, 20, 50, 100, 200, 500].find((m) => m > span / 8) || 1000;
  const x = b.x0 - pad / 2;
  const y = -(b.y0 - pad / 2);
  el("line", { class: "scale-bar", x1: x, y1: y, x2: x + metres, y2: y, "vector-effect": "non-scaling-stroke" }, $("scale"));
  const t = el("text", { class: "label", x: x + metres / 2, y: y - 4 * unit, "font-size": 11 * unit, "stroke-width": 3 * unit, "text-anchor": "middle" }, $("scale"));
  t.textContent = `${metres} m`;
}

// ------------------------------------------------------------------ routing

async function loadRouting(id) {
  const box = $("routing");
  clear(box);
  let routing;
  try {
    routing = await api(`/v1/sites/${encodeURIComponent(id)}/routing`);
  } catch (e) {
    box.textContent = e.message;
    return;
  }
  const head = document.createElement("p");
  head.className = "small";
  head.textContent = `objective ${routing.objective}, domain threshold ${routing.domain_threshold}` + (routing.domain_flag ? " · flagged for inspection" : "");
  box.appendChild(head);
  for (const d of routing.decisions) {
    const div = document.createElement("div");
    div.className = "decision";
    const h = document.createElement("h3");
    h.textContent = `${d.horizon_steps} steps (${(d.horizon_steps * DT).toFixed(1)} s): ${d.checkpoint_id}`;
    if (d.domain_flag) {
      const f = document.createElement("span");
      f.className = "flag";
      f.textContent = " domain flag";
      h.appendChild(f);
    }
    div.appendChild(h);
    const why = document.createElement("p");
    why.className = "small";
    why.textContent = d.reason + (d.residual == null ? "" : ` (pooled − chosen ${d.residual.toFixed(3)})`);
    div.appendChild(why);
    const table = document.createElement("table");
    table.className = "candidates";
    table.innerHTML = "<thead><tr><th>candidate</th><th>regime</th><th>objective</th><th>windows</th><th>evidence</th></tr></thead>";
    const body = document.createElement("tbody");
    for (const c of d.candidates) {
      const tr = document.createElement("tr");
      if (c.checkpoint_id === d.checkpoint_id) tr.className = "chosen";
      const metrics = Object.entries(c.metrics || {}).map(([k, v]) => `${k} ${Number(v).toFixed(3)}`).join(", ");
      const cells = [c.checkpoint_id, c.regime, c.objective_value == null ? "–" : c.objective_value.toFixed(3), String(c.windows),
        (c.evidence_source || "none") + (metrics ? `: ${metrics}` : "")];
      for (const text of cells) {
        const td = document.createElement("td");
        td.textContent = text;
        tr.appendChild(td);
      }
      body.appendChild(tr);
    }
    table.appendChild(body);
    div.appendChild(table);
    box.appendChild(div);
  }
}

// ------------------------------------------------------------------ jobs

async function loadJobs() {
  const only = $("jobs-site-only").checked && view.site;
  const path = only ? `/v1/jobs?limit=20&site=${encodeURIComponent(view.site.id)}` : "/v1/jobs?limit=20";
  const jobs = await api(path);
  const body = $("jobs").querySelector("tbody");
  clear(body);
  for (const j of jobs) {
    const tr = document.createElement("tr");
    tr.className = `job job-${j.state}`;
    tr.title = `${j.id}${j.error ? `: ${j.error}` : ""}`;
    for (const text of [j.kind, (j.params && j.params.site_id) || "", j.state]) {
      const td = document.createElement("td");
      td.textContent = text;
      tr.appendChild(td);
    }
    const td = document.createElement("td");
    const bar = document.createElement("progress");
    bar.max = 1;
    bar.value = j.progress;
    td.appendChild(bar);
    td.appendChild(document.createTextNode(` ${Math.round(j.progress * 100)} %`));
    tr.appendChild(td);
    body.appendChild(tr);
  }
}

// ------------------------------------------------------------------ replay

async function startReplay(site) {
  $("replay").hidden = !site.has_recording;
  $("no-replay").hidden = site.has_recording;
  if (!site.has_recording) return;
  const first = await fetchWindow(null);
  const slider = $("time");
  slider.min = first.start_s;
  slider.max = first.end_s;
  const t = Number(query.get("t"));
  await seek(query.has("t") && Number.isFinite(t) ? t : first.start_s);
}

/** Loads the window that starts at `from` (the recording's start when null). */
async function fetchWindow(from) {
  const id = encodeURIComponent(view.site.id);
  const path = from == null ? `/v1/sites/${id}/recording` : `/v1/sites/${id}/recording?from_s=${from.toFixed(2)}&to_s=${(from + WINDOW_S).toFixed(2)}`;
  view.window = await api(path);
  return view.window;
}

/** Makes sure the loaded window covers [a, b] (b − a well under the window). */
async function cover(a, b) {
  const w = view.window;
  if (w && a >= w.from_s && b <= w.to_s) return;
  if (!view.loading) view.loading = fetchWindow(Math.max(a, w ? w.start_s : a)).finally(() => (view.loading = null));
  await view.loading;
}

async function seek(t) {
  const w = view.window;
  t = Math.min(Math.max(t, w.start_s), w.end_s);
  await cover(t - HISTORY * DT - 0.5, Math.min(t + 12, w.end_s));
  view.t = t;
  $("time").value = t;
  $("t-input").value = t.toFixed(1);
  drawFrame();
}

/** The sample of `track` at `t` (within half a step), or null. */
function sampleAt(track, t) {
  const s = track.samples;
  let lo = 0;
  let hi = s.length - 1;
  while (lo < hi) {
    const mid = (lo + hi) >> 1;
    if (s[mid].t_s < t - DT / 2) lo = mid + 1;
    else hi = mid;
  }
  return s[lo] && Math.abs(s[lo].t_s - t) <= DT / 2 + 1e-6 ? s[lo] : null;
}

function signalAt(group, t) {
  let state = "unknown";
  for (const c of group.changes) {
    if (c.t_s <= t) state = c.state;
    else break;
  }
  return state;
}

function drawFrame() {
  const w = view.window;
  const t = view.t;
  const layer = $("agents");
  clear(layer);
  const unit = view.unit || 0.1;
  const select = $("agent");
  const keep = select.value;
  const visible = [];
  for (const track of w.tracks) {
    const s = sampleAt(track, t);
    if (!s) continue;
    const vehicle = track.class !== "pedestrian";
    const c = el("circle", { class: `agent ${vehicle ? "vehicle" : "pedestrian"}${track.id === keep ? " selected" : ""}`, cx: s.x_m, cy: -s.y_m, r: (vehicle ? 4.5 : 3) * unit, "data-id": track.id }, layer);
    el("title", {}, c).textContent = `${track.class} ${track.id}`;
    if (vehicle) {
      visible.push(track.id);
      c.addEventListener("click", () => {
        select.value = track.id;
        drawFrame();
      });
    }
  }
  // The agent list: the vehicles on the map now, the chosen one kept while it is.
  const ids = Array.from(select.options).map((o) => o.value);
  if (ids.join("\n") !== visible.join("\n")) {
    clear(select);
    for (const id of visible) {
      const o = document.createElement("option");
      o.value = id;
      o.textContent = id;
      select.appendChild(o);
    }
    if (visible.includes(keep)) select.value = keep;
  }
  const groups = new Map(w.signals.map((g) => [g.group_id, signalAt(g, t)]));
  for (const line of document.querySelectorAll("#stop-lines line")) {
    line.setAttribute("class", `stop-line sig-${groups.get(line.dataset.group) || "unknown"}`);
  }
  $("t-label").textContent = `t = ${t.toFixed(1)} s of ${w.start_s.toFixed(1)}–${w.end_s.toFixed(1)} s · ${layer.childNodes.length} agent(s)`;
  drawTimeline();
}

/** One row per signal group over the loaded window, coloured by canonical state, with the
 * replay's moment as a cursor. */
function drawTimeline() {
  const w = view.window;
  const svg = $("timeline");
  clear(svg);
  const rowH = 14;
  const left = 60;
  const width = 1000;
  svg.setAttribute("viewBox", `0 0 ${width} ${Math.max(1, w.signals.length) * rowH + 4}`);
  svg.setAttribute("height", Math.max(1, w.signals.length) * rowH + 4);
  const x = (t) => left + ((t - w.from_s) / (w.to_s - w.from_s || 1)) * (width - left);
  w.signals.forEach((g, row) => {
    const y = row * rowH + 2;
    el("text", { x: 2, y: y + rowH - 3, "font-size": 11 }, svg).textContent = `SG ${g.group_id}`;
    g.changes.forEach((c, i) => {
      const a = Math.max(c.t_s, w.from_s);
      const b = i + 1 < g.changes.length ? g.changes[i + 1].t_s : w.to_s;
      if (b <= a) return;
      const r = el("rect", { class: `sig-${c.state}`, x: x(a), y, width: Math.max(0.5, x(b) - x(a)), height: rowH - 3 }, svg);
      el("title", {}, r).textContent = `${c.raw_state} (${c.state}) from ${c.t_s.toFixed(1)} s`;
    });
  });
  el("line", { class: "cursor", x1: x(view.t), x2: x(view.t), y1: 0, y2: w.signals.length * rowH + 4 }, svg);
}

function frame(now) {
  if (!view.playing) return;
  const dt = view.lastFrame ? Math.min(0.25, (now - view.lastFrame) / 1000) : 0;
  view.lastFrame = now;
  const next = view.t + dt;
  if (next >= view.window.end_s) {
    togglePlay();
    return;
  }
  const w = view.window;
  if (next + 2 > w.to_s && w.to_s < w.end_s) {
    cover(next - HISTORY * DT - 0.5, Math.min(next + 12, w.end_s)).catch((e) => status(e.message, true));
  }
  view.t = next;
  $("time").value = next;
  $("t-input").value = next.toFixed(1);
  drawFrame();
  requestAnimationFrame(frame);
}

function togglePlay() {
  view.playing = !view.playing;
  view.lastFrame = 0;
  $("play").textContent = view.playing ? "pause" : "play";
  if (view.playing) requestAnimationFrame(frame);
}

// ------------------------------------------------------------------ prediction

/** The last consecutive 10-Hz samples of `track` up to `t`, at most HISTORY. */
function historyOf(track, t) {
  const upto = track.samples.filter((s) => s.t_s <= t + 1e-6);
  let first = upto.length - 1;
  while (first > 0 && upto.length - first < HISTORY && Math.abs(upto[first].t_s - upto[first - 1].t_s - DT) < 0.01 * DT) first -= 1;
  return upto.slice(first);
}

/** A hue from blue (least likely sample) to red (most likely). */
function likelihoodColour(ll, lo, hi) {
  const f = hi > lo ? (ll - lo) / (hi - lo) : 1;
  return `hsl(${Math.round(220 - 220 * f)}, 80%, 45%)`;
}

async function predict() {
  const note = $("predict-status");
  const id = $("agent").value;
  const track = view.window.tracks.find((tr) => tr.id === id);
  if (!track) {
    note.textContent = "choose a vehicle on the map first";
    return;
  }
  const samples = Number($("samples").value);
  const horizon = Number($("horizon").value);
  await cover(view.t - HISTORY * DT - 0.5, Math.min(view.t + horizon * DT + 0.5, view.window.end_s));
  const fresh = view.window.tracks.find((tr) => tr.id === id) || track;
  const history = historyOf(fresh, view.t);
  if (history.length < 21) {
    note.textContent = `${id} has only ${history.length} consecutive samples before t; the API needs 21`;
    return;
  }
  const t0 = history[0].t_s - 1e-6;
  const now = history[history.length - 1].t_s;
  const t1 = now + horizon * DT + 1e-6;
  const context = view.window.tracks
    .filter((tr) => tr.id !== id)
    .map((tr) => ({ id: tr.id, class: tr.class, samples: tr.samples.filter((s) => s.t_s >= t0 && s.t_s <= t1) }))
    .filter((tr) => tr.samples.length)
    .slice(0, 256);
  const signals = view.window.signals.map((g) => ({ group_id: g.group_id, changes: g.changes.map((c) => ({ t_s: c.t_s, raw_state: c.raw_state })) }));
  const request = {
    site_id: view.site.id, horizon_steps: horizon, samples, seed: 1,
    targets: [{ id, class: fresh.class, history }], context: { tracks: context, signals },
  };
  note.textContent = "predicting…";
  const answer = await api("/v1/predict", { method: "POST", body: JSON.stringify(request) });
  const target = answer.targets[0];
  const fan = $("fan");
  clear(fan);
  clear($("truth"));
  const lls = target.samples.map((s) => s.log_likelihood);
  const lo = Math.min(...lls);
  const hi = Math.max(...lls);
  const start = [history[history.length - 1].x_m, history[history.length - 1].y_m];
  target.samples.forEach((s, k) => {
    const points = [start, ...s.trajectory.map((p) => [p.x_m, p.y_m])];
    const line = el("polyline", { class: "fan-sample", points: points.map((p) => pt(p[0], p[1])).join(" "), stroke: likelihoodColour(s.log_likelihood, lo, hi), "vector-effect": "non-scaling-stroke", "data-sample": k }, fan);
    el("title", {}, line).textContent = `sample ${k}: log-likelihood ${s.log_likelihood.toFixed(2)}`;
  });
  const future = fresh.samples.filter((s) => s.t_s > now + 1e-6 && s.t_s <= t1);
  if (future.length) {
    el("polyline", { class: "truth", points: [start, ...future.map((s) => [s.x_m, s.y_m])].map((p) => pt(p[0], p[1])).join(" "), "vector-effect": "non-scaling-stroke" }, $("truth"));
  }
  note.textContent = `${target.samples.length} sample(s) of ${id} at t = ${now.toFixed(1)} s by ${answer.served_by.checkpoint_id} ` +
    `(${answer.served_by.regime}); colour: log-likelihood ${lo.toFixed(1)} (blue) to ${hi.toFixed(1)} (red); dashed: recorded truth (${future.length} steps)`;
}

// ------------------------------------------------------------------ wiring

function wire() {
  if (query.has("key")) $("key").value = query.get("key");
  $("play").addEventListener("click", togglePlay);
  $("time").addEventListener("input", (e) => seek(Number(e.target.value)).catch((err) => status(err.message, true)));
  $("t-input").addEventListener("change", (e) => seek(Number(e.target.value)).catch((err) => status(err.message, true)));
  $("agent").addEventListener("change", drawFrame);
  $("predict").addEventListener("click", () => predict().catch((e) => ($("predict-status").textContent = e.message)));
  $("jobs-site-only").addEventListener("change", () => loadJobs().catch((e) => status(e.message, true)));
  setInterval(() => {
    if (!document.hidden) loadJobs().catch((e) => status(e.message, true));
  }, JOBS_EVERY_MS);
  loadSites().catch((e) => status(e.message, true));
}

wire();
