// Version page: residual plots (per pose and histograms, before/after, calibration and
// held-out) and the singular values, drawn with the vendored uPlot. The residuals are
// fetched as JSON only now, so the page itself stays small for a 2000-pose version.
"use strict";

(function () {
  const BEFORE = "#a4262c";
  const AFTER = "#1d4e89";
  const SETS = [["calibration", "calibration sessions"], ["validation", "held-out sessions"]];

  function width(el) {
    return Math.max(320, Math.min(560, (el.clientWidth || 600) - 24));
  }

  function figure(parent, id, caption) {
    const fig = document.createElement("figure");
    fig.className = "plot";
    fig.id = id;
    const cap = document.createElement("figcaption");
    cap.textContent = caption;
    fig.appendChild(cap);
    parent.appendChild(fig);
    return fig;
  }

  function axes(xLabel, yLabel) {
    return [
      { label: xLabel, stroke: "#1b1f24", grid: { stroke: "#e4e7eb" } },
      { label: yLabel, stroke: "#1b1f24", grid: { stroke: "#e4e7eb" }, size: 60 },
    ];
  }

  function perPose(fig, set) {
    const x = set.before.map((_, i) => i + 1);
    const opts = {
      width: width(fig.parentNode), height: 240,
      scales: { x: { time: false } },
      axes: axes("pose", "residual (mm)"),
      series: [
        { label: "pose" },
        { label: "before (mm)", stroke: BEFORE, width: 1.5, points: { show: x.length <= 60 } },
        { label: "after (mm)", stroke: AFTER, width: 1.5, points: { show: x.length <= 60 } },
      ],
    };
    return new uPlot(opts, [x, set.before, set.after], fig);
  }

  // Common bins for before and after: Freedman-Diaconis-like count, 8..40 bins.
  function histogram(before, after) {
    const all = before.concat(after).filter(Number.isFinite);
    const lo = 0;
    const hi = Math.max(...all, 1e-9);
    const n = Math.max(8, Math.min(40, Math.ceil(Math.sqrt(all.length / 2))));
    const step = (hi - lo) / n;
    const count = (vals) => {
      const c = new Array(n + 1).fill(0);
      for (const v of vals) if (Number.isFinite(v)) c[Math.min(n - 1, Math.floor((v - lo) / step))]++;
      return c;
    };
    const edges = Array.from({ length: n + 1 }, (_, i) => lo + i * step);
    return [edges, count(before), count(after)];
  }

  function histo(fig, set) {
    const data = histogram(set.before, set.after);
    const step = uPlot.paths.stepped({ align: 1 });
    const opts = {
      width: width(fig.parentNode), height: 240,
      scales: { x: { time: false } },
      axes: axes("residual (mm)", "poses"),
      series: [
        { label: "residual (mm)" },
        { label: "before (poses)", stroke: BEFORE, fill: "rgba(164,38,44,0.25)", paths: step, points: { show: false } },
        { label: "after (poses)", stroke: AFTER, fill: "rgba(29,78,137,0.35)", paths: step, points: { show: false } },
      ],
    };
    return new uPlot(opts, data, fig);
  }

  function mean(a) {
    return a.length ? a.reduce((s, v) => s + v, 0) / a.length : NaN;
  }

  function residuals(section) {
    const status = document.getElementById("residuals-status");
    const box = document.getElementById("residual-plots");
    fetch(section.dataset.src, { credentials: "same-origin", headers: { Accept: "application/json" } })
      .then((r) => (r.ok ? r.json() : Promise.reject(new Error(`the server answered ${r.status}`))))
      .then((doc) => {
        let drawn = 0;
        const notes = [];
        for (const [key, words] of SETS) {
          const set = doc[key];
          if (!set) { notes.push(`no ${words}`); continue; }
          if (set.error) { notes.push(`${words}: ${set.error}`); continue; }
          const m = `mean before ${mean(set.before).toFixed(4)} mm, after ${mean(set.after).toFixed(4)} mm`;
          perPose(figure(box, `residuals-${key}`, `Residual per pose, ${words} (${set.n_poses} poses; ${m})`), set);
          histo(figure(box, `histogram-${key}`, `Histogram of the residuals, ${words} (mm)`), set);
          drawn++;
        }
        status.textContent = drawn
          ? `${doc.quantity}, in ${doc.unit}.` + (notes.length ? ` Not shown: ${notes.join("; ")}.` : "")
          : `No residuals to plot: ${notes.join("; ")}.`;
        section.dataset.loaded = "yes";
      })
      .catch((e) => {
        status.textContent = `The residuals could not be loaded: ${e.message}.`;
        status.className = "alert";
        section.dataset.loaded = "error";
      });
  }

  function singular(fig) {
    const sv = JSON.parse(fig.dataset.values || "[]");
    if (!sv.length) return;
    const x = sv.map((_, i) => i + 1);
    const y = sv.map((v) => (v > 0 ? v : null));
    new uPlot({
      width: width(fig.parentNode), height: 220,
      scales: { x: { time: false }, y: { distr: 3 } },
      axes: axes("index (largest first)", "singular value (scaled, log)"),
      series: [{ label: "index" }, { label: "singular value", stroke: AFTER, width: 1.5 }],
    }, [x, y], fig);
  }

  function start() {
    const section = document.getElementById("residuals");
    if (section && window.uPlot) residuals(section);
    const sv = document.getElementById("singular-values");
    if (sv && window.uPlot) singular(sv);
    const conflict = document.getElementById("alias-conflict");
    if (conflict) conflict.focus();
  }

  if (document.readyState === "loading") document.addEventListener("DOMContentLoaded", start);
  else start();
})();
