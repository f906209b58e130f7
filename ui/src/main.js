// The inspector page: the sessions list and the server view (polled), and
// one session's live view (server-sent events). Everything is fetched with
// the API key in the Authorization header, so the page sees what the key
// sees; images arrive inside the events as data: URLs.
import uPlot from "uplot";
import "uplot/dist/uPlot.min.css";
import { fetchEventSource } from "@microsoft/fetch-event-source";
import "./style.css";

const $ = (sel) => document.querySelector(sel);
const KEY = "adawam-inspector-key";
let key = sessionStorage.getItem(KEY) || "";
let selected = null; // { id, controller, steps, charts }
const STEPS_SHOWN = 128; // the timeline's width, at most the server's ring
const ACTION_CHUNKS = 4;

function headers() {
  return key ? { Authorization: `Bearer ${key}` } : {};
}

function status(text) {
  $("#status").textContent = text;
}

async function getJson(path) {
  const res = await fetch(path, { headers: headers() });
  if (res.status === 401) {
    $("#key-form").hidden = false;
    throw new Error("this server needs an API key");
  }
  if (!res.ok) throw new Error(`${path}: ${res.status}`);
  return res.json();
}

$("#key-form").addEventListener("submit", (e) => {
  e.preventDefault();
  key = $("#key").value.trim();
  sessionStorage.setItem(KEY, key);
  closeSession();
  refresh();
});

// ---- sessions list and server view, polled ----

function fmtAge(s) {
  if (s < 90) return `${s.toFixed(0)} s`;
  if (s < 5400) return `${(s / 60).toFixed(0)} min`;
  return `${(s / 3600).toFixed(1)} h`;
}

// Rows are kept per session and updated in place: a poll changes only the
// cells whose text changed, so a row being clicked is never replaced.
function renderSessions(list) {
  const body = $("#sessions tbody");
  $("#no-sessions").hidden = list.length > 0;
  const kept = new Map([...body.children].map((tr) => [tr.dataset.sessionId, tr]));
  let at = body.firstElementChild;
  for (const s of list) {
    let tr = kept.get(s.session_id);
    kept.delete(s.session_id);
    if (!tr) {
      tr = document.createElement("tr");
      tr.dataset.sessionId = s.session_id;
      tr.addEventListener("click", () => openSession(s.session_id));
    }
    tr.classList.toggle("selected", Boolean(selected && selected.id === s.session_id));
    const cells = [
      s.session_id.slice(0, 8),
      s.tenant,
      s.mode,
      s.step,
      fmtAge(s.age_s),
      s.last_latency_ms == null ? "" : s.last_latency_ms.toFixed(1),
      `${(100 * s.text_fire_rate).toFixed(0)}%`,
      `${(100 * s.visual_fire_rate).toFixed(0)}%`,
      s.in_flight ? "stepping" : "",
    ];
    while (tr.children.length < cells.length) tr.appendChild(document.createElement("td"));
    cells.forEach((c, i) => {
      const text = String(c);
      if (tr.children[i].textContent !== text) tr.children[i].textContent = text;
    });
    tr.lastChild.className = "busy";
    tr.title = `${s.task} — ${s.subtask}`;
    // Moved only when out of order (a new row, or one listed earlier).
    if (tr !== at) body.insertBefore(tr, at);
    at = tr.nextElementSibling;
  }
  for (const tr of kept.values()) tr.remove();
}

const serverHistory = { t: [], stages: {}, queue: [], visual: [], text: [] };
let lastLoad = null;
let serverChart = null;
const STAGES = ["perceive", "reason", "imagine", "act"];

function renderServer(v) {
  const l = v.load;
  const n = $("#server-numbers");
  n.replaceChildren();
  const items = [
    ["sessions", v.sessions],
    ["queue", l.queue_depth],
    ["<VR> backlog", l.visual_backlog],
    ["<TR> backlog", l.text_backlog],
    ["<VR> degraded", l.visual_degraded],
    ["<VR> refused", l.visual_refused],
    ["<TR> degraded", l.text_degraded],
    ["<TR> refused", l.text_refused],
    ["pages", v.pages],
    ["ring memory", `${(v.inspector_bytes / 1024).toFixed(0)} KiB`],
    ["events dropped", v.events_dropped],
    ["model", v.model],
  ];
  for (const [k, val] of items) {
    const d = document.createElement("div");
    d.dataset.name = k;
    d.append(`${k} `);
    const b = document.createElement("b");
    b.textContent = String(val);
    d.appendChild(b);
    n.appendChild(d);
  }
  // Mean rows per batched call over the last poll, per stage.
  const h = serverHistory;
  h.t.push(v.uptime_s);
  for (const s of l.stages) {
    const prev = lastLoad && lastLoad.stages.find((p) => p.stage === s.stage);
    const calls = prev ? s.calls - prev.calls : 0;
    const rows = prev ? s.rows - prev.rows : 0;
    (h.stages[s.stage] ||= []).push(calls > 0 ? rows / calls : null);
  }
  h.queue.push(l.queue_depth);
  h.visual.push(l.visual_backlog);
  h.text.push(l.text_backlog);
  for (const a of [h.t, h.queue, h.visual, h.text, ...Object.values(h.stages)]) {
    if (a.length > 120) a.shift();
  }
  lastLoad = l;
  const data = [h.t, ...STAGES.map((s) => h.stages[s] || []), h.queue, h.visual, h.text];
  if (!serverChart) {
    const colors = ["#2563eb", "#059669", "#7c3aed", "#dc2626", "#6b7280", "#a855f7", "#10b981"];
    const names = [...STAGES.map((s) => `batch: ${s}`), "queue", "<VR> backlog", "<TR> backlog"];
    serverChart = new uPlot(
      {
        width: $("#sessions-panel").clientWidth - 30,
        height: 200,
        scales: { x: { time: false } },
        axes: [{ label: "uptime (s)" }, {}],
        series: [{ label: "s" }, ...names.map((label, i) => ({ label, stroke: colors[i], spanGaps: true }))],
      },
      data,
      $("#server-chart"),
    );
  } else {
    serverChart.setData(data);
  }
}

async function refresh() {
  try {
    const [list, server] = await Promise.all([getJson("/ui/api/sessions"), getJson("/ui/api/server")]);
    $("#key-form").hidden = !key;
    $("#model").textContent = server.model;
    renderSessions(list);
    renderServer(server);
    status("");
  } catch (e) {
    status(e.message);
  }
}

// ---- one session, live ----

function closeSession() {
  if (selected) selected.controller.abort();
  selected = null;
  $("#session-panel").hidden = true;
  for (const id of ["#timeline", "#actions", "#timings"]) $(id).replaceChildren();
}

function chart(el, series, height, xLabel) {
  el.replaceChildren();
  return new uPlot(
    {
      width: el.clientWidth || 700,
      height,
      scales: { x: { time: false } },
      axes: [{ label: xLabel }, {}],
      series: [{ label: xLabel }, ...series],
    },
    [[], ...series.map(() => [])],
    el,
  );
}

function openSession(id) {
  closeSession();
  const controller = new AbortController();
  $("#session-panel").hidden = false;
  $("#session-title").textContent = `Session ${id}`;
  $("#subtasks").replaceChildren();
  $("#frames").replaceChildren();
  const charts = {
    timeline: chart(
      $("#timeline"),
      [
        { label: "p(<TR>)", stroke: "#059669" },
        { label: "p(<VR>)", stroke: "#7c3aed" },
        { label: "<TR> fired", stroke: null, points: { show: true, size: 8, fill: "#059669" }, paths: () => null },
        { label: "<VR> fired", stroke: null, points: { show: true, size: 8, fill: "#7c3aed" }, paths: () => null },
      ],
      220,
      "step",
    ),
    actions: null,
    timings: chart(
      $("#timings"),
      ["queue", "encoder", "router", "text_reasoner", "video_dit", "action_dit", "total"].map((label, i) => ({
        label,
        stroke: ["#6b7280", "#2563eb", "#f59e0b", "#059669", "#7c3aed", "#dc2626", "#111827"][i],
      })),
      200,
      "step",
    ),
  };
  selected = { id, controller, steps: [], charts };
  for (const tr of document.querySelectorAll("#sessions tbody tr")) {
    tr.classList.toggle("selected", tr.dataset.sessionId === id);
  }
  fetchEventSource(`/ui/api/sessions/${encodeURIComponent(id)}/events`, {
    headers: headers(),
    signal: controller.signal,
    openWhenHidden: true,
    async onopen(res) {
      if (res.status === 404) {
        $("#session-note").textContent = "no such session for this key (it may have ended)";
        throw new Error("not found");
      }
      if (!res.ok) throw new Error(`events: ${res.status}`);
    },
    onmessage(ev) {
      if (!selected || selected.id !== id) return;
      const data = ev.data ? JSON.parse(ev.data) : null;
      if (ev.event === "snapshot") {
        $("#session-task").textContent = data.session.task;
        $("#session-note").textContent =
          `ring of ${data.ring_steps} steps; ` +
          (data.dream_every > 0
            ? `dream frames of 1 in ${data.dream_every} <VR> chunks (all, for a session that asks for dreams)`
            : "dream frames only for sessions that ask for dreams");
        for (const r of data.steps) addStep(r, false);
        redraw();
      } else if (ev.event === "step") {
        addStep(data, true);
        redraw();
      } else if (ev.event === "dropped") {
        $("#session-note").textContent = `this page fell behind: ${data} events dropped`;
      }
    },
    onerror(err) {
      // A 404 or a closed session ends the view; anything else retries.
      if (err.message === "not found") throw err;
    },
    onclose() {
      if (selected && selected.id === id) $("#session-note").textContent = "the session ended";
      throw new Error("closed");
    },
  }).catch(() => {});
}

function addStep(r, live) {
  const s = selected.steps;
  s.push(r);
  if (s.length > STEPS_SHOWN) s.shift();
  $("#session-subtask").textContent = r.subtask;
  if (r.subtask_changed || s.length === 1) {
    const li = document.createElement("li");
    li.textContent = `step ${r.step}: ${r.subtask}`;
    $("#subtasks").appendChild(li);
    if (live) li.scrollIntoView({ block: "nearest" });
  }
  if (r.cameras.length > 0) addRealFrames(r);
  if (r.dreams.length > 0) addDreamRow(r);
}

// A sampled dream: the camera frames of its step, its dreamed futures, then
// the camera frames of the steps that follow it as they come.
function addDreamRow(r) {
  const row = document.createElement("div");
  row.className = "frame-row";
  row.dataset.step = r.step;
  row.dataset.futures = Math.max(...r.dreams.map((d) => d.future));
  const title = document.createElement("b");
  title.textContent = `step ${r.step}`;
  row.appendChild(title);
  for (const c of r.cameras) row.appendChild(figure(c.png, `${c.camera} now`, "camera"));
  for (const d of r.dreams) row.appendChild(figure(d.png, `${d.camera} dream +${d.future}`, "dream"));
  const frames = $("#frames");
  frames.prepend(row);
  while (frames.children.length > 6) frames.lastChild.remove();
}

// Dream +k is the frame k chunks on (the model is trained on frames one
// chunk's stride apart): each sampled dream gets the camera frames of the
// next k steps as they come.
function addRealFrames(r) {
  for (const row of document.querySelectorAll("#frames .frame-row")) {
    const after = r.step - Number(row.dataset.step);
    if (after < 1 || after > Number(row.dataset.futures)) continue;
    for (const c of r.cameras) row.appendChild(figure(c.png, `${c.camera} came +${after}`, "came"));
  }
}

function figure(src, caption, cls) {
  const f = document.createElement("figure");
  const img = document.createElement("img");
  img.src = src;
  img.className = cls;
  img.alt = caption;
  const cap = document.createElement("figcaption");
  cap.textContent = caption;
  f.append(img, cap);
  return f;
}

function redraw() {
  const s = selected.steps;
  const x = s.map((r) => r.step);
  selected.charts.timeline.setData([
    x,
    s.map((r) => r.text_prob),
    s.map((r) => r.visual_prob),
    s.map((r) => (r.text ? 1.04 : null)),
    s.map((r) => (r.visual ? 1.08 : null)),
  ]);
  $("#timeline").dataset.points = String(s.length);
  selected.charts.timings.setData([
    x,
    ...["queue", "encoder", "router", "text_reasoner", "video_dit", "action_dit", "total"].map((k) =>
      s.map((r) => r.ms[k]),
    ),
  ]);
  // The last few chunks, one line per action dimension, over step + h/H.
  const recent = s.slice(-ACTION_CHUNKS);
  if (recent.length === 0) return;
  const dims = recent[recent.length - 1].action_dim;
  if (!selected.charts.actions || selected.charts.actionDims !== dims) {
    const palette = ["#2563eb", "#dc2626", "#059669", "#f59e0b", "#7c3aed", "#0891b2", "#be185d", "#4b5563"];
    selected.charts.actions = chart(
      $("#actions"),
      Array.from({ length: dims }, (_, d) => ({ label: `a${d}`, stroke: palette[d % palette.length] })),
      200,
      "step (+ h / H within the chunk)",
    );
    selected.charts.actionDims = dims;
  }
  const xs = [];
  const ys = Array.from({ length: dims }, () => []);
  for (const r of recent) {
    for (let h = 0; h < r.horizon; h++) {
      xs.push(r.step + h / r.horizon);
      for (let d = 0; d < dims; d++) ys[d].push(r.actions[h * r.action_dim + d] ?? null);
    }
  }
  selected.charts.actions.setData([xs, ...ys]);
}

refresh();
setInterval(refresh, 1000);
