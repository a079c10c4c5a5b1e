// The status page: polls GET /v1/status, draws the scenes, their live numbers and a view from above of the
// last localized camera positions over the mapping cameras, and localizes a photo picked or taken in the
// browser. Plain browser JavaScript, no library and no build step; it talks to this server only.
"use strict";

const POLL_MS = 2000;
const SVG_NS = "http://www.w3.org/2000/svg";
const TOKEN_KEY = "ascore-query-token";

let previous = null; // {atMs, answered: {scene: count}} of the last poll, for request rates
let pollTimer = null;

function token() {
  return sessionStorage.getItem(TOKEN_KEY);
}

function authHeaders() {
  const t = token();
  return t ? { Authorization: "Bearer " + t } : {};
}

function el(tag, attrs, ...children) {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs || {})) node.setAttribute(key, value);
  for (const child of children) node.append(child);
  return node;
}

function svg(tag, attrs) {
  const node = document.createElementNS(SVG_NS, tag);
  for (const [key, value] of Object.entries(attrs || {})) node.setAttribute(key, String(value));
  return node;
}

function fixed(value, digits) {
  return value === null || value === undefined ? "-" : Number(value).toFixed(digits);
}

function duration(seconds) {
  if (seconds < 120) return Math.round(seconds) + " s";
  if (seconds < 7200) return Math.round(seconds / 60) + " min";
  return (seconds / 3600).toFixed(1) + " h";
}

// The contract's accuracy (the trainer's evaluation on held-out frames), in one line.
function accuracyText(accuracy) {
  if (!accuracy) return "not recorded";
  const t = accuracy.median_translation_cm, r = accuracy.median_rotation_deg;
  const parts = [];
  if (t !== undefined && t !== null) parts.push(fixed(t, 1) + " cm / " + fixed(r, 1) + " deg median");
  if (accuracy.pct_5cm_5deg !== undefined) parts.push(fixed(accuracy.pct_5cm_5deg, 1) + " % in 5 cm / 5 deg");
  if (accuracy.frames !== undefined) parts.push(accuracy.frames + " frames");
  return parts.length ? parts.join(", ") : "recorded";
}

function renderTable(report, rates) {
  const body = document.querySelector("#scenes tbody");
  body.replaceChildren();
  for (const scene of report.scenes) {
    const answered = scene.localized + scene.not_localized;
    const summary = scene.recent_summary;
    const latency = summary.latency_ms;
    const row = el(
      "tr",
      { "data-scene": scene.id },
      el("td", { "data-field": "id" }, scene.id),
      el("td", { "data-field": "mode" }, scene.state === "on_store" ? scene.mode + " (on store)" : scene.mode),
      el("td", {}, scene.input_width + " x " + scene.input_height),
      el("td", { class: "accuracy", "data-field": "accuracy" }, accuracyText(scene.accuracy)),
      el("td", { class: "num", "data-field": "answered" }, String(answered)),
      el("td", { class: "num", "data-field": "rate" }, rates[scene.id] === undefined ? "-" : fixed(rates[scene.id], 2) + " /s"),
      el("td", { class: "num", "data-field": "localized" },
        summary.localized_ratio === null ? "-" : fixed(100 * summary.localized_ratio, 0) + " %"),
      el("td", { class: "num", "data-field": "latency" },
        latency ? fixed(latency.p50, 1) + " / " + fixed(latency.p95, 1) + " / " + fixed(latency.p99, 1) + " ms" : "-"),
    );
    body.append(row);
  }
  document.getElementById("window-note").textContent = report.recent_capacity
    ? "Localized share and latency over each scene's last " + report.recent_capacity +
      " answers; rates between the last two refreshes."
    : "recent_answers = 0: no answers are kept, so there are no positions, shares or latencies to show.";
}

// A nice scale-bar length in metres, about a fifth of `span`.
function scaleBar(span) {
  const raw = span / 5;
  const power = Math.pow(10, Math.floor(Math.log10(raw)));
  return [1, 2, 5, 10].map((m) => m * power).find((m) => m >= raw) || raw;
}

function renderPlan(scene, nowMs) {
  const size = 320, pad = 16;
  const recent = scene.recent.filter((a) => a.plan_uv);
  const points = scene.mapping_cameras_uv.concat(recent.map((a) => a.plan_uv));
  const figure = el("figure", { class: "plan", "data-scene": scene.id }, el("figcaption", {}, scene.id));
  const drawing = svg("svg", { class: "plan", viewBox: "0 0 " + size + " " + size, role: "img" });
  const title = svg("title", {});
  title.textContent =
    scene.id + ": " + scene.mapping_cameras_uv.length + " mapping cameras, " + recent.length + " recent positions";
  drawing.append(title);
  if (points.length === 0) {
    const note = svg("text", { x: pad, y: size / 2 });
    note.textContent = "no positions yet";
    drawing.append(note);
  } else {
    const us = points.map((p) => p[0]), vs = points.map((p) => p[1]);
    const uMin = Math.min(...us), uMax = Math.max(...us), vMin = Math.min(...vs), vMax = Math.max(...vs);
    const span = Math.max(uMax - uMin, vMax - vMin, 0.5);
    const scale = (size - 2 * pad) / span;
    const uMid = (uMin + uMax) / 2, vMid = (vMin + vMax) / 2;
    // Plan v points up on the screen (SVG's y points down), so the scene is seen from above, not mirrored.
    const x = (p) => size / 2 + (p[0] - uMid) * scale;
    const y = (p) => size / 2 - (p[1] - vMid) * scale;
    for (const p of scene.mapping_cameras_uv) drawing.append(svg("circle", { class: "mapping", cx: x(p), cy: y(p), r: 1.6 }));
    recent.forEach((answer, i) => {
      // Older answers fade; the newest is ringed.
      const ageS = Math.max(0, (nowMs - answer.at_unix_ms) / 1000);
      const opacity = Math.max(0.15, Math.exp(-ageS / 300)).toFixed(2);
      drawing.append(svg("circle", { class: "recent", cx: x(answer.plan_uv), cy: y(answer.plan_uv), r: 3, "fill-opacity": opacity }));
      if (i === recent.length - 1) {
        drawing.append(svg("circle", { class: "latest", cx: x(answer.plan_uv), cy: y(answer.plan_uv), r: 7 }));
      }
    });
    const bar = scaleBar(span);
    drawing.append(svg("line", { class: "scale", x1: pad, y1: size - pad, x2: pad + bar * scale, y2: size - pad }));
    const label = svg("text", { x: pad, y: size - pad - 5 });
    label.textContent = bar + " m";
    drawing.append(label);
  }
  figure.append(drawing);
  figure.append(el("div", { class: "muted" },
    scene.mapping_cameras_uv.length + " mapping cameras (grey), " + recent.length + " recent positions (red); " +
    "plan from " + scene.plan.source.replace("_", " ")));
  return figure;
}

function renderSceneChoice(report) {
  const select = document.getElementById("scene");
  const chosen = select.value;
  const ids = report.scenes.map((s) => s.id);
  if (ids.join(",") === Array.from(select.options).map((o) => o.value).join(",")) return;
  select.replaceChildren(...ids.map((id) => el("option", { value: id }, id)));
  if (ids.includes(chosen)) select.value = chosen;
}

function render(report) {
  const nowMs = Date.now();
  const answered = {};
  for (const s of report.scenes) answered[s.id] = s.localized + s.not_localized;
  const rates = {};
  if (previous) {
    const dt = (nowMs - previous.atMs) / 1000;
    for (const [id, count] of Object.entries(answered)) {
      if (id in previous.answered && dt > 0) rates[id] = Math.max(0, count - previous.answered[id]) / dt;
    }
  }
  previous = { atMs: nowMs, answered };
  document.getElementById("server").textContent =
    "version " + report.version + ", up " + duration(report.uptime_s) + ", " + report.scenes.length + " scenes";
  renderTable(report, rates);
  document.getElementById("plans").replaceChildren(...report.scenes.map((s) => renderPlan(s, nowMs)));
  renderSceneChoice(report);
}

async function poll() {
  clearTimeout(pollTimer);
  try {
    const response = await fetch("/v1/status", { headers: authHeaders(), cache: "no-store" });
    if (response.status === 401) {
      document.getElementById("main").hidden = true;
      document.getElementById("token-panel").hidden = false;
      document.getElementById("server").textContent = "needs the query token";
      if (token()) document.getElementById("token-error").textContent = "That token was refused.";
      return; // polling resumes when a token is given
    }
    if (!response.ok) throw new Error("status " + response.status);
    document.getElementById("token-panel").hidden = true;
    document.getElementById("main").hidden = false;
    render(await response.json());
  } catch (error) {
    document.getElementById("server").textContent = "cannot reach the server (" + error.message + "); retrying";
  }
  pollTimer = setTimeout(poll, POLL_MS);
}

// ---- EXIF: the focal length of a JPEG, if its camera wrote one (TIFF 6.0 and Exif 2.32 tag numbers).

function exifFocal(buffer) {
  const view = new DataView(buffer);
  if (view.byteLength < 4 || view.getUint16(0) !== 0xffd8) return null;
  let offset = 2;
  while (offset + 4 <= view.byteLength) {
    const marker = view.getUint16(offset);
    const length = view.getUint16(offset + 2);
    if ((marker & 0xff00) !== 0xff00 || marker === 0xffda) return null; // not a marker, or image data began
    if (marker === 0xffe1 && offset + 10 <= view.byteLength && view.getUint32(offset + 4) === 0x45786966) {
      return readTiff(view, offset + 10, offset + 2 + length);
    }
    offset += 2 + length;
  }
  return null;
}

function readTiff(view, start, end) {
  if (end > view.byteLength || start + 8 > end) return null;
  const little = view.getUint16(start) === 0x4949;
  const u16 = (at) => view.getUint16(start + at, little);
  const u32 = (at) => view.getUint32(start + at, little);
  const inside = (at, n) => start + at + n <= end;
  const entries = (ifd) => {
    const tags = {};
    if (!inside(ifd, 2)) return tags;
    const count = u16(ifd);
    for (let i = 0; i < count && inside(ifd + 2 + 12 * i, 12); i++) {
      const entry = ifd + 2 + 12 * i;
      const type = u16(entry + 2);
      if (type === 3) tags[u16(entry)] = u16(entry + 8); // SHORT
      else if (type === 4) tags[u16(entry)] = u32(entry + 8); // LONG
      else if (type === 5 || type === 10) { // RATIONAL at an offset
        const at = u32(entry + 8);
        if (inside(at, 8) && u32(at + 4) !== 0) tags[u16(entry)] = u32(at) / u32(at + 4);
      }
    }
    return tags;
  };
  const ifd0 = entries(u32(4));
  const exif = ifd0[0x8769] ? entries(ifd0[0x8769]) : {};
  return {
    focalMm: exif[0x920a],
    focal35Mm: exif[0xa405],
    planeXResolution: exif[0xa20e],
    planeUnit: exif[0xa210],
    pixelX: exif[0xa002],
    pixelY: exif[0xa003],
  };
}

// Focal length in pixels of the (EXIF-oriented) photo of `width` x `height`, and where it came from.
function focalPixels(exif, width, height) {
  if (!exif) return null;
  const unitMm = { 2: 25.4, 3: 10, 4: 1, 5: 0.001 }[exif.planeUnit || 2];
  if (exif.focalMm && exif.planeXResolution && unitMm) {
    // Pixels per millimetre on the sensor at the camera's own resolution, scaled to this photo's.
    const own = Math.max(exif.pixelX || 0, exif.pixelY || 0);
    const resize = own ? Math.max(width, height) / own : 1;
    return { focal: exif.focalMm * (exif.planeXResolution / unitMm) * resize, source: "EXIF focal length and sensor resolution" };
  }
  if (exif.focal35Mm) {
    // The 35 mm equivalent is defined over the frame diagonal (36 x 24 mm).
    return { focal: (exif.focal35Mm * Math.hypot(width, height)) / Math.hypot(36, 24), source: "EXIF 35 mm equivalent focal length" };
  }
  return null;
}

async function onPhoto() {
  const file = document.getElementById("photo").files[0];
  const source = document.getElementById("intrinsics-source");
  if (!file) return;
  const bitmap = await createImageBitmap(file); // applies the EXIF orientation, as the server does
  const width = bitmap.width, height = bitmap.height;
  bitmap.close();
  document.getElementById("cx").value = (width / 2).toFixed(1);
  document.getElementById("cy").value = (height / 2).toFixed(1);
  const focal = focalPixels(exifFocal(await file.arrayBuffer()), width, height);
  if (focal) {
    document.getElementById("fx").value = focal.focal.toFixed(1);
    document.getElementById("fy").value = focal.focal.toFixed(1);
    source.textContent = "(" + width + " x " + height + "; focal from " + focal.source + ", centre assumed)";
  } else {
    source.textContent = "(" + width + " x " + height + "; no focal length in the file: type fx and fy)";
  }
}

function showAnswer(answer) {
  const lines = answer.localized
    ? [
        "Localized, confidence " + fixed(answer.confidence, 2),
        "Camera centre (world, m): " + answer.camera_center.map((c) => fixed(c, 3)).join(", "),
        answer.inliers + " of " + answer.correspondences + " correspondences are inliers; " +
          fixed(answer.timings_ms.total, 1) + " ms in the pipeline",
      ]
    : ["Not localized: " + answer.reason.code + " (" + answer.reason.message + ")"];
  document.getElementById("answer").replaceChildren(
    ...lines.map((line) => el("p", { class: answer.localized ? "localized" : "not-localized" }, line)),
    el("details", {}, el("summary", {}, "Answer"), el("pre", {}, JSON.stringify(answer, null, 2))),
  );
}

async function onLocalize(event) {
  event.preventDefault();
  const button = document.getElementById("localize-button");
  const form = new FormData();
  form.append("image", document.getElementById("photo").files[0]);
  for (const field of ["fx", "fy", "cx", "cy"]) form.append(field, document.getElementById(field).value);
  const scene = document.getElementById("scene").value;
  button.disabled = true;
  try {
    const response = await fetch("/v1/scenes/" + encodeURIComponent(scene) + "/localize", {
      method: "POST",
      body: form,
      headers: authHeaders(),
    });
    const body = await response.json();
    if (response.ok) showAnswer(body);
    else document.getElementById("answer").replaceChildren(el("p", { class: "error" }, body.title + ": " + (body.detail || body.code)));
  } catch (error) {
    document.getElementById("answer").replaceChildren(el("p", { class: "error" }, "Request failed: " + error.message));
  } finally {
    button.disabled = false;
  }
  poll();
}

document.addEventListener("DOMContentLoaded", () => {
  document.getElementById("token-form").addEventListener("submit", (event) => {
    event.preventDefault();
    sessionStorage.setItem(TOKEN_KEY, document.getElementById("token").value);
    document.getElementById("token-error").textContent = "";
    poll();
  });
  document.getElementById("photo").addEventListener("change", () => {
    onPhoto().catch((error) => {
      document.getElementById("intrinsics-source").textContent = "(cannot read this photo: " + error.message + ")";
    });
  });
  document.getElementById("localize-form").addEventListener("submit", onLocalize);
  poll();
});
