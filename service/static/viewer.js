// evpr viewer, query page: a window of events in (an uploaded recording or a dataset sample),
// POST /localize, then the frame, the matches, the estimate and the map.
"use strict";

const $ = (id) => document.getElementById(id);
const state = { info: null, points: null, recording: null, samples: [], last: null, trail: [], following: null };

function setStatus(text, isError) {
  const s = $("status");
  s.textContent = text;
  s.className = isError ? "error" : "";
}

// ---- map -------------------------------------------------------------------------------------
function drawMap(result, truth) {
  const canvas = $("map"), ctx = canvas.getContext("2d");
  const W = canvas.width, H = canvas.height, pad = 16;
  ctx.clearRect(0, 0, W, H);
  ctx.fillStyle = "#f7f7f4";
  ctx.fillRect(0, 0, W, H);
  const pts = state.points;
  if (!pts || pts.count === 0) return;
  const lats = pts.lat.slice(), lons = pts.lon.slice();
  const extra = [];
  if (result) extra.push([result.location.lat, result.location.lon]);
  if (truth) extra.push([truth.lat, truth.lon]);
  for (const p of state.trail) extra.push([p.lat, p.lon]);
  for (const [a, o] of extra) { lats.push(a); lons.push(o); }
  const lat0 = Math.min(...lats), lat1 = Math.max(...lats);
  const lon0 = Math.min(...lons), lon1 = Math.max(...lons);
  const kx = Math.cos(((lat0 + lat1) / 2) * Math.PI / 180);  // metres per degree of lon vs lat
  const spanX = Math.max((lon1 - lon0) * kx, 1e-6), spanY = Math.max(lat1 - lat0, 1e-6);
  const s = Math.min((W - 2 * pad) / spanX, (H - 2 * pad) / spanY);
  const ox = (W - spanX * s) / 2, oy = (H - spanY * s) / 2;
  const xy = (lat, lon) => [ox + (lon - lon0) * kx * s, H - (oy + (lat - lat0) * s)];
  const pxPerM = s / 111320;
  ctx.fillStyle = "#9a9a9a";
  for (let i = 0; i < pts.count && i < pts.lat.length; i++) {
    const [x, y] = xy(pts.lat[i], pts.lon[i]);
    ctx.fillRect(x - 1, y - 1, 2, 2);
  }
  const dot = (lat, lon, color, r) => {
    const [x, y] = xy(lat, lon);
    ctx.beginPath(); ctx.arc(x, y, r, 0, 2 * Math.PI); ctx.fillStyle = color; ctx.fill();
    return [x, y];
  };
  if (state.trail.length) {
    ctx.strokeStyle = "#dd6b20"; ctx.lineWidth = 2;
    ctx.beginPath();
    state.trail.forEach((p, i) => { const [x, y] = xy(p.lat, p.lon); i ? ctx.lineTo(x, y) : ctx.moveTo(x, y); });
    ctx.stroke();
    for (const p of state.trail) dot(p.lat, p.lon, "#dd6b20", 3);
  }
  if (result && result.matches.length) {
    const m = result.matches[0];
    dot(m.lat, m.lon, "#2b6cb0", 4);
  }
  let est = null;
  if (result) {
    const { lat, lon } = result.location;
    const [x, y] = xy(lat, lon);
    ctx.beginPath(); ctx.arc(x, y, Math.max(4, 35 * pxPerM), 0, 2 * Math.PI);
    ctx.strokeStyle = "rgba(200,30,30,0.6)"; ctx.lineWidth = 1.5; ctx.stroke();
    est = dot(lat, lon, "#c81e1e", 5);
  }
  if (truth) {
    const g = dot(truth.lat, truth.lon, "#1a8f3a", 5);
    if (est) {
      ctx.beginPath(); ctx.moveTo(est[0], est[1]); ctx.lineTo(g[0], g[1]);
      ctx.strokeStyle = "#333"; ctx.setLineDash([4, 3]); ctx.stroke(); ctx.setLineDash([]);
    }
  }
}

// ---- result ----------------------------------------------------------------------------------
async function thumb(img, id) {
  try {
    const resp = await evpr.fetch(`/images/${encodeURIComponent(id)}?size=160`);
    img.src = URL.createObjectURL(await resp.blob());
  } catch (e) {
    img.alt = `no image (${e.message})`;
  }
}

function showResult(out, truth, tookMs) {
  $("result").hidden = false;
  if (out.frame_png_base64) $("frame").src = "data:image/png;base64," + out.frame_png_base64;
  const loc = out.location;
  // a fix when p_correct clears the threshold (docs/confidence.md); an answer without p_correct
  // comes from uncalibrated models and is a fix as before
  const fix = out.fix !== false;
  const p = loc.p_correct == null ? "n/a" : loc.p_correct.toFixed(2);
  $("fix").textContent = fix ? "fix" : "NO FIX";
  $("fix").className = fix ? "fix yes" : "fix no";
  $("fix").title = out.fix_reason || "";
  $("fix").dataset.fix = String(fix);
  let text = `estimate ${loc.lat.toFixed(6)}, ${loc.lon.toFixed(6)} · p_correct ${p} · confidence ${loc.confidence.toFixed(2)} · support ${loc.support}`;
  if (out.fix_reason) text += ` · ${out.fix_reason}`;
  if (truth) {
    const err = evpr.haversine(loc.lat, loc.lon, truth.lat, truth.lon);
    text += ` · ground truth ${truth.lat.toFixed(6)}, ${truth.lon.toFixed(6)} · error ${err.toFixed(1)} m`;
    $("estimate").dataset.errorM = err.toFixed(1);
  } else {
    delete $("estimate").dataset.errorM;
  }
  $("estimate").textContent = text;
  const tb = $("timings").tBodies[0];
  tb.replaceChildren();
  for (const [k, v] of Object.entries(out.timings_ms)) {
    const tr = document.createElement("tr");
    tr.append(evpr.el("th", {}, k), evpr.el("td", {}, v.toFixed(2)));
    tb.append(tr);
  }
  const tr = document.createElement("tr");
  tr.append(evpr.el("th", {}, "browser round trip"), evpr.el("td", {}, tookMs.toFixed(1)));
  tb.append(tr);
  const ol = $("matches");
  ol.replaceChildren();
  for (const m of out.matches) {
    const li = evpr.el("li", { "data-id": m.id });
    const img = evpr.el("img", { alt: m.id, width: "160" });
    const cap = evpr.el("span", {}, `#${m.rank} ${m.id} · d ${m.retrieval_distance.toFixed(3)}` +
      (m.rerank_score === null || m.rerank_score === undefined ? "" : ` · p ${m.rerank_score.toFixed(2)}`));
    if (truth) {
      const e = evpr.haversine(m.lat, m.lon, truth.lat, truth.lon);
      cap.textContent += ` · ${e.toFixed(0)} m`;
      if (e <= 35) li.classList.add("correct");
    }
    li.append(img, cap);
    ol.append(li);
    thumb(img, m.id);
  }
  drawMap(out, truth);
}

// ---- query -----------------------------------------------------------------------------------
function options() {
  const p = new URLSearchParams();
  p.set("top_k", String(Math.max(1, parseInt($("top-k").value, 10) || 10)));
  p.set("rerank", $("rerank").checked ? "true" : "false");
  p.set("return_frame", "true");
  return p;
}

async function localize(extra) {
  const windowMs = parseFloat($("window-ms").value) || 25;
  let url, truth = null;
  const sample = $("samples").hidden ? "" : $("sample").value;
  if (state.source === "sample" && sample) {
    const [trav, idx] = sample.split("/");
    url = `/samples/${encodeURIComponent(trav)}/${idx}/window?window_ms=${windowMs}`;
  } else if (state.recording) {
    url = `/recordings/${state.recording.id}/window?window_ms=${windowMs}&t_end_us=${$("t-end").value}`;
  } else {
    setStatus("drop a recording or pick a sample first", true);
    return;
  }
  const t0 = performance.now();
  setStatus("localising…");
  $("go").disabled = true;
  try {
    const win = await evpr.fetch(url);
    const h = (k) => win.headers.get("X-Evpr-" + k);
    if (h("Lat") !== null) truth = { lat: parseFloat(h("Lat")), lon: parseFloat(h("Lon")) };
    const body = await win.arrayBuffer();
    const p = options();
    for (const [k, v] of Object.entries(extra || {})) p.set(k, String(v));
    p.set("width", h("Width"));
    p.set("height", h("Height"));
    const resp = await evpr.fetch(`/localize?${p}`, {
      method: "POST", body, headers: { "Content-Type": "application/octet-stream" },
    });
    const out = await resp.json();
    const took = performance.now() - t0;
    state.last = out;
    if (!extra) state.trail = [];
    if (out.sequence) state.trail.push({ lat: out.sequence.location.lat, lon: out.sequence.location.lon });
    showResult(out, truth, took);
    setStatus(`${h("Events")} events in ${windowMs} ms ending at ${h("T-End-Us")} us · answered in ${took.toFixed(0)} ms`);
    document.body.dataset.state = "result";
    return out;
  } catch (e) {
    setStatus(e.message, true);
    document.body.dataset.state = "error";
    return null;
  } finally {
    $("go").disabled = false;
  }
}

// ---- tracks and sessions ----------------------------------------------------------------------
// Play the uploaded recording as a track: windows every `step` ms in one service session, so
// each answer carries a sequence estimate; their trail is drawn on the map.
async function play() {
  const rec = state.recording;
  if (!rec) return;
  const stepUs = Math.max(1, parseFloat($("step-ms").value) || 25) * 1000;
  const windowUs = (parseFloat($("window-ms").value) || 25) * 1000;
  const session = `viewer-${rec.id}-${Date.now().toString(36)}`;
  const ends = [];
  for (let t = rec.t_first_us + windowUs; t <= rec.t_last_us; t += stepUs) ends.push(Math.round(t));
  if (!ends.length) ends.push(rec.t_last_us);
  state.trail = [];
  state.source = "recording";
  $("play").disabled = true;
  document.body.dataset.state = "track";
  for (let i = 0; i < ends.length; i++) {
    $("t-end").value = String(ends[i]);
    const out = await localize({ session, sequence: 10 });
    if (!out) break;
    setStatus(`track ${session}: ${i + 1}/${ends.length} windows · sequence estimate ` +
      `${out.sequence.location.lat.toFixed(6)}, ${out.sequence.location.lon.toFixed(6)} (${out.sequence.method})` +
      (out.sequence.fix === false ? " · no fix" : ""));
  }
  document.body.dataset.trail = String(state.trail.length);
  document.body.dataset.state = "track-done";
  $("play").disabled = false;
  $("session").dataset.last = session;
}

async function listSessions() {
  const data = await (await evpr.fetch("/sessions")).json();
  const sel = $("session");
  sel.replaceChildren(evpr.el("option", { value: "" }, `— ${data.count} live sessions —`));
  for (const s of data.sessions) sel.append(evpr.el("option", { value: s.id }, `${s.id} (${s.queries} queries)`));
  if (sel.dataset.last && data.sessions.some((s) => s.id === sel.dataset.last)) sel.value = sel.dataset.last;
}

// Follow a live session (a robot's, or a track's): its trail of sequence estimates, once a second.
async function followTick() {
  const id = state.following;
  if (!id) return;
  try {
    const s = await (await evpr.fetch(`/sessions/${encodeURIComponent(id)}`)).json();
    state.trail = s.trail.map((p) => ({ lat: p.lat, lon: p.lon }));
    const last = s.trail[s.trail.length - 1];
    $("follow-status").textContent = `${s.id}: ${s.queries} queries, idle ${s.idle_s.toFixed(1)} s` +
      (last ? ` · last estimate ${last.lat.toFixed(6)}, ${last.lon.toFixed(6)} (confidence ${last.confidence.toFixed(2)})` : "");
    drawMap(state.last, null);
    document.body.dataset.follow = String(s.queries);
    setTimeout(followTick, 1000);
  } catch (e) {
    $("follow-status").textContent = e.message;
    state.following = null;
    $("follow").textContent = "Follow";
  }
}

function toggleFollow() {
  if (state.following) {
    state.following = null;
    $("follow").textContent = "Follow";
    return;
  }
  const id = $("session").value;
  if (!id) { $("follow-status").textContent = "list the sessions and pick one"; return; }
  state.following = id;
  $("follow").textContent = "Stop";
  followTick();
}

async function upload(file) {
  setStatus(`reading ${file.name}…`);
  try {
    const resp = await evpr.fetch(`/recordings?name=${encodeURIComponent(file.name)}`, {
      method: "POST", body: file, headers: { "Content-Type": "application/octet-stream" },
    });
    const rec = await resp.json();
    state.recording = rec;
    state.source = "recording";
    $("recording").hidden = false;
    $("rec-info").textContent = `${rec.name}: ${rec.format}, ${rec.width}x${rec.height}, ${rec.events} events, ` +
      `${((rec.t_last_us - rec.t_first_us) / 1e6).toFixed(2)} s`;
    const r = $("t-end");
    r.min = String(rec.t_first_us);
    r.max = String(rec.t_last_us);
    r.value = String(rec.t_last_us);
    $("t-end-out").textContent = `${((rec.t_last_us - rec.t_first_us) / 1e6).toFixed(3)} s`;
    $("go").disabled = false;
    await localize();
  } catch (e) {
    setStatus(e.message, true);
    document.body.dataset.state = "error";
  }
}

async function loadSamples() {
  const resp = await evpr.fetch("/samples");
  const data = await resp.json();
  state.samples = data.samples;
  const sel = $("sample");
  sel.append(evpr.el("option", { value: "" }, `— ${data.samples.length} ${data.split} samples —`));
  for (const s of data.samples) {
    sel.append(evpr.el("option", { value: `${s.traverse}/${s.index}` }, `${s.traverse} #${s.index} (t ${(s.t_us / 1e6).toFixed(2)} s)`));
  }
  $("samples").hidden = false;
  sel.addEventListener("change", () => {
    if (!sel.value) return;
    state.source = "sample";
    $("go").disabled = false;
    localize();
  });
}

async function init() {
  evpr.bindKeyInput($("api-key"));
  const drop = $("drop");
  drop.addEventListener("dragover", (e) => { e.preventDefault(); drop.classList.add("over"); });
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", (e) => {
    e.preventDefault();
    drop.classList.remove("over");
    if (e.dataTransfer.files.length) upload(e.dataTransfer.files[0]);
  });
  $("file").addEventListener("change", (e) => { if (e.target.files.length) upload(e.target.files[0]); });
  $("t-end").addEventListener("input", (e) => {
    const rec = state.recording;
    if (rec) $("t-end-out").textContent = `${((e.target.value - rec.t_first_us) / 1e6).toFixed(3)} s`;
  });
  $("t-end").addEventListener("change", () => { state.source = "recording"; localize(); });
  $("go").addEventListener("click", () => localize());
  $("play").addEventListener("click", play);
  $("refresh-sessions").addEventListener("click", () => listSessions().catch((e) => { $("follow-status").textContent = e.message; }));
  $("follow").addEventListener("click", toggleFollow);
  try {
    state.info = await (await evpr.fetch("/info")).json();
    if (!state.info.viewer || !state.info.viewer.results) $("results-link").hidden = true;
    if (!state.info.ready) {
      setStatus(`service not ready: ${state.info.reason}`, true);
      return;
    }
    $("window-ms").value = String(state.info.frame.window_us / 1000);
    $("top-k").value = String(Math.min(10, state.info.defaults ? state.info.defaults.top_k || 10 : 10));
    state.points = await (await evpr.fetch("/map/points")).json();
    drawMap(null, null);
    if (state.info.viewer && state.info.viewer.dataset) await loadSamples();
    setStatus(`ready: ${state.info.index.count} database images, ${state.info.model.preset} model (${state.info.model.backend}/${state.info.model.precision})`);
    document.body.dataset.state = "ready";
  } catch (e) {
    setStatus(e.message + (e.status === 401 ? " (enter the API key above, then reload)" : ""), true);
    document.body.dataset.state = "error";
  }
}

init();
