// The demo page: draws the camera image and the state over it, turns two clicks into one action.
"use strict";
const M = 40;                       // grey margin around the image: a click there is outside the image
const canvas = document.getElementById("scene");
const ctx = canvas.getContext("2d");
const $ = (id) => document.getElementById(id);
let view = null, img = new Image(), clicks = [], busy = false, ws = null;

function connect() {
  ws = new WebSocket(`ws://${location.host}/ws`);
  ws.onopen = () => { $("conn").textContent = "connected"; $("conn").className = "badge ok"; };
  ws.onclose = () => { $("conn").textContent = "disconnected, retrying…"; $("conn").className = "badge bad";
                       setTimeout(connect, 1000); };
  ws.onmessage = (ev) => {
    const msg = JSON.parse(ev.data);
    if (msg.op === "view") { busy = false; clicks = []; showView(msg); }
    else if (msg.op === "checked") { busy = false; $("message").textContent = `grasping p${msg.p_g + 1}: now click `
                                     + "where it should go"; }
    else if (msg.op === "error") { busy = false; clicks = []; showError(msg.message);
                                   if (view) $("message").textContent = view.message || ""; draw(); }
  };
}

function showError(text) { const e = $("error"); e.textContent = text; e.hidden = false; }
function clearError() { $("error").hidden = true; $("error").textContent = ""; }
const fmt = (x, d = 3) => (x === null || x === undefined) ? "–" : Number(x).toFixed(d);

function showView(v) {
  view = v;
  $("task").textContent = `${v.task} · ${v.mode}`;
  $("goal").textContent = v.goal_text ? `Goal: ${v.goal_text}.` : "";
  $("episode").textContent = v.episode;
  $("step").textContent = v.step; $("tmax").textContent = v.t_max;
  const flatten = v.task === "flatten";
  $("err-name").innerHTML = flatten ? "coverage f<sub>t</sub> (goal ≥ 0.9)" : "e<sub>t</sub> (goal ≤ 0.1)";
  $("err").textContent = fmt(flatten ? v.f_t : v.e_t);
  $("f_t").textContent = fmt(v.f_t);
  $("reward").textContent = fmt(v.reward_so_far, 1);
  $("final").textContent = v.done ? fmt(v.final_reward, 1) : "–";
  $("message").textContent = v.message || "";
  $("keep").disabled = !v.done;
  $("dataset").textContent = v.dataset;
  const s = v.stats;
  $("s-episodes").textContent = s.episodes;
  $("s-mean").textContent = fmt(s.mean_reward, 1); $("s-std").textContent = fmt(s.std, 1);
  $("s-steps").textContent = fmt(s.mean_steps, 2);
  $("p-mean").textContent = fmt(s.paper.mean_reward, 1); $("p-std").textContent = fmt(s.paper.std, 1);
  $("p-steps").textContent = fmt(s.paper.mean_steps, 2);
  $("hint").innerHTML = v.refused ? "Perception does not trust what the camera sees, so nothing can be clicked: "
      + "<b>discard</b> the episode to try again once the cell is clear."
    : v.done ? "The episode is over: <b>keep</b> it for the dataset or <b>discard</b> it."
    : 'Click a <b class="g">grasp point</b> near an endpoint, then a <b class="p">placement point</b>.';
  if (v.refused) showError(v.refused); else clearError();
  const next = new Image();
  next.onload = () => { img = next; draw(); canvas.dataset.ready = v.episode + ":" + v.step; };
  next.src = v.image;
}

function poly(points, style, dash, close = true) {
  if (!points || points.length < 2) return;
  ctx.save(); ctx.strokeStyle = style; ctx.lineWidth = 2; ctx.setLineDash(dash);
  ctx.beginPath(); points.forEach(([u, v], i) => i ? ctx.lineTo(M + u, M + v) : ctx.moveTo(M + u, M + v));
  if (close) ctx.closePath(); ctx.stroke(); ctx.restore();
}

// a label sits outside the cloth (away from the centre ``c``), and below a point that lies on another
// already labelled (a folded corner on its partner), so that two labels never overlap
function marker([u, v], colour, label, c = null, stacked = false) {
  ctx.save(); ctx.fillStyle = colour; ctx.strokeStyle = "#000";
  ctx.beginPath(); ctx.arc(M + u, M + v, 6, 0, 2 * Math.PI); ctx.fill(); ctx.stroke();
  if (label) {
    let dx = 8, dy = -8;
    if (c) { const n = Math.hypot(u - c[0], v - c[1]) || 1; dx = 14 * (u - c[0]) / n - 8; dy = 14 * (v - c[1]) / n + 4; }
    if (stacked) dy += 16;
    ctx.font = "bold 13px system-ui"; ctx.fillStyle = "#fff"; ctx.strokeStyle = "#000"; ctx.lineWidth = 3;
    ctx.strokeText(label, M + u + dx, M + v + dy); ctx.fillText(label, M + u + dx, M + v + dy);
  }
  ctx.restore();
}

function draw() {
  ctx.fillStyle = "#555"; ctx.fillRect(0, 0, canvas.width, canvas.height);
  if (!view) return;
  ctx.drawImage(img, M, M, view.width, view.height);
  poly(view.workspace, "#eee", [6, 4]);
  poly(view.goal, "#19c37d", [10, 5]);
  const c = view.endpoints.length ? view.endpoints.reduce(([a, b], [u, v]) => [a + u / view.endpoints.length,
                                                                                 b + v / view.endpoints.length], [0, 0]) : [0, 0];
  view.endpoints.forEach((p, i) => marker(p, "#ffd400", `p${i + 1}`, c, view.endpoints.some(
    (q, j) => j < i && Math.hypot(q[0] - p[0], q[1] - p[1]) < 14)));
  if (view.centre) marker(view.centre, "#ff8c00", "c");
  if (view.last_action && !clicks.length) {
    ctx.save(); ctx.globalAlpha = 0.5; marker(view.last_action.grasp_uv, "#19c37d", "");
    marker(view.last_action.place_uv, "#2f7de1", ""); ctx.restore();
  }
  if (clicks[0]) marker(clicks[0], "#19c37d", "grasp");
  if (clicks[1]) marker(clicks[1], "#2f7de1", "place");
}

canvas.addEventListener("click", (ev) => {
  if (!view || view.refused || busy || !ws || ws.readyState !== WebSocket.OPEN) return;
  const r = canvas.getBoundingClientRect();
  const u = (ev.clientX - r.left) * canvas.width / r.width - M;
  const v = (ev.clientY - r.top) * canvas.height / r.height - M;
  clearError();
  clicks.push([u, v]); draw();
  if (clicks.length === 1) { busy = true; ws.send(JSON.stringify({ op: "check", grasp: clicks[0] })); }
  if (clicks.length === 2) { busy = true; $("message").textContent = "the arm is moving…";
                              ws.send(JSON.stringify({ op: "act", grasp: clicks[0], place: clicks[1] })); }
});
$("keep").addEventListener("click", () => { clearError(); ws.send(JSON.stringify({ op: "keep" })); });
$("discard").addEventListener("click", () => { clearError(); clicks = []; ws.send(JSON.stringify({ op: "discard" })); });
connect();
