// stitch dashboard: live state over a WebSocket, commands over REST (no external code).
"use strict";

const $ = (id) => document.getElementById(id);
const state = { token: "", status: null, ws: null, lastSeq: 0, authed: false, wsRetry: 500 };

// The token comes from the URL fragment (never sent to the server or its logs) or the form.
(function takeToken() {
  const m = location.hash.match(/token=([^&]+)/);
  if (m) {
    sessionStorage.setItem("stitch-token", decodeURIComponent(m[1]));
    history.replaceState(null, "", location.pathname + location.search);
  }
  state.token = sessionStorage.getItem("stitch-token") || "";
  $("token").value = state.token;
})();

function headers() {
  const h = { "Content-Type": "application/json" };
  if (state.token) h["Authorization"] = "Bearer " + state.token;
  return h;
}

function say(text, ok) {
  const m = $("message");
  m.textContent = text;
  m.className = ok ? "msg-ok" : "msg-bad";
}

async function post(path, body) {
  const r = await fetch(path, { method: "POST", headers: headers(), body: JSON.stringify(body || {}) });
  let data = null;
  try { data = await r.json(); } catch (e) { data = null; }
  if (!r.ok) {
    const d = data && data.detail;
    const msg = typeof d === "string" ? d : d && d.message ? d.message
      : Array.isArray(d) ? d.map((e) => (e.loc || []).slice(1).join(".") + ": " + e.msg).join("; ")
      : r.statusText;
    throw new Error(msg + " (" + r.status + ")");
  }
  return data;
}

// ---- pause: its own acknowledged path, retried until the server says the robot holds ----
async function pause() {
  const ack = $("pause-ack");
  ack.textContent = "pausing…";
  ack.className = "";
  for (let attempt = 1; attempt <= 5; attempt++) {
    try {
      const r = await post("/api/pause", { source: "dashboard" });
      ack.textContent = `PAUSED: robot holding (hold took ${r.hold_ms.toFixed(2)} ms, logged #${r.seq})`;
      ack.className = "ack-ok";
      return;
    } catch (e) {
      ack.textContent = `pause not acknowledged (try ${attempt}): ${e.message}`;
      ack.className = "ack-bad";
    }
  }
  ack.textContent += " — USE THE HARDWARE E-STOP";
}
$("pause").addEventListener("click", pause);
document.addEventListener("keydown", (e) => {
  if (e.code === "Space" && !["INPUT", "SELECT", "TEXTAREA"].includes(e.target.tagName)) {
    e.preventDefault();
    pause();
  }
});

// ---- commands ----
// Who acts: recorded with every approval and hand-back (21 CFR Part 11: who, when, what).
$("operator").value = localStorage.getItem("stitch-operator") || "surgeon";
$("operator").addEventListener("change", () => localStorage.setItem("stitch-operator", operator()));
function operator() {
  const name = $("operator").value.trim().replace(/[^\w .@-]/g, "").slice(0, 64);
  return name || "surgeon";
}
async function command(cmd) {
  try {
    let body = { operator: operator() };
    if (cmd === "approve") {
      const st = state.status, plan = st && st.plan;
      if (!plan || !plan.suture_hash) throw new Error("no plan to approve");
      // what this page shows: the run, the suture, its own plan hash, the status reviewed
      Object.assign(body, { run_id: st.run_id, suture: st.suture, suture_hash: plan.suture_hash,
                            status_seq: st.last_seq });
    }
    if (cmd === "abort" && !confirm("Abort the trial? The robot holds and the trial ends.")) return;
    if (cmd === "handback") {
      const f = $("handback-form");
      body.error_type = f.querySelector("input[name=error_type]:checked").value;
      body.note = $("note").value;
      body.choice = $("choice").value;
    }
    const r = await post("/api/" + cmd, body);
    say(`${cmd}: ${r.message || "done"}`, true);
  } catch (e) {
    say(`${cmd} refused: ${e.message}`, false);
  }
}
for (const b of document.querySelectorAll("button[data-cmd]")) {
  if (b.id === "handback") continue;
  b.addEventListener("click", () => command(b.dataset.cmd));
}
$("handback-form").addEventListener("submit", (e) => { e.preventDefault(); command("handback"); });
$("speed-form").addEventListener("submit", async (e) => {
  e.preventDefault();
  try {
    await post("/api/speed", { factor: Number($("speed").value) });
    say("speed set", true);
  } catch (err) { say("speed refused: " + err.message, false); }
});
$("token-form").addEventListener("submit", (e) => {
  e.preventDefault();
  state.token = $("token").value.trim();
  sessionStorage.setItem("stitch-token", state.token);
  if (state.ws) state.ws.close();
  startPresence();
});

// ---- rendering ----
const mm = (v) => (v == null ? "–" : v.map((x) => (x * 1000).toFixed(1)).join(", "));
function render(s) {
  state.status = s;
  $("suture").textContent = s.n_sutures ? `${s.suture} of ${s.n_sutures}` : "–";
  $("phase").textContent = s.phase;
  const why = s.reason || "";
  $("reason").textContent = why.length > 90 ? why.slice(0, 87) + "…" : why;
  $("reason").title = why;
  $("robot").textContent = Object.entries(s.robot || {}).map(([k, v]) => typeof v === "object" && v
    ? `${k}: ${v.operating_state}` + (v.jaw_rad != null ? ` (jaw ${(v.jaw_rad * 180 / Math.PI).toFixed(0)}°)` : "")
    : `${k}: ${v}`).join(" · ") || "–";
  const hold = s.finished ? "trial ended; robot holding"
    : s.paused ? `HOLDING (${s.hold_reason || "paused"})`
    : s.awaiting_approval ? "waiting for approval"
    : s.phase === "FAILED" ? "failure detected: robot holding, take over"
    : s.phase === "TAKEN_OVER" ? "taken over: autonomy not commanding"
    : ["IDLE", "PLANNING"].includes(s.phase) ? "planning (no motion)" : "autonomous";
  $("hold").textContent = s.error ? `CONTROLLER FAILED, robot holding: ${s.error}`
    : s.log_problem ? `EVENT LOG DOES NOT VERIFY, robot holding: ${s.log_problem}` : hold;
  const n = s.needle;
  $("needle").textContent = !n ? "–" : n.found
    ? `centre (${mm(n.center_world)}) mm · ${n.quality} · conf ${n.confidence.toFixed(2)} · σ ${(n.sigma_m * 1000).toFixed(2)} mm`
    : "not found";
  $("operators").textContent = String(s.operators);
  $("run-id").textContent = s.run_id + (s.recovered_from ? ` (recovered from ${s.recovered_from})` : "");
  $("simtime").textContent = s.t_s.toFixed(1) + " s at ×" + s.speed;
  if (document.activeElement !== $("speed")) $("speed").value = s.speed;
  const plan = s.plan;
  $("plan-hash").textContent = plan ? plan.hash.slice(0, 16) : "–";
  const tb = $("plan-table").querySelector("tbody");
  tb.innerHTML = "";
  if (plan) {
    plan.insertion.forEach((p, i) => {
      const tr = document.createElement("tr");
      if (i === s.suture - 1) tr.className = "next";
      tr.innerHTML = `<td>${i + 1}</td><td>${mm(p)}</td><td>${mm(plan.extraction[i])}</td>`;
      tb.appendChild(tr);
    });
  }
  const allowed = new Set(s.allowed || []);
  for (const b of document.querySelectorAll("button[data-cmd]")) {
    b.disabled = !state.token || !allowed.has(b.dataset.cmd);
  }
  document.body.dataset.phase = s.phase;
  document.body.dataset.paused = String(!!s.paused);
}

function addEvent(r) {
  if (r.seq <= state.lastSeq) return;
  state.lastSeq = r.seq;
  const tb = $("events").querySelector("tbody");
  const tr = document.createElement("tr");
  tr.className = "k-" + r.kind.replace(/[^a-z]+/g, "-");
  tr.dataset.kind = r.kind;
  const t = new Date(r.t_wall * 1000).toISOString().slice(11, 23);
  const td = (x) => { const c = document.createElement("td"); c.textContent = x; return c; };
  tr.append(td(r.seq), td(t), td(r.t_s.toFixed(2)), td(r.kind), td(JSON.stringify(r.data)));
  tb.prepend(tr);
  while (tb.rows.length > 1000) tb.deleteRow(-1);
  if (["suture_done", "trial_end", "failure", "handback"].includes(r.kind)) loadMetrics();
}

async function loadEvents() {
  const r = await (await fetch(`/api/events?after=${state.lastSeq}&limit=1000`)).json();
  r.events.forEach(addEvent);
}

const METRIC_ROWS = [
  ["trials", "trials"], ["avg_sutures", "avg sutures"], ["std_sutures", "std sutures"],
  ["single_suture_success_rate", "single-suture success"], ["closure_rate", "closure rate"],
  ["mean_time_per_suture_s", "mean time / suture (s)"], ["errors.A", "errors A"], ["errors.T", "errors T"],
  ["errors.I", "errors I"], ["errors.M", "errors M"], ["errors.total", "errors total"],
  ["needle_estimate_success_rate", "needle estimate success"],
];
const pick = (o, path) => path.split(".").reduce((a, k) => (a == null ? a : a[k]), o);
const fmt = (v) => (v == null ? "–" : typeof v === "number" ? (Number.isInteger(v) ? String(v) : v.toFixed(3)) : String(v));
async function loadMetrics() {
  try {
    const m = await (await fetch("/api/metrics")).json();
    const tb = $("metrics-table").querySelector("tbody");
    tb.innerHTML = "";
    for (const [key, label] of METRIC_ROWS) {
      const tr = document.createElement("tr");
      tr.innerHTML = `<td>${label}</td><td>${fmt(pick(m.this_run, key))}</td><td>${fmt(pick(m.all_runs, key))}</td>`;
      tb.appendChild(tr);
    }
  } catch (e) { /* shown next time */ }
}

async function verify() {
  try {
    const v = await (await fetch("/api/log/verify")).json();
    $("verify").textContent = v.ok ? `chain ok · ${v.records} records · ${v.checkpoints} signed heads`
      : `BROKEN at #${v.first_bad_seq}: ${v.reason}`;
    $("verify").className = "badge " + (v.ok ? "on" : "bad");
  } catch (e) { /* offline */ }
}

// ---- operator presence: a worker of its own, so a busy page (software WebGL in the 3D
// view) cannot delay the heartbeats that keep the robot allowed to move ----
const PRESENCE = `
let ws = null, beat = null, url = "", token = "";
function open() {
  ws = new WebSocket(url);
  ws.onopen = () => {
    ws.send(JSON.stringify({ type: "auth", token }));
    beat = setInterval(() => ws.readyState === 1 && ws.send('{"type":"heartbeat"}'), 200);
  };
  ws.onmessage = (m) => { const d = JSON.parse(m.data); if (d.type === "auth") postMessage(d.ok); };
  ws.onclose = () => { clearInterval(beat); postMessage(false); setTimeout(open, 500); };
}
onmessage = (e) => {
  url = e.data.url; token = e.data.token;
  if (ws) { ws.onclose = null; ws.close(); clearInterval(beat); }
  if (token) open();
};`;
let presence = null;
function startPresence() {
  if (!presence) {
    presence = new Worker(URL.createObjectURL(new Blob([PRESENCE], { type: "text/javascript" })));
    presence.onmessage = (e) => { document.body.dataset.presence = String(e.data); };
  }
  const url = (location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/api/ws";
  presence.postMessage({ url, token: state.token });
}

// ---- live connection ----
function connect() {
  const ws = new WebSocket((location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/api/ws");
  state.ws = ws;
  ws.onopen = () => {
    state.wsRetry = 500;
    $("conn").textContent = "live";
    $("conn").className = "badge on";
    if (state.token) ws.send(JSON.stringify({ type: "auth", token: state.token }));
    loadEvents();
  };
  ws.onmessage = (m) => {
    const msg = JSON.parse(m.data);
    if (msg.type === "status") render(msg.status);
    else if (msg.type === "event") addEvent(msg.record);
    else if (msg.type === "auth") {
      state.authed = msg.ok;
      $("role").textContent = msg.ok ? "operator" : "observer (wrong token)";
      $("role").className = "badge " + (msg.ok ? "on" : "bad");
    }
  };
  ws.onclose = () => {
    $("conn").textContent = "offline";
    $("conn").className = "badge off";
    $("role").textContent = "observer";
    $("role").className = "badge off";
    setTimeout(connect, state.wsRetry);
    state.wsRetry = Math.min(state.wsRetry * 2, 5000);
  };
}

(async function start() {
  try {
    const cfg = await (await fetch("/api/config")).json();
    if (cfg.viser_port) {
      const url = `${location.protocol}//${location.hostname}:${cfg.viser_port}/`;
      $("viser").src = url;
      $("viser-link").href = url;
    } else {
      $("viser-link").textContent = "(3D view disabled)";
    }
  } catch (e) { /* the page still works without the 3D view */ }
  connect();
  startPresence();
  loadMetrics();
  verify();
  setInterval(verify, 10000);
  setInterval(loadMetrics, 5000);
})();
