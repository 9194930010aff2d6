// The e4p dashboard: only the public API, with the user's key kept in sessionStorage.
"use strict";
const API = "api/v1"; // relative to the page: under a proxy's path (E4P_ROOT_PATH) too
// a link may name the project to open: /#project=NAME (e4p demo prints one)
const linked = new URLSearchParams(location.hash.slice(1)).get("project");
const state = { key: sessionStorage.getItem("e4p-key") || "", me: null, project: linked, runId: null };
const charts = {};
window.e4pCharts = charts; // the browser tests read the charts' points from here

const $ = (id) => document.getElementById(id);
const fmt = (v, d = 3) => (v === null || v === undefined ? "–" : typeof v === "number" ? v.toFixed(d) : String(v));
// a map by source as `source=value`, as the CLI's tables give it: as JSON, {"pt":[0,1],"pm":[0.858,1]}
// read as punctuation, and a narrow cell broke it anywhere
const bySource = (o) => Object.entries(o || {})
  .map(([s, v]) => `${s}=${JSON.stringify(v, (k, x) => (typeof x === "number" ? +x.toFixed(3) : x))}`).join(" ");
// a closed-loop evaluation as successes out of episodes with the 95% interval, as `e4p runs compare`: a
// rate alone, "0" beside "0.005", claims a difference that 200 episodes cannot resolve
const success = (ev) => (ev ? `${ev.successes}/${ev.episodes} [${fmt(ev.ci_low, 3)}, ${fmt(ev.ci_high, 3)}]` : "");
// pt, pm, tm: the order the method and the CLI name them in (alphabetical put pm first)
const SOURCES = ["pt", "pm", "tm"];
// the API's times are UTC ISO 8601 with microseconds: to the second, labelled UTC
const when = (iso) => (iso ? `${iso.slice(0, 19).replace("T", " ")} UTC` : "");
const esc = (s) => String(s ?? "").replace(/[&<>"]/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;" })[c]);

async function api(path, opts = {}) {
  const r = await fetch(API + path, { ...opts, headers: { Authorization: "Bearer " + state.key, ...(opts.headers || {}) } });
  if (!r.ok) {
    let detail = r.statusText;
    try { const j = await r.json(); detail = typeof j.detail === "string" ? j.detail : (j.detail.msg || JSON.stringify(j.detail)); } catch (e) {}
    const err = new Error(`${r.status}: ${detail}`); err.status = r.status; throw err;
  }
  return r.json();
}

function showError(e) { const el = $("error"); el.hidden = !e; el.textContent = e ? String(e.message || e) : ""; }

// `empty` (HTML): what a table with no rows says instead, where a new project showed bare headers
function table(el, columns, rows, empty = "") {
  el.innerHTML = "<tr>" + columns.map(([h]) => `<th>${esc(h)}</th>`).join("") + "</tr>" +
    rows.map((r) => "<tr>" + columns.map(([, f]) => `<td>${f(r)}</td>`).join("") + "</tr>").join("") +
    (rows.length || !empty ? "" : `<tr><td class="empty" colspan="${columns.length}">${empty}</td></tr>`);
}

function lineChart(id, datasets, yLabel) {
  const cfg = {
    type: "line", data: { datasets },
    options: {
      animation: false, parsing: false, responsive: true,
      scales: { x: { type: "linear", min: 0, max: 1, title: { display: true, text: "flow time t" } },
                y: { title: { display: true, text: yLabel } } },
      plugins: { legend: { labels: { filter: (item) => !item.text.startsWith("_") } } },
      elements: { point: { radius: 0 } },
    },
  };
  if (charts[id]) { charts[id].data.datasets = datasets; charts[id].update(); return; }
  charts[id] = new Chart($("chart-" + id), cfg);
}

const pts = (xs, ys) => xs.map((x, i) => ({ x, y: ys[i] }));
const vline = (x, label, color) => ({ label, data: [{ x, y: 0 }, { x, y: 1 }], borderColor: color, borderDash: [6, 4], borderWidth: 2 });

function drawAuc(c, tpm) {
  if (!c) { lineChart("auc", [], "AUC"); return; }
  const sigma = tpm ? tpm.sigma : 0.05;
  lineChart("auc", [
    { label: "AUC(t)", data: pts(c.t, c.auc), borderColor: "#2a6df4", borderWidth: 2 },
    { label: "_band low", data: pts(c.t, c.ci_low), borderColor: "transparent" },
    { label: "95% band", data: pts(c.t, c.ci_high), borderColor: "transparent", backgroundColor: "#2a6df433", fill: "-1" },
    { label: "_sigma low", data: [{ x: 0, y: 0.5 - sigma }, { x: 1, y: 0.5 - sigma }], borderColor: "transparent" },
    { label: "chance ± σ", data: [{ x: 0, y: 0.5 + sigma }, { x: 1, y: 0.5 + sigma }], borderColor: "transparent", backgroundColor: "#8884", fill: "-1" },
    ...(tpm ? [vline(tpm.value, `t_pm = ${tpm.value.toFixed(3)}`, "#d12")] : []),
  ], "AUC");
}

function drawReliance(c, ttm) {
  if (!c) { lineChart("reliance", [], "reliance"); return; }
  const band = (lo, hi, color) => lo && hi ? [
    { label: "_lo", data: pts(c.t, lo), borderColor: "transparent" },
    { label: "_hi", data: pts(c.t, hi), borderColor: "transparent", backgroundColor: color, fill: "-1" }] : [];
  lineChart("reliance", [
    { label: "d_act(t)", data: pts(c.t, c.d_act), borderColor: "#1f77b4", borderWidth: 2 },
    ...band(c.d_act_low, c.d_act_high, "#1f77b433"),
    { label: "d_ctx(t)", data: pts(c.t, c.d_ctx), borderColor: "#ff7f0e", borderWidth: 2 },
    ...band(c.d_ctx_low, c.d_ctx_high, "#ff7f0e33"),
    ...(ttm ? [vline(ttm.value, `t_tm = ${ttm.value.toFixed(3)}`, "#2a2")] : []),
  ], "reliance");
}

// the task_index values the dataset's demos show, as uploaded or renumbered, each with LeRobot's
// name for it where the data names it (a dataset described before tasks were listed: its range)
function taskOf(d) {
  if (!d.stats.has_task_index) return "–";
  if (d.tasks.length) {
    return d.tasks.map((t) => t.task ? `${t.task_index} <span class="task">${esc(t.task)}</span>` : String(t.task_index)).join("<br>");
  }
  const lo = d.stats.context_stats.min.at(-1), hi = d.stats.context_stats.max.at(-1);
  return lo === hi ? String(lo) : `${lo}–${hi}`;
}

async function optional(path) {
  try { return await api(path); } catch (e) { if (e.status === 404) return null; throw e; }
}

// a boundary's warnings, a dataset's notes: one line each
const warnings = (lines) => (lines || []).map((w) => `<div class="warning">⚠ ${esc(w)}</div>`).join("");

function boundaryCard(kind, b, jobs) {
  $(kind + "-value").textContent = b ? b.value.toFixed(3) : "–";
  // curves posted from elsewhere have no job, and an interval only where it was sent: say where they came from
  const ci = b && b.ci_low != null && b.ci_high != null ? `[${fmt(b.ci_low)}, ${fmt(b.ci_high)}] · ` : "";
  const from = b && (b.job_id != null ? `job ${esc(b.job_id)}`
    : esc((b.settings && b.settings.source) || "posted curves"));
  $(kind + "-meta").innerHTML = b
    ? ci + from + (b.stale ? ' · <span class="stale">stale</span>' : "")
      + (b.stale_reason ? `<div class="stale">${esc(b.stale_reason)}</div>` : "")
      + warnings(b.warnings)
    : missingBoundary(kind.slice(2), jobs);
}

// a card without its boundary: the diagnosis on its way, why the last one failed, or what to run
// (as `e4p boundaries` says it), where it said "not diagnosed yet" whatever had happened
function missingBoundary(source, jobs) {
  const last = jobs.find((j) => j.kind === `diagnose_${source}`); // newest first
  if (last && (last.status === "queued" || last.status === "running")) {
    return `not diagnosed yet: diagnose_${source} job ${last.id} is ${last.status}`;
  }
  if (last && last.status === "failed") return `diagnose_${source} job ${last.id} failed` + warnings([last.message]);
  const needs = source === "pm" ? "pt and pm datasets" : "a pt dataset";
  return `not diagnosed yet: <code>e4p diagnose ${esc(state.project)} ${source}</code> (it needs ${needs})`;
}

async function refresh() {
  if (!state.project) return;
  const name = state.project;
  const p = encodeURIComponent(name);
  // the boundaries first: a curve is stored with its boundary, so one asked for where there is none is a
  // 404, which the browser's console shows as an error on every refresh of a project not yet diagnosed
  const b = await api(`/projects/${p}/boundaries`);
  const curve = (kind, boundary) => (boundary ? optional(`/projects/${p}/curves?kind=${kind}`) : null);
  const [win, datasets, jobs, history, runs, auc, rel, health] = await Promise.all([
    api(`/projects/${p}/admission`), api(`/projects/${p}/datasets`),
    api(`/jobs?project=${p}&limit=50`), api(`/projects/${p}/boundaries/history`), api(`/runs?project=${p}`),
    curve("auc", b.t_pm), curve("reliance", b.t_tm), api("/healthz")]);
  if (state.project !== name) return; // another project was chosen while these were on their way
  boundaryCard("t_pm", b.t_pm, jobs); boundaryCard("t_tm", b.t_tm, jobs);
  $("windows").innerHTML = Object.entries(win).map(([s, w]) => `${s}: ${w ? `[${fmt(w[0])}, ${fmt(w[1])}]` : "–"}`).join("<br>");
  drawAuc(auc, b.t_pm); drawReliance(rel, b.t_tm);
  table($("datasets"), [["id", (d) => d.id], ["source", (d) => d.source], ["name", (d) => esc(d.name)],
    ["task", taskOf], ["episodes", (d) => d.n_episodes], ["frames", (d) => d.n_frames], ["fps", (d) => d.fps ?? "–"], ["size", (d) => (d.size_bytes < 1048576 ? (d.size_bytes / 1024).toFixed(1) + " KiB" : (d.size_bytes / 1048576).toFixed(1) + " MiB")],
    ["uploaded", (d) => esc(when(d.created_at))], ["key", (d) => esc(d.created_by ?? "")],
    ["notes", (d) => warnings(d.stats.notes)]],
    [...datasets].sort((a, b2) => SOURCES.indexOf(a.source) - SOURCES.indexOf(b2.source) || a.id - b2.id),
    `no datasets yet: a station uploads one with <code>e4p upload ${esc(name)} FILE --source pt</code>`);
  const admin = state.me && state.me.scopes.includes("admin");
  const waiting = jobs.some((j) => j.status === "queued");
  $("workers").innerHTML = health.workers === 0
    ? `<span class="stale">no worker is running</span>${waiting ? ": the queued jobs wait until one starts (<code>e4p worker</code>)" : ""}`
    : `workers running: ${health.workers}`;
  table($("jobs"), [["id", (j) => j.id], ["kind", (j) => j.kind], ["status", (j) => j.status],
    ["progress", (j) => `<progress max="1" value="${j.progress}"></progress> ${Math.round(100 * j.progress)}%`],
    ["message", (j) => esc(j.message)], ["attempts", (j) => j.attempts],
    ["", (j) => admin && (j.status === "queued" || j.status === "running") ? `<button class="cancel" data-job="${j.id}">cancel</button>` : ""]], jobs,
    "no jobs yet");
  table($("history"), [["kind", (h) => h.kind], ["value", (h) => fmt(h.value)], ["interval", (h) => `[${fmt(h.ci_low)}, ${fmt(h.ci_high)}]`],
    ["job", (h) => esc(h.job_id ?? "external")], ["datasets", (h) => esc(bySource(h.dataset_ids))], ["stale", (h) => (h.stale ? "yes" : "")],
    ["computed", (h) => esc(when(h.computed_at))]], history, "no boundary computed yet");
  let compare = { runs: [] };
  if (runs.length) compare = await api(`/projects/${p}/runs/compare?ids=${runs.map((r) => r.id).join(",")}`);
  if (state.project !== name) return;
  // the pt-only policy diagnose_tm trained to read t_tm off is a run too: say so, or it reads as a native baseline
  const probes = new Set(runs.filter((r) => r.purpose === "probe").map((r) => r.id));
  table($("runs"), [["run", (r) => `<a href="#" data-run="${r.run_id}">${r.run_id}</a>`], ["status", (r) => r.status],
    ["admission", (r) => esc(r.admission) + (probes.has(r.run_id) ? " (t_tm probe)" : "")], ["windows", (r) => esc(bySource(r.windows))], ["π", (r) => esc(bySource(r.pi))],
    ["step", (r) => r.step], ["val loss", (r) => fmt(r.final_val_loss, 4)], ["action MSE", (r) => fmt(r.action_mse, 4)],
    ["success", (r) => success(r.evaluations.simulator)]], compare.runs,
    `no runs yet: <code>e4p train ${esc(name)}</code> queues one`);
  // figures in one column that do not compare (scored on other episodes or tasks), as `e4p runs compare` says
  $("runs-warnings").innerHTML = warnings(compare.warnings);
  // the run chosen, while it is still listed (a deleted run's curve would be a 404 on every refresh)
  const runId = runs.some((r) => r.id === state.runId) ? state.runId : runs[0] && runs[0].id;
  let data = [];
  if (runId) {
    const m = await api(`/runs/${runId}/metrics?limit=10000`);
    if (state.project !== name) return;
    // validation is measured every 200 steps and at the end, so a short run has one point: draw
    // the points, or a lone one would be a line of zero length, invisible. The train loss is logged
    // every log_every steps and at the end: a run no longer than that has one point too
    const val = pts(m.step, m.val_loss).filter((q) => q.y !== null);
    const train = pts(m.step, m.loss).filter((q) => q.y !== null);
    data = [{ label: "train loss", data: train, borderColor: "#2a6df4", backgroundColor: "#2a6df4", pointRadius: train.length === 1 ? 3 : 0 }];
    // a run with val_fraction 0 has no validation loss: no legend entry for a curve that is not there
    if (val.length) data.push({ label: "validation loss", data: val, borderColor: "#d12", backgroundColor: "#d12", pointRadius: 3 });
  }
  $("loss-caption").textContent = runId ? `Loss curve of run ${runId}` : "Loss curve (no run yet)";
  // a log axis shows a loss falling by decades; over less than one decade Chart.js crowds its
  // labels into each other (1.91, 1.93, 1.95 on top of one another), so a flat loss gets a linear one
  const ys = data.flatMap((d) => d.data.map((q) => q.y)).filter((y) => y > 0);
  const yType = ys.length && Math.max(...ys) / Math.min(...ys) >= 10 ? "logarithmic" : "linear";
  const lc = { animation: false, parsing: false, aspectRatio: 4, scales: { x: { type: "linear", title: { display: true, text: "step" } }, y: { type: yType, title: { display: true, text: "loss" } } } };
  if (charts.loss) { charts.loss.data.datasets = data; charts.loss.options.scales.y.type = yType; charts.loss.update(); } else charts.loss = new Chart($("chart-loss"), { type: "line", data: { datasets: data }, options: lc });
}

async function selectProject(name) {
  if (name !== state.project) state.runId = null; // a run chosen in the last project is not one of this one's
  state.project = name;
  history.replaceState(null, "", `#project=${encodeURIComponent(name)}`);
  $("project").hidden = false;
  $("project-name").textContent = name;
  document.querySelectorAll("#projects button").forEach((b) => b.classList.toggle("active", b.dataset.name === name));
  await refresh();
}

async function start() {
  // until a key that may read is in, the poll does not refresh (a bad key was a 401 every 2 s); it
  // tries the key again where the server could not be reached, not where it refused the key
  state.me = null;
  state.refused = false;
  state.starting = true;
  let me = null;
  try {
    me = await api("/whoami");
    showError(null); // here, not before: a retry's error stays up until the key is in, not flickering
    $("whoami").textContent = `key ${me.name}: ${me.scopes.join(", ")}`;
    if (!me.scopes.some((s) => s === "read" || s === "admin")) {
      // a station's upload key: every call after this one would be a 403
      showError(`key ${me.name} may only ${me.scopes.join(", ")}; the dashboard reads, so it needs a key with ` +
        "the read scope (e4p keys create --name NAME --scopes read)");
      refused();
      return;
    }
    state.me = me;
    const projects = await api("/projects");
    $("projects").innerHTML = projects.map((p) => `<button data-name="${esc(p.name)}">${esc(p.name)}</button>`).join("") || "no projects yet";
    const known = projects.some((p) => p.name === state.project);
    if (projects.length) await selectProject(known ? state.project : projects[0].name);
  } catch (e) {
    // the key refused (401): nothing a key before it could read stays up; the server away (a 5xx, or
    // no answer): the poll gives the key again. Once the key is in, the poll refreshes from here on
    if (!me && e.status >= 400 && e.status < 500) { $("whoami").textContent = ""; refused(); }
    showError(e);
  } finally { state.starting = false; }
}

// a key refused (or one that may not read) shows nothing a key before it could read
function refused() {
  state.refused = true;
  $("projects").innerHTML = "";
  $("project").hidden = true;
}

$("login").addEventListener("submit", (ev) => {
  ev.preventDefault();
  state.key = $("key").value.trim();
  sessionStorage.setItem("e4p-key", state.key);
  start();
});
$("projects").addEventListener("click", (ev) => { if (ev.target.dataset.name) selectProject(ev.target.dataset.name).catch(showError); });
$("jobs").addEventListener("click", async (ev) => {
  const id = ev.target.dataset.job;
  if (!id) return;
  try { await api(`/jobs/${id}/cancel`, { method: "POST" }); await refresh(); } catch (e) { showError(e); }
});
$("runs").addEventListener("click", (ev) => { if (ev.target.dataset.run) { ev.preventDefault(); state.runId = +ev.target.dataset.run; refresh().catch(showError); } });

// a link pasted into the open dashboard (e4p demo prints one) changes only the hash
window.addEventListener("hashchange", () => {
  const name = new URLSearchParams(location.hash.slice(1)).get("project");
  if (name && name !== state.project && state.me) selectProject(name).catch(showError);
});

$("key").value = state.key;
if (state.key) start();
// live updates by polling. An error a poll showed (the server restarting, the network away) goes
// once a poll succeeds again: it stayed up, saying the dashboard was broken long after it was not
let pollFailed = false;
setInterval(() => {
  if (document.hidden) return;
  if (!state.me) { if (state.key && !state.refused && !state.starting) start(); return; }
  if (!state.project) return;
  refresh().then(() => { if (pollFailed) { pollFailed = false; showError(null); } },
    (e) => { pollFailed = true; showError(e); });
}, 2000);
