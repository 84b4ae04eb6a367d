// Wheelchair perception dashboard: Server-Sent Events in, canvases and tables out. No build step.
"use strict";

(() => {
  const $ = (id) => document.getElementById(id);

  const LABEL_COLORS = {
    door: "#f5a524", desk: "#22d3ee", bed: "#a78bfa", box: "#34d399",
    cabinet: "#f472b6", chair: "#60a5fa", table: "#fb7185",
  };
  const PALETTE = ["#f5a524", "#22d3ee", "#a78bfa", "#34d399", "#f472b6", "#60a5fa", "#fb7185", "#facc15"];
  const SERIES = ["#5b9dff", "#f5a524", "#34d399", "#f472b6", "#a78bfa", "#22d3ee", "#facc15", "#fb7185", "#94a3b8"];
  const CHAIR_LENGTH_M = 1.10;
  const CHAIR_WIDTH_M = 0.90;

  function labelColor(label) {
    if (LABEL_COLORS[label]) return LABEL_COLORS[label];
    let h = 0;
    for (const c of label) h = (h * 31 + c.charCodeAt(0)) >>> 0;
    return PALETTE[h % PALETTE.length];
  }

  const fmt = (v, d = 2) => (v === null || v === undefined || Number.isNaN(v) ? "—" : Number(v).toFixed(d));

  // Events per second over a sliding window; falls to 0 when the events stop.
  class RateMeter {
    constructor(windowMs = 2000) { this.w = windowMs; this.t = []; }
    tick(now) { this.t.push(now); this.trim(now); }
    trim(now) { while (this.t.length && this.t[0] < now - this.w) this.t.shift(); }
    hz(now) {
      this.trim(now);
      const n = this.t.length;
      if (n < 2) return 0;
      let span = this.t[n - 1] - this.t[0];
      const gap = span / (n - 1);
      const silence = now - this.t[n - 1];
      if (silence > gap) span += silence - gap;
      return span > 0 ? ((n - 1) * 1000) / span : 0;
    }
  }

  // What the page exposes for tests and for a curious operator's console.
  const dash = (window.dashboard = {
    updates: 0, updateHz: 0, images: 0, imageHz: 0, frameSeq: null, errors: 0,
    connected: false, state: null, history: null,
  });

  // The access token, when the dashboard has one: given once in the address
  // (#token=… is never sent to the server; ?token=… works too), then kept for this tab and
  // taken out of the address bar. Every API call and the event stream carry it.
  const TOKEN = (() => {
    const fromUrl = new URLSearchParams(location.hash.slice(1)).get("token")
      || new URLSearchParams(location.search).get("token");
    let t = fromUrl;
    try {
      if (fromUrl) sessionStorage.setItem("dashboard-token", fromUrl);
      else t = sessionStorage.getItem("dashboard-token");
    } catch (e) { /* storage disabled: the token lives in this page only */ }
    if (fromUrl && history.replaceState) {
      const u = new URL(location.href);
      u.hash = ""; u.searchParams.delete("token");
      history.replaceState(null, "", u.pathname + u.search);
    }
    return t || null;
  })();
  const authHeaders = TOKEN ? { Authorization: `Bearer ${TOKEN}` } : {};
  const withToken = (url) => (TOKEN ? `${url}${url.includes("?") ? "&" : "?"}token=${encodeURIComponent(TOKEN)}` : url);
  const api = (url) => fetch(url, { cache: "no-store", headers: authHeaders });
  dash.hasToken = TOKEN !== null;
  // For the page's other scripts (enroll.js): a request that carries the token.
  dash.request = (url, opts = {}) =>
    fetch(url, { cache: "no-store", ...opts, headers: { ...authHeaders, ...(opts.headers || {}) } });

  const updateMeter = new RateMeter();
  const imageMeter = new RateMeter();
  let lastMessageAt = 0;

  // ------------------------------------------------------------------ canvas helpers

  function prepare(canvas) {
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(canvas.clientWidth));
    const h = Math.max(1, Math.round(canvas.clientHeight));
    if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(h * dpr)) {
      canvas.width = Math.round(w * dpr);
      canvas.height = Math.round(h * dpr);
    }
    const ctx = canvas.getContext("2d");
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    return { ctx, w, h };
  }

  function tag(ctx, text, x, y, color, { font = "600 12px system-ui, sans-serif", pad = 4, below = false } = {}) {
    ctx.font = font;
    const tw = ctx.measureText(text).width;
    const th = 16;
    const maxX = ctx.canvas.clientWidth - tw - pad * 2 - 1;
    const bx = Math.round(Math.max(0, Math.min(x, maxX)));
    const by = Math.round(below ? y : y - th);
    ctx.fillStyle = color;
    ctx.fillRect(bx, by, tw + pad * 2, th);
    ctx.fillStyle = "#0b1020";
    ctx.textBaseline = "middle";
    ctx.fillText(text, bx + pad, by + th / 2 + 0.5);
  }

  function placeholder(ctx, w, h, text) {
    ctx.fillStyle = "#0f1627";
    ctx.fillRect(0, 0, w, h);
    ctx.fillStyle = "#5d6a86";
    ctx.font = "13px system-ui, sans-serif";
    ctx.textAlign = "center";
    ctx.textBaseline = "middle";
    ctx.fillText(text, w / 2, h / 2);
    ctx.textAlign = "left";
  }

  // -------------------------------------------------------------------------- images

  class ImageFeed {
    constructor(kind, onImage) {
      this.kind = kind; this.onImage = onImage;
      this.busy = false; this.rev = -1; this.bitmap = null; this.seq = null; this.wanted = -1;
    }
    // One request in flight; when it lands and a newer frame is known, the next one starts.
    maybeFetch(rev) {
      if (rev !== null && rev !== undefined) this.wanted = Math.max(this.wanted, rev);
      if (this.busy || this.wanted <= 0 || this.wanted <= this.rev) return;
      this.busy = true;
      const asked = this.wanted;
      api(`/api/frame/${this.kind}.jpg?rev=${asked}`)
        .then(async (r) => {
          if (r.status !== 200) return;
          const gotRev = Number(r.headers.get("X-Frame-Rev"));
          const seq = Number(r.headers.get("X-Frame-Seq"));
          const bmp = await createImageBitmap(await r.blob());
          if (this.bitmap && this.bitmap.close) this.bitmap.close();
          this.bitmap = bmp; this.seq = seq;
          // The server may answer with its cached image (it encodes at most at the page rate):
          // then this frame is not taken as seen, and the next state message asks again.
          this.rev = gotRev;
          if (gotRev < asked) this.wanted = asked;
          this.onImage(this);
        })
        .catch(() => {})
        .finally(() => {
          this.busy = false;
          if (this.wanted > this.rev && this.wanted > asked) this.maybeFetch(null);
        });
    }
  }

  const colorFeed = new ImageFeed("color", (f) => {
    dash.images += 1;
    dash.frameSeq = f.seq;
    imageMeter.tick(performance.now());
    drawColor();
  });
  const depthFeed = new ImageFeed("depth", () => drawDepth());

  function drawQuads(ctx, sx, sy, items, { labels = true, width = 2 } = {}) {
    for (const d of items) {
      const c = d.corners_px;
      if (!c || c.length !== 4) continue;
      const color = labelColor(d.label);
      ctx.beginPath();
      c.forEach(([u, v], i) => (i ? ctx.lineTo(u * sx, v * sy) : ctx.moveTo(u * sx, v * sy)));
      ctx.closePath();
      ctx.fillStyle = color + "22";
      ctx.fill();
      ctx.lineWidth = width;
      ctx.strokeStyle = color;
      ctx.stroke();
      if (!labels) continue;
      const top = c.reduce((a, b) => (b[1] < a[1] || (b[1] === a[1] && b[0] < a[0]) ? b : a));
      const dist = d.distance_m === null ? "" : `  ${fmt(d.distance_m, 2)} m`;
      const text = `${d.label}${d.id ? " #" + d.id : ""}  ${fmt(d.score, 2)}${dist}`;
      const x = Math.max(0, top[0] * sx - width / 2);
      const y = top[1] * sy;
      if (y < 18) tag(ctx, text, x, Math.max(0, y), color, { below: true });
      else tag(ctx, text, x, y, color);
    }
  }

  function drawColor() {
    const { ctx, w, h } = prepare($("color"));
    const bmp = colorFeed.bitmap;
    if (!bmp) { placeholder(ctx, w, h, "waiting for the camera…"); return; }
    ctx.drawImage(bmp, 0, 0, w, h);
    const st = dash.state;
    if (!st) return;
    const fw = st.frame.width || bmp.width;
    const fh = st.frame.height || bmp.height;
    drawQuads(ctx, w / fw, h / fh, st.detections.items);
    if (dash.colorOverlay) dash.colorOverlay(ctx, w / fw, h / fh);
  }
  dash.redrawColor = () => drawColor();

  function drawDepth() {
    const { ctx, w, h } = prepare($("depth"));
    const bmp = depthFeed.bitmap;
    if (!bmp) { placeholder(ctx, w, h, "waiting for depth…"); return; }
    ctx.drawImage(bmp, 0, 0, w, h);
    const st = dash.state;
    if (!st) return;
    const fw = st.frame.width || bmp.width;
    const fh = st.frame.height || bmp.height;
    ctx.globalAlpha = 0.9;
    drawQuads(ctx, w / fw, h / fh, st.detections.items, { labels: false, width: 1.5 });
    ctx.globalAlpha = 1;
  }

  // ----------------------------------------------------------------------- the map

  function drawMap() {
    const { ctx, w, h } = prepare($("map"));
    const st = dash.state;
    ctx.fillStyle = "#0f1627";
    ctx.fillRect(0, 0, w, h);
    const items = st ? st.detections.items : [];
    const cam = st ? st.camera : { x_m: 0, y_m: 0, hfov_deg: null };

    // Extent: always the chair and 5 m ahead; grows to keep every object in view.
    let xMax = 5.5, xMin = -1.2, yMax = 3.0;
    for (const d of items) {
      const pts = d.footprint || (d.position ? [d.position] : []);
      for (const [x, y] of pts) {
        xMax = Math.max(xMax, x + 0.8); xMin = Math.min(xMin, x - 0.8);
        yMax = Math.max(yMax, Math.abs(y) + 0.8);
      }
    }
    const s = Math.min(w / (2 * yMax), h / (xMax - xMin));
    const u0 = w / 2;
    const v0 = h / 2 + ((xMax + xMin) / 2) * s;
    const P = (x, y) => [u0 - y * s, v0 - x * s];

    // Metre grid, with the axis through the chair a little brighter.
    const xa = Math.floor(xMin - (h / s)), xb = Math.ceil(xMax + h / s);
    const ya = Math.ceil(w / s);
    ctx.lineWidth = 1;
    for (let x = xa; x <= xb; x++) {
      const [, v] = P(x, 0);
      ctx.strokeStyle = x === 0 ? "#2f4068" : "#1b2744";
      ctx.beginPath(); ctx.moveTo(0, v + 0.5); ctx.lineTo(w, v + 0.5); ctx.stroke();
      if (x > 0) {
        ctx.fillStyle = "#5d6a86"; ctx.font = "11px system-ui, sans-serif"; ctx.textBaseline = "bottom";
        ctx.fillText(`${x} m`, 6, v - 2);
      }
    }
    for (let y = -ya; y <= ya; y++) {
      const [u] = P(0, y);
      ctx.strokeStyle = y === 0 ? "#2f4068" : "#1b2744";
      ctx.beginPath(); ctx.moveTo(u + 0.5, 0); ctx.lineTo(u + 0.5, h); ctx.stroke();
    }

    // The camera's field of view.
    if (cam && cam.hfov_deg) {
      const half = (cam.hfov_deg / 2) * Math.PI / 180;
      const r = Math.hypot(xMax, yMax) + 1;
      const [cu, cv] = P(cam.x_m, cam.y_m);
      const [au, av] = P(cam.x_m + r * Math.cos(half), cam.y_m + r * Math.sin(half));
      const [bu, bv] = P(cam.x_m + r * Math.cos(-half), cam.y_m + r * Math.sin(-half));
      const g = ctx.createRadialGradient(cu, cv, 0, cu, cv, r * s);
      g.addColorStop(0, "rgba(91,157,255,0.16)");
      g.addColorStop(1, "rgba(91,157,255,0.02)");
      ctx.fillStyle = g;
      ctx.beginPath(); ctx.moveTo(cu, cv); ctx.lineTo(au, av); ctx.lineTo(bu, bv); ctx.closePath(); ctx.fill();
      ctx.strokeStyle = "rgba(91,157,255,0.35)";
      ctx.setLineDash([4, 4]);
      ctx.beginPath(); ctx.moveTo(au, av); ctx.lineTo(cu, cv); ctx.lineTo(bu, bv); ctx.stroke();
      ctx.setLineDash([]);
    }

    // Objects: floor footprints, centres, approach poses.
    for (const d of items) {
      const color = labelColor(d.label);
      if (d.footprint) {
        ctx.beginPath();
        d.footprint.forEach(([x, y], i) => { const [u, v] = P(x, y); i ? ctx.lineTo(u, v) : ctx.moveTo(u, v); });
        ctx.closePath();
        ctx.fillStyle = color + "40"; ctx.fill();
        ctx.lineWidth = 2; ctx.strokeStyle = color; ctx.stroke();
      }
      if (d.position) {
        const [u, v] = P(d.position[0], d.position[1]);
        ctx.fillStyle = color;
        ctx.beginPath(); ctx.arc(u, v, 3, 0, 2 * Math.PI); ctx.fill();
        const aff = d.affordance;
        let text = d.label;
        if (d.distance_m !== null) text += ` ${fmt(d.distance_m, 1)} m`;
        tag(ctx, text, u + 8, v - 6, color, { font: "600 11px system-ui, sans-serif", pad: 3 });
        if (aff && aff.approach && d.frame === "base") {
          const [ax, ay, yawDeg] = aff.approach;
          const [pu, pv] = P(ax, ay);
          const yaw = yawDeg * Math.PI / 180;
          const [qu, qv] = P(ax + 0.45 * Math.cos(yaw), ay + 0.45 * Math.sin(yaw));
          ctx.strokeStyle = color; ctx.lineWidth = 1.5; ctx.setLineDash([3, 3]);
          ctx.beginPath(); ctx.arc(pu, pv, 5, 0, 2 * Math.PI); ctx.stroke();
          ctx.setLineDash([]);
          ctx.beginPath(); ctx.moveTo(pu, pv); ctx.lineTo(qu, qv); ctx.stroke();
        }
      }
    }

    // The chair: 1.10 m x 0.90 m footprint centred on the base origin, facing +x.
    const [c0u, c0v] = P(CHAIR_LENGTH_M / 2, CHAIR_WIDTH_M / 2);
    const cw = CHAIR_WIDTH_M * s, ch = CHAIR_LENGTH_M * s;
    ctx.fillStyle = "rgba(230,235,245,0.10)";
    ctx.strokeStyle = "#e6ebf5";
    ctx.lineWidth = 1.5;
    roundRect(ctx, c0u, c0v, cw, ch, Math.min(10, cw / 5));
    ctx.fill(); ctx.stroke();
    const [hu, hv] = P(CHAIR_LENGTH_M / 2 + 0.25, 0);
    const [tu, tv] = P(CHAIR_LENGTH_M / 2 - 0.15, 0);
    ctx.fillStyle = "#e6ebf5";
    ctx.beginPath(); ctx.moveTo(hu, hv); ctx.lineTo(tu - 7, tv); ctx.lineTo(tu + 7, tv); ctx.closePath(); ctx.fill();
    ctx.font = "600 11px system-ui, sans-serif"; ctx.textAlign = "center"; ctx.textBaseline = "middle";
    const [mu, mv] = P(-0.05, 0);
    ctx.fillText("chair", mu, mv);
    ctx.textAlign = "left";

    // Axes key.
    ctx.fillStyle = "#8b98b4"; ctx.font = "11px system-ui, sans-serif"; ctx.textBaseline = "bottom";
    ctx.fillText("x ↑ forward · y ← left · 1 m grid", 8, h - 8);

    const frames = new Set(items.map((d) => d.frame).filter(Boolean));
    $("map-meta").textContent = frames.has("camera")
      ? "camera frame, laid flat (no mount known)"
      : "chair base frame";
  }

  function roundRect(ctx, x, y, w, h, r) {
    ctx.beginPath();
    ctx.moveTo(x + r, y);
    ctx.arcTo(x + w, y, x + w, y + h, r);
    ctx.arcTo(x + w, y + h, x, y + h, r);
    ctx.arcTo(x, y + h, x, y, r);
    ctx.arcTo(x, y, x + w, y, r);
    ctx.closePath();
  }

  // --------------------------------------------------------------------- the charts

  function niceStep(span, target) {
    const raw = span / Math.max(1, target);
    const p = Math.pow(10, Math.floor(Math.log10(raw)));
    const m = raw / p;
    return (m <= 1 ? 1 : m <= 2 ? 2 : m <= 5 ? 5 : 10) * p;
  }

  // series: [{name, color, dash, t: [...s ago...], v: [...]}]
  function lineChart(canvas, series, { unit = "", empty = "no metrics yet" } = {}) {
    const { ctx, w, h } = prepare(canvas);
    ctx.fillStyle = "#0f1627";
    ctx.fillRect(0, 0, w, h);
    const live = series.filter((s) => s.v.some((v) => v !== null));
    if (!live.length) { placeholder(ctx, w, h, empty); return; }

    // Legend first: it decides where the plot starts.
    ctx.font = "11px system-ui, sans-serif";
    ctx.textBaseline = "middle";
    let lx = 46, ly = 10;
    const legend = [];
    for (const s of live) {
      const last = [...s.v].reverse().find((v) => v !== null);
      const text = `${s.name} ${fmt(last, last >= 100 ? 0 : 1)}`;
      const tw = ctx.measureText(text).width + 26;
      if (lx + tw > w - 6) { lx = 46; ly += 15; }
      legend.push({ s, text, x: lx, y: ly });
      lx += tw;
    }
    const top = ly + 14, left = 42, right = 10, bottom = 20;
    const pw = w - left - right, ph = h - top - bottom;

    let span = 30;
    let vmax = 0;
    for (const s of live) {
      for (let i = 0; i < s.t.length; i++) {
        if (s.v[i] === null) continue;
        span = Math.max(span, s.t[i]);
        vmax = Math.max(vmax, s.v[i]);
      }
    }
    span = Math.min(Math.ceil(span / 10) * 10, 3600);
    const ystep = niceStep(vmax * 1.15 || 1, 4);
    const ymax = Math.max(ystep, Math.ceil((vmax * 1.15) / ystep) * ystep);
    const X = (ago) => left + pw * (1 - ago / span);
    const Y = (v) => top + ph * (1 - v / ymax);

    ctx.lineWidth = 1;
    ctx.fillStyle = "#5d6a86";
    ctx.textAlign = "right";
    for (let v = 0; v <= ymax + 1e-9; v += ystep) {
      const y = Math.round(Y(v)) + 0.5;
      ctx.strokeStyle = v === 0 ? "#2f4068" : "#1b2744";
      ctx.beginPath(); ctx.moveTo(left, y); ctx.lineTo(w - right, y); ctx.stroke();
      ctx.fillText(`${+v.toFixed(2)}${unit}`, left - 6, y);
    }
    ctx.textAlign = "center";
    ctx.textBaseline = "top";
    const xstep = niceStep(span, 5);
    for (let a = 0; a <= span + 1e-9; a += xstep) {
      const x = Math.round(X(a)) + 0.5;
      ctx.strokeStyle = "#16203a";
      ctx.beginPath(); ctx.moveTo(x, top); ctx.lineTo(x, top + ph); ctx.stroke();
      ctx.fillText(a === 0 ? "now" : `−${a} s`, x, top + ph + 5);
    }
    ctx.textAlign = "left";

    ctx.save();
    ctx.beginPath(); ctx.rect(left, top - 2, pw, ph + 4); ctx.clip();
    for (const s of live) {
      ctx.strokeStyle = s.color;
      ctx.lineWidth = s.width || 1.8;
      ctx.setLineDash(s.dash ? [5, 4] : []);
      ctx.beginPath();
      let pen = false;
      for (let i = 0; i < s.t.length; i++) {
        if (s.v[i] === null) { pen = false; continue; }
        const x = X(s.t[i]), y = Y(s.v[i]);
        if (pen) ctx.lineTo(x, y); else { ctx.moveTo(x, y); pen = true; }
      }
      ctx.stroke();
    }
    ctx.restore();
    ctx.setLineDash([]);

    ctx.textBaseline = "middle";
    for (const { s, text, x, y } of legend) {
      ctx.strokeStyle = s.color; ctx.lineWidth = 2.5;
      ctx.setLineDash(s.dash ? [4, 3] : []);
      ctx.beginPath(); ctx.moveTo(x, y); ctx.lineTo(x + 16, y); ctx.stroke();
      ctx.setLineDash([]);
      ctx.fillStyle = "#c9d3ea";
      ctx.fillText(text, x + 21, y);
    }
  }

  function drawCharts() {
    const hist = dash.history;
    const comps = hist ? hist.components : {};
    const now = hist ? hist.now + (performance.now() - hist.receivedAt) / 1000 : 0;
    const ago = (t) => t.map((x) => Math.max(0, now - x));

    const fps = [];
    Object.keys(comps).sort().forEach((name, i) => {
      const c = comps[name];
      const color = SERIES[i % SERIES.length];
      fps.push({ name: `${name} out`, color, t: ago(c.t), v: c.fps_out });
      const differs = c.fps_in.some((v, k) => v !== null && Math.abs(v - (c.fps_out[k] || 0)) > 0.05);
      if (differs) fps.push({ name: `${name} in`, color, dash: true, width: 1.3, t: ago(c.t), v: c.fps_in });
    });
    lineChart($("fps-chart"), fps);

    // Stage latencies of the component that reports stages (the service, usually).
    const names = Object.keys(comps);
    const withStages = names.filter((n) => Object.keys(comps[n].stages_p50_ms).length);
    const pick = withStages.includes("perception") ? "perception" : withStages[0] || names[0];
    const lat = [];
    if (pick) {
      const c = comps[pick];
      const t = ago(c.t);
      const lastOf = (arr) => { for (let k = arr.length - 1; k >= 0; k--) if (arr[k] !== null) return arr[k]; return -1; };
      const stages = Object.entries(c.stages_p50_ms)
        .filter(([n]) => n !== "total")
        .sort((a, b) => lastOf(b[1]) - lastOf(a[1]))
        .slice(0, 6);
      stages.forEach(([n, v], i) => lat.push({ name: n, color: SERIES[(i + 1) % SERIES.length], t, v }));
      if (c.stages_p50_ms.total) lat.push({ name: "total", color: "#e6ebf5", width: 2.2, t, v: c.stages_p50_ms.total });
      if (c.latency_p95_ms.some((v) => v !== null)) {
        lat.push({ name: "end-to-end p95", color: "#ef4444", dash: true, t, v: c.latency_p95_ms });
      }
      $("lat-meta").textContent = `${pick} · p50 per stage, ms`;
    }
    lineChart($("lat-chart"), lat, { empty: "no stage timings yet" });
  }

  // ------------------------------------------------------------------- the panels

  function el(tagName, cls, text) {
    const e = document.createElement(tagName);
    if (cls) e.className = cls;
    if (text !== undefined) e.textContent = text;
    return e;
  }

  function distCell(d) {
    const td = el("td", "num", fmt(d.distance_m, 2));
    if (d.uncertainty_m !== null && d.distance_m !== null) td.append(el("span", "pm", `±${fmt(d.uncertainty_m, 2)}`));
    return td;
  }

  let tableKey = "";
  function renderTable(st) {
    const items = st.detections.items;
    const status = st.controller.status;
    const targetId = status && status.target_id ? status.target_id : 0;
    const key = JSON.stringify([targetId, items.map((d) => [d.id, d.label, d.source, d.score, d.size_m, d.distance_m, d.uncertainty_m, d.yaw_deg, d.position, d.affordance])]);
    const ds = st.detections;
    $("det-meta").textContent = ds.seq === null
      ? "waiting for the service…"
      : `${items.length} object${items.length === 1 ? "" : "s"} · frame #${ds.seq} · ${fmt(ds.rx_hz, 1)} Hz`;
    if (key === tableKey) return;
    tableKey = key;
    const body = $("det-body");
    body.replaceChildren();
    if (!items.length) {
      const tr = el("tr", "empty"); const td = el("td", "", "no detections"); td.colSpan = 8;
      tr.append(td); body.append(tr); return;
    }
    for (const d of items) {
      const tr = el("tr");
      tr.dataset.label = d.label;
      const lab = el("td", "label");
      const sw = el("span", "swatch"); sw.style.background = labelColor(d.label);
      lab.append(sw, document.createTextNode(d.label));
      if (d.source && d.source !== "appearance") lab.append(el("span", "source-chip", d.source));
      if (targetId && d.id === targetId) lab.append(el("span", "target-chip", "target"));
      const size = d.size_m ? d.size_m.map((v) => fmt(v, 2)).join(" × ") : "—";
      const pos = d.position ? `${fmt(d.position[0], 2)}, ${fmt(d.position[1], 2)}` : "—";
      const cells = [
        lab,
        el("td", "num", d.id ? String(d.id) : "—"),
        el("td", "num", fmt(d.score, 2)),
        el("td", "num size", size),
        distCell(d),
        el("td", "num", fmt(d.yaw_deg, 1)),
        el("td", "num" + (d.frame === "camera" ? " dim" : ""), pos),
      ];
      const aff = el("td", "aff");
      if (d.affordance) {
        const a = d.affordance;
        aff.append(el("span", "verdict " + (a.ok ? "yes" : "no"), `${a.ok ? "✓" : "✗"} ${a.kind}`), el("span", "why", a.text));
      } else if (d.reason) {
        aff.append(el("span", "why", d.reason));
      } else {
        aff.append(el("span", "why", "—"));
      }
      cells.push(aff);
      tr.append(...cells);
      body.append(tr);
    }
  }

  let timingKey = "";
  function renderTimings(st) {
    const t = st.detections.timings_ms || {};
    // Longest first: the legend holds two lines (a fixed height, so that the page does not
    // move as a frame's stage list changes); what does not fit is the least costly.
    const parts = Object.entries(t)
      .filter(([k, v]) => k !== "total" && v !== null && v > 0)
      .sort((a, b) => b[1] - a[1]);
    const box = $("timings");
    box.hidden = !parts.length;
    if (!parts.length) return;
    const sum = parts.reduce((a, [, v]) => a + v, 0);
    const total = t.total || sum;
    $("timings-total").textContent = `${fmt(total, 1)} ms · frame #${st.detections.seq}`;
    const key = parts.map(([k, v]) => `${k}:${v.toFixed(1)}`).join("|");
    if (key === timingKey) return;
    timingKey = key;
    const bar = $("timing-bar"), legend = $("timing-legend");
    const segs = [], items = [];
    parts.forEach(([k, v], i) => {
      const color = SERIES[(i + 1) % SERIES.length];
      const seg = el("span"); seg.style.width = `${(100 * v) / Math.max(total, sum)}%`; seg.style.background = color;
      seg.title = `${k} ${fmt(v, 1)} ms`;
      segs.push(seg);
      const item = el("span"); const sw = el("i"); sw.style.background = color;
      item.append(sw, document.createTextNode(k), el("b", "", `${fmt(v, 1)}`));
      items.push(item);
    });
    bar.replaceChildren(...segs);
    legend.replaceChildren(...items);
  }

  function renderController(st) {
    const { status, velocity } = st.controller;
    const mode = status ? status.mode : velocity ? velocity.mode : "unknown";
    const m = $("ctl-mode");
    m.textContent = mode === "unknown" ? "—" : mode;
    m.dataset.mode = mode;
    $("ctl-meta").textContent = status ? `status ${fmt(status.age_s, 1)} s ago` : "no status";
    if (status) {
      $("ctl-message").textContent = status.message || "—";
      $("ctl-target").textContent = status.target_label
        ? `target ${status.target_label}${status.target_id ? " #" + status.target_id : ""}` : "";
      const r = $("ctl-refused");
      r.hidden = !status.refused;
      r.textContent = status.refused ? `refused: ${status.refused}` : "";
      const bars = $("ctl-bars");
      bars.replaceChildren();
      for (const [name, v] of [["safety", status.safety], ["comfort", status.comfort], ["obedience", status.obedience]]) {
        const row = el("div", "bar");
        const track = el("div", "track"); const fill = el("div", "fill");
        fill.style.width = `${Math.round(Math.max(0, Math.min(1, v || 0)) * 100)}%`;
        track.append(fill);
        row.append(el("span", "", name), track, el("b", "", fmt(v, 2)));
        bars.append(row);
      }
      const chips = $("ctl-stale");
      chips.replaceChildren(...status.stale_inputs.map((s) => el("span", "chip", `stale: ${s}`)));
    }
    $("ctl-v").textContent = velocity ? fmt(velocity.v_mps, 2) : "—";
    $("ctl-w").textContent = velocity ? fmt(velocity.omega_radps, 2) : "—";
    const k = velocity ? velocity.user_weight : status ? status.user_weight : null;
    $("ctl-k").textContent = fmt(k, 2);
  }

  function renderHealth(st) {
    const list = $("components");
    const comps = st.components;
    if (!comps.length) {
      if (!list.querySelector(".empty")) list.replaceChildren(el("li", "empty", "no components seen"));
      return;
    }
    const keep = new Set(comps.map((c) => c.name));
    for (const li of [...list.children]) if (!keep.has(li.dataset.component)) li.remove();
    comps.forEach((c, i) => {
      let li = list.querySelector(`[data-component="${CSS.escape(c.name)}"]`);
      if (!li) {
        li = el("li", "comp");
        li.dataset.component = c.name;
        li.append(el("span", "dot"), el("span", "name"), el("span", "reason"), el("span", "figs"));
      }
      if (list.children[i] !== li) list.insertBefore(li, list.children[i] || null);
      li.dataset.health = c.health;
      li.querySelector(".name").textContent = c.name;
      let reason = c.reason;
      if (c.metrics_age_s !== null) reason += ` · ${fmt(c.metrics_age_s, 1)} s`;
      const r = li.querySelector(".reason");
      r.textContent = reason;
      r.title = c.metrics_age_s === null ? c.reason : `${c.reason}; last metrics ${fmt(c.metrics_age_s, 1)} s ago`;
      const parts = [];
      if (c.fps_out !== undefined) parts.push(`${fmt(c.fps_out, 1)} fps`);
      if (c.latency_p95_ms !== undefined && c.latency_p95_ms !== null) parts.push(`p95 ${fmt(c.latency_p95_ms, 0)} ms`);
      if (c.rss_mb) parts.push(`${fmt(c.rss_mb, 0)} MB`);
      if (c.cpu_percent !== undefined) parts.push(`cpu ${fmt(c.cpu_percent, 0)}%`);
      if (c.errors) parts.push(`${c.errors} errors`);
      const figs = li.querySelector(".figs");
      const text = parts.join("|");
      if (figs.dataset.text !== text) {
        figs.dataset.text = text;
        figs.replaceChildren(...parts.map((p) => el("span", "", p)));
      }
    });
    const bad = comps.filter((c) => c.health === "bad").length;
    const warn = comps.filter((c) => c.health === "warn").length;
    $("health-meta").textContent = bad || warn
      ? `${bad} down · ${warn} degraded · ${comps.length} total` : `all ${comps.length} healthy`;
  }

  function renderErrors(st) {
    const e = st.errors;
    dash.errors = e.total;
    $("error-count").textContent = String(e.total);
    $("errors-stat").classList.toggle("has", e.total > 0);
    const box = $("errors");
    box.hidden = e.total === 0;
    if (!e.total) return;
    const list = $("error-list");
    const bySource = Object.entries(e.by_source).map(([s, n]) => `${s} ${n}`).join(" · ");
    const rows = [el("li", "", "")];
    rows[0].append(el("b", "", `${e.total} total`), document.createTextNode(`by source: ${bySource}`));
    for (const r of e.recent.slice(0, 3)) {
      const li = el("li");
      li.append(el("b", "", r.source), document.createTextNode(`${r.message} (${fmt(r.age_s, 0)} s ago)`));
      li.title = r.message;
      rows.push(li);
    }
    list.replaceChildren(...rows);
  }

  function renderStatus(st, now) {
    $("robot").textContent = st.robot;
    $("update-rate").textContent = fmt(dash.updateHz, 1);
    $("image-rate").textContent = fmt(dash.imageHz, 1);
    $("frame-seq").textContent = dash.frameSeq === null ? "—" : `#${dash.frameSeq}`;
    $("frame-rate").textContent = fmt(st.frame.rx_hz, 1);
    $("det-rate").textContent = fmt(st.detections.rx_hz, 1);
    $("pipeline-ms").textContent = fmt(st.detections.pipeline_ms, 0);
    const missed = st.samples_missed || { total: 0, by_key: {} };
    $("missed-count").textContent = String(missed.total);
    $("missed-stat").title = Object.keys(missed.by_key || {}).length
      ? Object.entries(missed.by_key).map(([k, n]) => `${k}: ${n}`).join("\n")
      : "samples lost on the way that the publishers' caches could not refill";
    $("depth-max").textContent = `${st.depth_max_m} m`;
    const f = st.frame;
    $("color-meta").textContent = f.seq === null
      ? "no frame yet"
      : `${f.width}×${f.height} · #${dash.frameSeq ?? f.seq} · ${fmt(f.rx_hz, 1)} Hz in · ${fmt(dash.imageHz, 1)} fps shown`;
    $("depth-meta").textContent = f.seq === null ? "" : `turbo, 0–${st.depth_max_m} m · no reading = grey`;
    const s = st.server;
    $("server-line").textContent =
      `server up ${fmt(s.uptime_s, 0)} s · ${s.rss_mb === null ? "?" : fmt(s.rss_mb, 0)} MB RSS · ` +
      `${s.clients} page${s.clients === 1 ? "" : "s"} · JPEG encodes colour ${s.encodes.color || 0}, depth ${s.encodes.depth || 0}`;
  }

  // ------------------------------------------------------------------- the stream

  let lastCharts = 0;
  function onState(st) {
    const now = performance.now();
    lastMessageAt = now;
    dash.state = st;
    dash.updates += 1;
    updateMeter.tick(now);
    dash.updateHz = updateMeter.hz(now);
    dash.imageHz = imageMeter.hz(now);
    setConn("live");
    colorFeed.maybeFetch(st.frame.rev);
    depthFeed.maybeFetch(st.frame.rev);
    renderStatus(st, now);
    renderTable(st);
    renderTimings(st);
    renderController(st);
    renderHealth(st);
    renderErrors(st);
    // Canvases are redrawn only when what they show changed: new detections (overlays, map)
    // or a new image (its own callback). That keeps the page light on a busy machine.
    const key = `${st.detections.seq}|${st.detections.items.length}|${st.camera.hfov_deg}|${st.camera.x_m}`;
    if (key !== overlayKey) {
      overlayKey = key;
      drawColor();
      drawDepth();
      drawMap();
    }
    if (now - lastCharts > 250) { lastCharts = now; drawCharts(); }
  }
  let overlayKey = "";

  function setConn(state) {
    const p = $("conn");
    if (p.dataset.state === state) return;
    p.dataset.state = state;
    p.textContent = {
      live: "live", stale: "stalled", down: "reconnecting", connecting: "connecting",
      auth: TOKEN ? "wrong token" : "token needed", busy: "server busy",
    }[state];
    p.title = state === "auth"
      ? "This dashboard needs its access token: add #token=TOKEN to its address" : "";
    dash.connected = state === "live";
  }

  // The browser retries a dropped stream by itself; a refused one (401, 503) it does not:
  // then ask why, say it, and try again a little later.
  let retryMs = 1000;
  function connect() {
    const es = new EventSource(withToken("/api/events"));
    es.addEventListener("state", (ev) => { retryMs = 1000; onState(JSON.parse(ev.data)); });
    es.addEventListener("history", (ev) => {
      const h = JSON.parse(ev.data);
      h.receivedAt = performance.now();
      dash.history = h;
      drawCharts();
    });
    es.onerror = () => {
      if (es.readyState !== EventSource.CLOSED) { setConn("down"); return; }
      es.close();
      // The API answering while the stream was refused means the pages limit (503).
      api("/api/state")
        .then((r) => setConn(r.status === 401 ? "auth" : r.ok || r.status === 503 ? "busy" : "down"))
        .catch(() => setConn("down"))
        .finally(() => {
          setTimeout(connect, retryMs);
          retryMs = Math.min(retryMs * 2, 15000);
        });
    };
  }

  setInterval(() => {
    const now = performance.now();
    if (lastMessageAt && now - lastMessageAt > 1500 && $("conn").dataset.state === "live") setConn("stale");
    dash.updateHz = updateMeter.hz(now);
    $("update-rate").textContent = fmt(dash.updateHz, 1);
  }, 500);
  window.addEventListener("resize", () => { drawColor(); drawDepth(); drawMap(); drawCharts(); });

  drawColor(); drawDepth(); drawMap(); drawCharts();
  connect();
})();
