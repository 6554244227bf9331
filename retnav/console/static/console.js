// retnav console: the live view, its overlays, two plots and the controls. No build step.
"use strict";

const view = document.getElementById("view");
const ctx = view.getContext("2d");
const $ = (id) => document.getElementById(id);
const WINDOW_S = 20;          // the plots' time window (s)
const series = [];            // [{t, height, truthClearance, force}]
let state = null;             // the newest state (paired with the next binary frame)
let pending = null;
window.consoleStats = { frames: 0, lastSeq: -1, phase: null, state: null };

function say(text, isError) {
  const m = $("message");
  m.textContent = text || "";
  m.style.color = isError ? "#ffb347" : "#9fd";
}

async function post(name, body) {
  const r = await fetch(`/api/${name}`, {
    method: "POST", headers: { "Content-Type": "application/json" },
    body: JSON.stringify(body || {}),
  });
  const out = await r.json().catch(() => ({ error: `HTTP ${r.status}` }));
  if (!r.ok) { say(out.error || `refused (HTTP ${r.status})`, true); return null; }
  say("");
  return out;
}

function dot(p, color, r) {
  if (!p) return;
  ctx.beginPath(); ctx.arc(p[0], p[1], r, 0, 2 * Math.PI);
  ctx.strokeStyle = color; ctx.lineWidth = 2; ctx.stroke();
}

function cross(p, color) {
  if (!p) return;
  ctx.strokeStyle = color; ctx.lineWidth = 2; ctx.beginPath();
  ctx.moveTo(p[0] - 7, p[1]); ctx.lineTo(p[0] + 7, p[1]);
  ctx.moveTo(p[0], p[1] - 7); ctx.lineTo(p[0], p[1] + 7); ctx.stroke();
}

function overlays(s) {
  if (s.plan_px && s.plan_px.length > 1) {
    ctx.strokeStyle = "#7CFC00"; ctx.lineWidth = 1.5; ctx.beginPath();
    s.plan_px.forEach((p, i) => (i ? ctx.lineTo(p[0], p[1]) : ctx.moveTo(p[0], p[1])));
    ctx.stroke();
  }
  cross(s.goal_px, "#ff3b3b");
  if (s.rcm_px && s.rcm_px[0] >= 0 && s.rcm_px[0] < view.width && s.rcm_px[1] >= 0 &&
      s.rcm_px[1] < view.height) {  // the RCM estimate, when the incision is in view
    const [u, v] = s.rcm_px; ctx.strokeStyle = "#ffffff"; ctx.lineWidth = 1.5; ctx.beginPath();
    ctx.moveTo(u, v - 7); ctx.lineTo(u + 7, v); ctx.lineTo(u, v + 7); ctx.lineTo(u - 7, v);
    ctx.closePath(); ctx.stroke();
  }
  dot(s.tracked_goal_px, "#ff66ff", 9);
  dot(s.predicted_goal_px, "#ffd400", 5);
  dot(s.tip_px, "#00e5ff", 4);
  ctx.fillStyle = "rgba(0,0,0,0.55)"; ctx.fillRect(0, 0, 300, 22);
  ctx.fillStyle = "#fff"; ctx.font = "13px system-ui";
  const drift = s.truth ? s.truth.eye_offset_mm : null;
  ctx.fillText(`t ${s.t.toFixed(2)} s  ${s.phase}` +
    (drift ? `  eye moved ${drift[0].toFixed(2)}, ${drift[1].toFixed(2)} mm` : ""), 6, 15);
  if (s.rcm_mm) {
    ctx.fillStyle = "rgba(0,0,0,0.55)"; ctx.fillRect(0, 22, 300, 20); ctx.fillStyle = "#fff";
    const r = s.rcm_mm, tr = s.tracked_drift_mm;
    ctx.fillText(`RCM estimate ${r[0].toFixed(2)}, ${r[1].toFixed(2)}, ${r[2].toFixed(2)} mm` +
      (tr ? `  tracked ${tr[0].toFixed(2)}, ${tr[1].toFixed(2)}` : ""), 6, 36);
  }
}

function plot(canvas, key, lines, limit, unit) {
  const c = canvas.getContext("2d"), W = canvas.width, H = canvas.height;
  c.fillStyle = "#1d2127"; c.fillRect(0, 0, W, H);
  if (!series.length) return;
  const t1 = series[series.length - 1].t, t0 = t1 - WINDOW_S;
  let hi = limit ? limit * 1.1 : 0.5;
  for (const s of series) for (const l of lines) if (s[l.key] != null) hi = Math.max(hi, s[l.key]);
  const x = (t) => ((t - t0) / WINDOW_S) * (W - 40) + 35, y = (v) => H - 15 - (v / hi) * (H - 25);
  c.strokeStyle = "#444"; c.fillStyle = "#889"; c.font = "10px system-ui";
  for (let k = 0; k <= 4; k++) {
    const v = (hi * k) / 4; c.beginPath(); c.moveTo(35, y(v)); c.lineTo(W, y(v)); c.stroke();
    c.fillText(v.toFixed(hi < 5 ? 2 : 0), 2, y(v) + 3);
  }
  if (limit) {
    c.setLineDash([6, 4]); c.strokeStyle = "#ff4444"; c.beginPath();
    c.moveTo(35, y(limit)); c.lineTo(W, y(limit)); c.stroke(); c.setLineDash([]);
    c.fillStyle = "#ff6666"; c.fillText(`${limit} ${unit} limit`, W - 90, y(limit) - 3);
  }
  c.fillStyle = "#889"; c.fillText(`-${WINDOW_S} s`, 35, H - 2); c.fillText("now", W - 22, H - 2);
  lines.forEach((l, i) => {
    c.strokeStyle = l.color; c.lineWidth = 1.5; c.beginPath(); let on = false;
    for (const s of series) {
      if (s.t < t0 || s[l.key] == null) { on = false; continue; }
      on ? c.lineTo(x(s.t), y(s[l.key])) : c.moveTo(x(s.t), y(s[l.key])); on = true;
    }
    c.stroke(); c.fillStyle = l.color; c.fillText(l.label, 40 + i * 150, 10);
  });
}

function table(s) {
  const t = s.last_trial, body = $("last-trial").tBodies[0];
  if (!t) { body.textContent = "none yet"; return; }
  const f = (v, d) => (v == null ? "—" : Number(v).toFixed(d));
  const rows = [["trial", t.trial], ["status", t.status], ["reason", t.reason],
    ["XY error (truth)", `${f(t.xy_error_mm, 4)} mm`],
    ["final clearance (truth)", `${f(t.final_clearance_mm, 3)} mm`],
    ["time", `${f(t.time_s, 2)} s`], ["max scleral force", `${f(t.max_scleral_force_mN, 1)} mN`],
    ["retina contact", t.hit ? "yes" : "no"]];
  body.replaceChildren(...rows.map(([k, v]) => {  // text, never markup: reasons are strings
    const tr = document.createElement("tr");
    for (const x of [k, v]) { const td = document.createElement("td"); td.textContent = String(x); tr.appendChild(td); }
    return tr;
  }));
}

function show(s, bitmap) {
  if (s.size && (view.width !== s.size[0] || view.height !== s.size[1])) {
    view.width = s.size[0]; view.height = s.size[1];  // the camera's own size
  }
  ctx.drawImage(bitmap, 0, 0, view.width, view.height);
  overlays(s);
  const ph = $("phase"); ph.textContent = s.phase.replace("_", " "); ph.className = `phase ${s.phase}`;
  $("reason").textContent = s.reason || "";
  $("eye-label").textContent = `${s.eye.kind} eye, seed ${s.eye.seed}, ${s.predictor}, ${s.protocol}`;
  series.push({ t: s.t, height: s.predicted_height_mm ?? null,
    truthClearance: s.truth ? s.truth.clearance_mm : null, force: s.force_mN });
  while (series.length && series[0].t < s.t - WINDOW_S) series.shift();
  if (series.length > 1 && series[series.length - 2].t > s.t) series.splice(0, series.length - 1);
  plot($("clearance-plot"), "height", [
    { key: "height", color: "#ffd400", label: "predicted (network / oracle)" },
    { key: "truthClearance", color: "#00e5ff", label: "clearance (simulator truth)" }], null, "mm");
  plot($("force-plot"), "force", [{ key: "force", color: "#ff9f43", label: "FBG reading" }],
    s.force_limit_mN, "mN");
  table(s);
  $("stats").textContent = `frame ${s.seq}, control period ${s.period_s.toFixed(3)} s` +
    (s.period_wall_ms != null ? `, computed in ${s.period_wall_ms.toFixed(1)} ms` : "") +
    (s.error ? ` — error: ${s.error}` : "");
  window.consoleStats.frames += 1; window.consoleStats.lastSeq = s.seq;
  window.consoleStats.phase = s.phase; window.consoleStats.state = s;
}

function connect() {
  const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
  ws.binaryType = "blob";
  ws.onmessage = async (ev) => {
    if (typeof ev.data === "string") { pending = JSON.parse(ev.data); return; }
    const s = pending; pending = null;
    if (!s) return;
    const bitmap = await createImageBitmap(ev.data);
    state = s; show(s, bitmap);
  };
  ws.onclose = () => { say("connection lost; retrying", true); setTimeout(connect, 1000); };
}

view.addEventListener("click", async (ev) => {
  const r = view.getBoundingClientRect();
  const u = ((ev.clientX - r.left) * view.width) / r.width;
  const v = ((ev.clientY - r.top) * view.height) / r.height;
  const out = await post("click", { u, v });
  if (out) say(`goal (${u.toFixed(0)}, ${v.toFixed(0)}) px: navigating`);
});
$("stop").onclick = () => post("stop");
$("retract").onclick = () => post("retract");
$("resume").onclick = () => post("resume");
$("drift").onclick = () => post("drift");
$("configure").onclick = () => {
  const now = window.consoleStats.state;
  const body = { seed: parseInt($("seed").value, 10) || 0, predictor: $("predictor").value };
  // the eye only when it changes: a new kind brings its own protocol
  if (!now || now.eye.kind !== $("eye").value) body.eye = $("eye").value;
  if ($("predictor-path").value) body.predictor_path = $("predictor-path").value;
  post("configure", body).then((o) => o && say(`a fresh ${o.eye} eye, seed ${o.seed}`));
};
document.addEventListener("keydown", (ev) => {
  if (ev.key === "Escape" || (ev.key === " " && ev.target === document.body)) post("stop");
});
connect();
