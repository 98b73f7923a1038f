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

  // Tick labels that stay readable on a log axis (0.001, 0.01, ..., 1e+4).
  function logTicks(u, vals) {
    return vals.map((v) => (v == null ? "" : (v >= 1e4 || v < 1e-3 ? v.toExponential(0) : String(+v.toPrecision(3)))));
  }

  function axes(xLabel, yLabel, xLog, yLog) {
    const x = { label: xLabel, stroke: "#1b1f24", grid: { stroke: "#e4e7eb" } };
    const y = { label: yLabel, stroke: "#1b1f24", grid: { stroke: "#e4e7eb" }, size: 64 };
    if (xLog) x.values = logTicks;
    if (yLog) y.values = logTicks;
    return [x, y];
  }

  // Before and after often differ by decades (mm before, um after): a log axis then.
  function positive(vals) {
    return vals.filter((v) => Number.isFinite(v) && v > 0);
  }

  function wantsLog(set) {
    const all = positive(set.before.concat(set.after));
    return all.length > 1 && Math.max(...all) / Math.min(...all) > 20;
  }

  function perPose(fig, set, log) {
    const x = set.before.map((_, i) => i + 1);
    const clean = (vals) => vals.map((v) => (log && !(v > 0) ? null : v));
    const opts = {
      width: width(fig.parentNode), height: 240,
      scales: { x: { time: false }, y: log ? { distr: 3 } : {} },
      axes: axes("pose", log ? "residual (mm, log)" : "residual (mm)", false, log),
      series: [
        { label: "pose" },
        { label: "before (mm)", stroke: BEFORE, width: 1.5, points: { show: x.length <= 60 } },
        { label: "after (mm)", stroke: AFTER, width: 1.5, points: { show: x.length <= 60 } },
      ],
    };
    return new uPlot(opts, [x, clean(set.before), clean(set.after)], fig);
  }

  // Common bins for before and after (8..40 of them), equal in log space on a log axis.
  function histogram(before, after, log) {
    const all = log ? positive(before.concat(after)) : before.concat(after).filter(Number.isFinite);
    const n = Math.max(8, Math.min(40, Math.ceil(Math.sqrt(all.length))));
    const f = log ? Math.log10 : (v) => v;
    const lo = log ? f(Math.min(...all)) : 0;
    const hi = f(Math.max(...all, 1e-9)) + 1e-9;
    const step = (hi - lo) / n;
    const count = (vals) => {
      const c = new Array(n + 1).fill(0);
      for (const v of vals) {
        if (!Number.isFinite(v) || (log && !(v > 0))) continue;
        c[Math.max(0, Math.min(n - 1, Math.floor((f(v) - lo) / step)))]++;
      }
      return c;
    };
    const edges = Array.from({ length: n + 1 }, (_, i) => (log ? 10 ** (lo + i * step) : lo + i * step));
    return [edges, count(before), count(after)];
  }

  function histo(fig, set, log) {
    const data = histogram(set.before, set.after, log);
    const step = uPlot.paths.stepped({ align: 1 });
    const opts = {
      width: width(fig.parentNode), height: 240,
      scales: { x: log ? { time: false, distr: 3 } : { time: false } },
      axes: axes(log ? "residual (mm, log)" : "residual (mm)", "poses", log, false),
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
          const log = wantsLog(set);
          perPose(figure(box, `residuals-${key}`, `Residual per pose, ${words} (${set.n_poses} poses; ${m})`), set, log);
          histo(figure(box, `histogram-${key}`, `Histogram of the residuals, ${words} (mm${log ? ", log bins" : ""})`), set, log);
          drawn++;
        }
        status.textContent = drawn
          ? `${doc.quantity}, in ${doc.unit}.` + (notes.length ? ` Not shown: ${notes.join("; ")}.` : "")
          : `No residuals to plot: ${notes.join("; ")}.`;
        section.dataset.loaded = "yes";
        // when the page became useful: bench/console_fleet.py reads it (time to interactive)
        if (window.performance && performance.mark) performance.mark("parcal:residuals-drawn");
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
    // Values below round-off of the largest are numerical zeros (the gauge directions of
    // a rank-deficient model): not drawn, counted in the caption. A log axis over dozens
    // of decades (1e-49 seen) would also make uPlot build a tick array it cannot allocate.
    const top = Math.max(...sv.filter((v) => Number.isFinite(v)));
    const floor = top * 1e-16;
    const y = sv.map((v) => (Number.isFinite(v) && v > floor ? v : null));
    const hidden = y.filter((v) => v === null).length;
    if (hidden) {
      const note = document.createElement("p");
      note.className = "muted";
      note.id = "singular-values-zeros";
      note.textContent = `${hidden} of ${sv.length} singular values are below round-off ` +
        `(< 1e-16 of the largest, numerically zero: directions the data do not see) and are not drawn.`;
      fig.appendChild(note);
    }
    if (hidden === sv.length) return;
    new uPlot({
      width: width(fig.parentNode), height: 220,
      scales: { x: { time: false }, y: { distr: 3 } },
      axes: axes("index (largest first)", "singular value (log)", false, true),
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
