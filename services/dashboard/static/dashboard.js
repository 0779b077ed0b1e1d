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

function curve(points) {
  const c = $("curve"), ctx = c.getContext("2d"), W = c.width, H = c.height, L = 44, B = 24;
  ctx.fillStyle = "#fff"; ctx.fillRect(0, 0, W, H);
  const lo = Math.min(-100, ...points.map((p) => p.reward)), hi = Math.max(100, ...points.map((p) => p.reward));
  const tmax = Math.max(10, ...points.map((p) => p.t));
  const x = (t) => L + (W - L - 10) * t / tmax, y = (r) => H - B - (H - B - 10) * (r - lo) / (hi - lo);
  ctx.strokeStyle = "#ccc"; ctx.fillStyle = "#555"; ctx.font = "11px system-ui";
  [lo, 0, 80, hi].forEach((r) => { ctx.beginPath(); ctx.moveTo(L, y(r)); ctx.lineTo(W - 10, y(r)); ctx.stroke();
                                   ctx.fillText(r.toFixed(0), 4, y(r) + 4); });
  ctx.fillText(`time (s), 0 – ${tmax.toFixed(0)}`, L, H - 6);
  if (!points.length) { ctx.fillText("no test episodes yet", L + 10, 20); return; }
  ctx.strokeStyle = "#1d4f91"; ctx.lineWidth = 2; ctx.beginPath();
  points.forEach((p, i) => i ? ctx.lineTo(x(p.t), y(p.reward)) : ctx.moveTo(x(p.t), y(p.reward))); ctx.stroke();
  ctx.fillStyle = "#1d4f91"; points.forEach((p) => { ctx.beginPath(); ctx.arc(x(p.t), y(p.reward), 3, 0, 7); ctx.fill(); });
}

function show(s) {
  $("run").textContent = `run ${s.run} · ${fmt(s.t)} s`;
  const l = s.learner;
  $("weights").textContent = fmt(l.weights_version); $("updates").textContent = fmt(l.updates);
  $("ups").textContent = fmt(l.updates_per_s, 1); $("received").textContent = fmt(l.received);
  $("behind").textContent = l.behind === null || l.behind === undefined ? "–" : (l.behind > 0 ? `yes (${fmt(l.behind)})` : "no");
  $("lag").textContent = fmt(l.policy_lag, 1);
  rows($("senders").tBodies[0], s.senders, (x) => [[x.name], [x.service], [fmt(x.transitions)], [fmt(x.per_s, 1)]]);
  rows($("processes").tBodies[0], s.processes, (p) => [[p.name], [p.service], [p.alive ? "alive" : "gone", p.alive ? "alive" : "gone"]]);
  curve(s.test_rewards);
  const h = s.heldout || [];
  rows($("heldout").tBodies[0], h, (e) => [[e.label === "pretrained" ? "end of pre-training" : "newest"],
    [`v${e.version}`], [fmt(e.updates)], [`${fmt(e.mean, 1)} ± ${fmt(e.sem, 1)}`],
    [`${fmt(100 * e.success_rate)} %`], [fmt(e.completion_mean, 3)], [fmt(e.steps_mean, 1)]]);
  $("noheldout").hidden = h.length > 0;
  if (s.camera) { $("camera").src = s.camera.data; $("camera").hidden = false; $("nocamera").hidden = true; }
  $("foxglove").textContent = s.foxglove_port ? `Foxglove: open a connection to ws://${location.hostname}:${s.foxglove_port}` : "";
  document.body.dataset.snapshots = String(Number(document.body.dataset.snapshots || 0) + 1);
}

function connect() {
  const ws = new WebSocket(`ws://${location.host}/ws`);
  ws.onopen = () => { $("conn").textContent = "connected"; $("conn").className = "badge ok"; };
  ws.onclose = () => { $("conn").textContent = "disconnected, retrying…"; $("conn").className = "badge bad"; setTimeout(connect, 1000); };
  ws.onmessage = (ev) => show(JSON.parse(ev.data));
}
connect();
