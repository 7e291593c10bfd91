// GE-Act console: one EventSource on /console/events; each `state` event is the whole picture
// (robots, their latest request, timings, workers). Images are fetched by URL only when a robot's
// request number changes, so an idle page costs one small event every two seconds.

const SVG = "http://www.w3.org/2000/svg";
const STAGE_LABELS = {
  parse: "parse (gateway)", grounding: "grounding (VLM)", encode: "encode (CoAE)", plan: "plan (SVP)",
  idm: "idm (actions)", decode: "decode (futures)", total: "total",
};
const TIMING_ORDER = ["parse", "grounding", "encode", "plan", "idm", "decode"];
const WORKER_ORDER = ["grounding", "encode", "plan", "idm", "decode"];

const body = document.body;
const statusEl = document.getElementById("status");
const updatedEl = document.getElementById("updated");
const listEl = document.getElementById("robot-list");
const emptyEl = document.getElementById("empty");
const workersBody = document.getElementById("workers-body");
const template = document.getElementById("robot-template");
const robots = new Map(); // robot_id -> {el, seq, views}

const fmt = (ms) => (ms == null ? "–" : ms >= 100 ? ms.toFixed(0) : ms.toFixed(1));
const el = (tag, attrs = {}, text) => {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (text != null) e.textContent = text;
  return e;
};
const svg = (tag, attrs = {}) => {
  const e = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  return e;
};
// Imagined frames can change under one seq (they follow their chunk): their URL names the chunk too.
const frameUrl = (r, kind, view, i) =>
  `/console/frames/${encodeURIComponent(r.robot_id)}/${r.seq}/${kind}/${encodeURIComponent(view)}/${i}.jpg` +
  (kind === "future" && r.future_chunk ? `?chunk=${encodeURIComponent(r.future_chunk)}` : "");

function setStatus(state, text) {
  body.dataset.state = state;
  if (statusEl.textContent !== text) statusEl.textContent = text; // role=status: announce changes only
}

// ------------------------------------------------------------------------------ workers
function renderWorkers(workers) {
  const rows = [];
  for (const stage of WORKER_ORDER) {
    const reps = workers[stage] || [];
    const tr = el("tr");
    tr.append(el("th", { scope: "row" }, stage), el("td", { class: "num" }, String(reps.length)));
    const td = el("td");
    if (!reps.length) td.append(el("span", { class: "none" }, "none live"));
    for (const w of reps) {
      td.append(el("span", { class: "worker" }, `${w.id} (${w.inflight})${w.suspect ? " – failed recently" : ""}`));
    }
    tr.append(td);
    rows.push(tr);
  }
  workersBody.replaceChildren(...rows);
}

// ------------------------------------------------------------------------------ robots
function createRobot(r) {
  const node = template.content.firstElementChild.cloneNode(true);
  const id = `robot-${r.robot_id}`;
  node.id = id;
  node.dataset.robot = r.robot_id;
  const title = node.querySelector(".robot-title");
  title.id = `${id}-title`;
  node.setAttribute("aria-labelledby", title.id);
  node.querySelector(".rid").textContent = r.robot_id;
  const entry = { el: node, seq: null, key: null, views: "" };
  robots.set(r.robot_id, entry);
  // Keep robots in a stable order (by id) so panels do not jump as they update.
  const after = [...robots.keys()].sort().find((k) => k > r.robot_id && robots.get(k).el.isConnected);
  listEl.insertBefore(node, after ? robots.get(after).el : null);
  return entry;
}

function buildViews(entry, r) {
  const box = entry.el.querySelector(".views");
  const figs = r.views.map((view) => {
    const fig = el("figure", { class: "view", "data-view": view });
    const img = el("img", { class: "current", width: "384", height: "256", alt: "", decoding: "async" });
    fig.append(el("figcaption", {}, `${view} camera`), img);
    fig.append(el("div", { class: "future-slot" }));
    return fig;
  });
  box.replaceChildren(...figs);
  entry.views = r.views.join(",");
}

function renderFutures(fig, r, view) {
  const slot = fig.querySelector(".future-slot");
  const n = r.future ? r.future[view] || 0 : 0;
  if (!n) {
    slot.replaceChildren(el("p", { class: "no-future" },
      "No imagined frames: this request did not ask for them (return_future, simulate --future)."));
    return;
  }
  const grid = el("div", { class: "future", role: "group", "aria-label": `${view}: imagined future frames` });
  for (let i = 0; i < n; i++) {
    const label = r.future_labels[i] || `#${i + 1}`;
    const f = el("figure");
    const img = el("img", {
      src: frameUrl(r, "future", view, i), width: "192", height: "128", decoding: "async",
      alt: `${view}, imagined frame ${label}${label.startsWith("+") ? " steps" : ""} ahead, request ${r.seq}`,
    });
    f.append(img, el("figcaption", {}, label));
    grid.append(f);
  }
  const title = r.future_is_own ? "Imagined future (SVP, decoded by the CoAE)"
    : "Imagined future of the previous request (this one's are still being decoded)";
  slot.replaceChildren(el("p", { class: "future-title" }, title), grid);
}

function renderPlot(entry, r) {
  const steps = r.actions.length;
  const dof = steps ? r.actions[0].length : 0;
  const n = Math.min(r.execute_n, steps);
  entry.el.querySelector(".plot-caption").textContent =
    `Action chunk: ${dof} joints over ${steps} steps (${(steps * r.dt).toFixed(2)} s); ` +
    `the first ${n} are executed, then the robot asks again`;
  const W = 160, H = 76, top = 14, bottom = 10, left = 4, right = 4;
  const x = (i) => left + (i / Math.max(1, steps - 1)) * (W - left - right);
  const panels = [];
  for (let j = 0; j < dof; j++) {
    const col = r.actions.map((row) => row[j]);
    let lo = Math.min(...col), hi = Math.max(...col);
    if (hi - lo < 1e-6) { lo -= 0.05; hi += 0.05; }
    const y = (v) => top + (1 - (v - lo) / (hi - lo)) * (H - top - bottom);
    const name = r.joint_names[j] || `j${j}`;
    const s = svg("svg", {
      class: "joint", viewBox: `0 0 ${W} ${H}`, role: "img", "data-joint": name,
      "aria-label": `${name}: from ${col[0].toFixed(3)} to ${col[steps - 1].toFixed(3)} ` +
        `(range ${lo.toFixed(3)} to ${hi.toFixed(3)}); steps 1 to ${n} executed`,
    });
    s.append(svg("rect", { class: "exec-bg", x: x(0), y: top, width: x(n - 1) - x(0), height: H - top - bottom }));
    const pts = (a, b) => col.slice(a, b).map((v, k) => `${x(a + k).toFixed(1)},${y(v).toFixed(1)}`).join(" ");
    s.append(svg("polyline", { class: "plan", points: pts(Math.max(0, n - 1), steps) }));
    s.append(svg("polyline", { class: "exec", points: pts(0, n) }));
    s.append(svg("line", { class: "split", x1: x(n - 1), x2: x(n - 1), y1: top - 2, y2: H - bottom + 2 }));
    const label = svg("text", { x: left, y: 10 });
    label.textContent = name;
    const range = svg("text", { class: "range", x: W - right, y: H - 1, "text-anchor": "end" });
    range.textContent = `${lo.toFixed(2)} … ${hi.toFixed(2)}`;
    s.append(label, range);
    panels.push(s);
  }
  const joints = entry.el.querySelector(".joints");
  joints.style.setProperty("--per-arm", String(Math.max(1, Math.ceil(dof / 2))));
  joints.replaceChildren(...panels);
}

function renderTiming(entry, r) {
  const t = r.timing, stats = r.stats.stages || {};
  const total = Math.max(t.total, 1e-6);
  entry.el.querySelector(".timing-caption").textContent =
    `Stage timings (ms): last request; p50 and p90 over the last ${Math.round(r.stats.window_s)} s ` +
    `(${r.stats.n} request${r.stats.n === 1 ? "" : "s"})`;
  const rows = [];
  for (const stage of TIMING_ORDER) {
    const row = t.rows[stage];
    if (!row) continue;
    const tr = el("tr", { "data-stage": stage });
    tr.append(el("th", { scope: "row" }, STAGE_LABELS[stage] || stage));
    const track = el("div", {
      class: "track", role: "img",
      "aria-label": `${stage} starts at ${fmt(row.start)} ms: ${fmt(row.compute)} ms compute, ` +
        `${fmt(row.queue)} ms batching wait, ${fmt(row.hop)} ms transport`,
    });
    const span = el("div", { class: "span" });
    span.style.left = `${(100 * row.start) / total}%`;
    span.style.width = `${(100 * row.ms) / total}%`;
    for (const part of ["compute", "queue", "hop"]) {
      if (row[part] > 0) {
        const seg = el("i", { class: `seg-${part}` });
        seg.style.width = `${(100 * row[part]) / Math.max(row.ms, 1e-6)}%`;
        span.append(seg);
      }
    }
    track.append(span);
    const bar = el("td", { class: "bar" });
    bar.append(track);
    const st = stats[stage] || {};
    tr.append(bar, el("td", { class: "num" }, fmt(row.ms)), el("td", { class: "num" }, fmt(st.p50)),
      el("td", { class: "num" }, fmt(st.p90)));
    rows.push(tr);
  }
  const st = stats.total || {};
  const tr = el("tr", { class: "total", "data-stage": "total" });
  const track = el("div", { class: "track", role: "img", "aria-label": `total ${fmt(t.total)} ms` });
  const span = el("div", { class: "span" });
  span.style.left = "0";
  span.style.width = "100%";
  const whole = el("i", { class: "seg-compute" });
  whole.style.width = "100%";
  span.append(whole);
  track.append(span);
  const bar = el("td", { class: "bar" });
  bar.append(track);
  tr.append(el("th", { scope: "row" }, "total"), bar, el("td", { class: "num" }, fmt(t.total)),
    el("td", { class: "num" }, fmt(st.p50)), el("td", { class: "num" }, fmt(st.p90)));
  rows.push(tr);
  entry.el.querySelector(".timing tbody").replaceChildren(...rows);
}

function renderRobot(r) {
  const entry = robots.get(r.robot_id) || createRobot(r);
  const node = entry.el;
  renderTiming(entry, r); // the minute's percentiles move even without a new request
  // A request's imagined frames arrive after its chunk (they never delay it): re-render then too.
  const key = `${r.seq}/${r.future_chunk || ""}`;
  if (entry.key === key) return;
  entry.key = key;
  entry.seq = r.seq;
  node.dataset.seq = String(r.seq);
  node.querySelector(".instruction").textContent = `“${r.instruction}”`;
  const ex = r.execution; // real-time chunking: the rows the robot froze from the chunk it was executing
  node.querySelector(".model").textContent = `${r.model} · ${r.embodiment}` + (ex ? ` · real-time chunking: ` +
    `${ex.frozen} of ${ex.remaining} rows frozen, ${ex.guided} guided (β ${ex.max_guidance}, ${ex.jacobian})` : "");
  node.querySelector(".seq").textContent = String(r.seq);
  const at = node.querySelector(".at");
  const when = new Date(r.time * 1000);
  at.dateTime = when.toISOString();
  at.textContent = when.toLocaleTimeString();
  if (entry.views !== r.views.join(",")) buildViews(entry, r);
  for (const fig of node.querySelectorAll(".view")) {
    const view = fig.dataset.view;
    const img = fig.querySelector("img.current");
    img.alt = `${view} camera of robot ${r.robot_id}, request ${r.seq}`;
    img.src = frameUrl(r, "view", view, 0);
    renderFutures(fig, r, view);
  }
  renderPlot(entry, r);
}

function render(doc) {
  renderWorkers(doc.workers || {});
  const seen = new Set();
  for (const r of doc.robots) {
    seen.add(r.robot_id);
    renderRobot(r);
  }
  for (const [id, entry] of robots) {
    if (!seen.has(id)) { entry.el.remove(); robots.delete(id); }
  }
  emptyEl.hidden = doc.robots.length > 0;
  updatedEl.textContent = `Updated ${new Date(doc.server_time * 1000).toLocaleTimeString()}`;
  body.dataset.version = String(doc.version);
}

// ------------------------------------------------------------------------------ connection
function connect() {
  const es = new EventSource("/console/events");
  es.addEventListener("state", (e) => {
    render(JSON.parse(e.data));
    setStatus("live", `Live · ${robotsLabel()}`);
  });
  es.addEventListener("error", async () => {
    if (es.readyState !== EventSource.CLOSED) {
      setStatus("reconnecting", "Reconnecting…"); // EventSource retries by itself
      return;
    }
    // Closed: the server refused the stream. Say why, then try again.
    let why = "the gateway is not reachable";
    try {
      const r = await fetch("/console/state", { credentials: "same-origin" });
      if (r.status === 401) why = "not authorized: open /console?token=<GEACT_API_TOKEN>";
      else if (!r.ok) why = `the gateway answered ${r.status}`;
    } catch (_) { /* keep the default */ }
    setStatus("error", `Disconnected: ${why}`);
    setTimeout(connect, 3000);
  });
}

const robotsLabel = () => `${robots.size} robot${robots.size === 1 ? "" : "s"}`;
connect();
