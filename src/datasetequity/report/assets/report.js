"use strict";
// datasetequity report: plain canvas drawing, no libraries, works offline.
(function () {
  const D = JSON.parse(document.getElementById("report-data").textContent);
  const status = { drawn: [], errors: [] };
  window.addEventListener("error", (e) => { status.errors.push(String(e.message)); document.body.dataset.error = status.errors.join("; "); });

  function colour(cluster) {
    if (cluster < 0) return "rgba(120,120,120,0.75)";
    const hue = (cluster * 137.508) % 360;
    return `hsl(${hue.toFixed(1)},65%,45%)`;
  }
  function el(tag, attrs, text) {
    const node = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) node.setAttribute(k, v);
    if (text !== undefined) node.textContent = text;
    return node;
  }
  function fmt(v, digits) { return v === null || v === undefined ? "-" : Number(v).toFixed(digits === undefined ? 3 : digits); }
  function done(id) { status.drawn.push(id); document.getElementById(id).dataset.rendered = "1"; }

  // ---- summary -------------------------------------------------------------------------
  function summary() {
    const s = D.summary, cards = document.getElementById("cards");
    const items = [["samples", s.samples], ["clusters", s.clusters], ["noise", `${s.noise} (${(100 * s.noise_fraction).toFixed(1)}%)`],
                   ["eps", s.eps === null || s.eps === undefined ? "-" : `${fmt(s.eps)}`], ["skipped inputs", s.skipped],
                   ["likelihood", D.estimators ? D.estimators.chosen : "cluster"]];
    for (const [k, v] of items) { const c = el("div", { class: "card" }); c.append(el("b", {}, String(v)), el("span", {}, k)); cards.append(c); }
    const params = document.getElementById("params");
    const rows = Object.entries(s.parameters || {});
    rows.push(["model", s.model], ["created", s.created], ["source", s.source ? JSON.stringify(s.source) : "-"]);
    for (const [k, v] of rows) { const tr = el("tr"); tr.append(el("th", {}, k), el("td", {}, typeof v === "object" && v !== null ? JSON.stringify(v) : String(v))); params.append(tr); }
    for (const w of s.warnings || []) document.getElementById("warnings").append(el("p", { class: "note" }, "warning: " + w));
  }

  // ---- scatter (2-D or 3-D, drag to rotate, wheel to zoom, hover for details) --------------
  function scatter() {
    const canvas = document.getElementById("scatter"), ctx = canvas.getContext("2d");
    const S = D.scatter, pts = S.points, tip = document.getElementById("tooltip");
    document.getElementById("scatter-note").textContent =
      `${S.three_d ? "3-D" : "2-D"} projection, coloured by cluster (grey: noise). Showing ${S.shown} of ${S.total} samples` +
      (S.shown < S.total ? " (down-sampled for drawing; the rarest samples are always shown)." : ".") +
      (S.three_d ? " Drag to rotate, wheel to zoom." : " Wheel to zoom.") + " Hover a point for its id and likelihood.";
    const centre = [0, 1, 2].map((a) => { let m = 0, n = 0; for (const p of pts) if (p[a] !== null) { m += p[a]; n++; } return n ? m / n : 0; });
    let radius = 1e-9;
    for (const p of pts) radius = Math.max(radius, Math.hypot(p[0] - centre[0], p[1] - centre[1], (p[2] || 0) - centre[2]));
    let yaw = 0.6, pitch = 0.35, zoom = 1, screen = [];
    function draw() {
      const w = canvas.width, h = canvas.height, scale = zoom * 0.45 * Math.min(w, h) / radius;
      ctx.clearRect(0, 0, w, h);
      const cy = Math.cos(yaw), sy = Math.sin(yaw), cp = Math.cos(pitch), sp = Math.sin(pitch);
      screen = pts.map((p, i) => {
        const x = p[0] - centre[0], y = p[1] - centre[1], z = S.three_d ? p[2] - centre[2] : 0;
        const x1 = S.three_d ? cy * x + sy * z : x, z1 = S.three_d ? -sy * x + cy * z : 0;
        const y1 = S.three_d ? cp * y - sp * z1 : y, depth = S.three_d ? sp * y + cp * z1 : 0;
        return [w / 2 + x1 * scale, h / 2 - y1 * scale, depth, i];
      });
      const order = screen.slice().sort((a, b) => a[2] - b[2]);
      for (const [sx, sy2, , i] of order) {
        const p = pts[i];
        ctx.fillStyle = colour(p[3]);
        ctx.beginPath();
        ctx.arc(sx, sy2, p[4] < 0.2 ? 4.2 : 3.0, 0, 2 * Math.PI);
        ctx.fill();
      }
    }
    let dragging = null;
    canvas.addEventListener("mousedown", (e) => { dragging = [e.clientX, e.clientY]; });
    window.addEventListener("mouseup", () => { dragging = null; });
    canvas.addEventListener("mousemove", (e) => {
      if (dragging && S.three_d) {
        yaw += (e.clientX - dragging[0]) * 0.01; pitch += (e.clientY - dragging[1]) * 0.01; dragging = [e.clientX, e.clientY]; draw();
      }
      const r = canvas.getBoundingClientRect(), mx = (e.clientX - r.left) * canvas.width / r.width, my = (e.clientY - r.top) * canvas.height / r.height;
      let best = -1, bestD = 64;
      for (const [sx, sy2, , i] of screen) { const d = (sx - mx) ** 2 + (sy2 - my) ** 2; if (d < bestD) { bestD = d; best = i; } }
      if (best < 0) { tip.style.display = "none"; return; }
      const p = pts[best];
      tip.innerHTML = "";
      tip.append(el("div", {}, p[5]), el("div", {}, `cluster ${p[3] < 0 ? "noise" : p[3]}, L = ${fmt(p[4])}`));
      if (p[6] >= 0) tip.append(el("img", { src: S.thumbnails[p[6]], alt: p[5] }));
      tip.style.left = e.clientX + 14 + "px"; tip.style.top = e.clientY + 10 + "px"; tip.style.display = "block";
    });
    canvas.addEventListener("mouseleave", () => { tip.style.display = "none"; });
    canvas.addEventListener("wheel", (e) => { e.preventDefault(); zoom *= e.deltaY < 0 ? 1.1 : 1 / 1.1; draw(); }, { passive: false });
    draw();
    done("scatter");
  }

  // ---- bar and line charts -----------------------------------------------------------------
  function axes(ctx, w, h, m, xLabel, yLabel, xTicks, yMax) {
    ctx.strokeStyle = "#888"; ctx.fillStyle = "#333"; ctx.font = "11px sans-serif"; ctx.lineWidth = 1;
    ctx.beginPath(); ctx.moveTo(m, 10); ctx.lineTo(m, h - m); ctx.lineTo(w - 10, h - m); ctx.stroke();
    ctx.fillText(xLabel, w / 2 - 30, h - 8);
    ctx.save(); ctx.translate(12, h / 2 + 20); ctx.rotate(-Math.PI / 2); ctx.fillText(yLabel, 0, 0); ctx.restore();
    for (const [x, label] of xTicks) ctx.fillText(label, x - 8, h - m + 14);
    ctx.fillText(String(yMax), 4, 16);
  }
  function bars(id, counts, xTicks, xLabel, yLabel, colourOf) {
    const canvas = document.getElementById(id), ctx = canvas.getContext("2d"), w = canvas.width, h = canvas.height, m = 40;
    const top = Math.max(1, ...counts), bw = (w - m - 14) / counts.length;
    counts.forEach((c, i) => {
      const bh = (h - m - 14) * c / top;
      ctx.fillStyle = colourOf ? colourOf(i) : "#3d7cb8";
      ctx.fillRect(m + 2 + i * bw, h - m - bh, Math.max(1, bw - 2), bh);
    });
    axes(ctx, w, h, m, xLabel, yLabel, xTicks(m, bw), top);
    done(id);
  }
  function histogram() {
    const H = D.likelihood_histogram, n = H.counts.length;
    bars("histogram", H.counts, (m, bw) => [0, 5, 10, 15, 20].map((k) => [m + k * bw, (k / n).toFixed(2)]),
         "likelihood L", "samples", (i) => `hsl(${(210 - 150 * i / n).toFixed(0)},60%,48%)`);
  }
  function clusterSizes() {
    const C = D.cluster_sizes;
    bars("sizes", C.counts.length ? C.counts : [0], (m, bw) => C.edges.slice(0, -1).map((e, i) => [m + i * bw + bw / 2, i % 3 === 0 ? String(e) : ""]),
         "cluster size (log bins)", "clusters");
  }
  function weightCurves() {
    const canvas = document.getElementById("weights"), ctx = canvas.getContext("2d"), w = canvas.width, h = canvas.height, m = 40;
    const legend = document.getElementById("weights-legend");
    D.weights.curves.forEach((c, k) => {
      ctx.strokeStyle = k === 0 ? "#c0392b" : `hsl(${(200 + 45 * k) % 360},55%,45%)`;
      ctx.lineWidth = k === 0 ? 2.6 : 1.4;
      ctx.beginPath();
      c.p.forEach((p, i) => { const x = m + p * (w - m - 14), y = h - m - c.w[i] * (h - m - 14); i ? ctx.lineTo(x, y) : ctx.moveTo(x, y); });
      ctx.stroke();
      const item = el("span", { style: `color:${ctx.strokeStyle};margin-right:14px` }, `η=${c.eta}, γ=${c.gamma}${k === 0 ? " (chosen)" : ""}`);
      legend.append(item);
    });
    axes(ctx, w, h, m, "likelihood p", "weight W", [0, 0.25, 0.5, 0.75, 1].map((p) => [m + p * (w - m - 14), String(p)]), 1);
    const T = D.weights.tail, n = D.scatter.total;
    legend.append(el("br"), el("span", { id: "weights-tail" },
      `${T.samples} of ${n} samples (${(100 * T.samples / Math.max(n, 1)).toFixed(1)}%) have L < ${T.below}; under the chosen ` +
      `weights they hold ${(100 * T.weight_share).toFixed(1)}% of the total weight.`));
    done("weights");
  }

  // ---- galleries, attributes, skipped inputs ------------------------------------------------
  function thumbnailStrip(images) {  // a row of thumbnails, each with its L
    const strip = el("div", { class: "strip" });
    for (const im of images) {
      const fig = el("figure");
      fig.append(im.src ? el("img", { src: im.src, alt: im.id, title: im.id }) : el("div", { class: "missing", title: "image not readable" }));
      fig.append(el("figcaption", {}, `L=${fmt(im.likelihood)}`));
      strip.append(fig);
    }
    return strip;
  }
  function galleries() {
    const root = document.getElementById("galleries");
    const rarest = D.galleries.rarest_samples || [];
    if (rarest.length) {  // by the bank's own likelihood, first
      root.append(el("h3", {}, `Rarest samples (by ${D.estimators.chosen}, the likelihood column)`));
      const box = el("div", { class: "gallery" });
      box.append(thumbnailStrip(rarest));
      root.append(box);
    }
    for (const [title, groups] of [["Rarest clusters (cluster L = |C_i| / max |C_j|)", D.galleries.rarest], ["Largest clusters", D.galleries.largest], ["Noise samples", D.galleries.noise || []]]) {
      if (!groups.length) continue;
      root.append(el("h3", {}, title));
      for (const g of groups) {
        const box = el("div", { class: "gallery" });
        box.append(el("div", { class: "note" }, `${g.cluster === null ? "noise" : "cluster " + g.cluster}: ${g.size} samples, L = ${fmt(g.likelihood)}`));
        box.append(thumbnailStrip(g.images));
        root.append(box);
      }
    }
    const est = D.estimators || { groups: [] };
    if (est.groups.length) {
      root.append(el("h3", {}, "Where the estimators disagree"));
      root.append(el("p", { class: "note" }, `likelihood column: ${est.chosen}; computed: ${est.computed.join(", ")}. ` +
        "Each row: samples among one estimator's rarest 5% that another puts at or above its median " +
        "(cl = cluster, de = density, ms = multiscale, gr = groups, mg = multiscale_groups, co = combined, lo = lof, gl = global, fr = frequency, ca = calibrated)."));
      for (const g of est.groups) {
        const box = el("div", { class: "gallery" });
        box.append(el("div", { class: "note" }, `rare by ${g.rare_by}, common by ${g.common_by}: ${g.count} sample${g.count === 1 ? "" : "s"}`));
        const strip = el("div", { class: "strip" });
        for (const im of g.images) {
          const fig = el("figure");
          fig.append(im.src ? el("img", { src: im.src, alt: im.id, title: im.id }) : el("div", { class: "missing", title: im.id }));
          const short = { cluster: "cl", density: "de", multiscale: "ms", groups: "gr", multiscale_groups: "mg", combined: "co", lof: "lo", global: "gl", frequency: "fr", calibrated: "ca" };
          fig.append(el("figcaption", {}, Object.entries(im.values).map(([k, v]) => `${short[k] || k}=${fmt(v)}`).join(" ")));
          strip.append(fig);
        }
        box.append(strip);
        root.append(box);
      }
    }
    done("galleries");
  }
  function objects() {  // an object bank's rarest objects per class, each beside its frame
    const root = document.getElementById("objects"), O = D.objects;
    if (!O) { document.getElementById("objects-section").hidden = true; return; }
    root.append(el("p", { class: "note" }, `${O.classes.reduce((n, c) => n + c.count, 0)} objects in ${O.frames} frames; ` +
      `each class's rarest by ${O.column}` + (O.all_classes > O.shown ? ` (the ${O.shown} largest of ${O.all_classes} classes)` : "") +
      "; under each object its frame."));
    for (const c of O.classes) {
      const box = el("div", { class: "gallery" });
      box.append(el("div", { class: "note" }, `${c.class}: ${c.count} objects`));
      const strip = el("div", { class: "strip" });
      for (const o of c.objects) {
        const fig = el("figure");
        fig.append(o.src ? el("img", { src: o.src, alt: o.id, title: o.id }) : el("div", { class: "missing", title: o.id }));
        if (o.frame_src) fig.append(el("img", { src: o.frame_src, alt: o.frame_id, title: "frame " + o.frame_id, class: "frame" }));
        fig.append(el("figcaption", {}, `L=${fmt(o.likelihood)} in class ${fmt(o.likelihood_in_class)} · frame ${o.frame_id}`));
        strip.append(fig);
      }
      box.append(strip);
      root.append(box);
    }
    done("objects");
  }
  function attributes() {
    const root = document.getElementById("attributes");
    if (!D.attributes.length) { root.append(el("p", { class: "note" }, "The bank has no metadata columns with 2 to 12 distinct values.")); done("attributes"); return; }
    for (const a of D.attributes) {
      root.append(el("h3", {}, a.column));
      const table = el("table"), head = el("tr");
      head.append(el("th", {}, "likelihood band"), el("th", {}, "samples"));
      for (const v of a.values) head.append(el("th", {}, v));
      table.append(head);
      a.bands.forEach((band, i) => {
        const tr = el("tr");
        tr.append(el("td", {}, band), el("td", { class: "num" }, String(a.samples[i])));
        a.shares[i].forEach((s) => { const td = el("td", { class: "num" }); td.append(el("span", { class: "bar", style: `width:${(40 * s).toFixed(1)}px` }), document.createTextNode(" " + (100 * s).toFixed(1) + "%")); tr.append(td); });
        table.append(tr);
      });
      root.append(table);
    }
    done("attributes");
  }
  function skipped() {
    const root = document.getElementById("skipped"), E = D.errors;
    if (!E.total) { root.append(el("p", { class: "note" }, "No input was skipped.")); done("skipped"); return; }
    root.append(el("p", { class: "note" }, `${E.total} inputs skipped` + (E.total > E.rows.length ? `, the first ${E.rows.length} listed (all in errors.csv)` : "") + "."));
    const table = el("table"), head = el("tr");
    for (const k of ["sample_id", "stage", "reason"]) head.append(el("th", {}, k));
    table.append(head);
    for (const r of E.rows) { const tr = el("tr"); for (const k of ["sample_id", "stage", "reason"]) tr.append(el("td", {}, r[k] || "")); table.append(tr); }
    root.append(table);
    done("skipped");
  }

  for (const step of [summary, scatter, histogram, clusterSizes, weightCurves, galleries, objects, attributes, skipped]) {
    try { step(); } catch (e) { status.errors.push(step.name + ": " + e.message); }
  }
  const rects = {};
  for (const node of document.querySelectorAll("[data-rendered]")) { const r = node.getBoundingClientRect(); rects[node.id] = [r.left + window.scrollX, r.top + window.scrollY, r.width, r.height]; }
  document.body.dataset.rects = JSON.stringify(rects);
  document.body.dataset.drawn = status.drawn.join(",");
  if (status.errors.length) document.body.dataset.error = status.errors.join("; ");
  document.body.dataset.status = status.errors.length ? "error" : "ok";
})();
