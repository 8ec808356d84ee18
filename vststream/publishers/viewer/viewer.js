// vststream viewer: a live 3D view of the WebSocket API (PROTOCOLS.md section 2), drawn with Canvas 2D.
//
// Per message the page only parses JSON, updates counters and keeps the newest frame; the scene is
// rebuilt and drawn on requestAnimationFrame when a new frame arrived or the camera moved, and the
// DOM overlay is refreshed a few times a second, so 240 Hz input costs little.
// World frame: Z up, millimetres. Quaternions (x, y, z, w).
"use strict";

(function () {
  // ---- bounds and constants --------------------------------------------------------------------
  const MAX_LATENCY_SAMPLES = 2048;      // ring of receive->publish totals for p50/p99
  const OVERLAY_PERIOD_MS = 250;         // DOM refresh period
  const BACKOFF_MIN_MS = 250;            // reconnect backoff: first retry
  const BACKOFF_MAX_MS = 4000;           // reconnect backoff: cap
  const PICK_RADIUS_PX = 14;             // click tolerance
  const MAX_MISSING_LISTED = 60;         // names shown in the missing list
  const FPS_WINDOW_MS = 1000;            // frames/s averaging window
  const GRID_HALF_MM = 4000;
  const GRID_STEP_MM = 500;
  const AXIS_MM = 100;                   // segment axes length
  const WORLD_AXIS_MM = 500;
  const FOV_RAD = 45 * Math.PI / 180;
  const NEAR_MM = 10;
  const DEFAULT_CAMERA = { target: [0, 0, 850], yaw: -Math.PI / 3, pitch: 0.3, dist: 4300 };

  const COLORS = {
    bg: "#11151c", grid: "#283040", gridMajor: "#3a4558",
    bone: "#e5e9f0", boneOccluded: "#c77d3a", stick: "rgba(136, 192, 208, 0.55)",
    labeled: "#5fd3f3", predicted: "#f0a040", residual: "#ff4d5e", unlabeled: "#8a8f98",
    x: "#e05050", y: "#50c050", z: "#5080f0", select: "#ffffff", joint: "#e5e9f0", label: "#c8d0dc",
  };
  const STATS_SAMPLES = 512;              // draw / message cost samples kept for the test hook

  // a fixed-size ring of numbers
  function Ring(n) { this.v = new Float64Array(n); this.n = 0; this.i = 0; }
  Ring.prototype.push = function (x) { this.v[this.i] = x; this.i = (this.i + 1) % this.v.length; if (this.n < this.v.length) this.n++; };
  Ring.prototype.sorted = function () { return this.v.slice(0, this.n).sort(); };
  Ring.prototype.mean = function () { let t = 0; for (let k = 0; k < this.n; k++) t += this.v[k]; return this.n ? t / this.n : NaN; };

  const KIND_LABELED = 1, KIND_PREDICTED = 2, KIND_RESIDUAL = 3, KIND_UNLABELED = 4;
  const KIND_NAMES = ["", "labeled", "predicted", "residual above threshold", "unlabeled"];

  const params = new URLSearchParams(location.search);
  const $ = (id) => document.getElementById(id);
  const canvas = $("view");
  const ctx = canvas.getContext("2d");
  const ui = {
    status: $("status"), mode: $("mode"), fps: $("fps"), drawfps: $("drawfps"), latency: $("latency"),
    dropped: $("dropped"), frameno: $("frameno"), received: $("received"), subjects: $("subjects"),
    unlabeled: $("unlabeled"), sourcefps: $("sourcefps"),
    missing: $("missing"), info: $("info"), pause: $("pause"), reset: $("reset"), follow: $("follow"),
    axes: $("axes"), sticks: $("sticks"), model: $("model"), threshold: $("threshold"),
    replay: $("replay"), play: $("play"), scrub: $("scrub"), speed: $("speed"), replayPos: $("replay-pos"),
    stepback: $("stepback"), stepfwd: $("stepfwd"),
  };

  // ---- state -----------------------------------------------------------------------------------
  const st = {
    ws: null, connected: false, everConnected: false, hello: null,
    mode: params.get("mode") === "file" ? "file" : "live",
    lastFrame: null,        // newest frame received
    shownFrame: null,       // frame on screen (frozen while paused in live mode)
    framesReceived: 0, messagesBad: 0, serverErrors: 0, lastError: "",
    lastFrameNo: null, gapDropped: 0, serverDropped: 0,
    latency: new Float64Array(MAX_LATENCY_SAMPLES), latencyCount: 0, latencyNext: 0,
    fpsMarks: [], drawCount: 0,
    drawMs: new Ring(STATS_SAMPLES), messageMs: new Ring(STATS_SAMPLES),
    paused: false, dirty: true, scene: null, sceneFrame: null, sourceRate: NaN,
    topo: new Map(),        // subject name -> {segments: Map, markers: [], sticks: [], local: Map}
    replay: { frames: 0, index: 0, playing: true, speed: 1, scrubbing: false },
    reconnectAttempt: 0, retryAt: 0, retryTimer: 0, connects: 0,
    selected: null,         // {kind: "marker"|"segment", subject, name}
    follow: false,
  };
  const cam = { target: DEFAULT_CAMERA.target.slice(), yaw: DEFAULT_CAMERA.yaw, pitch: DEFAULT_CAMERA.pitch,
                dist: DEFAULT_CAMERA.dist };
  let cssW = 1, cssH = 1;

  // ---- small math --------------------------------------------------------------------------------
  // v rotated by unit quaternion q = (x, y, z, w): v + 2w (u x v) + 2 u x (u x v)
  function rotate(q, v) {
    const x = q[0], y = q[1], z = q[2], w = q[3];
    const tx = 2 * (y * v[2] - z * v[1]), ty = 2 * (z * v[0] - x * v[2]), tz = 2 * (x * v[1] - y * v[0]);
    return [v[0] + w * tx + (y * tz - z * ty), v[1] + w * ty + (z * tx - x * tz), v[2] + w * tz + (x * ty - y * tx)];
  }
  function validVec(v) {
    return Array.isArray(v) && v.length >= 3 && Number.isFinite(v[0]) && Number.isFinite(v[1]) && Number.isFinite(v[2]);
  }
  function validQuat(q) {
    return Array.isArray(q) && q.length >= 4 && Number.isFinite(q[0]) && Number.isFinite(q[1]) &&
      Number.isFinite(q[2]) && Number.isFinite(q[3]);
  }
  function fmt(v, d) { return Number.isFinite(v) ? v.toFixed(d) : "–"; }
  function fmtVec(v, d) { return validVec(v) ? "[" + v.slice(0, 3).map((c) => fmt(c, d)).join(", ") + "]" : "null"; }
  function setText(el, s) { if (el.textContent !== s) el.textContent = s; }

  // camera basis, recomputed once per draw
  const view = { eye: [0, 0, 0], r: [1, 0, 0], u: [0, 0, 1], f: [0, 1, 0], focal: 1, cx: 0, cy: 0 };
  function updateView() {
    const cp = Math.cos(cam.pitch), sp = Math.sin(cam.pitch), cy = Math.cos(cam.yaw), sy = Math.sin(cam.yaw);
    const back = [cp * cy, cp * sy, sp];                      // from target towards the eye
    view.eye = [cam.target[0] + cam.dist * back[0], cam.target[1] + cam.dist * back[1], cam.target[2] + cam.dist * back[2]];
    view.f = [-back[0], -back[1], -back[2]];
    // right = f x Z, normalised (pitch is clamped below 90 degrees so this never vanishes)
    let rx = view.f[1], ry = -view.f[0];
    const rn = Math.hypot(rx, ry) || 1;
    rx /= rn; ry /= rn;
    view.r = [rx, ry, 0];
    // up = r x f
    const f = view.f;
    view.u = [ry * f[2], -rx * f[2], rx * f[1] - ry * f[0]];
    view.focal = (cssH / 2) / Math.tan(FOV_RAD / 2);
    view.cx = cssW / 2;
    view.cy = cssH / 2;
  }
  // world point -> camera coordinates [x right, y up, z depth]
  function toCam(p) {
    const dx = p[0] - view.eye[0], dy = p[1] - view.eye[1], dz = p[2] - view.eye[2];
    return [dx * view.r[0] + dy * view.r[1] + dz * view.r[2],
            dx * view.u[0] + dy * view.u[1] + dz * view.u[2],
            dx * view.f[0] + dy * view.f[1] + dz * view.f[2]];
  }
  function camToScreen(c) { return [view.cx + view.focal * c[0] / c[2], view.cy - view.focal * c[1] / c[2]]; }
  // world point -> [sx, sy, depth] in CSS pixels, or null behind the camera
  function project(p) {
    const c = toCam(p);
    if (c[2] < NEAR_MM) return null;
    const s = camToScreen(c);
    return [s[0], s[1], c[2]];
  }
  // add a world-space line to the current path, clipped at the near plane
  function pathLine(a, b) {
    let ca = toCam(a), cb = toCam(b);
    if (ca[2] < NEAR_MM && cb[2] < NEAR_MM) return;
    if (ca[2] < NEAR_MM || cb[2] < NEAR_MM) {
      const t = (NEAR_MM - ca[2]) / (cb[2] - ca[2]);
      const m = [ca[0] + t * (cb[0] - ca[0]), ca[1] + t * (cb[1] - ca[1]), NEAR_MM];
      if (ca[2] < NEAR_MM) ca = m; else cb = m;
    }
    const sa = camToScreen(ca), sb = camToScreen(cb);
    ctx.moveTo(sa[0], sa[1]);
    ctx.lineTo(sb[0], sb[1]);
  }

  // ---- topology from the hello -------------------------------------------------------------------
  function buildTopology(hello) {
    st.topo.clear();
    const subjects = Array.isArray(hello.subjects) ? hello.subjects : [];
    for (const s of subjects) {
      if (!s || typeof s.name !== "string") continue;
      const segments = new Map();
      for (const seg of Array.isArray(s.segments) ? s.segments : []) {
        if (seg && typeof seg.name === "string") segments.set(seg.name, { parent: typeof seg.parent === "string" ? seg.parent : null });
      }
      const local = new Map();   // marker -> {segment, position} (additive hello field, may be absent)
      const mp = s.marker_positions;
      if (mp && typeof mp === "object") {
        for (const name of Object.keys(mp)) {
          const e = mp[name];
          if (e && typeof e.segment === "string" && validVec(e.position)) local.set(name, { segment: e.segment, position: e.position });
        }
      }
      const markers = Array.isArray(s.markers) ? s.markers.filter((m) => typeof m === "string") : [];
      const sticks = Array.isArray(s.sticks) ? s.sticks.filter((p) => Array.isArray(p) && p.length === 2) : [];
      st.topo.set(s.name, { segments, markers, sticks, local, tips: leafTips(segments, local) });
    }
    rebuildSubjectRows();
  }
  // For a segment no other segment hangs from (head, hands, feet): the mean local position of its
  // markers, so its bone can be drawn from its joint centre to there.
  function leafTips(segments, local) {
    const parents = new Set();
    for (const seg of segments.values()) if (seg.parent) parents.add(seg.parent);
    const sums = new Map();
    for (const { segment, position } of local.values()) {
      if (!segments.has(segment) || parents.has(segment)) continue;
      const acc = sums.get(segment) || [0, 0, 0, 0];
      acc[0] += position[0]; acc[1] += position[1]; acc[2] += position[2]; acc[3] += 1;
      sums.set(segment, acc);
    }
    const tips = new Map();
    for (const [segment, a] of sums) tips.set(segment, [a[0] / a[3], a[1] / a[3], a[2] / a[3]]);
    return tips;
  }
  function topoFor(name, fs) {
    let t = st.topo.get(name);
    if (!t) {   // a subject the hello did not announce: learn what the frame shows
      t = { segments: new Map(), markers: [], sticks: [], local: new Map(), tips: new Map() };
      for (const seg of Object.keys(fs.segments || {})) t.segments.set(seg, { parent: null });
      t.markers = Object.keys(fs.markers || {});
      st.topo.set(name, t);
      rebuildSubjectRows();
    }
    return t;
  }

  // ---- scene: world-space primitives of one frame, rebuilt only when the shown frame changes -----
  function buildScene(frame) {
    const thr = Math.max(0, Number(ui.threshold.value) || 0);
    const scene = { markers: [], segments: [], bones: [], tips: [], sticks: [], missing: [], subjects: [], unlabeled: 0 };
    const subjects = Array.isArray(frame.subjects) ? frame.subjects : [];
    for (const fs of subjects) {
      if (!fs || typeof fs.name !== "string") continue;
      const t = topoFor(fs.name, fs);
      const segs = fs.segments && typeof fs.segments === "object" ? fs.segments : {};
      const mk = fs.markers && typeof fs.markers === "object" ? fs.markers : {};
      const poses = new Map();
      for (const name of Object.keys(segs)) {
        const s = segs[name];
        if (!s || !validVec(s.p) || !validQuat(s.q)) continue;
        const pose = { subject: fs.name, name, p: s.p, q: s.q, occluded: !!s.occluded,
                       parent: t.segments.has(name) ? t.segments.get(name).parent : null };
        poses.set(name, pose);
        scene.segments.push(pose);
      }
      for (const pose of poses.values()) {
        const parent = pose.parent ? poses.get(pose.parent) : null;
        if (parent) scene.bones.push({ a: parent.p, b: pose.p, occluded: pose.occluded, subject: fs.name, name: pose.name });
        const tip = t.tips.get(pose.name);
        if (tip) {
          const r = rotate(pose.q, tip);
          scene.tips.push({ a: pose.p, b: [pose.p[0] + r[0], pose.p[1] + r[1], pose.p[2] + r[2]], occluded: pose.occluded });
        }
      }
      const names = t.markers.length ? t.markers : Object.keys(mk);
      const modelPos = new Map();
      for (const name of names) {
        const pos = validVec(mk[name]) ? mk[name] : null;
        const loc = t.local.get(name);
        const pose = loc ? poses.get(loc.segment) : null;
        let model = null;
        if (pose) {
          const r = rotate(pose.q, loc.position);
          model = [pose.p[0] + r[0], pose.p[1] + r[1], pose.p[2] + r[2]];
          modelPos.set(name, model);
        }
        let kind = 0, residual = NaN;
        if (pos) {
          if (model) residual = Math.hypot(pos[0] - model[0], pos[1] - model[1], pos[2] - model[2]);
          kind = model && residual > thr ? KIND_RESIDUAL : KIND_LABELED;
        } else {
          scene.missing.push(st.topo.size > 1 ? fs.name + ":" + name : name);
          if (model) kind = KIND_PREDICTED;
        }
        if (kind) {
          scene.markers.push({ subject: fs.name, name, kind, p: pos || model, labeled: pos, model, residual,
                               segment: loc ? loc.segment : null, segmentOccluded: pose ? pose.occluded : null });
        }
      }
      for (const pair of t.sticks) {
        const a = validVec(mk[pair[0]]) ? mk[pair[0]] : modelPos.get(pair[0]);
        const b = validVec(mk[pair[1]]) ? mk[pair[1]] : modelPos.get(pair[1]);
        if (a && b) scene.sticks.push([a, b]);
      }
      scene.subjects.push({ name: fs.name, quality: fs.quality, residual_mm: fs.residual_mm,
                            root: rootOf(poses) });
    }
    const un = Array.isArray(frame.unlabeled) ? frame.unlabeled : [];
    for (let i = 0; i < un.length; i++) {
      if (!validVec(un[i])) continue;
      scene.unlabeled++;
      scene.markers.push({ subject: null, name: "unlabeled #" + i, kind: KIND_UNLABELED, p: un[i],
                           labeled: un[i], model: null, residual: NaN, segment: null });
    }
    return scene;
  }
  function rootOf(poses) {
    for (const pose of poses.values()) if (!pose.parent || !poses.has(pose.parent)) return pose.p;
    return null;
  }

  // ---- drawing -----------------------------------------------------------------------------------
  function resize() {
    const dpr = window.devicePixelRatio || 1;
    cssW = Math.max(1, canvas.clientWidth);
    cssH = Math.max(1, canvas.clientHeight);
    const w = Math.round(cssW * dpr), h = Math.round(cssH * dpr);
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    st.dirty = true;
  }

  function drawGrid() {
    ctx.lineWidth = 1;
    for (const major of [false, true]) {
      ctx.beginPath();
      for (let v = -GRID_HALF_MM; v <= GRID_HALF_MM; v += GRID_STEP_MM) {
        if ((v % 1000 === 0) !== major) continue;
        pathLine([v, -GRID_HALF_MM, 0], [v, GRID_HALF_MM, 0]);
        pathLine([-GRID_HALF_MM, v, 0], [GRID_HALF_MM, v, 0]);
      }
      ctx.strokeStyle = major ? COLORS.gridMajor : COLORS.grid;
      ctx.stroke();
    }
    ctx.lineWidth = 2;
    const o = [0, 0, 0];
    const axes = [[[WORLD_AXIS_MM, 0, 0], COLORS.x, "X"], [[0, WORLD_AXIS_MM, 0], COLORS.y, "Y"], [[0, 0, WORLD_AXIS_MM], COLORS.z, "Z"]];
    ctx.font = "11px system-ui, sans-serif";
    for (const [end, color, label] of axes) {
      ctx.beginPath(); pathLine(o, end); ctx.strokeStyle = color; ctx.stroke();
      const s = project(end);
      if (s) { ctx.fillStyle = color; ctx.fillText(label, s[0] + 4, s[1] - 4); }
    }
  }

  function drawScene(scene) {
    if (ui.sticks.checked && scene.sticks.length) {
      ctx.lineWidth = 1;
      ctx.strokeStyle = COLORS.stick;
      ctx.beginPath();
      for (const [a, b] of scene.sticks) pathLine(a, b);
      ctx.stroke();
    }
    // bones, occluded ones dashed in another colour
    ctx.lineWidth = 3;
    ctx.lineCap = "round";
    for (const occluded of [false, true]) {
      ctx.beginPath();
      let any = false;
      for (const b of scene.bones) if (b.occluded === occluded) { pathLine(b.a, b.b); any = true; }
      if (!any) continue;
      ctx.setLineDash(occluded ? [6, 5] : []);
      ctx.strokeStyle = occluded ? COLORS.boneOccluded : COLORS.bone;
      ctx.stroke();
    }
    ctx.setLineDash([]);
    // leaf segments: joint centre to the middle of their markers, thinner
    if (scene.tips.length) {
      ctx.lineWidth = 2;
      ctx.strokeStyle = COLORS.bone;
      ctx.beginPath();
      for (const b of scene.tips) if (!b.occluded) pathLine(b.a, b.b);
      ctx.stroke();
    }
    // joint centres
    ctx.fillStyle = COLORS.joint;
    ctx.beginPath();
    for (const s of scene.segments) {
      const p = project(s.p);
      if (p) { ctx.moveTo(p[0] + 3.5, p[1]); ctx.arc(p[0], p[1], 3.5, 0, 2 * Math.PI); }
    }
    ctx.fill();
    if (ui.axes.checked) {
      ctx.lineWidth = 1.5;
      const cols = [COLORS.x, COLORS.y, COLORS.z];
      for (let k = 0; k < 3; k++) {
        ctx.beginPath();
        const e = [0, 0, 0]; e[k] = AXIS_MM;
        for (const s of scene.segments) {
          const r = rotate(s.q, e);
          pathLine(s.p, [s.p[0] + r[0], s.p[1] + r[1], s.p[2] + r[2]]);
        }
        ctx.strokeStyle = cols[k];
        ctx.stroke();
      }
    }
    // markers, far to near so near dots cover far ones
    const drawn = [];
    const showModel = ui.model.checked;
    for (const m of scene.markers) {
      if (m.kind === KIND_PREDICTED && !showModel) continue;
      const p = project(m.p);
      if (p) drawn.push([p[2], p[0], p[1], m.kind]);
    }
    drawn.sort((a, b) => b[0] - a[0]);
    for (const [depth, x, y, kind] of drawn) {
      const radius = Math.max(2.5, Math.min(7, 26000 / depth));
      ctx.beginPath();
      ctx.arc(x, y, radius, 0, 2 * Math.PI);
      if (kind === KIND_PREDICTED) {
        ctx.lineWidth = 2;
        ctx.strokeStyle = COLORS.predicted;
        ctx.stroke();
      } else {
        ctx.fillStyle = kind === KIND_LABELED ? COLORS.labeled : kind === KIND_RESIDUAL ? COLORS.residual : COLORS.unlabeled;
        ctx.fill();
      }
    }
    // subject names above their highest joint centre
    ctx.font = "12px system-ui, sans-serif";
    ctx.fillStyle = COLORS.label;
    for (const s of scene.subjects) {
      let top = null;
      for (const seg of scene.segments) if (seg.subject === s.name && (!top || seg.p[2] > top[2])) top = seg.p;
      const p = top && project([top[0], top[1], top[2] + 300]);
      if (p) ctx.fillText(s.name, p[0] - ctx.measureText(s.name).width / 2, p[1]);
    }
    // selection ring
    const sel = findSelected(scene);
    if (sel) {
      const p = project(sel.p);
      if (p) {
        ctx.beginPath();
        ctx.arc(p[0], p[1], 10, 0, 2 * Math.PI);
        ctx.lineWidth = 2;
        ctx.strokeStyle = COLORS.select;
        ctx.stroke();
      }
    }
  }

  function draw() {
    const frame = st.shownFrame;
    const t0 = performance.now();
    if (frame && frame !== st.sceneFrame) {
      st.scene = buildScene(frame);
      st.sceneFrame = frame;
    }
    if (st.follow && followTarget()) st.dirty = true;   // not there yet: draw again next frame
    updateView();
    ctx.fillStyle = COLORS.bg;
    ctx.fillRect(0, 0, cssW, cssH);
    drawGrid();
    if (st.scene) drawScene(st.scene);
    st.drawCount++;
    st.drawMs.push(performance.now() - t0);
  }

  // Move the camera target a third of the way to the subject's root each draw: smooth, converges
  // in a few frames. Returns true while it is still more than 0.5 mm away.
  function followTarget() {
    const sel = st.selected && st.selected.subject;
    const s = st.scene && (st.scene.subjects.find((x) => x.root && x.name === sel) || st.scene.subjects.find((x) => x.root));
    if (!s) return false;
    let far = 0;
    for (let k = 0; k < 3; k++) {
      const d = s.root[k] - cam.target[k];
      cam.target[k] += Math.abs(d) < 0.5 ? d : d / 3;
      far = Math.max(far, Math.abs(d));
    }
    return far >= 0.5;
  }

  function frameLoop() {
    if (st.dirty || st.shownFrame !== st.sceneFrame) {
      st.dirty = false;
      draw();
    }
    requestAnimationFrame(frameLoop);
  }

  // ---- picking -----------------------------------------------------------------------------------
  function pickables(scene) {
    const out = [];
    for (const m of scene.markers) {
      if (m.kind === KIND_PREDICTED && !ui.model.checked) continue;
      out.push({ kind: "marker", subject: m.subject, name: m.name, p: m.p, item: m, priority: 0 });
    }
    for (const s of scene.segments) out.push({ kind: "segment", subject: s.subject, name: s.name, p: s.p, item: s, priority: 1 });
    for (const b of scene.bones) {   // a click on the middle of a bone picks the child segment
      const mid = [(b.a[0] + b.b[0]) / 2, (b.a[1] + b.b[1]) / 2, (b.a[2] + b.b[2]) / 2];
      const seg = scene.segments.find((s) => s.subject === b.subject && s.name === b.name);
      if (seg) out.push({ kind: "segment", subject: b.subject, name: b.name, p: mid, item: seg, priority: 2 });
    }
    return out;
  }
  function pickAt(x, y) {
    if (!st.scene) return null;
    updateView();
    let best = null, bestD = PICK_RADIUS_PX;
    for (const c of pickables(st.scene)) {
      const p = project(c.p);
      if (!p) continue;
      const d = Math.hypot(p[0] - x, p[1] - y) + c.priority * 0.5;   // markers win ties
      if (d < bestD) { bestD = d; best = c; }
    }
    return best;
  }
  function findSelected(scene) {
    const sel = st.selected;
    if (!sel || !scene) return null;
    if (sel.kind === "marker") return scene.markers.find((m) => m.name === sel.name && m.subject === sel.subject) || null;
    return scene.segments.find((s) => s.name === sel.name && s.subject === sel.subject) || null;
  }
  function select(hit) {
    st.selected = hit ? { kind: hit.kind, subject: hit.subject, name: hit.name } : null;
    st.dirty = true;
    updateInfo();
  }
  function updateInfo() {
    const sel = st.selected;
    if (!sel) { ui.info.classList.add("hidden"); return; }
    const it = findSelected(st.scene);
    let text;
    if (!it) {
      text = sel.name + "\n(not in this frame)";
    } else if (sel.kind === "marker") {
      text = [
        "marker " + it.name,
        it.subject ? "subject  " + it.subject : "not claimed by any subject",
        it.segment ? "segment  " + it.segment + (it.segmentOccluded ? " (occluded)" : "") : "",
        "state    " + KIND_NAMES[it.kind],
        "position " + fmtVec(it.labeled, 1),
        it.model ? "model    " + fmtVec(it.model, 1) : "",
        Number.isFinite(it.residual) ? "residual " + fmt(it.residual, 2) + " mm" : "",
      ].filter(Boolean).join("\n");
    } else {
      text = [
        "segment  " + it.name,
        "subject  " + it.subject,
        "parent   " + (it.parent || "(root)"),
        "p        " + fmtVec(it.p, 1),
        "q        [" + it.q.slice(0, 4).map((c) => fmt(c, 4)).join(", ") + "]",
        "occluded " + it.occluded,
      ].join("\n");
    }
    setText(ui.info, text);
    ui.info.classList.remove("hidden");
  }
  function screenPositionOf(name, subject) {
    if (!st.scene) return null;
    updateView();
    let it = st.scene.markers.find((m) => m.name === name && (subject === undefined || m.subject === subject));
    if (!it) it = st.scene.segments.find((s) => s.name === name && (subject === undefined || s.subject === subject));
    if (!it) return null;
    const p = project(it.p);
    if (!p) return null;
    const rect = canvas.getBoundingClientRect();
    return { x: rect.left + p[0], y: rect.top + p[1], depth: p[2] };
  }

  // ---- input: orbit, pan, zoom (mouse, touch, pen via pointer events) -----------------------------
  const pointers = new Map();
  let gesture = null;   // {x0, y0, t0, moved, button, shift}
  function clampPitch() { cam.pitch = Math.max(-1.5, Math.min(1.5, cam.pitch)); }
  function clampDist() { cam.dist = Math.max(150, Math.min(60000, cam.dist)); }
  function pan(dx, dy) {
    const mmPerPx = (2 * cam.dist * Math.tan(FOV_RAD / 2)) / cssH;
    for (let k = 0; k < 3; k++) cam.target[k] += (-dx * view.r[k] + dy * view.u[k]) * mmPerPx;
    if (st.follow) setFollow(false);
  }
  canvas.addEventListener("pointerdown", (ev) => {
    canvas.setPointerCapture(ev.pointerId);
    pointers.set(ev.pointerId, { x: ev.clientX, y: ev.clientY });
    if (pointers.size === 1) gesture = { x0: ev.clientX, y0: ev.clientY, moved: false, button: ev.button, shift: ev.shiftKey || ev.ctrlKey };
    else if (gesture) gesture.moved = true;   // a second finger: never a click
    ev.preventDefault();
  });
  canvas.addEventListener("pointermove", (ev) => {
    const prev = pointers.get(ev.pointerId);
    if (!prev) return;
    updateView();
    if (pointers.size === 1) {
      const dx = ev.clientX - prev.x, dy = ev.clientY - prev.y;
      if (gesture && Math.hypot(ev.clientX - gesture.x0, ev.clientY - gesture.y0) > 4) gesture.moved = true;
      if (gesture && gesture.moved) {
        if (gesture.button === 2 || gesture.button === 1 || gesture.shift) pan(dx, dy);
        else { cam.yaw -= dx * 0.006; cam.pitch += dy * 0.006; clampPitch(); }
      }
    } else if (pointers.size === 2) {
      const ids = [...pointers.keys()];
      const other = pointers.get(ids[0] === ev.pointerId ? ids[1] : ids[0]);
      const d0 = Math.hypot(prev.x - other.x, prev.y - other.y), d1 = Math.hypot(ev.clientX - other.x, ev.clientY - other.y);
      if (d0 > 1 && d1 > 1) { cam.dist *= d0 / d1; clampDist(); }
      pan((ev.clientX - prev.x) / 2, (ev.clientY - prev.y) / 2);   // midpoint moves by half
    }
    pointers.set(ev.pointerId, { x: ev.clientX, y: ev.clientY });
    st.dirty = true;
  });
  function endPointer(ev) {
    if (!pointers.has(ev.pointerId)) return;
    pointers.delete(ev.pointerId);
    if (pointers.size === 0 && gesture) {
      if (!gesture.moved && ev.type === "pointerup") {
        const rect = canvas.getBoundingClientRect();
        select(pickAt(ev.clientX - rect.left, ev.clientY - rect.top));
      }
      gesture = null;
    }
  }
  canvas.addEventListener("pointerup", endPointer);
  canvas.addEventListener("pointercancel", endPointer);
  canvas.addEventListener("wheel", (ev) => {
    ev.preventDefault();
    cam.dist *= Math.exp(ev.deltaY * 0.0012);
    clampDist();
    st.dirty = true;
  }, { passive: false });
  canvas.addEventListener("contextmenu", (ev) => ev.preventDefault());

  function resetView() {
    cam.target = DEFAULT_CAMERA.target.slice();
    cam.yaw = DEFAULT_CAMERA.yaw; cam.pitch = DEFAULT_CAMERA.pitch; cam.dist = DEFAULT_CAMERA.dist;
    st.dirty = true;
  }
  function setFollow(on) { st.follow = on; ui.follow.checked = on; st.dirty = true; }
  function setPaused(on) {
    if (st.mode === "file") {
      sendControl({ action: on ? "pause" : "play" });
      st.replay.playing = !on;
    } else {
      st.paused = on;
      if (!on) st.shownFrame = st.lastFrame;
    }
    refreshButtons();
  }
  function isPaused() { return st.mode === "file" ? !st.replay.playing : st.paused; }
  function refreshButtons() {
    const label = isPaused() ? (st.mode === "file" ? "Play" : "Resume") : "Pause";
    setText(ui.pause, label);
    setText(ui.play, isPaused() ? "Play" : "Pause");
  }
  ui.pause.addEventListener("click", () => setPaused(!isPaused()));
  ui.play.addEventListener("click", () => setPaused(!isPaused()));
  ui.reset.addEventListener("click", () => { setFollow(false); resetView(); });
  ui.follow.addEventListener("change", () => setFollow(ui.follow.checked));
  for (const el of [ui.axes, ui.sticks, ui.model]) el.addEventListener("change", () => { st.dirty = true; });
  ui.threshold.addEventListener("change", () => { st.sceneFrame = null; st.dirty = true; });
  ui.stepback.addEventListener("click", () => sendControl({ action: "step", delta: -1 }));
  ui.stepfwd.addEventListener("click", () => sendControl({ action: "step", delta: 1 }));
  ui.speed.addEventListener("change", () => sendControl({ action: "speed", speed: Number(ui.speed.value) }));
  ui.scrub.addEventListener("input", () => { st.replay.scrubbing = true; sendControl({ action: "seek", index: Number(ui.scrub.value) }); });
  ui.scrub.addEventListener("change", () => { st.replay.scrubbing = false; sendControl({ action: "seek", index: Number(ui.scrub.value) }); });
  window.addEventListener("keydown", (ev) => {
    if (ev.target instanceof HTMLInputElement || ev.target instanceof HTMLSelectElement) return;
    if (ev.key === " ") { setPaused(!isPaused()); ev.preventDefault(); }
    else if (ev.key === "r") { setFollow(false); resetView(); }
    else if (ev.key === "f") setFollow(!st.follow);
    else if (ev.key === "a") { ui.axes.checked = !ui.axes.checked; st.dirty = true; }
    else if (ev.key === "Escape") select(null);
    else if (ev.key === "," && st.mode === "file") sendControl({ action: "step", delta: -1 });
    else if (ev.key === "." && st.mode === "file") sendControl({ action: "step", delta: 1 });
  });
  window.addEventListener("resize", resize);

  // ---- connection --------------------------------------------------------------------------------
  function wsUrl() {
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    let url = proto + "//" + location.host + "/";
    const token = params.get("token");
    if (token) url += "?token=" + encodeURIComponent(token);
    return url;
  }
  function sendControl(msg) {
    if (st.mode !== "file" || !st.ws || !st.connected) return;
    msg.type = "replay";
    st.ws.send(JSON.stringify(msg));
  }
  function connect() {
    st.retryTimer = 0;
    setStatus();
    let ws;
    try { ws = new WebSocket(wsUrl()); } catch (e) { scheduleReconnect(); return; }
    st.ws = ws;
    ws.onopen = () => {
      if (st.ws !== ws) return;
      st.connected = true; st.everConnected = true; st.connects++; st.reconnectAttempt = 0;
      st.lastFrameNo = null;
      ws.send(JSON.stringify({ type: "subscribe", rate: "latest", format: "json" }));
      setStatus();
    };
    ws.onmessage = (ev) => {
      if (st.ws !== ws) return;
      if (typeof ev.data !== "string") { st.messagesBad++; return; }
      const t0 = performance.now();
      let m;
      try { m = JSON.parse(ev.data); } catch (e) { st.messagesBad++; return; }
      if (m && typeof m === "object") handleMessage(m); else st.messagesBad++;
      st.messageMs.push(performance.now() - t0);
    };
    ws.onclose = () => {
      if (st.ws !== ws) return;
      st.ws = null;
      st.connected = false;
      scheduleReconnect();
    };
    ws.onerror = () => { /* a close event follows */ };
  }
  function scheduleReconnect() {
    if (st.retryTimer) return;
    const n = st.reconnectAttempt++;
    const delay = Math.min(BACKOFF_MAX_MS, BACKOFF_MIN_MS * Math.pow(2, n)) * (0.8 + 0.4 * Math.random());
    st.retryAt = performance.now() + delay;
    st.retryTimer = setTimeout(connect, delay);
    setStatus();
  }
  function setStatus() {
    const el = ui.status;
    let cls, text;
    if (st.connected) {
      cls = "connected";
      text = st.mode === "file" ? "replay" : "live";
    } else if (st.retryTimer) {
      cls = "disconnected";
      const s = Math.max(0, (st.retryAt - performance.now()) / 1000);
      text = "disconnected, retrying in " + s.toFixed(1) + " s (attempt " + st.reconnectAttempt + ")";
      // a browser does not tell why a WebSocket upgrade failed: a refused token looks like a dead server
      if (!st.everConnected && st.reconnectAttempt >= 3 && !params.get("token")) {
        text += " \u2014 if the server requires a token, open this page with ?token=\u2026";
      }
    } else {
      cls = st.everConnected ? "disconnected" : "connecting";
      text = st.everConnected ? "disconnected, retrying now…" : "connecting…";
    }
    if (el.dataset.state !== cls) { el.className = "status " + cls; el.dataset.state = cls; }
    setText(el, text);
  }

  function handleMessage(m) {
    switch (m.type) {
      case "frame": onFrame(m); break;
      case "hello":
        st.hello = m;
        if (m.mode === "replay" || (m.replay && typeof m.replay === "object")) st.mode = "file";
        buildTopology(m);
        if (st.mode === "file") setupReplay(m.replay || {});
        st.sceneFrame = null;
        setText(ui.mode, st.mode === "file" ? "replay" : "live");
        setStatus();
        updateOverlay();
        break;
      case "dropped": if (Number.isFinite(m.count)) st.serverDropped += m.count; break;
      case "replay_state": onReplayState(m); break;
      case "error": st.serverErrors++; st.lastError = String(m.message); console.warn("server:", m.message); break;
      default: st.messagesBad++;
    }
  }
  function onFrame(m) {
    st.framesReceived++;
    st.fpsMarks.push(performance.now());
    if (st.fpsMarks.length > 4096) st.fpsMarks.splice(0, st.fpsMarks.length - 4096);
    const total = m.latency_us && m.latency_us.total;
    if (Number.isFinite(total)) {
      st.latency[st.latencyNext] = total;
      st.latencyNext = (st.latencyNext + 1) % MAX_LATENCY_SAMPLES;
      if (st.latencyCount < MAX_LATENCY_SAMPLES) st.latencyCount++;
    }
    if (Number.isInteger(m.frame)) {
      if (st.mode === "live" && st.lastFrameNo !== null) {
        const d = (m.frame - st.lastFrameNo) >>> 0;   // frame numbers wrap at 2^32
        if (d > 1 && d < 0x80000000) st.gapDropped += d - 1;
      }
      st.lastFrameNo = m.frame;
    }
    st.lastFrame = m;
    if (!st.paused || st.mode === "file") st.shownFrame = m;
  }

  // ---- replay (vststream view FILE.jsonl) ----------------------------------------------------------
  function setupReplay(info) {
    ui.replay.classList.remove("hidden");
    st.replay.frames = Number.isInteger(info.frames) ? info.frames : 0;
    ui.scrub.max = String(Math.max(0, st.replay.frames - 1));
  }
  function updateReplayPos() {
    const n = st.replay.frames;
    setText(ui.replayPos, (n ? st.replay.index + 1 : 0) + " / " + n + "  " + st.replay.speed + "×" + (st.replay.playing ? "" : "  paused"));
  }
  function onReplayState(m) {
    if (Number.isInteger(m.frames)) { st.replay.frames = m.frames; ui.scrub.max = String(Math.max(0, m.frames - 1)); }
    if (Number.isInteger(m.index)) st.replay.index = m.index;
    if (typeof m.playing === "boolean") st.replay.playing = m.playing;
    if (Number.isFinite(m.speed)) st.replay.speed = m.speed;
    if (!st.replay.scrubbing) ui.scrub.value = String(st.replay.index);
    if (document.activeElement !== ui.speed && Number(ui.speed.value) !== st.replay.speed) {
      const opt = [...ui.speed.options].find((o) => Number(o.value) === st.replay.speed);
      if (opt) ui.speed.value = opt.value;
    }
    updateReplayPos();   // replay_state comes a few times a second: no DOM churn
    refreshButtons();
  }

  // ---- overlay, refreshed a few times a second -----------------------------------------------------
  let lastDrawMark = { t: performance.now(), n: 0 };
  let sourceMark = null;   // {t, frame}: frame number seen at time t, for the source rate
  const subjectRows = new Map();
  function rebuildSubjectRows() {
    ui.subjects.replaceChildren();
    subjectRows.clear();
    for (const name of st.topo.keys()) {
      const row = document.createElement("div");
      row.className = "subject";
      const a = document.createElement("span"); a.textContent = name;
      const b = document.createElement("span"); b.textContent = "–";
      row.append(a, b);
      ui.subjects.append(row);
      subjectRows.set(name, b);
    }
  }
  function percentile(sorted, q) {
    if (!sorted.length) return NaN;
    return sorted[Math.min(sorted.length - 1, Math.floor(q * sorted.length))];
  }
  function updateOverlay() {
    const now = performance.now();
    const marks = st.fpsMarks;
    let i = 0;
    while (i < marks.length && marks[i] < now - FPS_WINDOW_MS) i++;
    if (i) marks.splice(0, i);
    setText(ui.fps, st.connected ? String(Math.round(marks.length * 1000 / FPS_WINDOW_MS)) : "0");
    // the source's rate from the frame numbers (live): how many of its frames this page gets
    if (st.mode === "live" && st.connected && st.lastFrameNo !== null) {
      if (!sourceMark || now - sourceMark.t >= 2000 || st.lastFrameNo < sourceMark.frame) {
        if (sourceMark && st.lastFrameNo >= sourceMark.frame && now > sourceMark.t) {
          st.sourceRate = (st.lastFrameNo - sourceMark.frame) * 1000 / (now - sourceMark.t);
        }
        sourceMark = { t: now, frame: st.lastFrameNo };
      }
    } else {
      sourceMark = null;
      st.sourceRate = NaN;
    }
    setText(ui.sourcefps, Number.isFinite(st.sourceRate) ? String(Math.round(st.sourceRate)) : "–");
    const dt = now - lastDrawMark.t;
    if (dt >= 1000) { setText(ui.drawfps, String(Math.round((st.drawCount - lastDrawMark.n) * 1000 / dt))); lastDrawMark = { t: now, n: st.drawCount }; }
    if (st.latencyCount) {
      const s = st.latency.slice(0, st.latencyCount).sort();
      setText(ui.latency, fmt(percentile(s, 0.5) / 1000, 2) + " / " + fmt(percentile(s, 0.99) / 1000, 2) + " ms");
    }
    const dropped = st.serverDropped + st.gapDropped;
    setText(ui.dropped, st.mode === "file" ? "–" : String(dropped) + (dropped ? " (gaps " + st.gapDropped + ", server " + st.serverDropped + ")" : ""));
    setText(ui.received, String(st.framesReceived));
    const f = st.shownFrame;
    setText(ui.frameno, f && Number.isInteger(f.frame) ? String(f.frame) : "–");
    const scene = st.scene;
    if (scene) {
      for (const s of scene.subjects) {
        const el = subjectRows.get(s.name);
        if (!el) continue;
        const q = Number(s.quality);
        setText(el, (Number.isFinite(q) ? "quality " + q.toFixed(2) : "quality –") +
                    (Number.isFinite(s.residual_mm) ? ", " + s.residual_mm.toFixed(1) + " mm" : ""));
        const cls = !Number.isFinite(q) ? "" : q >= 0.9 ? "q-good" : q >= 0.6 ? "q-fair" : "q-bad";
        if (el.className !== cls) el.className = cls;
      }
      setText(ui.unlabeled, String(scene.unlabeled));
      const miss = scene.missing;
      setText(ui.missing, miss.length ? miss.slice(0, MAX_MISSING_LISTED).join(" ") + (miss.length > MAX_MISSING_LISTED ? " …+" + (miss.length - MAX_MISSING_LISTED) : "") : "none");
    }
    if (st.mode === "file") updateReplayPos();
    refreshButtons();
    if (st.selected) updateInfo();
    setStatus();
  }

  // ---- test hook: read-only view of the state, and where something is drawn ------------------------
  window.vstViewer = {
    get framesReceived() { return st.framesReceived; },
    get connected() { return st.connected; },
    get connects() { return st.connects; },
    get lastFrame() { return st.lastFrame; },
    get hello() { return st.hello; },
    get mode() { return st.mode; },
    get paused() { return isPaused(); },
    get dropped() { return st.serverDropped + st.gapDropped; },
    get sourceRate() { return st.sourceRate; },
    get messagesBad() { return st.messagesBad; },
    get draws() { return st.drawCount; },
    get replay() { return Object.assign({}, st.replay); },
    get selected() { return st.selected ? Object.assign({}, st.selected) : null; },
    get missing() { return st.scene ? st.scene.missing.slice() : []; },
    screenPositionOf,
    // cost in ms of one draw and of handling one message (parse included): median, p99, mean
    // (browsers coarsen performance.now() to 0.1 ms or so: the mean is the figure for messages)
    costs() {
      const d = st.drawMs.sorted(), m = st.messageMs.sorted();
      return { draws: d.length, drawMsP50: percentile(d, 0.5), drawMsP99: percentile(d, 0.99), drawMsMean: st.drawMs.mean(),
               messages: m.length, messageMsP50: percentile(m, 0.5), messageMsP99: percentile(m, 0.99),
               messageMsMean: st.messageMs.mean() };
    },
    markerStates() {
      return st.scene ? st.scene.markers.map((m) => ({ subject: m.subject, name: m.name, state: KIND_NAMES[m.kind] })) : [];
    },
  };

  if (st.mode === "file") ui.replay.classList.remove("hidden");
  resize();
  resetView();
  setInterval(updateOverlay, OVERLAY_PERIOD_MS);
  requestAnimationFrame(frameLoop);
  connect();
})();
