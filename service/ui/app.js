// The operator page: reads the server-sent events of /ui/events (with the robot token
// from the URL fragment, #token=..., sent as a bearer header, never in a URL) and draws
// them. No framework, no build step, nothing fetched from elsewhere.
"use strict";

const state = { token: null, sessions: new Map(), made: 0 }; // session id -> its element

function tokenFromFragment() {
  const m = /(?:^|[#&])token=([^&]*)/.exec(location.hash);
  if (!m) return null;
  try {
    return decodeURIComponent(m[1]);
  } catch (err) {
    return m[1]; // a malformed escape: take it as typed
  }
}

function setStatus(text, ok) {
  const el = document.getElementById("status");
  el.textContent = text;
  el.className = "status " + (ok ? "ok" : "bad");
}

async function connect() {
  const headers = state.token ? { Authorization: "Bearer " + state.token } : {};
  let resp;
  try {
    resp = await fetch("/ui/events", { headers, cache: "no-store" });
  } catch (err) {
    setStatus("cannot reach the server; retrying", false);
    return setTimeout(connect, 2000);
  }
  if (resp.status === 401) {
    setStatus("this server needs its token", false);
    document.getElementById("tokenform").hidden = false;
    return;
  }
  if (!resp.ok) {
    setStatus("event stream refused: HTTP " + resp.status + "; retrying", false);
    return setTimeout(connect, 2000);
  }
  setStatus("live", true);
  const reader = resp.body.getReader();
  const decoder = new TextDecoder();
  let buffer = "";
  try {
    for (;;) {
      const { value, done } = await reader.read();
      if (done) break;
      buffer += decoder.decode(value, { stream: true });
      let cut;
      while ((cut = buffer.indexOf("\n\n")) >= 0) {
        const block = buffer.slice(0, cut);
        buffer = buffer.slice(cut + 2);
        const data = block.split("\n").filter((l) => l.startsWith("data: ")).map((l) => l.slice(6)).join("\n");
        if (data) render(JSON.parse(data));
      }
    }
    setStatus("stream ended; reconnecting", false);
  } catch (err) {
    setStatus("stream broken (" + err + "); reconnecting", false);
    try { reader.cancel(); } catch (e) { /* already closed */ }
  }
  setTimeout(connect, 1000);
}

// Every live replica of the namespace (GET /v1/fleet), each with a link to its own page
// where its HTTP address is one a browser can reach (a replica bound to 0.0.0.0 behind a
// proxy is listed without one).
async function pollFleet() {
  const headers = state.token ? { Authorization: "Bearer " + state.token } : {};
  try {
    const resp = await fetch("/v1/fleet", { headers, cache: "no-store" });
    if (resp.ok) renderFleet(await resp.json());
  } catch (err) { /* the event stream reports an unreachable server */ }
  setTimeout(pollFleet, 2000);
}

function renderFleet(view) {
  window.focuspoolFleet = view; // for the browser test
  const rows = (view.replicas || []).map((r) => {
    const http = r.http || {};
    const reachable = http.port && http.host && !["0.0.0.0", "::"].includes(http.host);
    const page = reachable ? `http://${http.host}:${http.port}/ui${location.hash}` : null;
    const name = page ? `<a href="${esc(page)}">${esc(r.server_id)}</a>` : esc(r.server_id);
    const me = r.server_id === view.this ? " (this page)" : "";
    return `<tr><td>${name}${esc(me)}</td><td>${esc(r.ready ? "ready" : "not ready")}</td>` +
      `<td>${esc((r.model || {}).version || "-")}</td><td>${esc(r.requests_ok)}</td><td>${esc(r.queue_depth)}</td>` +
      `<td>${esc(r.encoder_frames)} / ${esc(r.cached_frames)}</td></tr>`;
  });
  const total = (view.replicas || []).reduce((a, r) => a + (r.requests_ok || 0), 0);
  document.getElementById("fleet").innerHTML =
    `<table class="fleet"><tr><th>replica</th><th>state</th><th>model</th><th>requests ok</th><th>queue</th>` +
    `<th>frames encoded / cached</th></tr>${rows.join("")}</table>` +
    `<p class="dim">${rows.length} replica(s), ${esc(total)} requests answered in all</p>`;
}

function esc(s) {
  return String(s).replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" })[c]);
}

function kv(obj) {
  return "<dl class='kv'>" + Object.entries(obj).filter(([, v]) => v !== null && v !== undefined)
    .map(([k, v]) => `<dt>${esc(k)}</dt><dd>${esc(typeof v === "object" ? JSON.stringify(v) : v)}</dd>`).join("") + "</dl>";
}

function render(snap) {
  window.focuspoolLast = snap; // for the browser test and for a curious operator's console
  const m = snap.model || {};
  document.getElementById("modelbody").innerHTML = kv({
    name: m.name, version: m.version, trained: m.trained, created: m.created,
    sampler: m.sampler, pooling: m.pooling && `${m.pooling} ${m.stage || ""}`, precision: m.precision,
    checkpoint: (m.provenance || {}).checkpoint, "training commit": (m.provenance || {}).training_commit,
    step: (m.provenance || {}).step, dataset: (m.provenance || {}).dataset, evaluation: m.evaluation,
  });
  renderServer(snap.server || {});
  renderSessions(snap.sessions || []);
}

function renderServer(s) {
  const req = s.requests || {};
  const errors = Object.entries(req).filter(([k]) => k !== "ok").reduce((a, [, v]) => a + v, 0);
  const reloads = s.reloads || {};
  document.getElementById("serverstats").innerHTML = [
    ["sessions", s.sessions], ["queue depth", s.queue_depth], ["requests ok", req.ok || 0], ["errors", errors],
    ["reloads ok / failed", `${reloads.ok || 0} / ${reloads.failed || 0}`],
  ].map(([k, v]) => `<div><b>${esc(v)}</b>${esc(k)}</div>`).join("");
  const box = document.getElementById("histograms");
  const wanted = [["queue", "queue"], ["preprocess", "preprocess"], ["encode", "encode"], ["sample", "sample"],
                  ["request", "request, server side"]];
  for (const [key, label] of wanted) {
    drawHistogram(box, "hist-" + key, `${label} (ms)`, (s.stages_s || {})[key], 1000);
  }
  drawHistogram(box, "hist-batch", "batch size", s.batch_size, 1);
}

function figure(box, id, caption, w, h) {
  let fig = document.getElementById(id);
  if (!fig) {
    fig = document.createElement("figure");
    fig.id = id;
    fig.innerHTML = `<canvas width="${w}" height="${h}"></canvas><figcaption></figcaption>`;
    box.appendChild(fig);
  }
  fig.querySelector("figcaption").textContent = caption;
  return fig.querySelector("canvas");
}

function drawHistogram(box, id, caption, hist, scale) {
  const cv = figure(box, id, caption, 230, 110);
  const ctx = cv.getContext("2d");
  ctx.clearRect(0, 0, cv.width, cv.height);
  if (!hist || !hist.counts || !hist.counts.length) return;
  const counts = hist.counts, max = Math.max(1, ...counts), bw = cv.width / counts.length;
  cv.dataset.count = String(hist.total);
  ctx.fillStyle = "#3b6fd1";
  counts.forEach((c, i) => {
    const h = (c / max) * (cv.height - 22);
    ctx.fillRect(i * bw + 1, cv.height - 16 - h, bw - 2, h);
  });
  ctx.fillStyle = "#4a5262";
  ctx.font = "9px sans-serif";
  hist.le.forEach((le, i) => {
    if (i % 3 === 0) ctx.fillText(le === "+Inf" ? "inf" : String(+(parseFloat(le) * scale).toPrecision(2)), i * bw, cv.height - 4);
  });
  figure(box, id, `${caption}: ${hist.total} observed`, 230, 110);
}

function renderSessions(list) {
  const box = document.getElementById("sessions");
  if (!list.length) return;
  const seen = new Set();
  for (const s of list) {
    seen.add(s.id);
    let el = state.sessions.get(s.id); // by the id itself: ids that differ only in . : _ stay apart
    if (!el) {
      el = document.createElement("div");
      el.className = "session";
      el.dataset.session = s.id;
      el.dataset.key = String(state.made++); // never reused, so element ids stay unique
      state.sessions.set(s.id, el);
      el.innerHTML = "<h3></h3><div class='row cams'></div><div class='row'><figure><canvas class='chunk' width='420' height='170'></canvas><figcaption>planned chunk: x, y, z from the observation's row (mm) and gripper (dashed, -1 open to +1 closed); executable rows shaded, rows given as a prefix marked</figcaption></figure><div class='info'></div></div>";
      box.appendChild(el);
    }
    const t = s.timing || {};
    el.querySelector("h3").textContent = `${s.id}`;
    const err = s.last_error ? `<div class="error">last error ${esc(s.last_error.age_s)} s ago: ${esc(s.last_error.code)}: ${esc(s.last_error.message)}</div>` : "";
    el.querySelector(".info").innerHTML = kv({
      "frame": s.frame_id, "updated": s.age_s === null ? null : `${s.age_s} s ago`, "request rate": `${s.rate_hz} Hz`,
      "queue": fmt(t.queue_ms), "preprocess": fmt(t.preprocess_ms), "encode": fmt(t.encode_ms), "sample": fmt(t.sample_ms),
      "inference": fmt(t.inference_ms), "batch": t.batch_size,
    }) + err;
    const cams = el.querySelector(".cams");
    Object.entries(s.cameras || {}).forEach(([cam, c], k) => drawCamera(cams, `s${el.dataset.key}-cam${k}`, cam, c));
    if (s.chunk) drawChunk(el.querySelector("canvas.chunk"), s.chunk);
  }
  for (const [sid, el] of [...state.sessions]) {
    if (!seen.has(sid)) {
      el.remove();
      state.sessions.delete(sid);
    }
  }
  for (const child of [...box.children]) if (!child.dataset.session) child.remove(); // the placeholder
}

function fmt(ms) {
  return ms === undefined || ms === null ? null : `${ms.toFixed(1)} ms`;
}

function drawCamera(box, id, cam, c) {
  const size = 252;
  const cv = figure(box, id, `${cam}: frame as received, attention over the crop the encoder read`, size, size);
  const img = new Image();
  img.onload = () => {
    const ctx = cv.getContext("2d");
    ctx.clearRect(0, 0, size, size);
    ctx.drawImage(img, 0, 0, size, size);
    if (!c.attention) return;
    const [H, W] = c.image_hw || [img.height, img.width];
    const [h, w] = c.crop_hw || [H, W];
    const top = Math.floor((H - h) / 2), left = Math.floor((W - w) / 2); // the server's centre crop
    const sx = size / W, sy = size / H;
    const grid = c.attention, gh = grid.length, gw = grid[0].length;
    const max = Math.max(1e-12, ...grid.flat());
    let lit = 0;
    for (let i = 0; i < gh; i++) {
      for (let j = 0; j < gw; j++) {
        const a = grid[i][j] / max;
        if (a > 0.02) lit++;
        ctx.fillStyle = `rgba(255, 40, 0, ${(0.65 * a).toFixed(3)})`;
        ctx.fillRect((left + (j * w) / gw) * sx, (top + (i * h) / gh) * sy, (w / gw) * sx + 0.5, (h / gh) * sy + 0.5);
      }
    }
    ctx.strokeStyle = "rgba(255,255,255,0.8)";
    ctx.strokeRect(left * sx, top * sy, w * sx, h * sy);
    cv.dataset.attentionCells = String(lit);
  };
  img.src = c.jpeg;
}

function drawChunk(cv, chunk) {
  const ctx = cv.getContext("2d");
  const W = cv.width, H = cv.height, pad = 24, n = chunk.pos.length;
  ctx.clearRect(0, 0, W, H);
  const x = (i) => pad + (i * (W - 2 * pad)) / Math.max(1, n - 1);
  ctx.fillStyle = "rgba(59,111,209,0.10)";
  ctx.fillRect(x(chunk.start), 0, x(chunk.start + chunk.n_steps - 1) - x(chunk.start), H);
  if (chunk.prefix_rows) {
    ctx.fillStyle = "rgba(0,160,90,0.15)";
    ctx.fillRect(x(chunk.start), 0, x(chunk.start + chunk.prefix_rows - 1) - x(chunk.start), H);
  }
  // each axis relative to the row of the observation's own tick, in mm: the motion planned
  const base = chunk.pos[Math.min(chunk.start, n - 1)];
  const rel = chunk.pos.map((p) => p.map((v, k) => 1000 * (v - base[k])));
  const all = rel.flat();
  const lo = Math.min(...all, -1), hi = Math.max(...all, 1), span = hi - lo;
  const y = (v) => H - pad - ((v - lo) / span) * (H - 2 * pad);
  ["#d1453b", "#2e9e5b", "#3b6fd1"].forEach((colour, k) => {
    ctx.strokeStyle = colour;
    ctx.beginPath();
    rel.forEach((p, i) => (i ? ctx.lineTo(x(i), y(p[k])) : ctx.moveTo(x(i), y(p[k]))));
    ctx.stroke();
    ctx.fillStyle = colour;
    ctx.fillText("xyz"[k], W - pad + 4, y(rel[n - 1][k]) + 3);
  });
  ctx.setLineDash([4, 3]);
  ctx.strokeStyle = "#555";
  ctx.beginPath();
  const g = (v) => H - pad - ((v + 1) / 2) * (H - 2 * pad); // gripper: -1 open .. +1 closed
  chunk.gripper.forEach((v, i) => (i ? ctx.lineTo(x(i), g(v)) : ctx.moveTo(x(i), g(v))));
  ctx.stroke();
  ctx.setLineDash([]);
  ctx.fillStyle = "#4a5262";
  ctx.font = "10px sans-serif";
  ctx.fillText(`${hi.toFixed(0)} mm`, 2, pad - 6);
  ctx.fillText(`${lo.toFixed(0)} mm`, 2, H - 16);
  ctx.fillText("row 0", pad, H - 6);
  ctx.fillText(`row ${n - 1}`, W - pad - 30, H - 6);
}

document.getElementById("tokenform").addEventListener("submit", (ev) => {
  ev.preventDefault();
  state.token = document.getElementById("token").value;
  history.replaceState(null, "", "#token=" + encodeURIComponent(state.token));
  document.getElementById("tokenform").hidden = true;
  connect();
});

state.token = tokenFromFragment();
connect();
pollFleet();
