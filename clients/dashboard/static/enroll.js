// Enrolment from the page: a box drawn on the live colour image, a recorded pass, the views
// kept, confirm. Talks to /api/enroll… (see clients/dashboard/enroll_http.py). No build step.
"use strict";

(() => {
  const $ = (id) => document.getElementById(id);
  const dash = window.dashboard;
  if (!dash || !$("enroll")) return;

  const en = (dash.enroll = { status: null, box: null, drawing: false, polls: 0, thumbsOf: null });
  let drag = null;       // {u0, v0} while the mouse is down, image pixels
  let thumbUrls = [];

  function el(tagName, cls, text) {
    const e = document.createElement(tagName);
    if (cls) e.className = cls;
    if (text !== undefined) e.textContent = text;
    return e;
  }

  // ------------------------------------------------------------------ the box on the image

  function frameSize() {
    const f = dash.state && dash.state.frame;
    return f && f.width && f.height ? [f.width, f.height] : [640, 480];
  }

  function toImage(ev) {
    const c = $("color");
    const r = c.getBoundingClientRect();
    const [fw, fh] = frameSize();
    const u = Math.max(0, Math.min(fw, ((ev.clientX - r.left) / r.width) * fw));
    const v = Math.max(0, Math.min(fh, ((ev.clientY - r.top) / r.height) * fh));
    return [u, v];
  }

  function setBox(box) {
    en.box = box;
    $("enroll-box").textContent = box
      ? `box: ${box.map((x) => Math.round(x)).join(", ")} px`
      : "box: the depth cluster nearest the centre";
    dash.redrawColor();
  }

  function setDrawing(on) {
    en.drawing = on;
    $("enroll-draw").classList.toggle("active", on);
    $("color").classList.toggle("drawing", on);
  }

  dash.colorOverlay = (ctx, sx, sy) => {
    const b = en.box;
    if (!b) return;
    ctx.save();
    ctx.strokeStyle = "#facc15";
    ctx.lineWidth = 2;
    ctx.setLineDash([6, 4]);
    ctx.strokeRect(b[0] * sx, b[1] * sy, (b[2] - b[0]) * sx, (b[3] - b[1]) * sy);
    ctx.restore();
  };

  const canvas = $("color");
  canvas.addEventListener("mousedown", (ev) => {
    if (!en.drawing) return;
    const [u, v] = toImage(ev);
    drag = { u0: u, v0: v };
    ev.preventDefault();
  });
  canvas.addEventListener("mousemove", (ev) => {
    if (!drag) return;
    const [u, v] = toImage(ev);
    setBox([Math.min(drag.u0, u), Math.min(drag.v0, v), Math.max(drag.u0, u), Math.max(drag.v0, v)]);
  });
  window.addEventListener("mouseup", (ev) => {
    if (!drag) return;
    const [u, v] = toImage(ev);
    const b = [Math.min(drag.u0, u), Math.min(drag.v0, v), Math.max(drag.u0, u), Math.max(drag.v0, v)];
    drag = null;
    setDrawing(false);
    setBox(b[2] - b[0] >= 4 && b[3] - b[1] >= 4 ? b : null);
  });

  $("enroll-draw").addEventListener("click", () => {
    setDrawing(!en.drawing);
    // The form is below the image: bring the image into view to draw on (instantly, so that it
    // does not move under the pointer; scroll-margin-top keeps it clear of the sticky header).
    if (en.drawing) canvas.scrollIntoView({ block: "nearest", behavior: "instant" });
  });
  $("enroll-clear").addEventListener("click", () => { setDrawing(false); setBox(null); });

  // ------------------------------------------------------------------ requests

  async function post(path, body) {
    const r = await dash.request(path, {
      method: "POST",
      headers: { "Content-Type": "application/json" },
      body: JSON.stringify(body),
    });
    let doc = {};
    try { doc = await r.json(); } catch (e) { doc = { error: `${r.status} ${r.statusText}` }; }
    if (!r.ok) throw new Error(doc.error || doc.text || `${r.status} ${r.statusText}`);
    showRequestError(null);
    return doc;
  }

  // A refused request (bad box, no token, busy): said under the form until the next one.
  function showRequestError(err) {
    const box = $("enroll-refused");
    box.hidden = !err;
    box.textContent = err ? err.message : "";
  }

  $("enroll-record").addEventListener("click", async () => {
    const body = {
      label: $("enroll-label").value.trim(),
      seconds: Number($("enroll-seconds").value),
      box: en.box ? en.box.map((x) => Math.round(x * 10) / 10) : null,
    };
    try {
      await post("/api/enroll/start", body);
      await poll();
    } catch (err) { showRequestError(err); }
  });

  $("enroll-confirm").addEventListener("click", async () => {
    const job = en.status && en.status.job;
    if (!job) return;
    try { await post("/api/enroll/confirm", { job: job.id }); await poll(); } catch (err) { showRequestError(err); }
  });

  $("enroll-discard").addEventListener("click", async () => {
    const job = en.status && en.status.job;
    if (!job) return;
    try { await post("/api/enroll/discard", { job: job.id }); await poll(); } catch (err) { showRequestError(err); }
  });

  // ------------------------------------------------------------------ the job's view

  async function loadThumbs(job) {
    const key = `${job.id}:${job.thumbs}`;
    if (en.thumbsOf === key) return;
    en.thumbsOf = key;
    thumbUrls.forEach((u) => URL.revokeObjectURL(u));
    thumbUrls = [];
    const kept = (job.summary && job.summary.kept) || [];
    const figs = [];
    for (let i = 0; i < job.thumbs; i++) {
      const r = await dash.request(`/api/enroll/thumb?job=${job.id}&i=${i}`);
      if (!r.ok) continue;
      const url = URL.createObjectURL(await r.blob());
      thumbUrls.push(url);
      const fig = el("figure");
      const img = el("img");
      img.src = url;
      img.alt = `view ${i + 1}`;
      const k = kept[i];
      fig.append(img, el("figcaption", "", k ? `yaw ${k.yaw_deg}° · pitch ${k.pitch_deg}°` : `view ${i + 1}`));
      figs.push(fig);
    }
    $("enroll-thumbs").replaceChildren(...figs);
  }

  function render(st) {
    en.status = st;
    const off = $("enroll-off");
    off.hidden = st.available;
    off.textContent = st.why_not || "";
    for (const id of ["enroll-label", "enroll-seconds", "enroll-draw", "enroll-clear", "enroll-record"]) {
      $(id).disabled = !st.available;
    }
    $("enroll-seconds").max = String(st.max_seconds || 30);
    const classes = st.model_classes || [];
    $("enroll-meta").textContent = st.model_dir
      ? `${st.model_dir} · ${classes.length} class${classes.length === 1 ? "" : "es"}${classes.length ? ": " + classes.join(", ") : ""}`
      : "off";
    const job = st.job;
    $("enroll-job").hidden = !job;
    if (!job) { $("enroll-thumbs").replaceChildren(); en.thumbsOf = null; return; }
    const busy = ["recording", "enrolling", "confirming"].includes(job.state);
    $("enroll-record").disabled = !st.available || busy;
    const pill = $("enroll-state");
    pill.dataset.state = job.state;
    pill.textContent = job.state;
    $("enroll-stage").textContent = `${job.label} · ${job.frames} frames` + (job.stage ? ` · ${job.stage}` : "");
    $("enroll-stages").replaceChildren(...job.stages.map((s) => {
      const li = el("li");
      li.append(el("b", "", s.stage), document.createTextNode(` ${s.detail}`));
      return li;
    }));
    const err = $("enroll-error");
    err.hidden = !job.error;
    err.textContent = job.error || "";
    $("enroll-warnings").replaceChildren(...job.warnings.map((w) => el("li", "", w)));
    const sm = job.summary;
    const summary = $("enroll-summary");
    summary.hidden = !sm;
    if (sm) {
      summary.textContent = `${sm.views} views kept of ${sm.frames} frames (${sm.tracked_frames} tracked) · ` +
        `yaw ${sm.yaw_deg[0]}…${sm.yaw_deg[1]}° · pitch ${sm.pitch_deg[0]}…${sm.pitch_deg[1]}° · ` +
        `${Math.round(sm.features_per_view)} keypoints a view · found by ${sm.found_by} · ` +
        (sm.size_lwh_m ? `size ${sm.size_lwh_m.map((v) => v.toFixed(2)).join(" × ")} m · ` : "") +
        `classes: ${sm.classes.join(", ")}`;
      loadThumbs(job);
    } else {
      $("enroll-thumbs").replaceChildren();
      en.thumbsOf = null;
    }
    $("enroll-confirm").hidden = job.state !== "ready";
    $("enroll-discard").hidden = busy || job.state === "done";
    const sw = $("enroll-switch");
    const reload = job.reload;
    sw.hidden = !(job.state === "done" || reload);
    sw.classList.toggle("bad", !!(reload && reload.answered && !reload.ok));
    sw.textContent = job.state === "done"
      ? `Written: ${job.model_id || "?"}. ` + (reload ? reload.text : "The service's folder watch switches to it.")
      : "";
  }

  async function poll() {
    try {
      const r = await dash.request("/api/enroll");
      if (!r.ok) return;
      const st = await r.json();
      en.polls += 1;
      render(st);
    } catch (e) { /* the next poll tries again */ }
  }

  // Fast while a job runs, slow otherwise.
  (function loop() {
    poll().finally(() => {
      const job = en.status && en.status.job;
      const busy = job && ["recording", "enrolling", "confirming"].includes(job.state);
      setTimeout(loop, busy ? 400 : 2000);
    });
  })();
})();
