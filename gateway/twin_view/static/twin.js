// LP-19 twin view: draws /api/scene once, then every snapshot of /api/events (server-sent events).
// Metres -> SVG user units: X = (x - x_min) * k, Y = (y_max - y) * k, with k = scene.px_per_m; the mapping is
// published on the <svg> as data-px-per-m, data-x-min-m, data-y-max-m so that a test reads positions back.
"use strict";

const NS = "http://www.w3.org/2000/svg";
const token = new URLSearchParams(location.search).get("token");
const q = token ? "?token=" + encodeURIComponent(token) : "";
const $ = (id) => document.getElementById(id);
const twin = { scene: null, last: null, received: 0, seqs: [], frameDelaysMs: [], statusDelaysMs: [],
               faultShownAt: {}, samples: [], lastStatusWall: null, errors: 0 };
window.twin = twin;

let K = 60, X0 = 0, Y1 = 0;
const X = (x) => +((x - X0) * K).toFixed(2);
const Y = (y) => +((Y1 - y) * K).toFixed(2);
const pts = (list) => list.map((p) => X(p[0]) + "," + Y(p[1])).join(" ");

function attrs(el, a) { for (const k in a) el.setAttribute(k, a[k]); return el; }
function node(tag, a, parent) { const el = attrs(document.createElementNS(NS, tag), a); parent.appendChild(el); return el; }
function setLine(el, p, r) { attrs(el, { x1: X(p[0]), y1: Y(p[1]), x2: X(r[0]), y2: Y(r[1]) }); }
function text(id, s) { const el = $(id); if (el.textContent !== s) el.textContent = s; }
function fmt(v, d, unit) { return v === null || v === undefined ? "-" : v.toFixed(d) + (unit || ""); }

function setupScene(sc) {
  twin.scene = sc;
  K = sc.px_per_m; X0 = sc.x_min_m; Y1 = sc.y_max_m;
  const svg = $("crane");
  const w = (sc.x_max_m - sc.x_min_m) * K, h = (sc.y_max_m - sc.y_min_m) * K;
  attrs(svg, { viewBox: `0 0 ${w} ${h}`, "data-px-per-m": K, "data-x-min-m": X0, "data-y-max-m": Y1 });
  const grid = $("grid");
  for (let x = Math.ceil(sc.x_min_m); x <= sc.x_max_m; x++) {
    node("line", { class: "grid-line", x1: X(x), x2: X(x), y1: 0, y2: h }, grid);
    node("text", { class: "grid-label", x: X(x) + 2, y: h - 3 }, grid).textContent = x + " m";
  }
  for (let y = Math.ceil(sc.y_min_m) + 1; y <= sc.y_max_m; y++) {
    node("line", { class: "grid-line", x1: 0, x2: w, y1: Y(y), y2: Y(y) }, grid);
    node("text", { class: "grid-label", x: 2, y: Y(y) - 2 }, grid).textContent = y + " m";
  }
  attrs($("workspace"), { points: pts(sc.workspace) });
  attrs($("carrier"), { points: pts(sc.carrier) });
  const [lo, hi] = sc.height_band_m;
  const yTop = hi === null ? sc.y_max_m : hi, yBot = lo === null ? sc.y_min_m : lo;
  attrs($("band"), { x: X(sc.reach_m[0]), y: Y(yTop), width: (sc.reach_m[1] - sc.reach_m[0]) * K,
                     height: (yTop - yBot) * K });
  setLine($("reach-min"), [sc.reach_m[0], yBot - 0.3], [sc.reach_m[0], yTop + 0.3]);
  setLine($("reach-max"), [sc.reach_m[1], yBot - 0.3], [sc.reach_m[1], yTop + 0.3]);
  attrs($("reach-min-label"), { x: X(sc.reach_m[0]) + 3, y: Y(yBot - 0.55) }).textContent = `min reach ${sc.reach_m[0]} m`;
  attrs($("reach-max-label"), { x: X(sc.reach_m[1]) - 3, y: Y(yBot - 0.55), "text-anchor": "end" }).textContent = `max reach ${sc.reach_m[1]} m`;
  attrs($("scale-label"), { x: w - 150, y: 14 }).textContent = `to scale: 1 m = ${K} units`;
  const cyl = $("cylinders");
  for (const name of sc.cylinders) {
    node("line", { id: `bracket-base-${name}`, class: "bracket" }, cyl);
    node("line", { id: `bracket-rod-${name}`, class: "bracket" }, cyl);
    node("line", { id: `barrel-${name}`, class: "barrel" }, cyl);
    node("line", { id: `rod-${name}`, class: "rod" }, cyl);
    node("circle", { id: `pin-${name}`, class: "cyl-pin", r: 3 }, cyl);
  }
  text("machine", sc.machine);
  for (const id of ["plot-vel", "plot-acc", "plot-spool", "plot-cap"]) attrs($(id), { viewBox: "0 0 400 110", preserveAspectRatio: "none" });
}

function drawCrane(s) {
  const L = s.linkage, svg = $("crane");
  svg.dataset.seq = s.seq;
  const vis = (el, on) => el.setAttribute("visibility", on ? "visible" : "hidden");
  for (const id of ["boom", "arm", "head", "o1", "b", "cgd-sensor"]) vis($(id), !!L);
  if (L) {
    setLine($("boom"), L.o1, L.b);
    setLine($("arm"), L.b, L.a);
    attrs($("o1"), { cx: X(L.o1[0]), cy: Y(L.o1[1]) });
    attrs($("b"), { cx: X(L.b[0]), cy: Y(L.b[1]) });
    attrs($("head"), { points: pts(L.head) });
    attrs($("cgd-sensor"), { cx: X(L.a[0]), cy: Y(L.a[1]), "data-x-m": L.a[0], "data-y-m": L.a[1] });
    for (const c of L.cylinders) {
      setLine($(`bracket-base-${c.name}`), c.base_foot, c.base);
      setLine($(`bracket-rod-${c.name}`), c.rod_foot, c.rod_end);
      setLine($(`barrel-${c.name}`), c.base, c.barrel_end);
      setLine($(`rod-${c.name}`), c.barrel_end, c.rod_end);
      attrs($(`pin-${c.name}`), { cx: X(c.base[0]), cy: Y(c.base[1]) });
    }
  }
  const est = $("cgd-est");
  vis(est, s.cgd_x_m !== null);
  if (s.cgd_x_m !== null) attrs(est, { cx: X(s.cgd_x_m), cy: Y(s.cgd_y_m), "data-x-m": s.cgd_x_m, "data-y-m": s.cgd_y_m });
  attrs($("trail"), { points: pts(s.trail) });
  const hl = $("held-line");
  vis(hl, !!s.held_line);
  if (s.held_line) {
    const l = s.held_line, r = 14;
    setLine(hl, [l.x0_m - r * l.ux, l.y0_m - r * l.uy], [l.x0_m + r * l.ux, l.y0_m + r * l.uy]);
  }
}

function drawPanel(s) {
  const box = $("state-box");
  box.className = "box " + (s.state || "");
  text("state", s.state || "no status");
  text("state-text", s.state_text || "");
  text("mode", s.mode ? s.mode.toLowerCase() : "-");
  text("speed-mode", s.speed_mode ? `${s.speed_mode.toLowerCase()} (${s.speed_mode_m_s} m/s)` : "-");
  text("cap", s.speed_cap === null ? "-" : `${(s.speed_cap * 100).toFixed(0)} %`);
  text("cgd", s.cgd_x_m === null ? "no estimate" : `x ${s.cgd_x_m.toFixed(3)} m  y ${s.cgd_y_m.toFixed(3)} m`);
  text("cgd-raw", s.sensor_cgd_x_m === null ? "-" : `x ${s.sensor_cgd_x_m.toFixed(3)} m  y ${s.sensor_cgd_y_m.toFixed(3)} m`);
  text("disagree", s.pose_disagreement_m === null ? "-" : `${(s.pose_disagreement_m * 1000).toFixed(1)} mm`);
  text("rods", s.extension_m.map((e) => (e === null ? "-" : (e * 1000).toFixed(1))).join(" / "));
  text("stick", s.joystick ? `x ${s.joystick.x.toFixed(2)} y ${s.joystick.y.toFixed(2)} buttons ${s.joystick.buttons.join("")}` : "-");
  const rec = $("recommendation");
  rec.className = "box" + (s.recommendation === "FAULT" ? " fault" : s.recommendation && s.recommendation !== "NONE" ? " advice" : "");
  text("recommendation", s.recommendation_text || "-");
  const flags = $("flags");
  const fk = s.flags.join(",");
  if (flags.dataset.key !== fk) {
    flags.dataset.key = fk;
    flags.replaceChildren(...(s.flags.length ? s.flags.map((f, i) => {
      const li = document.createElement("li"); li.className = "on"; li.dataset.flag = f;
      li.textContent = s.flags_text[i]; return li;
    }) : [Object.assign(document.createElement("li"), { className: "dim", textContent: "none" })]));
  }
  drawFaults(s);
  text("lamps", s.lamps ? `amber ${s.lamps.amber ? "on" : "off"}, red ${s.lamps.red ? "on" : "off"}` : "");
  text("rates", Object.entries(s.frame_rates).map(([k, v]) => `${k} ${v.toFixed(0)}/s`).join(" · ") +
       (Object.keys(s.rejected).length ? " · rejected " + JSON.stringify(s.rejected) : ""));
  const src = s.source || {};
  if (src.kind === "replay") {
    $("replay").hidden = false;
    text("source", `replay ${src.log}${src.ended ? " (end)" : src.paused ? " (paused)" : ""}`);
    text("play", src.paused ? "play" : "pause");
    const seek = $("seek");
    seek.max = src.duration_s;
    if (document.activeElement !== seek) seek.value = src.t_s;
    text("clock", `${src.t_s.toFixed(1)} / ${src.duration_s.toFixed(1)} s`);
    const sp = $("speed");
    if (document.activeElement !== sp && +sp.value !== src.speed) sp.value = String(src.speed);
  } else if (src.kind === "live") {
    text("source", `live: ${src.bus}`);
  } else if (src.kind === "bench") {
    text("source", "gateway bench (real time)");
  }
}

function drawFaults(s) {
  const ul = $("faults"), now = Date.now();
  const key = s.active_faults.map((f) => `${f.spn}/${f.fmi}`).join(",");
  if (ul.dataset.key === key) return;
  ul.dataset.key = key;
  if (!s.active_faults.length) {
    ul.replaceChildren(Object.assign(document.createElement("li"), { className: "dim", textContent: "none" }));
    return;
  }
  ul.replaceChildren(...s.active_faults.map((f) => {
    const k = `${f.spn}/${f.fmi}`;
    if (!(k in twin.faultShownAt)) twin.faultShownAt[k] = now;
    const li = document.createElement("li");
    li.className = "fault";
    Object.assign(li.dataset, { spn: f.spn, fmi: f.fmi, name: f.name, shownAt: twin.faultShownAt[k] });
    const head = document.createElement("div");
    head.append(Object.assign(document.createElement("b"), { textContent: f.name }), " ",
                Object.assign(document.createElement("span"), { className: "code", textContent: `SPN ${f.spn} FMI ${f.fmi} ×${f.occurrence}` }));
    const what = Object.assign(document.createElement("div"), { className: "text", textContent: f.text });
    const how = Object.assign(document.createElement("div"), { className: "recovery", textContent: "recovers when: " + f.recovery });
    li.append(head, what, how);
    return li;
  }));
  for (const k of Object.keys(twin.faultShownAt)) if (!key.split(",").includes(k)) delete twin.faultShownAt[k];
}

const PLOT_PERIOD_MS = 200;  // the plots redraw at 5 Hz (the crane and the panel at every update)
const PLOTS = [
  { id: "plot-vel", key: "rod_velocity_m_s", series: 3, range: () => { const m = Math.max(...twin.scene.rod_velocity_limit_m_s) * 1.2; return [-m, m]; },
    limits: () => twin.scene.rod_velocity_limit_m_s.flatMap((v) => [v, -v]) },
  { id: "plot-acc", key: "rod_accel_m_s2", series: 3, range: () => [-0.4, 0.4],
    limits: () => twin.scene.rod_accel_limit_m_s2.flatMap((v) => [v, -v]) },
  { id: "plot-spool", key: "spool_permille", series: 3, range: () => [-1000, 1000], limits: () => [] },
  { id: "plot-cap", key: "speed_cap", series: 1, range: () => [0, 1.05], limits: () => [], colour: 3 },
];

function drawPlots() {
  const S = twin.samples;
  if (!twin.scene || !S.length) return;
  const t1 = S[S.length - 1].t_s, t0 = t1 - twin.scene.plot_s;
  for (const p of PLOTS) {
    const svg = $(p.id), [lo, hi] = p.range();
    const px = (t) => ((t - t0) / (t1 - t0 || 1)) * 400, py = (v) => 110 - ((Math.max(lo, Math.min(hi, v)) - lo) / (hi - lo)) * 110;
    if (!svg.dataset.ready) {
      svg.dataset.ready = "1";
      node("line", { class: "zero", x1: 0, x2: 400, y1: py(0), y2: py(0) }, svg);
      for (const v of [...new Set(p.limits())]) node("line", { class: "limit", x1: 0, x2: 400, y1: py(v), y2: py(v) }, svg);
      for (let i = 0; i < p.series; i++) node("polyline", { class: `series c${p.colour ?? i}`, "data-series": i }, svg);
    }
    const lines = svg.querySelectorAll("polyline");
    for (let i = 0; i < p.series; i++) {
      const out = [];
      for (const s of S) {
        const v = p.series === 1 ? s[p.key] : s[p.key][i];
        if (v !== null && v !== undefined) out.push(px(s.t_s).toFixed(1) + "," + py(v).toFixed(1));
      }
      lines[i].setAttribute("points", out.join(" "));
    }
  }
}

function addSample(s) {
  const S = twin.samples, smp = s.sample;
  if (!smp) return;
  if (S.length && smp.t_s < S[S.length - 1].t_s - 0.5) { S.length = 0; loadHistory(); }
  if (!S.length || smp.t_s > S[S.length - 1].t_s) S.push(smp);
  const cut = smp.t_s - twin.scene.history_s;
  while (S.length && S[0].t_s < cut) S.shift();
}

function onState(s) {
  twin.received++;
  twin.last = s;
  twin.seqs.push(s.seq);
  if (twin.seqs.length > 2000) twin.seqs.shift();
  drawCrane(s);
  drawPanel(s);
  addSample(s);
  const now_ms = performance.now();
  if (!(now_ms - (twin.plotsAt || 0) < PLOT_PERIOD_MS)) { twin.plotsAt = now_ms; drawPlots(); }
  const now = Date.now() / 1000;
  if (s.frame_wall_s !== null) { twin.frameDelaysMs.push((now - s.frame_wall_s) * 1000); if (twin.frameDelaysMs.length > 5000) twin.frameDelaysMs.shift(); }
  if (s.status_wall_s !== null && s.status_wall_s !== twin.lastStatusWall) {
    twin.lastStatusWall = s.status_wall_s;
    twin.statusDelaysMs.push((now - s.status_wall_s) * 1000);
    if (twin.statusDelaysMs.length > 5000) twin.statusDelaysMs.shift();
  }
}

function loadHistory() {
  fetch("api/history" + q).then((r) => r.json()).then((h) => {
    const S = twin.samples, first = S.length ? S[0].t_s : Infinity;
    S.unshift(...h.samples.filter((s) => s.t_s < first));
    drawPlots();
  }).catch(() => {});
}

function control(body) {
  fetch("api/replay" + q, { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) })
    .catch(() => {});
}

function connect() {
  const es = new EventSource("api/events" + q);
  es.addEventListener("open", () => { $("link").className = "ok"; text("link", "live stream"); });
  es.addEventListener("error", () => { twin.errors++; $("link").className = "bad"; text("link", "stream lost, retrying…"); });
  es.addEventListener("state", (ev) => {
    try { onState(JSON.parse(ev.data)); } catch (e) { twin.errors++; console.error(e); }
  });
  twin.source = es;
}

function start() {
  $("play").addEventListener("click", () => control({ action: twin.last && twin.last.source.paused ? "play" : "pause" }));
  $("speed").addEventListener("change", (e) => control({ action: "speed", speed: +e.target.value }));
  $("seek").addEventListener("change", (e) => control({ action: "seek", t_s: +e.target.value }));
  fetch("api/scene" + q).then((r) => r.json()).then((sc) => { setupScene(sc); loadHistory(); connect(); })
    .catch((e) => { text("link", "cannot load the scene: " + e); });
}

document.addEventListener("DOMContentLoaded", start);
