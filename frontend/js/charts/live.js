// The live θ plot: the thigh angle of the last ~30 s and, under it, the device's own detected
// mode as a band (colour + pattern + letter), with the observer's labels as vertical lines.
// While a personalization run has a candidate, the server's shadow replay of it (socket
// messages of type "shadow") is a second band under the device's, labelled with its step.
// Chunks are appended as they arrive and drawn at most once per animation frame (one
// Plotly.react per frame, svg scatter: headless browsers and tablets have no WebGL to spare).

import { MODES, MODE_COLORS } from "../dom.js";
import { plotly } from "./plot.js";

const PATTERNS = { walk: "", sit: "/", stair_ascent: "-", stair_descent: "|" };
const TEXT_ON = { walk: "#ffffff", sit: "#1b2430", stair_ascent: "#ffffff", stair_descent: "#1b2430" };
const DISPLAY_RATE_HZ = 50;    // more points than this per second are not visible at 30 s
const CONFIG = { responsive: true, displaylogo: false, displayModeBar: false, staticPlot: false };

/** A band's runs of one mode: [{mode, start, end}] over the times `t` and modes `mode`. */
function runsOf(t, mode) {
  const out = [];
  let begin = 0;
  for (let i = 1; i <= mode.length; i += 1) {
    if (i === mode.length || mode[i] !== mode[begin]) {
      if (mode[begin]) {
        const end = i < mode.length ? t[i] : t[i - 1];
        out.push({ mode: mode[begin], start: t[begin], end });
      }
      begin = i;
    }
  }
  return out;
}

/** One mode band as a horizontal bar trace on the category `row` of yaxis2, from x0 on. */
function bandTrace(band, row, x0, windowS) {
  return { type: "bar", orientation: "h", yaxis: "y2", name: `${row} mode`,
    y: band.map(() => row), base: band.map((r) => Math.max(r.start, x0)),
    x: band.map((r) => Math.max(r.end - Math.max(r.start, x0), 0.01)),
    width: 0.9,
    marker: { color: band.map((r) => MODE_COLORS[r.mode] || "#999"),
      line: { width: 0 },
      pattern: { shape: band.map((r) => PATTERNS[r.mode] || ""), fgcolor: "#ffffff",
        size: 7, solidity: 0.25 } },
    // the letter where it fits (a run that has just begun gets it a moment later)
    text: band.map((r) => (r.end - Math.max(r.start, x0) < 0.03 * windowS ? ""
      : MODES[r.mode] ? MODES[r.mode].key : "?")),
    textposition: "inside", insidetextanchor: "middle", constraintext: "none",
    textfont: { color: band.map((r) => TEXT_ON[r.mode] || "#1b2430"), size: 13 },
    hoverinfo: "skip", showlegend: false };
}

/** A live plot in `el`; `onDrawn(seqs)` is called after each frame that drew new chunks
 * (or new shadow modes: then with the chunk seqs of that frame, possibly none). */
export function createLivePlot(el, { windowS = 30, onDrawn = () => {} } = {}) {
  let originS = 0;        // server UNIX time of x = 0 (the trial's start)
  let t = [];             // seconds since origin
  let theta = [];
  let mode = [];
  let seen = new Set();   // seqs already in the buffers
  let loadedUntil = -Infinity; // last time (s since origin) of the fetched samples
  let labels = [];        // [{t_s (corrected, server UNIX), mode, pending}]
  let waitingSeqs = [];
  let shadow = null;      // the candidate's band: {t, mode, seen, step, setId, lastSeq, fresh}
  let frame = null;
  let drawing = false;
  let again = false;
  let revision = 0;
  let destroyed = false;
  let drawMs = null;      // how long the last frame took to build and draw

  function trim() {
    if (!t.length) return;
    const keepFrom = t[t.length - 1] - windowS - 2;
    let cut = 0;
    while (cut < t.length && t[cut] < keepFrom) cut += 1;
    if (cut > 0) {
      t.splice(0, cut);
      theta.splice(0, cut);
      mode.splice(0, cut);
    }
    if (shadow) {
      let shadowCut = 0;
      while (shadowCut < shadow.t.length && shadow.t[shadowCut] < keepFrom) shadowCut += 1;
      shadow.t.splice(0, shadowCut);
      shadow.mode.splice(0, shadowCut);
    }
  }

  function resort() {
    const order = t.map((_, i) => i).sort((a, b) => t[a] - t[b]);
    t = order.map((i) => t[i]);
    theta = order.map((i) => theta[i]);
    mode = order.map((i) => mode[i]);
  }

  function push(times, angles, modes) {
    let outOfOrder = false;
    const last = t.length ? t[t.length - 1] : -Infinity;
    for (let i = 0; i < times.length; i += 1) {
      if (times[i] < last) outOfOrder = true;
      t.push(times[i]);
      theta.push(angles[i]);
      mode.push(modes ? modes[i] : null);
    }
    if (outOfOrder) resort();
    trim();
  }

  /** Add one WebSocket chunk message; returns false for a seq already drawn. */
  function addChunk(chunk) {
    if (seen.has(chunk.seq)) return false;
    seen.add(chunk.seq);
    const rate = chunk.sample_rate_hz;
    const stride = Math.max(1, Math.ceil(rate / DISPLAY_RATE_HZ));
    const first = Math.round((chunk.t0_s - originS) * rate);
    const times = [];
    const angles = [];
    const modes = [];
    const n = chunk.thigh_angle_deg.length;
    for (let i = 0; i < n; i += 1) {
      if ((first + i) % stride !== 0) continue;
      const at = chunk.t0_s + i / rate - originS;
      if (at <= loadedUntil) continue; // already drawn from the fetched samples
      times.push(at);
      angles.push(chunk.thigh_angle_deg[i]);
      modes.push(chunk.fsm_mode ? chunk.fsm_mode[i] : null);
    }
    push(times, angles, modes);
    waitingSeqs.push(chunk.seq);
    schedule();
    return true;
  }

  /** Add one shadow message (the candidate's mode per sample of a stored chunk). */
  function addShadow(msg) {
    if (!shadow || shadow.setId !== msg.set_id) {
      // a newer candidate (the run's next step): its band starts over
      shadow = { t: [], mode: [], seen: new Set(), step: msg.step, setId: msg.set_id, lastSeq: null, fresh: false };
    }
    if (shadow.seen.has(msg.seq)) return false;
    shadow.seen.add(msg.seq);
    const rate = msg.sample_rate_hz;
    const stride = Math.max(1, Math.ceil(rate / DISPLAY_RATE_HZ));
    const first = Math.round((msg.t0_s - originS) * rate);
    const times = [];
    const modes = [];
    const n = msg.fsm_mode.length;
    for (let i = 0; i < n; i += 1) {
      if ((first + i) % stride !== 0 && i !== n - 1) continue;
      times.push(msg.t0_s + i / rate - originS);
      modes.push(msg.fsm_mode[i]);
    }
    const last = shadow.t.length ? shadow.t[shadow.t.length - 1] : -Infinity;
    shadow.t.push(...times);
    shadow.mode.push(...modes);
    if (times.length && times[0] < last) {
      const order = shadow.t.map((_, i) => i).sort((a, b) => shadow.t[a] - shadow.t[b]);
      shadow.t = order.map((i) => shadow.t[i]);
      shadow.mode = order.map((i) => shadow.mode[i]);
    }
    if (shadow.lastSeq === null || msg.seq > shadow.lastSeq) shadow.lastSeq = msg.seq;
    shadow.fresh = true;
    trim();
    schedule();
    return true;
  }

  /** Fill from GET /trials/{id}/samples (time_s in server UNIX seconds); chunks already added
   * after the fetched samples are kept, later chunks only add what comes after them. */
  function load(document) {
    const times = document.time_s || [];
    const rel = [];
    const angles = [];
    const modes = [];
    for (let i = 0; i < times.length; i += 1) {
      if (times[i] === null) continue;
      rel.push(times[i] - originS);
      angles.push(document.thigh_angle_deg[i]);
      modes.push(document.fsm_mode ? document.fsm_mode[i] : null);
    }
    if (rel.length) loadedUntil = rel[rel.length - 1];
    const keep = t.map((v, i) => i).filter((i) => t[i] > loadedUntil);
    const [kt, ky, km] = [keep.map((i) => t[i]), keep.map((i) => theta[i]), keep.map((i) => mode[i])];
    t = [];
    theta = [];
    mode = [];
    push(rel, angles, modes);
    push(kt, ky, km);
    schedule();
  }

  /** Labels by time with a row each, so that letters of close labels do not overlap. */
  function staggered(shown) {
    const sorted = [...shown].sort((a, b) => a.t_s - b.t_s);
    let previous = -Infinity;
    let level = 0;
    return sorted.map((l) => {
      level = l.t_s - previous < 0.03 * windowS ? (level + 1) % 4 : 0;
      previous = l.t_s;
      return [l, level];
    });
  }

  function figure() {
    const x1 = t.length ? Math.max(t[t.length - 1], windowS) : windowS;
    const x0 = x1 - windowS;
    const band = runsOf(t, mode).filter((r) => r.end >= x0);
    const shadowBand = shadow ? runsOf(shadow.t, shadow.mode).filter((r) => r.end >= x0) : null;
    const rows = shadowBand ? ["candidate", "device"] : ["device"];
    let lo = -30;
    let hi = 110;
    for (const v of theta) {
      if (v === null) continue;
      if (v < lo + 5) lo = v - 5;
      if (v > hi - 5) hi = v + 5;
    }
    const shown = labels.filter((l) => l.t_s - originS >= x0 && l.t_s - originS <= x1 + 1);
    const data = [
      { type: "scatter", mode: "lines", x: t, y: theta, name: "θ thigh angle",
        line: { color: "#1b2430", width: 1.6 }, hoverinfo: "skip", cliponaxis: true },
      bandTrace(band, "device", x0, windowS),
      shadowBand ? bandTrace(shadowBand, "candidate", x0, windowS) : null,
    ].filter(Boolean);
    const layout = {
      margin: { t: 22, r: 12, b: 42, l: shadowBand ? 78 : 58 },
      font: { family: "system-ui, sans-serif", size: 12 },
      paper_bgcolor: "#ffffff", plot_bgcolor: "#ffffff",
      showlegend: false, hovermode: false, dragmode: false, barmode: "overlay",
      datarevision: revision, uirevision: "live",
      xaxis: { range: [x0, x1], title: { text: "time in trial (s)" }, fixedrange: true, anchor: "y2",
        zeroline: false, gridcolor: "#eef1f5" },
      yaxis: { domain: [shadowBand ? 0.3 : 0.2, 1], range: [lo, hi], title: { text: "θ thigh (deg)" },
        fixedrange: true, zeroline: false, gridcolor: "#eef1f5" },
      // the candidate's band (when there is one) under the device's, each named at its left
      yaxis2: { domain: [0, shadowBand ? 0.22 : 0.12], type: "category", fixedrange: true,
        showgrid: false, categoryorder: "array", categoryarray: rows, tickvals: rows,
        ticktext: rows.map((row) => (row === "candidate" ? `candidate<br>(step ${shadow.step})` : "device")),
        range: [-0.5, rows.length - 0.5] },
      shapes: shown.map((l) => ({ type: "line", xref: "x", yref: "paper", x0: l.t_s - originS,
        x1: l.t_s - originS, y0: shadowBand ? 0.26 : 0.16, y1: 1, line: { color: MODE_COLORS[l.mode] || "#555",
          width: 2, dash: l.pending ? "dot" : "solid" } })),
      annotations: staggered(shown).map(([l, level]) => ({ x: l.t_s - originS, xref: "x",
        y: 1, yref: "paper", yanchor: "bottom", xanchor: level ? "left" : "center",
        xshift: level ? 2 : 0, yshift: -14 * level, showarrow: false,
        text: MODES[l.mode] ? MODES[l.mode].key : "?",
        font: { size: 12, color: "#1b2430" }, bgcolor: "#ffffff" })),
    };
    return { data, layout };
  }

  async function draw() {
    frame = null;
    if (destroyed) return;
    if (drawing) { again = true; return; }
    drawing = true;
    const seqs = waitingSeqs;
    waitingSeqs = [];
    const shadowDrawn = Boolean(shadow && shadow.fresh);
    if (shadow) shadow.fresh = false;
    revision += 1;
    try {
      const began = performance.now();
      const { data, layout } = figure();
      await plotly().react(el, data, layout, CONFIG);
      drawMs = performance.now() - began;
      el.dataset.drawn = "true";
      el.dataset.points = String(t.length);
      if ((seqs.length || shadowDrawn) && !destroyed) onDrawn(seqs, drawMs);
    } finally {
      drawing = false;
      if (again) { again = false; schedule(); }
    }
  }

  function schedule() {
    if (frame !== null || destroyed) return;
    frame = window.requestAnimationFrame(() => { void draw(); });
  }

  return {
    /** Start over for a trial that began at `startS` (server UNIX seconds). */
    reset(startS) {
      originS = startS;
      t = [];
      theta = [];
      mode = [];
      seen = new Set();
      loadedUntil = -Infinity;
      waitingSeqs = [];
      shadow = null;
      schedule();
    },
    addChunk,
    addShadow,
    load,
    /** The candidate's band: {step, setId, lastSeq, mode (newest)}, or null before any shadow. */
    shadowInfo() {
      if (!shadow) return null;
      let newest = null;
      for (let i = shadow.mode.length - 1; i >= 0 && !newest; i -= 1) newest = shadow.mode[i];
      return { step: shadow.step, setId: shadow.setId, lastSeq: shadow.lastSeq, mode: newest };
    },
    /** The labels drawn as lines ({t_s corrected, mode, pending}). */
    setLabels(next) {
      labels = next;
      schedule();
    },
    /** The newest device mode in the buffers (null before any). */
    currentMode() {
      for (let i = mode.length - 1; i >= 0; i -= 1) if (mode[i]) return mode[i];
      return null;
    },
    lastTimeS() {
      return t.length ? t[t.length - 1] + originS : null;
    },
    destroy() {
      destroyed = true;
      if (frame !== null) window.cancelAnimationFrame(frame);
      if (window.Plotly) window.Plotly.purge(el);
    },
  };
}
