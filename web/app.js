// stitch dashboard: live state over WebSockets, commands over REST, no external code.
// The banner says what the robot is doing and nothing else: it is recomputed from the latest
// status four times a second, and turns OFFLINE as soon as status stops arriving.
"use strict";

const $ = (id) => document.getElementById(id);
const STALE_MS = 1500; // no status for this long: the page cannot know what the robot does
const ACTIVE = ["HANDOVER", "PRE_INSERTION", "INSERTION", "THREAD_SWEEP", "EXTRACTION"];
const state = {
  token: "", authed: false, status: null, lastStatusAt: 0, wsOpen: false, ws: null, wsRetry: 500,
  lastSeq: 0, progress: null, phaseNames: {}, frameSeq: -1, camBusy: false, camWanted: -1, camShown: "",
  noCamera: false, lastPhase: "", pausing: false, ackAt: 0,
  replay: null, // a replay of a recording (GET /api/config): read-only, playback controls
};
const wsURL = (path) => (location.protocol === "https:" ? "wss://" : "ws://") + location.host + path;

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

// One message per result, replaced by the next; it says when, and fades after 20 s.
let sayTimer = null;
function say(text, ok) {
  const m = $("message");
  m.textContent = `${new Date().toTimeString().slice(0, 8)} ${text}`;
  m.className = ok ? "msg-ok" : "msg-bad";
  clearTimeout(sayTimer);
  sayTimer = setTimeout(() => { m.textContent = ""; }, 20000);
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

const phaseName = (p) => state.phaseNames[p] || (p || "").replace(/_/g, " ").toLowerCase();
const offline = () => !state.wsOpen || performance.now() - state.lastStatusAt > STALE_MS;

// ---- pause: its own acknowledged path, retried until the server says the robot holds ----
async function pause() {
  const ack = $("pause-ack");
  if (state.replay) { ack.textContent = state.replay.read_only; return; }
  if (state.pausing) return;
  state.pausing = true;
  ack.textContent = "pausing…";
  ack.className = "";
  for (let attempt = 1; ; attempt++) {
    try {
      const r = await post("/api/pause", { source: "dashboard" });
      ack.textContent = `Robot holding: hold took ${r.hold_ms.toFixed(1)} ms, logged #${r.seq}`;
      ack.className = "ack-ok";
      state.ackAt = performance.now();
      break;
    } catch (e) {
      ack.textContent = `PAUSE NOT ACKNOWLEDGED (try ${attempt}, retrying): USE THE HARDWARE E-STOP`;
      ack.className = "ack-bad";
      await new Promise((res) => setTimeout(res, 400));
    }
  }
  state.pausing = false;
}
$("pause").addEventListener("click", pause);
// Space pauses wherever the focus is, except while typing; it never presses a focused button.
const typing = (t) => ["INPUT", "SELECT", "TEXTAREA"].includes(t.tagName) && t.type !== "checkbox" && t.type !== "radio";
document.addEventListener("keydown", (e) => {
  if (e.code === "Space" && !typing(e.target)) {
    e.preventDefault();
    if (state.replay) playback({ playing: false }); else pause();
  }
}, true);
document.addEventListener("keyup", (e) => { if (e.code === "Space" && !typing(e.target)) e.preventDefault(); }, true);

// ---- commands ----
// Who acts: recorded with every approval and hand-back (21 CFR Part 11: who, when, what).
$("operator").value = localStorage.getItem("stitch-operator") || "surgeon";
$("operator").addEventListener("change", () => localStorage.setItem("stitch-operator", operator()));
function operator() {
  const name = $("operator").value.trim().replace(/[^\w .@-]/g, "").slice(0, 64);
  return name || "surgeon";
}
const LABEL = { approve: "Approve", resume: "Resume", takeover: "Take over", abort: "Abort",
  handback: "Hand back", speed: "Speed", remeasure: "Re-measure", accept: "Accept estimate" };
async function command(cmd) {
  const s = state.status;
  let body = { operator: operator() };
  const what = cmd === "approve" && s ? `Approve suture ${s.suture} of ${s.n_sutures}` : LABEL[cmd];
  try {
    if (reasonFor(cmd)) throw new Error(reasonFor(cmd));
    // an approval names what this page shows: the run, the suture, its own plan hash, the status seen
    if (cmd === "approve") Object.assign(body, { run_id: s.run_id, suture: s.suture,
                                                 suture_hash: s.plan.suture_hash, status_seq: s.last_seq });
    if (cmd === "abort" && !confirm("Abort the trial? The robot holds and the trial ends.")) return;
    if (cmd === "handback") {
      body.error_type = document.querySelector("input[name=error_type]:checked").value;
      body.note = $("note").value;
      body.choice = $("choice").value;
    }
    if (cmd === "speed") body = { factor: Number($("speed").value) };
    const r = await post("/api/" + cmd, body);
    say(`${what}: done${r.phase ? ", now " + phaseName(r.phase) : r.speed ? ", ×" + r.speed : ""}`, true);
    if (cmd === "handback") $("handback-form").reset(); // the next hand-back starts blank
  } catch (e) {
    say(`${what} refused: ${e.message}`, false);
  }
  updateControls();
}
for (const b of document.querySelectorAll("button[data-cmd]")) {
  if (["handback", "speed"].includes(b.dataset.cmd)) continue;
  b.addEventListener("click", () => command(b.dataset.cmd));
}
$("handback-form").addEventListener("submit", (e) => { e.preventDefault(); command("handback"); });
$("handback-form").addEventListener("change", () => updateControls());
$("speed-form").addEventListener("submit", (e) => { e.preventDefault(); command("speed"); });
$("token-form").addEventListener("submit", (e) => {
  e.preventDefault();
  state.token = $("token").value.trim();
  state.authed = false;
  sessionStorage.setItem("stitch-token", state.token);
  if (state.ws) state.ws.close();
  startPresence();
  updateControls();
});

// Why a control cannot be used now ("" when it can): shown on hover, and it disables it.
function reasonFor(cmd) {
  const s = state.status;
  if (state.replay) return state.replay.read_only;
  if (offline()) return "offline: the console cannot be reached; use the hardware e-stop";
  if (!state.token) return "observer: type the operator token first (anyone may pause)";
  if (!state.authed) return "observer: this operator token was not accepted (anyone may pause)";
  if (!s) return "no status yet";
  if (cmd === "speed") return "";
  if (!(s.allowed || []).includes(cmd)) return `${LABEL[cmd]} is not possible now: ${phaseName(s.phase)}`;
  if (cmd === "approve" && !(s.plan && s.plan.suture_hash)) return "no plan to approve yet";
  if (cmd === "handback") {
    if (!document.querySelector("input[name=error_type]:checked")) return "choose what failed (A, T, I or M)";
    if (!$("choice").value) return "choose what happens next (retry, done by hand, skip or end)";
  }
  return "";
}

function updateControls() {
  for (const b of document.querySelectorAll("button[data-cmd]")) {
    const why = reasonFor(b.dataset.cmd);
    b.disabled = !!why;
    b.title = why;
    if (b.parentElement.classList.contains("why")) b.parentElement.title = why; // hover on disabled
  }
  const s = state.status;
  $("approve").textContent = s && s.n_sutures && !s.finished ? `Approve suture ${s.suture} of ${s.n_sutures}` : "Approve";
}

// The subtask a failure or a take-over stopped, as /api/progress says for the status shown
// (null while the progress is from another phase or suture).
function stoppedSubtask() {
  const p = state.progress;
  const s = state.status;
  if (!p || !s || p.phase !== s.phase || p.suture !== s.suture) return null;
  return p.subtasks.find((t) => ["failed", "taken over"].includes(t.state)) || null;
}
const lower = (name) => name.charAt(0).toLowerCase() + name.slice(1);

// ---- the banner ----
function bannerState() {
  const [text, cls, detail] = liveBannerState();
  if (!state.replay) return [text, cls, detail];
  if (cls === "offline") return ["REPLAY · OFFLINE", "offline", "the replay server cannot be reached"];
  return ["REPLAY · " + text, "replay", `recorded run ${state.status.run_id}, read-only (no robot): ${detail}`];
}

function liveBannerState() {
  const s = state.status;
  if (offline() || !s) {
    return ["OFFLINE - USE THE HARDWARE E-STOP", "offline", state.wsOpen
      ? "no status from the console for over 1.5 s: the robot's state is unknown"
      : "the console cannot be reached: the robot's state is unknown; PAUSE keeps retrying"];
  }
  const where = `Suture ${s.suture} of ${s.n_sutures} · ${phaseName(s.phase)}`;
  if (s.finished) return ["FINISHED", "finished", `${phaseName(s.phase)}: the robot holds. ${s.reason || ""}`];
  if (s.error || s.log_problem) {
    return ["PAUSED", "paused", `robot holding: ${s.error ? "the controller failed (" + s.error + ")" : s.log_problem}`];
  }
  if (s.paused && s.recovery) {
    const r = s.recovery;
    return ["PAUSED", "paused", `recovered after a restart: sutures ${(r.sutures_finished || []).join(", ") || "none"} finished; stopped in ${phaseName(r.stopped_at.phase)} of suture ${r.stopped_at.suture}; ${r.continues_at_suture ? "continues at suture " + r.continues_at_suture + " after Resume and a new approval" : "nothing left to do"}`];
  }
  if (s.paused) return ["PAUSED", "paused", `robot holding (${s.hold_reason || "paused"}) · ${where} · Resume when ready`];
  const arms = Object.values(s.robot || {}).map((v) => (typeof v === "object" && v ? v.operating_state : v));
  if (ACTIVE.includes(s.phase) && arms.length && arms.every((a) => a === "PAUSED")) {
    return ["PAUSED", "paused", `robot holding (${s.hold_reason || "pause requested"}) · ${where}`];
  }
  if (s.phase === "TAKEN_OVER") {
    const t = stoppedSubtask();
    return ["TAKEN OVER", "takenover", `Suture ${s.suture} of ${s.n_sutures} · ${t ? t.name + " taken over by a person" : phaseName(s.phase)}: autonomy is not commanding${s.teleop ? "; the surgeon console teleoperates the arms" : ""}; hand back when done`];
  }
  if (s.phase === "REVIEW") return ["WAITING FOR YOU", "waiting", `a doubtful needle estimate (${s.reason || "review"}): re-measure, accept or take over · the robot holds`];
  if (s.phase === "AWAITING_APPROVAL") return ["WAITING FOR YOU", "waiting", `review and approve suture ${s.suture} of ${s.n_sutures} · the robot holds`];
  if (s.phase === "FAILED") return ["WAITING FOR YOU", "waiting", `failure detected, the robot holds: take over · ${s.reason || where}`];
  if (s.phase === "IDLE" || s.phase === "PLANNING") return ["AUTONOMOUS", "autonomous", `${phaseName(s.phase)} (no motion)`];
  return ["AUTONOMOUS", "autonomous", `${where} · the robot moves by itself: PAUSE stops it`];
}

function renderBanner() {
  const [text, cls, detail] = bannerState();
  if ($("banner-state").textContent !== text) $("banner-state").textContent = text;
  $("banner-detail").textContent = detail;
  $("banner-detail").title = detail;
  $("banner").className = "banner b-" + cls;
  document.body.dataset.banner = text;
  $("cam-box").classList.toggle("frozen", cls === "offline");
  // Offline, every card shows what was last known, not what is: marked stale.
  for (const c of document.querySelectorAll(".card:not(#camera)")) c.classList.toggle("stale", cls === "offline");
  if (cls === "offline") $("cam-note").textContent = "OFFLINE: this image is not live";
  else if (state.noCamera) $("cam-note").textContent = "this run has no camera";
  else if (state.frameSeq >= 0) $("cam-note").textContent = "";
  // The acknowledgement belongs to the pause: gone once the run moves on (it never outlives it).
  if ($("pause-ack").className === "ack-ok" && cls !== "paused" && performance.now() - state.ackAt > 1500) {
    $("pause-ack").textContent = "";
    $("pause-ack").className = "";
  }
  $("conn").textContent = offline() ? "offline" : state.replay ? "replay" : "live";
  $("conn").className = "badge " + (offline() ? "bad" : "on");
  updateControls();
}
setInterval(renderBanner, 250);

// ---- status ----
const mm = (v) => (v == null ? "–" : v.map((x) => (x * 1000).toFixed(1)).join(", "));
function render(s) {
  state.status = s;
  state.lastStatusAt = performance.now();
  $("suture").textContent = s.n_sutures ? `${s.suture} of ${s.n_sutures}` : "–";
  $("phase").textContent = phaseName(s.phase);
  $("phase").dataset.phase = s.phase;
  const why = s.reason || "";
  $("reason").textContent = why.length > 80 ? why.slice(0, 77) + "…" : why;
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
  $("hold").textContent = s.error ? `CONTROLLER FAILED, robot holding: ${s.error}` : hold;
  const n = s.needle;
  $("needle").textContent = !n ? "–" : n.found
    ? `${n.quality} · conf ${n.confidence.toFixed(2)} · σ ${(n.sigma_m * 1000).toFixed(2)} mm · ${n.n_measurements} measurements`
    : "not found";
  $("operators").textContent = String(s.operators);
  $("run-id").textContent = s.run_id + (s.recovered_from ? ` (recovered from ${s.recovered_from})` : "");
  $("plan-hash").textContent = s.plan ? s.plan.hash : "–";
  $("simtime").textContent = s.t_s.toFixed(1) + " s at ×" + s.speed;
  if (document.activeElement !== $("speed")) $("speed").value = s.speed;
  if (s.replay) renderPlayback(s.replay);
  if (s.phase !== state.lastPhase || s.suture !== state.lastSuture) {
    state.lastPhase = s.phase;
    state.lastSuture = s.suture;
    loadProgress();
  }
  renderBanner();
}

// ---- progress and plan review ----
const num = (v, unit) => (v == null ? "–" : `${v} ${unit}`);
let progressBusy = false;
async function loadProgress() {
  if (progressBusy) return;
  progressBusy = true;
  try {
    const p = await (await fetch("/api/progress")).json();
    state.progress = p;
    state.phaseNames = p.phase_names || state.phaseNames;
    renderProgress(p);
  } catch (e) { /* offline: the banner says so */ }
  progressBusy = false;
}

function el(tag, cls, text) {
  const e = document.createElement(tag);
  if (cls) e.className = cls;
  if (text != null) e.textContent = text;
  return e;
}

function renderProgress(p) {
  const ol = $("subtasks");
  ol.replaceChildren(...p.subtasks.map((t) => {
    const li = el("li", "s-" + t.state.replace(/ /g, "-"), t.name);
    li.dataset.state = t.state;
    li.dataset.phase = t.phase;
    const extra = ["current", "review", "failed", "taken over"].includes(t.state)
      ? `${t.state} · ${t.elapsed_s != null ? t.elapsed_s.toFixed(0) + " s" : ""}${t.typical_s != null ? " of ~" + t.typical_s.toFixed(0) + " s" : ""}`
      : t.state === "done" && t.duration_s != null ? `done · ${t.duration_s.toFixed(0)} s` : t.state;
    li.append(el("small", "", extra));
    return li;
  }));
  $("strip").replaceChildren(...p.sutures.map((r) => {
    const sp = el("span", "t-" + r.state.split(" ")[0], `${r.index}: ${r.label}`);
    sp.dataset.state = r.state;
    sp.title = r.duration_s != null ? `${r.duration_s} s` : r.state;
    return sp;
  }));
  const c = p.clock;
  $("clock").textContent = c.elapsed_s == null ? "" : `trial clock ${fmtS(c.elapsed_s)} (sim) · ${fmtS(c.elapsed_wall_s)} wall`;
  $("left").textContent = c.left_text ? `Time left: ${c.left_text}` : "";
  renderReview(p);
  renderFailures(p.failures);
  const t = stoppedSubtask(); // the hand-back's choices name the step they are about
  $("choice-retry").textContent = t ? `retry ${lower(t.name)}` : "retry the current step";
  $("choice-done").textContent = t ? `I did ${lower(t.name)} by hand: go on` : "I did this step by hand: go on";
  renderBanner();
}
const fmtS = (s) => (s == null ? "–" : `${Math.floor(s / 60)}:${String(Math.floor(s % 60)).padStart(2, "0")}`);

function renderReview(p) {
  const r = p.review;
  const s = state.status;
  const body = $("review-body");
  if (["DONE", "ABORTED"].includes(p.phase)) { // nothing is left to approve: no plan lingers
    $("review-title").textContent = "Plan review: the trial has ended";
    body.textContent = `${phaseName(p.phase)}: nothing to approve.`;
    body.className = "dim";
    return;
  }
  $("review-title").textContent = r ? `Plan review: suture ${r.suture} of ${r.n_sutures}` : "Plan review";
  if (!r) { body.textContent = "no plan yet"; body.className = "dim"; return; }
  body.className = "";
  const u = r.uncertainty || {};
  const travel = Object.entries(r.arm_travel_mm || {}).map(([k, v]) => `${k} ${v} mm`).join(", ") || "–";
  const rows = [
    ["Wound width W / height H", `${num(r.width_mm, "mm")} / ${num(r.height_mm, "mm")}`],
    ["Bite span (insertion to extraction)", num(r.bite_span_mm, "mm")],
    ["Insertion depth below the top", num(r.insertion_depth_mm, "mm")],
    ["Thread length d / cinch distance D" + r.suture, `${num(r.thread_length_mm, "mm")} / ${num(r.cinch_mm, "mm")}`],
    ["Tool to bite point, straight line (g1 in, g2 out)", travel],
    ["Plan fit (top / centre RMS, valid depth)", `${num(u.top_rms_mm, "mm")} / ${num(u.centre_rms_mm, "mm")}, ${u.valid_depth_pct != null ? u.valid_depth_pct + " %" : "–"}`],
    ["Needle estimate (tip 3σ, confidence)", u.needle_tip_3sigma_mm != null ? `${u.needle_tip_3sigma_mm} mm, ${u.needle_confidence} (${u.needle_quality})` : "not measured yet"],
  ];
  const table = el("table");
  for (const [k, v] of rows) {
    const tr = el("tr");
    tr.append(el("td", "", k), el("td", "", v));
    table.append(tr);
  }
  const ch = el("div", "changes " + (r.changes && r.changes.known && !r.changes.same ? "msg-bad" : "dim"),
    "Since the last approved plan: " + ((r.changes && r.changes.text) || "–"));
  const awaiting = s && s.awaiting_approval;
  const note = el("div", "dim", awaiting ? "The camera shows this suture's points (yellow)." : "Approved; shown for reference.");
  body.replaceChildren(table, ch, note);
}

function renderFailures(fs) {
  const box = $("failure-list");
  if (!fs.length) { box.textContent = "none"; box.className = "dim"; return; }
  box.className = "";
  box.replaceChildren(...fs.slice().reverse().map((f) => {
    const d = el("div", "failure");
    d.append(el("div", "", `Suture ${f.suture}, ${f.subtask_name}: ${f.error_type} (${f.error_name}) — ${f.detail}`));
    const meas = Object.entries(f.measured || {}).map(([k, v]) => `${k} = ${typeof v === "number" ? v.toFixed(2) : v}`).join(", ");
    d.append(el("div", "dim", "Measured: " + (meas || "nothing recorded")));
    d.append(el("div", "", "Check: " + f.check));
    if (f.handback) d.append(el("div", "dim", `Handed back: ${f.handback.choice}${f.handback.note ? " · " + f.handback.note : ""}`));
    return d;
  }));
}
setInterval(loadProgress, 2000); // the clock and elapsed times

// ---- the live camera: a push per new frame, then one fetch at a time ----
function layers() {
  return [...document.querySelectorAll(".toggles input[type=checkbox][value]:checked")].map((x) => x.value).join(",");
}
const eye = () => document.querySelector("input[name=eye]:checked").value;
const zoom = () => ($("zoom").checked ? 1 : 0);
const wantedKey = () => `${state.camWanted}|${layers()}|${eye()}|${zoom()}`;
function loadFrame() {
  if (state.camBusy || state.noCamera || state.camWanted < 0) return;
  const key = wantedKey();
  if (key === state.camShown) return;
  const seq = state.camWanted;
  state.camBusy = true;
  const next = new Image();
  next.onload = () => {
    const img = $("cam");
    img.src = next.src;
    img.dataset.seq = String(seq);
    state.frameSeq = seq;
    state.camShown = key;
    if (!offline()) $("cam-note").textContent = "";
    $("cam-info").textContent = `frame #${seq} · ${eye()} camera`;
    state.camBusy = false;
    loadFrame(); // a newer frame (or other overlays) may have been asked for meanwhile
  };
  next.onerror = () => { state.camBusy = false; setTimeout(loadFrame, 500); };
  next.src = `/api/frames/left.jpg?layers=${layers()}&eye=${eye()}&zoom=${zoom()}&seq=${seq}`;
}
for (const t of document.querySelectorAll(".toggles input")) t.addEventListener("change", loadFrame);
function connectFrames() {
  const ws = new WebSocket(wsURL("/api/frames/ws"));
  ws.onmessage = (m) => {
    const msg = JSON.parse(m.data);
    if (msg.type === "no_camera") {
      state.noCamera = true;
      $("cam-note").textContent = "this run has no camera";
      return;
    }
    if (msg.type === "frame" && msg.seq >= 0 && msg.seq !== state.camWanted) {
      state.camWanted = msg.seq;
      loadFrame();
    }
  };
  ws.onclose = () => { if (!state.noCamera) setTimeout(connectFrames, 1000); };
}

// ---- event log, metrics, chain ----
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
  if (["subtask", "suture_done", "failure", "handback", "approval", "trial_start"].includes(r.kind)) loadProgress();
}

async function loadEvents() {
  const r = await (await fetch(`/api/events?after=${state.lastSeq}&limit=1000`)).json();
  r.events.forEach(addEvent);
}

const METRIC_ROWS = [
  ["trials", "trials"], ["avg_sutures", "avg sutures"], ["std_sutures", "std sutures"],
  ["single_suture_success_rate", "single-suture success"], ["closure_rate", "closure rate"],
  ["mean_time_per_suture_s", "mean time / suture (s)"], ["corrections", "corrections"],
  ["skipped", "skipped sutures"], ["reviews", "estimate reviews"],
  ["errors.A", "errors A"], ["errors.T", "errors T"],
  ["errors.I", "errors I"], ["errors.M", "errors M"], ["errors.total", "errors total"],
  ["errors_by.surgeon", "typed by the surgeon"],
  ["corrections_by.surgeon.A", "corrections A (surgeon)"], ["corrections_by.surgeon.T", "corrections T (surgeon)"],
  ["corrections_by.surgeon.I", "corrections I (surgeon)"], ["corrections_by.surgeon.M", "corrections M (surgeon)"],
  ["corrections_by.automatic", "corrections after a detected failure"],
  ["review_decisions.remeasure", "reviews: re-measured"], ["review_decisions.accept", "reviews: accepted"],
  ["review_decisions.takeover", "reviews: taken over"],
  ["needle_estimate_success_rate", "needle estimate success"],
];
const pick = (o, path) => {
  const v = path.split(".").reduce((a, k) => (a == null ? a : a[k]), o);
  return v && typeof v === "object" ? Object.values(v).reduce((a, b) => a + b, 0) : v; // a count per type: total
};
const fmt = (v) => (v == null ? "–" : typeof v === "number" ? (Number.isInteger(v) ? String(v) : v.toFixed(3)) : String(v));
async function loadMetrics() {
  try {
    const m = await (await fetch("/api/metrics")).json();
    const tb = $("metrics-table").querySelector("tbody");
    tb.replaceChildren(...METRIC_ROWS.map(([key, label]) => {
      const tr = el("tr");
      const rows = (m.this_run && m.this_run.paper_rows) || {};
      tr.append(el("td", "", label), el("td", "", fmt(pick(m.this_run, key))),
        ...["autonomous", "+1", "+2"].map((k) => el("td", "", fmt(pick(rows[k], key)))),
        el("td", "", fmt(pick(m.all_runs, key))));
      tr.dataset.metric = key;
      return tr;
    }));
  } catch (e) { /* shown next time */ }
}

async function verify() {
  if (state.replay) {
    $("verify").textContent = "recording · no signed chain to verify";
    $("verify").className = "badge off";
    return;
  }
  try {
    const v = await (await fetch("/api/log/verify")).json();
    $("verify").textContent = v.ok
      ? `chain ok · ${v.records} records · ${v.checkpoints} signed heads · head ${v.head_hash.slice(0, 12)}`
      : `LOG DOES NOT VERIFY${v.first_bad_seq != null ? " at #" + v.first_bad_seq : ""}: ${v.reason}`;
    $("verify").title = v.ok ? `head hash ${v.head_hash}` : v.reason;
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
  presence.postMessage({ url: wsURL("/api/ws"), token: state.token });
}

// ---- live connection ----
function connect() {
  const ws = new WebSocket(wsURL("/api/ws"));
  state.ws = ws;
  ws.onopen = () => {
    state.wsRetry = 500;
    state.wsOpen = true;
    if (state.token) ws.send(JSON.stringify({ type: "auth", token: state.token }));
    loadEvents();
    loadProgress();
  };
  ws.onmessage = (m) => {
    const msg = JSON.parse(m.data);
    if (msg.type === "status") render(msg.status);
    else if (msg.type === "event") addEvent(msg.record);
    else if (msg.type === "replay_seek") restartLog();
    else if (msg.type === "auth") {
      state.authed = msg.ok;
      $("role").textContent = msg.ok ? "operator" : "observer (wrong token)";
      $("role").className = "badge " + (msg.ok ? "on" : "bad");
      updateControls();
    }
  };
  ws.onclose = () => {
    state.wsOpen = false;
    state.authed = false;
    $("role").textContent = "observer";
    $("role").className = "badge off";
    renderBanner();
    setTimeout(connect, state.wsRetry);
    state.wsRetry = Math.min(state.wsRetry * 2, 2000);
  };
}

(async function start() {
  renderBanner();
  try {
    const cfg = await (await fetch("/api/config")).json();
    if (cfg.replay) setupReplay(cfg.replay);
    if (cfg.viser_port) {
      const url = `${location.protocol}//${location.hostname}:${cfg.viser_port}/`;
      $("viser").src = url;
      $("viser-link").href = url;
    } else {
      $("viser-link").textContent = "(3D view disabled)";
    }
  } catch (e) { /* the page still works without the 3D view */ }
  connect();
  connectFrames();
  startPresence();
  loadMetrics();
  verify();
  setInterval(verify, 10000);
  setInterval(loadMetrics, 5000);
})();

// ---- replay: a recording plays back read-only; play / pause, speed and seek ----
function setupReplay(r) {
  state.replay = r;
  document.body.dataset.mode = "replay";
  $("playback").hidden = false;
  $("token-form").hidden = true;
  $("pause").disabled = true;
  $("pause").title = r.read_only;
  $("pb-note").textContent = r.read_only;
  $("pb-seek").max = String(r.duration_s);
  $("pb-play").addEventListener("click", () => playback({ playing: !state.replay.playing }));
  $("pb-speed").addEventListener("change", () => playback({ speed: Number($("pb-speed").value) }));
  $("pb-seek").addEventListener("change", () => playback({ t_s: Number($("pb-seek").value) }));
  renderPlayback(r);
  updateControls();
}

async function playback(body) {
  try {
    renderPlayback(await post("/api/replay", body));
  } catch (e) {
    say(`playback: ${e.message}`, false);
  }
}

function renderPlayback(p) {
  Object.assign(state.replay, p);
  $("pb-play").textContent = p.playing ? "❚❚ Pause playback" : "▶ Play";
  $("pb-play").dataset.playing = String(p.playing);
  if (document.activeElement !== $("pb-seek")) $("pb-seek").value = String(p.t_s);
  if (document.activeElement !== $("pb-speed")) $("pb-speed").value = String(p.speed);
  $("pb-time").textContent = `${fmtS(p.t_s)} / ${fmtS(p.duration_s)}${p.ended ? " (end)" : ""}`;
}

// A seek back in the recording: the log, the progress and the metrics start again from there.
function restartLog() {
  state.lastSeq = 0;
  $("events").querySelector("tbody").replaceChildren();
  loadEvents();
  loadProgress();
  loadMetrics();
}
