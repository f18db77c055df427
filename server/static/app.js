// The /ui page: streams an EXR sequence through a /v1 session, shows PNG previews the server makes
// (POST /v1/preview), a wipe between layers, a scrubber, a per-frame chart and a zip download.
// No build step, no dependencies. Errors from the API are shown as the API words them.
"use strict";

const $ = (id) => document.getElementById(id);
const LAYERS = [["noisy", "noisy"], ["realtime", "realtime"], ["quality", "quality preset"], ["reference", "reference"]];
const SERIES = [  // chart panels: key, label, digits
  ["psnr", "PSNR dB (8-bit preview)", 2], ["temporal", "temporal error", 4], ["ms", "denoise ms", 1]];
const COLORS = { psnr: "#6fb7ff", temporal: "#f2a83b", ms: "#8fd18f" };

const state = {
  token: sessionStorage.getItem("svgf-token") || "",
  connected: false,
  instance: null,     // X-Server-Instance seen last: a new value means the server restarted
  files: [],          // [{n, name, file, ref}] sorted by frame number
  frames: [],         // per processed frame: {n, name, out, qout, ms, qms, hist, psnr, temporal}
  previews: new Map(), // "layer|k|exposure|view" -> Promise<object URL>
  pixels: [],         // per frame k: {out, ref} Uint8ClampedArray of the exposure-1 srgb previews (metrics)
  running: false,
  stop: false,
  current: -1,
  follow: true,       // show each frame as it arrives until the user scrubs
  playing: null,
};

class ApiFailure extends Error {
  constructor(status, error, detail) {
    super(`${status ? status + " " : ""}${error}: ${detail}`);
    this.status = status; this.error = error; this.detail = detail;
  }
}

// --- API ------------------------------------------------------------------------------------------
async function api(path, opts = {}) {
  const headers = Object.assign({}, opts.headers || {});
  if (state.token) headers["Authorization"] = "Bearer " + state.token;
  let r;
  try {
    r = await fetch(path, Object.assign({}, opts, { headers }));
  } catch (e) {
    throw new ApiFailure(0, "unreachable", `cannot reach the server (${e.message}); it may be restarting or ` +
      "stopped: wait for it, then press Start again");
  }
  const inst = r.headers.get("X-Server-Instance");
  let restarted = false;
  if (inst) {
    restarted = state.instance !== null && inst !== state.instance;
    state.instance = inst;
  }
  if (!r.ok) {
    let body = null;
    const text = await r.text();
    try { body = JSON.parse(text); } catch (e) { body = null; }
    const f = body && body.error ? new ApiFailure(r.status, body.error, body.detail)
      : new ApiFailure(r.status, "http_" + r.status, text || r.statusText);
    if (restarted) f.message += " (the server restarted: its sessions are gone; press Start to run the sequence again)";
    throw f;
  }
  return r;
}

function showError(err) {
  const msg = err instanceof ApiFailure ? err.message : String(err && err.message || err);
  $("error-text").textContent = msg;
  $("error").hidden = false;
}
function clearError() { $("error").hidden = true; $("error-text").textContent = ""; }

async function connect(ev) {
  if (ev) ev.preventDefault();
  clearError();
  state.token = $("token").value.trim();
  try {
    const r = await api("/v1/preview");
    const info = await r.json();
    const sel = $("view-mode");
    sel.innerHTML = "";
    for (const [name, doc] of Object.entries(info.views)) {
      const o = document.createElement("option");
      o.value = name; o.textContent = name; o.title = doc;
      sel.appendChild(o);
    }
    sel.value = info.default;
    state.connected = true;
    sessionStorage.setItem("svgf-token", state.token);
    $("conn").textContent = "connected";
    $("conn").className = "ok";
  } catch (e) {
    state.connected = false;
    $("conn").textContent = "not connected";
    $("conn").className = "muted";
    showError(e);
  }
  updateButtons();
}

// --- inputs ---------------------------------------------------------------------------------------
function frameNumber(name, fallback) {
  const m = name.replace(/\.[^.]*$/, "").match(/(\d+)(?!.*\d)/);
  return m ? parseInt(m[1], 10) : fallback;
}

function pick(noisy, refs) {
  const byNum = (list) => Array.from(list).map((f, i) => ({ n: frameNumber(f.name, i), name: f.name, file: f }))
    .sort((a, b) => a.n - b.n || a.name.localeCompare(b.name));
  if (noisy) state.files = byNum(noisy);
  if (refs) state.refFiles = byNum(refs);
  const refMap = new Map((state.refFiles || []).map((r) => [r.n, r.file]));
  for (const f of state.files) f.ref = refMap.get(f.n) || null;
  const withRef = state.files.filter((f) => f.ref).length;
  $("picked").textContent = state.files.length ? `${state.files.length} frames (${state.files[0].name} .. ` +
    `${state.files[state.files.length - 1].name}), ${withRef} with a reference` : "no frames picked";
  updateButtons();
}

function updateButtons() {
  $("start").disabled = state.running || !state.connected || !state.files.length;
  $("stop").disabled = !state.running;
  $("download").disabled = state.running || !state.frames.some((f) => f && f.out);
  const n = state.frames.length;
  $("scrub").disabled = n === 0;
  $("play").disabled = n < 2;
  for (const id of ["layer-a", "layer-b"]) {
    for (const o of $(id).options) o.disabled = !layerAvailable(o.value);
  }
}

function layerAvailable(layer) {
  const f = state.frames[0];
  if (layer === "noisy") return state.frames.length > 0;
  if (layer === "realtime") return !!(f && f.out);
  if (layer === "quality") return !!(f && f.qout);
  if (layer === "reference") return !!(f && f.ref);
  return false;
}

// --- the run --------------------------------------------------------------------------------------
async function start() {
  clearError();
  stopPlay();
  for (const p of state.previews.values()) p.then(URL.revokeObjectURL, () => {});
  state.previews.clear();
  state.frames = []; state.pixels = []; state.current = -1; state.follow = true;
  state.running = true; state.stop = false;
  updateButtons(); drawChart(); setProgress(0);
  let sessions = [];
  try {
    let quality = null;
    if ($("quality").checked) {
      try { quality = JSON.parse($("quality-settings").value || "{}"); } catch (e) {
        throw new Error(`quality preset settings: not JSON (${e.message})`);
      }
    }
    const first = state.files[0];
    const r0 = await api("/v1/preview?exposure=1&view=srgb", { method: "POST", headers: exrType, body: first.file });
    const width = +r0.headers.get("X-Width"), height = +r0.headers.get("X-Height");
    const png0 = URL.createObjectURL(await r0.blob());
    const mk = async (settings, preset) => (await (await api("/v1/sessions", {
      method: "POST", headers: { "Content-Type": "application/json" },
      body: JSON.stringify({ width, height, preset, ...(settings && Object.keys(settings).length ? { settings } : {}) }),
    })).json()).id;
    sessions.push(await mk(null, "realtime"));
    if (quality) sessions.push(await mk(quality, "quality"));
    state.previews.set(key("noisy", 0, 1, "srgb"), Promise.resolve(png0));
    state.size = [width, height];
    for (let k = 0; k < state.files.length && !state.stop; k++) {
      await runFrame(k, sessions);
      setProgress(k + 1);
    }
    $("download-text").textContent = state.stop ? `stopped after ${state.frames.length} frames` : "";
  } catch (e) {
    showError(e);
  } finally {
    for (const id of sessions) api(`/v1/sessions/${id}`, { method: "DELETE" }).catch(() => {});
    state.running = false;
    updateButtons();
  }
}

const exrType = { "Content-Type": "image/x-exr" };

async function runFrame(k, sessions) {
  const src = state.files[k];
  const rec = { n: src.n, name: src.name, ref: src.ref, psnr: null, temporal: null };
  const send = async (id) => {
    const r = await api(`/v1/sessions/${id}/frames?frame_index=${k}`, { method: "POST", headers: exrType, body: src.file });
    return { blob: await r.blob(), ms: +r.headers.get("X-Denoise-Ms"), hist: +r.headers.get("X-History-Mean") };
  };
  const a = await send(sessions[0]);
  rec.out = a.blob; rec.ms = a.ms; rec.hist = a.hist;
  if (sessions[1]) { const b = await send(sessions[1]); rec.qout = b.blob; rec.qms = b.ms; }
  state.frames[k] = rec;
  if (rec.ref) {  // metrics on the exposure-1 srgb previews (the tonemap the CLI's PSNR uses), 8-bit
    const [po, pr] = await Promise.all([preview("realtime", k, 1, "srgb"), preview("reference", k, 1, "srgb")]);
    const [o, r] = await Promise.all([pixelsOf(po), pixelsOf(pr)]);
    state.pixels[k] = { out: o, ref: r };
    rec.psnr = psnr(o, r);
    if (k > 0 && state.pixels[k - 1]) rec.temporal = temporalError(o, state.pixels[k - 1].out, r, state.pixels[k - 1].ref);
    if (k > 1) delete state.pixels[k - 2];
  } else {
    await preview("realtime", k, 1, "srgb");
  }
  $("scrub").max = String(state.frames.length - 1);
  updateButtons();
  drawChart();
  if (state.follow) await show(k, true);
}

function setProgress(done) {
  const n = state.files.length;
  $("progress").max = Math.max(1, n); $("progress").value = done;
  $("progress-text").textContent = `${done} / ${n} frames`;
}

// --- previews -------------------------------------------------------------------------------------
function key(layer, k, exposure, view) { return `${layer}|${k}|${exposure}|${view}`; }

function preview(layer, k, exposure, view) {
  const id = key(layer, k, exposure, view);
  if (!state.previews.has(id)) {
    const f = state.frames[k];
    const body = layer === "noisy" ? state.files[k].file : layer === "realtime" ? f.out
      : layer === "quality" ? f.qout : f.ref;
    const q = `exposure=${exposure}&view=${encodeURIComponent(view)}${layer === "reference" ? "&final=true" : ""}`;
    const p = api(`/v1/preview?${q}`, { method: "POST", headers: exrType, body })
      .then((r) => r.blob()).then((b) => URL.createObjectURL(b));
    p.catch(() => state.previews.delete(id));  // a failed preview is fetched again next time
    state.previews.set(id, p);
  }
  return state.previews.get(id);
}

async function pixelsOf(url) {
  const img = new Image();
  img.src = url;
  await img.decode();
  const c = document.createElement("canvas");
  c.width = img.naturalWidth; c.height = img.naturalHeight;
  const g = c.getContext("2d", { willReadFrequently: true });
  g.drawImage(img, 0, 0);
  return g.getImageData(0, 0, c.width, c.height).data;
}

function psnr(a, b) {
  let s = 0, n = 0;
  for (let i = 0; i < a.length; i += 4) {
    for (let c = 0; c < 3; c++) { const d = (a[i + c] - b[i + c]) / 255; s += d * d; }
    n += 3;
  }
  const mse = s / n;
  return mse === 0 ? Infinity : -10 * Math.log10(mse);
}

function temporalError(o, op, r, rp) {
  let s = 0, n = 0;
  for (let i = 0; i < o.length; i += 4) {
    for (let c = 0; c < 3; c++) s += Math.abs((o[i + c] - op[i + c]) - (r[i + c] - rp[i + c])) / 255;
    n += 3;
  }
  return s / n;
}

function exposure() { return Math.pow(2, +$("exposure").value); }

let showToken = 0;
async function show(k, auto) {
  if (k < 0 || k >= state.frames.length || !state.frames[k]) return;
  const my = ++showToken;
  state.current = k;
  if (!auto) $("scrub").value = String(k);
  else $("scrub").value = String(k);
  const f = state.frames[k];
  const ex = exposure(), view = $("view-mode").value;
  const la = pickLayer("layer-a"), lb = pickLayer("layer-b");
  $("frame-text").textContent = `frame ${f.n} (${k + 1}/${state.files.length}) ${f.name}`;
  const meanMs = mean(state.frames.map((x) => x && x.ms));
  $("stats").textContent = `denoise ${f.ms.toFixed(1)} ms` + (f.qms ? ` (quality ${f.qms.toFixed(1)} ms)` : "") +
    `, history mean ${f.hist.toFixed(2)} frames; mean ${meanMs.toFixed(1)} ms over ${state.frames.length} frames` +
    (f.psnr !== null ? `; PSNR ${fmt(f.psnr, 2)} dB` : "") + (f.temporal !== null ? `, temporal ${fmt(f.temporal, 4)}` : "");
  drawCursor();
  try {
    const [ua, ub] = await Promise.all([preview(la, k, ex, view), preview(lb, k, ex, view)]);
    if (my !== showToken) return;
    await Promise.all([setSrc($("img-a"), ua), setSrc($("img-b"), ub)]);
    $("label-a").textContent = layerName(la); $("label-b").textContent = layerName(lb);
    $("viewer-empty").hidden = true;
  } catch (e) {
    if (my === showToken) showError(e);
  }
}

function setSrc(img, url) {
  if (img.getAttribute("src") === url) return Promise.resolve();
  img.src = url;
  return img.decode().catch(() => {});
}

function pickLayer(id) {
  const sel = $(id);
  if (layerAvailable(sel.value)) return sel.value;
  const fallback = id === "layer-a" ? ["noisy", "realtime"] : ["reference", "quality", "realtime", "noisy"];
  return fallback.find(layerAvailable) || "noisy";
}
function layerName(l) { return (LAYERS.find((x) => x[0] === l) || [l, l])[1]; }
function mean(xs) { const v = xs.filter((x) => typeof x === "number" && isFinite(x)); return v.length ? v.reduce((a, b) => a + b, 0) / v.length : NaN; }
function fmt(v, d) { return v === Infinity ? "inf" : v.toFixed(d); }

// --- wipe, scrub, play ----------------------------------------------------------------------------
function setWipe(pct) {
  pct = Math.round(Math.max(0, Math.min(100, pct)) * 10) / 10;
  $("wipe").value = String(pct);
  $("clip-b").style.clipPath = `inset(0 0 0 ${pct}%)`;
  $("wipe-line").style.left = pct + "%";
}

function dragWipe(ev) {
  if (ev.type === "pointerdown") $("viewer").setPointerCapture(ev.pointerId);
  else if (!(ev.buttons & 1)) return;
  const r = $("viewer").getBoundingClientRect();
  setWipe(((ev.clientX - r.left) / r.width) * 100);
}

function togglePlay() {
  if (state.playing) { stopPlay(); return; }
  const fps = Math.max(1, Math.min(120, +$("fps").value || 24));
  $("play").textContent = "Pause";
  let busy = false;
  state.playing = setInterval(async () => {
    if (busy) return;  // a frame still loading: skip a tick rather than queue (the page never piles up work)
    busy = true;
    state.follow = false;
    await show((state.current + 1) % state.frames.length);
    busy = false;
  }, 1000 / fps);
}
function stopPlay() { if (state.playing) clearInterval(state.playing); state.playing = null; $("play").textContent = "Play"; }

// --- chart (SVG: one circle per frame and series, data-series / data-frame for tests) --------------
const SVGNS = "http://www.w3.org/2000/svg";
function el(name, attrs, parent) {
  const e = document.createElementNS(SVGNS, name);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (parent) parent.appendChild(e);
  return e;
}

function drawChart() {
  const svg = $("chart");
  svg.innerHTML = "";
  const W = Math.max(200, Math.round(svg.getBoundingClientRect().width) || 640), H = 300, left = 52, right = 8;
  svg.setAttribute("viewBox", `0 0 ${W} ${H}`);
  const n = Math.max(1, state.files.length);
  const hasRef = state.files.some((f) => f.ref);
  const series = SERIES.filter(([s]) => hasRef || s === "ms");
  const ph = H / series.length;
  const x = (k) => left + (n === 1 ? 0.5 : k / (n - 1)) * (W - left - right);
  series.forEach(([s, label, digits], i) => {
    const top = i * ph + 16, bottom = (i + 1) * ph - 14;
    const pts = state.frames.map((f, k) => [k, f && f[s]]).filter(([, v]) => typeof v === "number" && isFinite(v));
    const g = el("g", { "class": "series", "data-series": s }, svg);
    el("line", { x1: left, x2: W - right, y1: bottom, y2: bottom, "class": "axis" }, g);
    const t = el("text", { x: left + 4, y: top - 4 }, g);
    t.textContent = label;
    if (!pts.length) return;
    let lo = Math.min(...pts.map((p) => p[1])), hi = Math.max(...pts.map((p) => p[1]));
    if (hi - lo < 1e-9) { lo -= 0.5 * (Math.abs(lo) || 1); hi += 0.5 * (Math.abs(hi) || 1); }
    const y = (v) => bottom - ((v - lo) / (hi - lo)) * (bottom - top);
    for (const [v, yy] of [[hi, top], [lo, bottom]]) {
      const tt = el("text", { x: left - 4, y: yy + 4, "text-anchor": "end" }, g);
      tt.textContent = v.toFixed(digits);
    }
    el("polyline", { points: pts.map(([k, v]) => `${x(k)},${y(v)}`).join(" "), fill: "none",
      stroke: COLORS[s], "stroke-width": 1.5, "vector-effect": "non-scaling-stroke" }, g);
    for (const [k, v] of pts) {
      const c = el("circle", { cx: x(k), cy: y(v), r: 3, fill: COLORS[s], "class": "pt", "data-frame": k,
        "data-value": v }, g);
      el("title", {}, c).textContent = `frame ${state.frames[k].n}: ${fmt(v, digits)}`;
      c.addEventListener("click", () => { state.follow = false; stopPlay(); show(k); });
    }
  });
  el("line", { id: "chart-cursor", "class": "cursor", x1: -10, x2: -10, y1: 0, y2: H }, svg);
  state.chartX = x;
  drawCursor();
}

function drawCursor() {
  const c = $("chart-cursor");
  if (!c || state.current < 0 || !state.chartX) return;
  const xx = state.chartX(state.current);
  c.setAttribute("x1", xx); c.setAttribute("x2", xx);
}

// --- download (a stored zip, built here) ----------------------------------------------------------
const CRC_TABLE = (() => {
  const t = new Uint32Array(256);
  for (let n = 0; n < 256; n++) { let c = n; for (let k = 0; k < 8; k++) c = c & 1 ? 0xEDB88320 ^ (c >>> 1) : c >>> 1; t[n] = c >>> 0; }
  return t;
})();
function crc32(u8) { let c = 0xFFFFFFFF; for (let i = 0; i < u8.length; i++) c = CRC_TABLE[(c ^ u8[i]) & 0xFF] ^ (c >>> 8); return (c ^ 0xFFFFFFFF) >>> 0; }

async function zip(entries) {  // [{name, blob}] -> Blob (method 0: stored)
  const parts = [], central = [];
  let offset = 0;
  for (const { name, blob } of entries) {
    const data = new Uint8Array(await blob.arrayBuffer());
    const nm = new TextEncoder().encode(name), crc = crc32(data);
    const head = new DataView(new ArrayBuffer(30));
    head.setUint32(0, 0x04034b50, true); head.setUint16(4, 20, true); head.setUint32(14, crc, true);
    head.setUint32(18, data.length, true); head.setUint32(22, data.length, true); head.setUint16(26, nm.length, true);
    parts.push(head, nm, data);
    const cd = new DataView(new ArrayBuffer(46));
    cd.setUint32(0, 0x02014b50, true); cd.setUint16(4, 20, true); cd.setUint16(6, 20, true);
    cd.setUint32(16, crc, true); cd.setUint32(20, data.length, true); cd.setUint32(24, data.length, true);
    cd.setUint16(28, nm.length, true); cd.setUint32(42, offset, true);
    central.push(cd, nm);
    offset += 30 + nm.length + data.length;
  }
  const size = central.reduce((s, p) => s + p.byteLength, 0);
  const end = new DataView(new ArrayBuffer(22));
  end.setUint32(0, 0x06054b50, true); end.setUint16(8, entries.length, true); end.setUint16(10, entries.length, true);
  end.setUint32(12, size, true); end.setUint32(16, offset, true);
  return new Blob([...parts, ...central, end], { type: "application/zip" });
}

async function download() {
  const done = state.frames.filter((f) => f && f.out);
  const entries = done.map((f) => ({ name: `denoised/${f.name}`, blob: f.out }));
  for (const f of done) if (f.qout) entries.push({ name: `quality/${f.name}`, blob: f.qout });
  const blob = await zip(entries);
  const a = document.createElement("a");
  a.href = URL.createObjectURL(blob);
  a.download = "denoised.zip";
  document.body.appendChild(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(a.href), 60000);
  $("download-text").textContent = `denoised.zip: ${entries.length} EXR files, ${(blob.size / 1048576).toFixed(1)} MiB`;
}

// --- wiring ---------------------------------------------------------------------------------------
function init() {
  for (const [id, def] of [["layer-a", "noisy"], ["layer-b", "realtime"]]) {
    const sel = $(id);
    for (const [v, label] of LAYERS) { const o = document.createElement("option"); o.value = v; o.textContent = label; sel.appendChild(o); }
    sel.value = def;
    sel.addEventListener("change", () => show(state.current));
  }
  $("token").value = state.token;
  $("login").addEventListener("submit", connect);
  $("error-close").addEventListener("click", clearError);
  $("files").addEventListener("change", (e) => pick(e.target.files, null));
  $("refs").addEventListener("change", (e) => pick(null, e.target.files));
  const drop = $("drop");
  drop.addEventListener("dragover", (e) => { e.preventDefault(); drop.classList.add("over"); });
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", (e) => {
    e.preventDefault(); drop.classList.remove("over");
    const all = Array.from(e.dataTransfer.files).filter((f) => /\.exr$/i.test(f.name));
    const isRef = (f) => /(^|[^a-z])(ref|reference|gt)([^a-z]|$)/i.test(f.name);
    pick(all.filter((f) => !isRef(f)), all.some(isRef) ? all.filter(isRef) : null);
  });
  $("start").addEventListener("click", start);
  $("stop").addEventListener("click", () => { state.stop = true; });
  $("wipe").addEventListener("input", (e) => setWipe(+e.target.value));
  $("viewer").addEventListener("pointerdown", dragWipe);
  $("viewer").addEventListener("pointermove", dragWipe);
  $("scrub").addEventListener("input", (e) => { state.follow = false; stopPlay(); show(+e.target.value); });
  $("play").addEventListener("click", togglePlay);
  $("exposure").addEventListener("input", () => {
    const v = +$("exposure").value;
    $("exposure-text").textContent = `${v >= 0 ? "+" : ""}${v} EV`;
    show(state.current);
  });
  $("view-mode").addEventListener("change", () => show(state.current));
  $("download").addEventListener("click", () => download().catch(showError));
  setWipe(50);
  drawChart();
  updateButtons();
  if (state.token) connect();
}

init();
