// nanompc workspace: live SEM view, drawing of path and restricted zones, run/stop, review.
// Plain browser JavaScript, no dependencies. Geometry is kept in the stage frame [µm]; the
// live frame's calibration (origin_um, scale_um_per_px) maps it to image pixels.
"use strict";
(() => {
  const $ = (id) => document.getElementById(id);
  const token = new URLSearchParams(location.search).get("token");
  const withToken = (p) => token ? p + (p.includes("?") ? "&" : "?") + "token=" + encodeURIComponent(token) : p;
  const canvas = $("live");
  const ctx = canvas.getContext("2d");

  // --- state -------------------------------------------------------------------------------
  const S = {
    ws: null, controller: false, frame: null, meta: null, pendingMeta: null, frames: 0,
    zoom: 1, pan: [0, 0], fitted: false,
    points: [], zones: [], proposals: [], undo: [],
    drag: null, cursorUm: null, idleTip: null,
    run: null, steps: [], limits: null, defaults: null, plotData: {},
  };

  // --- coordinates -------------------------------------------------------------------------
  const cal = () => S.meta || { origin_um: [-305, -230], scale_um_per_px: 1, width_px: 610, height_px: 460 };
  // Image coordinates: pixel i of the frame is drawn over [i, i + 1); the calibration's
  // origin_um is the stage position of the centre of pixel (0, 0), i.e. of image point 0.5.
  const umToImg = (p) => { const c = cal(); return [(p[0] - c.origin_um[0]) / c.scale_um_per_px + 0.5, (p[1] - c.origin_um[1]) / c.scale_um_per_px + 0.5]; };
  const imgToUm = (q) => { const c = cal(); return [c.origin_um[0] + (q[0] - 0.5) * c.scale_um_per_px, c.origin_um[1] + (q[1] - 0.5) * c.scale_um_per_px]; };
  const imgToScreen = (q) => [q[0] * S.zoom + S.pan[0], q[1] * S.zoom + S.pan[1]];
  const screenToImg = (s) => [(s[0] - S.pan[0]) / S.zoom, (s[1] - S.pan[1]) / S.zoom];
  const umToScreen = (p) => imgToScreen(umToImg(p));
  const screenToUm = (s) => imgToUm(screenToImg(s));
  const umPerScreenPx = () => cal().scale_um_per_px / S.zoom;
  const round3 = (x) => Math.round(x * 1000) / 1000;
  const fmt = (x, d = 1) => (x === null || x === undefined || !isFinite(x)) ? "–" : x.toFixed(d);

  function fitView() {
    const c = cal();
    S.zoom = Math.min(canvas.width / c.width_px, canvas.height / c.height_px);
    S.pan = [(canvas.width - c.width_px * S.zoom) / 2, (canvas.height - c.height_px * S.zoom) / 2];
    draw();
  }

  // --- drawing -----------------------------------------------------------------------------
  function circle(cx, cy, r, stroke, dash, width = 1.5) {
    ctx.beginPath(); ctx.setLineDash(dash || []); ctx.strokeStyle = stroke; ctx.lineWidth = width;
    ctx.arc(cx, cy, Math.max(r, 0.5), 0, 2 * Math.PI); ctx.stroke(); ctx.setLineDash([]);
  }

  // The engine's smooth path (`Path::smooth`, src/geometry/path.rs): consecutive duplicates
  // dropped, phantom end points by reflection, one centripetal Catmull–Rom segment (α = 0.5)
  // per pair of points, each sampled at least every SAMPLE_STEP_UM of chord. The samples lie
  // on the engine's curve (it resamples the same curve at uniform arclength).
  const SAMPLE_STEP_UM = 0.5;
  const sub2 = (a, b) => [a[0] - b[0], a[1] - b[1]];
  const dist = (a, b) => Math.hypot(a[0] - b[0], a[1] - b[1]);
  function catmullRom(p0, p1, p2, p3, u) {
    const knot = (a, b) => Math.max(Math.sqrt(dist(a, b)), 1e-9);
    const t0 = 0, t1 = t0 + knot(p0, p1), t2 = t1 + knot(p1, p2), t3 = t2 + knot(p2, p3);
    const t = t1 + u * (t2 - t1);
    const lerp = (a, b, ta, tb) => { const w = (t - ta) / (tb - ta); return [a[0] * (1 - w) + b[0] * w, a[1] * (1 - w) + b[1] * w]; };
    const a1 = lerp(p0, p1, t0, t1), a2 = lerp(p1, p2, t1, t2), a3 = lerp(p2, p3, t2, t3);
    return lerp(lerp(a1, a2, t0, t2), lerp(a2, a3, t1, t3), t1, t2);
  }
  function smoothPath(points) {
    const P = [];
    for (const p of points) if (!P.length || dist(p, P[P.length - 1]) > 1e-9) P.push(p);
    if (P.length < 2) return P;
    const m = P.length;
    const ext = (i) => i < 0 ? sub2([2 * P[0][0], 2 * P[0][1]], P[1])
      : i >= m ? sub2([2 * P[m - 1][0], 2 * P[m - 1][1]], P[m - 2]) : P[i];
    const out = [];
    for (let seg = 0; seg < m - 1; seg++) {
      const [p0, p1, p2, p3] = [ext(seg - 1), ext(seg), ext(seg + 1), ext(seg + 2)];
      const n = Math.max(1, Math.ceil(dist(p2, p1) / SAMPLE_STEP_UM));
      for (let i = seg === 0 ? 0 : 1; i <= n; i++) out.push(catmullRom(p0, p1, p2, p3, i / n));
    }
    return out;
  }
  const pathPreview = () => (S.points.length >= 2 && $("smooth").checked) ? smoothPath(S.points) : S.points;

  function polyline(pts, stroke, width, dash) {
    if (pts.length < 2) return;
    ctx.beginPath(); ctx.setLineDash(dash || []); ctx.strokeStyle = stroke; ctx.lineWidth = width;
    pts.forEach((p, i) => { const s = umToScreen(p); i ? ctx.lineTo(s[0], s[1]) : ctx.moveTo(s[0], s[1]); });
    ctx.stroke(); ctx.setLineDash([]);
  }

  function scaleBar() {
    // A round length close to 120 screen pixels.
    const target = 120 * umPerScreenPx();
    const pow = Math.pow(10, Math.floor(Math.log10(target)));
    const len = [1, 2, 5, 10].map((m) => m * pow).filter((v) => v <= target).pop() || pow;
    const px = len / umPerScreenPx();
    const x = canvas.width - px - 20, y = canvas.height - 22;
    ctx.fillStyle = "rgba(0,0,0,.55)"; ctx.fillRect(x - 8, y - 18, px + 16, 30);
    ctx.fillStyle = "#fff"; ctx.fillRect(x, y, px, 4);
    ctx.font = "12px sans-serif"; ctx.textAlign = "center"; ctx.fillText(len + " µm", x + px / 2, y - 5);
    ctx.textAlign = "left";
  }

  function draw() {
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    ctx.fillStyle = "#000"; ctx.fillRect(0, 0, canvas.width, canvas.height);
    if (S.frame) {
      ctx.imageSmoothingEnabled = S.zoom < 2;
      const c = cal();
      ctx.drawImage(S.frame, S.pan[0], S.pan[1], c.width_px * S.zoom, c.height_px * S.zoom);
    }
    const k = 1 / umPerScreenPx();
    // Stage axes at the origin (the probe's start).
    const o = umToScreen([0, 0]);
    ctx.strokeStyle = "rgba(255,255,255,.25)"; ctx.lineWidth = 1;
    ctx.beginPath(); ctx.moveTo(o[0] - 12, o[1]); ctx.lineTo(o[0] + 30, o[1]); ctx.moveTo(o[0], o[1] - 12); ctx.lineTo(o[0], o[1] + 30); ctx.stroke();
    // Proposed zones (dotted), zones (r_c solid, r_s dashed).
    for (const z of S.proposals) { const s = umToScreen(z.center_um); circle(s[0], s[1], z.r_c_um * k, "#6ec6ff", [2, 3]); }
    S.zones.forEach((z, i) => {
      const s = umToScreen(z.center_um);
      circle(s[0], s[1], z.r_c_um * k, "#ff5252", null, 2);
      circle(s[0], s[1], z.r_s_um * k, "#ffab40", [6, 4]);
      ctx.fillStyle = "#ffab40"; ctx.font = "12px sans-serif";
      ctx.fillText("Z" + (i + 1) + " r_s " + fmt(z.r_s_um), s[0] + z.r_s_um * k + 3, s[1]);
    });
    // Path.
    polyline(pathPreview(), "#00e676", 2);
    S.points.forEach((p, i) => {
      const s = umToScreen(p);
      ctx.fillStyle = i === 0 ? "#00e676" : "#b9f6ca"; ctx.beginPath(); ctx.arc(s[0], s[1], 5, 0, 2 * Math.PI); ctx.fill();
      ctx.fillStyle = "#fff"; ctx.font = "11px sans-serif"; ctx.fillText(String(i + 1), s[0] + 6, s[1] - 6);
    });
    // Trajectory of the run: measured (estimate) and true.
    const est = S.steps.filter((r) => r.x_um !== null).map((r) => [r.x_um, r.y_um]);
    const tru = S.steps.filter((r) => r.x_true_um !== null).map((r) => [r.x_true_um, r.y_true_um]);
    polyline(tru, "#ffd740", 2);
    polyline(est, "#40c4ff", 1.5, [4, 3]);
    // Localized tip.
    const tip = S.meta && S.meta.tip;
    if (tip) {
      const s = imgToScreen([tip.x_px + 0.5, tip.y_px + 0.5]);
      const col = tip.lost ? "#ff1744" : "#00e5ff";
      circle(s[0], s[1], 9, col, null, 2);
      ctx.strokeStyle = col; ctx.beginPath(); ctx.moveTo(s[0] - 14, s[1]); ctx.lineTo(s[0] + 14, s[1]); ctx.moveTo(s[0], s[1] - 14); ctx.lineTo(s[0], s[1] + 14); ctx.stroke();
      ctx.fillStyle = col; ctx.font = "12px sans-serif";
      ctx.fillText((tip.lost ? "LOST " : "") + "score " + tip.score.toFixed(2), s[0] + 12, s[1] + 22);
    }
    scaleBar();
  }

  // --- shapes list and undo ----------------------------------------------------------------
  function snapshot() { S.undo.push(JSON.stringify({ p: S.points, z: S.zones })); if (S.undo.length > 200) S.undo.shift(); }
  function undo() { const u = S.undo.pop(); if (!u) return; const o = JSON.parse(u); S.points = o.p; S.zones = o.z; changed(); }
  function changed() {
    const lines = S.points.map((p, i) => `P${i + 1}  x ${fmt(p[0], 1)}  y ${fmt(p[1], 1)} µm`);
    S.zones.forEach((z, i) => lines.push(`Z${i + 1}  c (${fmt(z.center_um[0])}, ${fmt(z.center_um[1])})  r_c ${fmt(z.r_c_um)}  r_s ${fmt(z.r_s_um)} µm`));
    $("shapes").textContent = lines.join("\n") || "nothing drawn (stage frame, µm)";
    document.body.dataset.points = S.points.length;
    document.body.dataset.zones = S.zones.length;
    draw();
  }
  const margin = () => Math.max(0.5, parseFloat($("margin").value) || 2);
  const mode = () => document.querySelector("input[name=mode]:checked").value;

  // --- mouse -------------------------------------------------------------------------------
  // Canvas pixels of a mouse event: the drawing fills the content box (inside the border).
  const evPos = (e) => {
    const r = canvas.getBoundingClientRect();
    return [(e.clientX - r.left - canvas.clientLeft) * canvas.width / canvas.clientWidth,
      (e.clientY - r.top - canvas.clientTop) * canvas.height / canvas.clientHeight];
  };
  const near = (a, b, px) => Math.hypot(a[0] - b[0], a[1] - b[1]) <= px;

  canvas.addEventListener("contextmenu", (e) => e.preventDefault());
  canvas.addEventListener("mousedown", (e) => {
    canvas.focus();
    S.pointer = { down: [e.clientX, e.clientY], up: null };
    const s = evPos(e), um = screenToUm(s);
    if (e.button === 2 || e.button === 1 || mode() === "pan") { S.drag = { kind: "pan", last: s }; return; }
    if (e.button !== 0) return;
    if (mode() === "path") {
      const i = S.points.findIndex((p) => near(umToScreen(p), s, 7));
      snapshot();
      if (i >= 0) S.drag = { kind: "point", i };
      else { S.points.push([round3(um[0]), round3(um[1])]); S.drag = { kind: "point", i: S.points.length - 1 }; }
    } else if (mode() === "zone") {
      const i = S.zones.findIndex((z) => near(umToScreen(z.center_um), s, 7));
      snapshot();
      if (i >= 0) S.drag = { kind: "zone-move", i };
      else {
        S.zones.push({ center_um: [round3(um[0]), round3(um[1])], r_c_um: 0, r_s_um: margin() });
        S.drag = { kind: "zone-radius", i: S.zones.length - 1 };
      }
    }
    changed();
  });
  window.addEventListener("mousemove", (e) => {
    const s = evPos(e), um = screenToUm(s);
    S.cursorUm = um;
    $("cursor").textContent = `cursor: x ${fmt(um[0])} y ${fmt(um[1])} µm (stage)`;
    const d = S.drag;
    if (!d) return;
    if (d.kind === "pan") { S.pan[0] += s[0] - d.last[0]; S.pan[1] += s[1] - d.last[1]; d.last = s; draw(); return; }
    if (d.kind === "point") S.points[d.i] = [round3(um[0]), round3(um[1])];
    if (d.kind === "zone-move") S.zones[d.i].center_um = [round3(um[0]), round3(um[1])];
    if (d.kind === "zone-radius") {
      const z = S.zones[d.i];
      z.r_c_um = round3(Math.hypot(um[0] - z.center_um[0], um[1] - z.center_um[1]));
      z.r_s_um = round3(z.r_c_um + margin());
    }
    changed();
  });
  window.addEventListener("mouseup", (e) => {
    if (S.pointer) S.pointer.up = [e.clientX, e.clientY];
    const d = S.drag; S.drag = null;
    if (d && d.kind === "zone-radius" && S.zones[d.i].r_c_um < 1) { S.zones.splice(d.i, 1); S.undo.pop(); changed(); }
  });
  canvas.addEventListener("wheel", (e) => {
    e.preventDefault();
    S.wheelAt = [e.clientX, e.clientY];
    const s = evPos(e), q = screenToImg(s);
    S.zoom = Math.min(20, Math.max(0.2, S.zoom * (e.deltaY < 0 ? 1.15 : 1 / 1.15)));
    S.pan = [s[0] - q[0] * S.zoom, s[1] - q[1] * S.zoom];
    draw();
  }, { passive: false });
  window.addEventListener("keydown", (e) => {
    if (e.key === "Escape") { stop(); e.preventDefault(); }
    if ((e.ctrlKey || e.metaKey) && e.key === "z") { undo(); e.preventDefault(); }
  });

  $("undo").onclick = undo;
  $("clear").onclick = () => { snapshot(); S.points = []; S.zones = []; S.steps = []; changed(); };
  $("fit").onclick = fitView;
  $("smooth").onchange = draw;
  $("detect").onclick = async () => {
    const r = await fetch(withToken("/api/detect"));
    const j = await r.json();
    if (!r.ok) return say(j.error || r.statusText, true);
    S.proposals = j.zones;
    const box = $("proposals"); box.textContent = "";
    j.zones.forEach((z, i) => {
      const b = document.createElement("button");
      b.textContent = `accept (${fmt(z.center_um[0])}, ${fmt(z.center_um[1])}) r_c ${fmt(z.r_c_um)}`;
      b.className = "accept";
      b.onclick = () => {
        snapshot();
        S.zones.push({ center_um: z.center_um.map(round3), r_c_um: round3(z.r_c_um), r_s_um: round3(z.r_c_um + margin()) });
        S.proposals = S.proposals.filter((p) => p !== z); b.remove(); changed();
      };
      box.appendChild(b);
    });
    if (!j.zones.length) box.textContent = "no objects found";
    draw();
  };

  // --- run ---------------------------------------------------------------------------------
  function say(msg, err) { $("message").textContent = msg; $("message").className = "mono" + (err ? " err" : ""); }
  function plan() {
    const num = (id) => parseFloat($(id).value);
    return {
      points_um: S.points, smooth: $("smooth").checked, zones: S.zones,
      desired_speed_um_s: num("vd"), horizon_steps: parseInt($("horizon").value, 10),
      th_min_s: num("thmin"), th_max_s: num("thmax"), avoidance_side: $("side").value,
      bypass_axis_off: $("bypass").checked, sensor: $("sensor").value,
      scan_mode: parseInt($("scan").value, 10), speed: $("speed").value,
    };
  }
  // The run fields and the plan keys they hold; the server's `defaults` (hello, /api/status)
  // fill them: the page keeps no copy of the controller's defaults.
  const FIELDS = [
    ["vd", "desired_speed_um_s"], ["horizon", "horizon_steps"], ["thmin", "th_min_s"], ["thmax", "th_max_s"],
    ["side", "avoidance_side"], ["bypass", "bypass_axis_off"], ["sensor", "sensor"], ["scan", "scan_mode"], ["speed", "speed"],
  ];
  function applyDefaults(d) {
    for (const [id, key] of FIELDS) {
      if (d[key] === undefined || d[key] === null) continue;
      const el = $(id);
      if (el.type === "checkbox") el.checked = !!d[key]; else el.value = String(d[key]);
    }
  }
  function send(obj) { if (S.ws && S.ws.readyState === 1) S.ws.send(JSON.stringify(obj)); else say("not connected", true); }
  function stop() { if (S.run) send({ type: "stop" }); }
  // A trial starts where the tip stands. A path whose first point is farther than this from
  // the tip's measured position is not found from there (on hardware the run ends at once as
  // `stalled`): Start asks first and offers to begin the path at the tip.
  const TIP_START_WARN_UM = 5;
  function startGap() {
    const t = S.idleTip;
    if (!t || !S.points.length) return null;
    const tip = [t.x_um, t.y_um], d = dist(S.points[0], tip);
    return d > TIP_START_WARN_UM ? { d, tip } : null;
  }
  function showStartWarning(g) {
    $("startwarn").hidden = !g;
    document.body.dataset.startWarning = g ? fmt(g.d) : "";
    if (g) $("startwarntext").textContent = `P1 is ${fmt(g.d)} µm from the tip (measured at (${fmt(g.tip[0])}, ${fmt(g.tip[1])}) µm). ` +
      `A trial starts where the tip is; farther than ${TIP_START_WARN_UM} µm from the path's start it does not find the path (on hardware it ends at once as stalled).`;
  }
  function begin() { showStartWarning(null); S.steps = []; send({ type: "start", plan: plan() }); }
  $("start").onclick = () => {
    if (S.points.length < 2) return say("draw at least two path points", true);
    const g = startGap();
    if (g) return showStartWarning(g);
    begin();
  };
  $("fromtip").onclick = () => {
    const g = startGap();
    if (g) { snapshot(); S.points.unshift([round3(g.tip[0]), round3(g.tip[1])]); changed(); }
    begin();
  };
  $("anyway").onclick = begin;
  $("cancelstart").onclick = () => showStartWarning(null);
  $("stop").onclick = stop;
  $("claim").onclick = () => send({ type: "claim" });

  function setRole(controller) {
    S.controller = controller;
    $("role").textContent = controller ? "controlling" : "view only";
    $("role").className = "badge " + (controller ? "ok" : "warn");
    $("claim").hidden = controller;
    $("start").disabled = !controller || !!S.run;
    $("stop").disabled = !controller || !S.run;
  }
  function setRun(run) {
    S.run = run;
    document.body.dataset.runState = run ? "running" : (document.body.dataset.runState === "idle" ? "idle" : "finished");
    if (run) { document.body.dataset.runId = run.run_id; S.limits = run.limits; }
    $("runinfo").textContent = run ? "running " + run.run_id : "";
    setRole(S.controller);
  }

  // The end of a run replaces the last step's drive values: outcome, reason (table `trials`)
  // and the axes stopped.
  async function showEnd(m) {
    const outcome = (m.outcomes || []).join(", ") || m.status;
    let reasons = [];
    try {
      const r = await fetch(withToken("/api/runs/" + encodeURIComponent(m.run_id)));
      if (r.ok) reasons = (await r.json()).trials.map((t) => t.reason).filter((x) => x);
    } catch (e) { /* the reason stays unknown */ }
    // A new run may have started while the reasons were fetched: its display wins.
    if (S.run) return;
    const reason = reasons.join("; ") || m.error || (outcome === "completed" ? "end of the path reached" : "–");
    const last = S.steps[S.steps.length - 1];
    const ok = outcome === "completed";
    $("stepinfo").textContent = `${ok ? "ENDED" : "STOPPED"}: run ${m.run_id} ${outcome.toUpperCase()}, all axes stopped\nreason: ${reason}` +
      (last ? `\nlast step k ${last.k}  t ${fmt(last.t_s)} s  est (${fmt(last.x_um)}, ${fmt(last.y_um)}) µm` : "");
    $("stepinfo").className = "mono ended " + (ok ? "ok" : "bad");
    document.body.dataset.reason = reason;
    document.body.dataset.ended = m.run_id;
  }

  // --- live plots --------------------------------------------------------------------------
  function plot(cv, series, hlines, label) {
    S.plotData[cv.id] = { label, series: series.map((x) => x.v), hlines: hlines.map((h) => h.v) };
    const g = cv.getContext("2d"), W = cv.width, H = cv.height, L = 34, B = 14;
    g.fillStyle = "#15181b"; g.fillRect(0, 0, W, H);
    const xs = S.steps.map((r) => r.t_s);
    let lo = Infinity, hi = -Infinity;
    for (const s of series) for (const v of s.v) if (v !== null && isFinite(v)) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
    for (const h of hlines) { lo = Math.min(lo, h.v); hi = Math.max(hi, h.v); }
    if (!isFinite(lo)) { lo = 0; hi = 1; }
    if (hi - lo < 1e-9) { hi += 1; lo -= 1; }
    const pad = (hi - lo) * 0.08; lo -= pad; hi += pad;
    const t0 = xs.length ? xs[0] : 0, t1 = xs.length > 1 ? xs[xs.length - 1] : t0 + 1;
    const X = (t) => L + (t - t0) / (t1 - t0 || 1) * (W - L - 4), Y = (v) => H - B - (v - lo) / (hi - lo) * (H - B - 12);
    g.font = "10px sans-serif"; g.fillStyle = "#9aa0a6";
    const d = hi - lo < 10 ? 1 : 0;
    g.fillText(label, L + 2, 10); g.fillText(fmt(hi, d), 2, Y(hi) + 8); g.fillText(fmt(lo, d), 2, Y(lo));
    g.fillText(fmt(t0, 0) + " s", L, H - 2); g.fillText(fmt(t1, 0) + " s", W - 40, H - 2);
    for (const h of hlines) { g.strokeStyle = h.c; g.setLineDash([4, 3]); g.beginPath(); g.moveTo(L, Y(h.v)); g.lineTo(W - 4, Y(h.v)); g.stroke(); g.setLineDash([]); }
    for (const s of series) {
      g.strokeStyle = s.c; g.lineWidth = 1.5; g.setLineDash(s.d || []); g.beginPath(); let on = false;
      s.v.forEach((v, i) => { if (v === null || !isFinite(v)) { on = false; return; } const x = X(xs[i]), y = Y(v); on ? g.lineTo(x, y) : g.moveTo(x, y); on = true; });
      g.stroke(); g.setLineDash([]);
    }
  }
  const COLORS = ["#ffd740", "#69f0ae", "#40c4ff", "#ff80ab"];
  function plots() {
    const run = S.run || S.lastPlan;
    const zones = (run && run.plan && run.plan.zones) || [];
    // The true ρ where the platform has a truth (simulation), else the measured one (hardware).
    const truth = S.steps.some((r) => (r.rho_true_um || []).some((v) => v !== null && isFinite(v)));
    const key = truth ? "rho_true_um" : "rho_um";
    plot($("rhoplot"), zones.map((z, j) => ({ v: S.steps.map((r) => (r[key] || [])[j] ?? null), c: COLORS[j % 4] })),
      zones.map((z, j) => ({ v: z.r_s_um, c: COLORS[j % 4] })), zones.length ? `ρ ${truth ? "true" : "measured"} [µm], dashed: r_s` : "ρ [µm]: no zone");
    const l = S.limits || {};
    plot($("aplot"), [{ v: S.steps.map((r) => r.stopped[0] ? null : r.amplitude_v[0]), c: "#ff8a80" }, { v: S.steps.map((r) => r.stopped[1] ? null : r.amplitude_v[1]), c: "#82b1ff" }],
      l.amplitude_min_v ? [{ v: l.amplitude_min_v[0], c: "#ff8a80" }, { v: l.amplitude_max_v[0], c: "#777" }, { v: l.amplitude_min_v[1], c: "#82b1ff" }] : [], "a [V] x red, y blue; (15)");
    plot($("fplot"), [{ v: S.steps.map((r) => r.stopped[0] ? null : r.frequency_hz[0]), c: "#ff8a80" }, { v: S.steps.map((r) => r.stopped[1] ? null : r.frequency_hz[1]), c: "#82b1ff" }],
      l.frequency_min_hz ? [{ v: l.frequency_min_hz[0], c: "#777" }, { v: l.frequency_max_hz[0], c: "#777" }] : [], "f [Hz] x red, y blue; (15)");
    // The rate bounds of (15): |Δa| ≤ max_amplitude_step_v, |Δf| ≤ max_frequency_step_hz per
    // control step, as fractions of their bound (dashed: ±1). Δ between consecutive steps with
    // the axis running (the closed loop's own check); none across a stop.
    const da = l.max_amplitude_step_v, df = l.max_frequency_step_hz;
    const rate = (key, h, bound) => S.steps.map((r, i) => {
      const p = S.steps[i - 1];
      if (!p || !bound || r.stopped[h] || p.stopped[h] || p.trial !== r.trial) return null;
      return (r[key][h] - p[key][h]) / bound;
    });
    plot($("rateplot"), [
      { v: rate("amplitude_v", 0, da), c: "#ff8a80" }, { v: rate("amplitude_v", 1, da), c: "#82b1ff" },
      { v: rate("frequency_hz", 0, df), c: "#ff8a80", d: [3, 2] }, { v: rate("frequency_hz", 1, df), c: "#82b1ff", d: [3, 2] },
    ], da ? [{ v: 1, c: "#777" }, { v: -1, c: "#777" }] : [],
    da ? `Δa/${da} V, Δf/${df} Hz (dotted) per step` : "Δa, Δf per step");
  }

  // --- socket ------------------------------------------------------------------------------
  function connect() {
    const ws = new WebSocket((location.protocol === "https:" ? "wss://" : "ws://") + location.host + withToken("/ws"));
    ws.binaryType = "blob";
    S.ws = ws;
    ws.onopen = () => { $("conn").textContent = "connected"; $("conn").className = "badge ok"; };
    ws.onclose = () => {
      $("conn").textContent = "disconnected"; $("conn").className = "badge bad";
      setTimeout(connect, 2000);
    };
    ws.onmessage = async (ev) => {
      if (typeof ev.data !== "string") {
        const meta = S.pendingMeta; S.pendingMeta = null;
        const bmp = await createImageBitmap(ev.data);
        S.frame = bmp; S.meta = meta; S.frames += 1;
        // Where the next trial starts: the tip of the microscope's idle view.
        if (meta && meta.source === "idle" && !S.run) S.idleTip = meta.tip && !meta.tip.lost ? meta.tip : null;
        document.body.dataset.frames = S.frames;
        if (!S.fitted) { S.fitted = true; fitView(); }
        const t = meta && meta.tip;
        $("tip").textContent = t ? `tip: x ${fmt(t.x_um)} y ${fmt(t.y_um)} µm  score ${t.score.toFixed(3)}  ${t.status}` : "tip: not localized";
        $("frameinfo").textContent = `${meta.source} (${S.microscope || "sim"}) frame #${meta.seq}  t ${fmt(meta.t_s, 1)} s  ${meta.scale_um_per_px} µm/px`;
        draw();
        return;
      }
      const m = JSON.parse(ev.data);
      switch (m.type) {
        case "frame": S.pendingMeta = m; break;
        case "hello":
          S.limits = m.limits;
          // The server's defaults fill the run fields once (a reconnect keeps the operator's edits).
          if (!S.defaults) applyDefaults(m.defaults || {});
          S.defaults = m.defaults; setRole(m.controller); setRun(m.running);
          S.microscope = (m.microscope && m.microscope.source) || "sim";
          S.stage = m.stage || "sim";
          document.body.dataset.microscope = S.microscope;
          // What the platform file fixes: the sensor (a physical stage has no truth for `ideal`;
          // a replay/folder/capture microscope cannot image a simulated stage), the simulated
          // SEM's scan mode (its own microscope only) and the simulation speed (simulations only).
          {
            const why = `set by the platform file (stage ${S.stage}, ${S.microscope} microscope)`;
            const fixed = { sensor: S.stage !== "sim" || S.microscope !== "sim", scan: S.microscope !== "sim", speed: S.stage !== "sim" };
            for (const id of ["sensor", "scan", "speed"]) {
              $(id).disabled = fixed[id];
              $(id).title = fixed[id] ? why : "";
            }
            // The fixed sensor is the server's default for this platform.
            if (fixed.sensor && m.defaults && m.defaults.sensor) $("sensor").value = m.defaults.sensor;
          }
          if (m.microscope && m.microscope.error) say(m.microscope.error, true);
          if (m.running && m.running.plan) { S.lastPlan = m.running; }
          break;
        case "control": setRole(m.controller); break;
        case "started":
          S.steps = []; S.lastPlan = m; S.idleTip = null; setRun(m); say("run " + m.run_id + " started");
          $("stepinfo").textContent = "run " + m.run_id + " started, waiting for the first control step";
          $("stepinfo").className = "mono"; break;
        case "step":
          S.steps.push(m); document.body.dataset.steps = S.steps.length;
          $("stepinfo").textContent = `k ${m.k}  t ${fmt(m.t_s)} s  case ${m.case}  T_h ${fmt(m.th_s, 2)} s  ${m.qp_status}\n` +
            `est (${fmt(m.x_um)}, ${fmt(m.y_um)})  true (${fmt(m.x_true_um)}, ${fmt(m.y_true_um)}) µm  err ${fmt(m.err_um, 2)} µm\n` +
            ["x", "y"].map((a, h) => m.stopped[h] ? `${a} stopped` : `${a} a ${fmt(m.amplitude_v[h])} V f ${fmt(m.frequency_hz[h])} Hz`).join("   ");
          $("stepinfo").className = "mono";
          plots(); draw(); break;
        case "finished":
          setRun(null); document.body.dataset.runState = "finished";
          document.body.dataset.outcome = (m.outcomes || []).join(",");
          showEnd(m);
          say(`run ${m.run_id} (${m.status}): trial ${(m.outcomes || []).join(", ") || "none"}${m.error ? "\n" + m.error : ""}`,
            m.status !== "completed" || (m.outcomes || []).some((o) => o !== "completed"));
          loadRuns(); break;
        case "stopping": say("stopping " + m.run_id + " …"); break;
        case "accepted": break;
        case "error": say(m.message, true); break;
        default: break;
      }
    };
  }

  // --- review ------------------------------------------------------------------------------
  async function loadRuns() {
    const r = await fetch(withToken("/api/runs"));
    if (!r.ok) return;
    const j = await r.json();
    const t = document.createElement("table");
    for (const run of j.runs) {
      const tr = t.insertRow();
      tr.insertCell().textContent = run.run_id;
      const st = tr.insertCell(); st.textContent = run.status; st.className = "st-" + run.status;
      trialsCell(tr.insertCell(), run);
      tr.insertCell().textContent = run.duration_s === null ? "–" : fmt(run.duration_s, 1) + " s";
      tr.dataset.run = run.run_id;
      tr.onclick = () => showRun(run.run_id);
    }
    $("runs").textContent = ""; $("runs").appendChild(t);
  }
  // The trials of a runs-list row: their outcomes (a `completed` run may hold an `aborted`
  // trial), the last one's reason as the tooltip.
  function trialsCell(c, run) {
    const counts = Object.entries(run.outcomes || {});
    c.textContent = counts.length === 0 ? "–"
      : counts.map(([o, n]) => (counts.length === 1 && n === 1 ? o : `${n} ${o}`)).join(", ");
    c.dataset.outcomes = counts.map(([o]) => o).join(",");
    if (counts.length) c.className = counts.every(([o]) => o === "completed") ? "st-completed" : "st-interrupted";
    const last = run.last_trial;
    if (last) c.title = "last trial " + last.outcome + (last.reason ? ": " + last.reason : "");
  }
  const fileUrl = (id, f) => withToken(`/api/runs/${encodeURIComponent(id)}/files/${f.split("/").map(encodeURIComponent).join("/")}`);
  async function showRun(id) {
    const r = await fetch(withToken("/api/runs/" + encodeURIComponent(id)));
    const j = await r.json();
    const d = $("detail"); d.textContent = ""; d.dataset.run = id; delete d.dataset.report;
    if (!r.ok) { d.textContent = j.error; return; }
    const h = document.createElement("div");
    h.className = "mono";
    h.textContent = `${j.run_id}\n${j.status}, seed ${j.seed}, ${j.script}` + (j.error ? "\n" + j.error : "");
    d.appendChild(h);
    if (j.trials.length) {
      const t = document.createElement("table");
      const keys = ["trial", "outcome", "mean_err_um", "max_err_um", "min_rho_um", "duration_s", "steps"];
      const hr = t.insertRow(); keys.forEach((k) => { const c = document.createElement("th"); c.textContent = k; hr.appendChild(c); });
      j.trials.forEach((row) => { const tr = t.insertRow(); keys.forEach((k) => tr.insertCell().textContent = typeof row[k] === "number" ? (Number.isInteger(row[k]) ? row[k] : row[k].toFixed(2)) : row[k]); });
      d.appendChild(t);
    }
    const links = document.createElement("div");
    if (j.has_plan) { const a = document.createElement("a"); a.href = fileUrl(id, "plan.rhai"); a.textContent = "plan.rhai"; a.target = "_blank"; links.appendChild(a); links.append(" "); }
    for (const tb of j.tables) for (const f of tb.files) { const a = document.createElement("a"); a.href = fileUrl(id, f); a.textContent = f; links.appendChild(a); links.append(" "); }
    d.appendChild(links);
    const rep = document.createElement("button"); rep.id = "report"; rep.textContent = "Report (metrics + figures)"; d.appendChild(rep);
    const out = document.createElement("div"); out.id = "figures"; d.appendChild(out);
    const figs = (list) => { for (const f of list) { const img = document.createElement("img"); img.src = fileUrl(id, f); img.alt = f; out.appendChild(img); } };
    rep.onclick = async () => {
      rep.disabled = true; out.textContent = "building the report…";
      const rr = await fetch(withToken(`/api/runs/${encodeURIComponent(id)}/report`), { method: "POST" });
      const jj = await rr.json(); rep.disabled = false; out.textContent = "";
      if (!rr.ok) { out.textContent = jj.error; return; }
      const pre = document.createElement("div"); pre.className = "mono"; pre.textContent = jj.summary + (jj.notes.length ? "\n" + jj.notes.join("\n") : ""); out.appendChild(pre);
      figs(jj.figures);
      d.dataset.report = id;
    };
    figs(j.figures);
  }
  $("refresh").onclick = loadRuns;

  // Used by the browser tests and handy from the console: screen offset of a stage point from
  // the canvas centre (CSS pixels), and the current drawing.
  window.workspace = {
    umToCanvasOffset: (x, y) => {
      const s = umToScreen([x, y]), w = canvas.clientWidth, h = canvas.clientHeight;
      return [s[0] * w / canvas.width - w / 2, s[1] * h / canvas.height - h / 2];
    },
    drawing: () => ({ points: S.points, zones: S.zones }),
    // The localized tip of the latest frame (null before the first or when not found).
    tip: () => (S.meta && S.meta.tip) || null,
    // The tip of the latest idle frame since the last run (where the next trial starts).
    idleTip: () => S.idleTip || null,
    proposals: () => S.proposals,
    // Viewport coordinates of the last press on the live view and of its release.
    pointer: () => S.pointer || null,
    wheel: () => S.wheelAt || null,
    plan,
    // The drawn path as previewed (the engine's curve when smooth) [µm].
    preview: () => pathPreview(),
    // The latest frame's calibration and the view (zoom, pan in canvas pixels).
    calibration: () => cal(),
    view: () => ({ zoom: S.zoom, pan: S.pan.slice(), canvas_px: [canvas.width, canvas.height] }),
    defaults: () => S.defaults,
    lastStep: () => S.steps[S.steps.length - 1] || null,
    // What each live plot shows: its label, series and bound lines.
    plots: () => S.plotData,
  };

  changed(); plots(); connect(); loadRuns();
})();
