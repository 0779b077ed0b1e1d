// The live page: one snapshot per message from /ws, drawn into cards, tables and a reward curve.
"use strict";
const $ = (id) => document.getElementById(id);
const fmt = (x, d = 0) => (x === null || x === undefined) ? "–" : Number(x).toFixed(d);

function rows(tbody, items, cells) {
  tbody.replaceChildren(...items.map((it) => {
    const tr = document.createElement("tr");
    cells(it).forEach(([text, cls]) => { const td = document.createElement("td"); td.textContent = text;
                                         if (cls) td.className = cls; tr.appendChild(td); });
    return tr;
  }));
}

// test rewards over time, scaled to the data (with 0 and 80 marked), their rolling mean over the last
// ten, and when the end of pre-training's held-out result came in (the first tests are of that policy)
function curve(points, pretrainedAt, now) {
  const c = $("curve"), ctx = c.getContext("2d"), W = c.width, H = c.height, L = 44, B = 24;
  ctx.fillStyle = "#fff"; ctx.fillRect(0, 0, W, H);
  const rs = points.map((p) => p.reward);
  const lo = Math.min(0, ...rs) - 5, hi = Math.max(100, ...rs) + 5;
  const tmax = Math.max(10, now || 0, pretrainedAt || 0, ...points.map((p) => p.t));  // the run so far
  const x = (t) => L + (W - L - 10) * t / tmax, y = (r) => H - B - (H - B - 10) * (r - lo) / (hi - lo);
  ctx.strokeStyle = "#ccc"; ctx.fillStyle = "#555"; ctx.font = "11px system-ui";
  [Math.ceil(lo), 0, 80, Math.floor(hi)].forEach((r) => { ctx.beginPath(); ctx.moveTo(L, y(r)); ctx.lineTo(W - 10, y(r));
                                                          ctx.stroke(); ctx.fillText(r.toFixed(0), 4, y(r) + 4); });
  ctx.fillText(`time (s), 0 – ${tmax.toFixed(0)}`, L, H - 6);
  if (pretrainedAt !== null && pretrainedAt !== undefined) {
    ctx.save(); ctx.setLineDash([4, 4]); ctx.strokeStyle = "#19c37d"; ctx.beginPath();
    ctx.moveTo(x(pretrainedAt), 10); ctx.lineTo(x(pretrainedAt), H - B); ctx.stroke(); ctx.restore();
    const label = "end of pre-training's held-out result", w = ctx.measureText(label).width;
    ctx.fillStyle = "#19c37d"; ctx.fillText(label, x(pretrainedAt) + (x(pretrainedAt) + 4 + w > W - 4 ? -w - 4 : 4), 20);
  }
  if (!points.length) { ctx.fillStyle = "#555"; ctx.fillText("no test episodes yet", L + 10, 36); return; }
  ctx.strokeStyle = "#9db5d6"; ctx.lineWidth = 1; ctx.beginPath();
  points.forEach((p, i) => i ? ctx.lineTo(x(p.t), y(p.reward)) : ctx.moveTo(x(p.t), y(p.reward))); ctx.stroke();
  ctx.fillStyle = "#9db5d6"; points.forEach((p) => { ctx.beginPath(); ctx.arc(x(p.t), y(p.reward), 2.5, 0, 7); ctx.fill(); });
  ctx.strokeStyle = "#1d4f91"; ctx.lineWidth = 2.5; ctx.beginPath();
  points.forEach((p, i) => { const w = rs.slice(Math.max(0, i - 9), i + 1), m = w.reduce((a, b) => a + b, 0) / w.length;
                             i ? ctx.lineTo(x(p.t), y(m)) : ctx.moveTo(x(p.t), y(m)); });
  ctx.stroke();
}

function show(s) {
  $("run").textContent = [`run ${s.run}`, s.task, s.mode, s.engine, s.algo ? `algorithm ${s.algo}` : "",
                           `${fmt(s.t)} s` + (s.left !== null && s.left !== undefined ? ` · ${fmt(s.left)} s left` : "")]
                          .filter(Boolean).join(" · ");
  $("verdict").textContent = s.verdict || "";
  const l = s.learner;
  $("weights").textContent = fmt(l.weights_version); $("updates").textContent = fmt(l.updates);
  $("ups").textContent = fmt(l.updates_per_s, 1); $("received").textContent = fmt(l.received);
  $("behind").textContent = l.behind === null || l.behind === undefined ? "–" : (l.behind > 0 ? "behind" : "keeping up");
  $("behind-why").textContent = l.behind > 0 ? s.behind_verdict : "";
  $("lag").textContent = fmt(l.policy_lag, 1);
  rows($("senders").tBodies[0], s.senders, (x) => [[x.name], [x.service], [fmt(x.transitions)], [fmt(x.per_s, 1)]]);
  const stateClass = (st) => st === "running" ? "alive" : st.startsWith("finished") ? "left" : "gone";
  rows($("processes").tBodies[0], s.processes, (p) => [[p.name], [p.service], [p.state, stateClass(p.state)]]);
  const h = s.heldout || [];
  const pre = h.find((e) => e.label === "pretrained");
  curve(s.test_rewards, pre ? pre.t : null, s.t);
  rows($("heldout").tBodies[0], h, (e) => [[e.label === "pretrained" ? "end of pre-training" : "newest"],
    [`v${e.version}`], [fmt(e.updates)], [`${fmt(e.mean, 1)} ± ${fmt(e.sem, 1)}`],
    [`${fmt(100 * e.success_rate)} %`], [fmt(e.completion_mean, 3)], [fmt(e.steps_mean, 1)]]);
  $("noheldout").hidden = h.length > 0;
  const v = s.validation || [];
  rows($("validation").tBodies[0], v, (e) => [[(e.label === "pretrained" ? "end of pre-training" : "newest") +
    (e.version === s.kept_version ? " (kept)" : "")], [`v${e.version}`], [fmt(e.updates)], [`${fmt(e.mean, 1)} ± ${fmt(e.sem, 1)}`],
    [`${fmt(100 * e.success_rate)} %`], [fmt(e.completion_mean, 3)], [fmt(e.steps_mean, 1)]]);
  $("validationbox").hidden = v.length === 0;
  if (s.camera) { $("camera").src = s.camera.data; $("camera").hidden = false; $("nocamera").hidden = true; }
  $("foxglove").textContent = s.foxglove_port ? `Foxglove: open a connection to ws://${location.hostname}:${s.foxglove_port}` : "";
  document.body.dataset.snapshots = String(Number(document.body.dataset.snapshots || 0) + 1);
}

function connect() {
  const ws = new WebSocket(`ws://${location.host}/ws`);
  ws.onopen = () => { $("conn").textContent = "connected"; $("conn").className = "badge ok"; $("ended").hidden = true; };
  ws.onclose = () => {
    $("conn").textContent = "disconnected, retrying…"; $("conn").className = "badge bad";
    // what the page showed is no longer known: say so instead of showing every process alive
    document.querySelectorAll("#processes td.alive").forEach((td) => { td.textContent = "unknown"; td.className = "unknown"; });
    // (a process that had finished or was lost stays as it was last seen)
    $("ended").hidden = false;
    $("run").textContent = $("run").textContent.replace(/ · [\d,.]+ s left$/, " · ended");  // no time left to count
    setTimeout(connect, 1000);
  };
  ws.onmessage = (ev) => show(JSON.parse(ev.data));
}
connect();
