// Job page: follows the job's event stream (Server-Sent Events), moves the progress bar
// and draws one residual curve per metric as the iterations arrive. Plain JavaScript, no
// library: the page needs a progress element and a line chart, nothing more.
"use strict";

(function () {
  const TERMINAL = new Set(["succeeded", "failed", "cancelled"]);
  const root = document.getElementById("job");
  if (!root) return;
  const budget = Number(root.dataset.budget) || 1;
  const loadedTerminal = TERMINAL.has(root.dataset.status);
  const bar = document.getElementById("job-progress");
  const iterText = document.getElementById("job-iteration");
  const statusEl = document.getElementById("job-status");
  const curves = document.getElementById("curves");
  const series = new Map(); // metric -> {attempt, points: [[iteration, value]], canvas}

  function axisLabel(metric) {
    const words = metric.replace(/_/g, " ");
    return words.endsWith(" mm") ? words.slice(0, -3) + " (mm)" : words;
  }

  function seriesFor(metric) {
    let s = series.get(metric);
    if (s) return s;
    const fig = document.createElement("figure");
    const canvas = document.createElement("canvas");
    canvas.width = 560;
    canvas.height = 300;
    canvas.className = "residual-curve";
    canvas.dataset.metric = metric;
    canvas.setAttribute("role", "img");
    canvas.setAttribute("aria-label", axisLabel(metric) + " per iteration");
    const cap = document.createElement("figcaption");
    cap.textContent = axisLabel(metric) + " per iteration";
    fig.append(canvas, cap);
    curves.append(fig);
    s = { attempt: null, points: [], canvas: canvas, caption: cap };
    series.set(metric, s);
    return s;
  }

  function niceTicks(lo, hi, n) {
    const span = hi - lo || Math.abs(hi) || 1;
    const step0 = span / n;
    const mag = Math.pow(10, Math.floor(Math.log10(step0)));
    const step = [1, 2, 5, 10].map((m) => m * mag).find((s) => s >= step0);
    const out = [];
    for (let t = Math.ceil(lo / step) * step; t <= hi + step * 1e-9; t += step) out.push(t);
    return out;
  }

  function draw(metric, s) {
    const c = s.canvas;
    const g = c.getContext("2d");
    const W = c.width, H = c.height, L = 64, R = 12, T = 12, B = 40;
    g.clearRect(0, 0, W, H);
    g.fillStyle = "#ffffff";
    g.fillRect(0, 0, W, H);
    const pts = s.points.filter((p) => p[1] !== null && isFinite(p[1]));
    if (!pts.length) return;
    const xs = pts.map((p) => p[0]), ys = pts.map((p) => p[1]);
    const x0 = Math.min(...xs), x1 = Math.max(Math.max(...xs), x0 + 1);
    let y0 = Math.min(0, ...ys), y1 = Math.max(...ys);
    if (y1 <= y0) y1 = y0 + 1;
    const X = (x) => L + ((x - x0) / (x1 - x0)) * (W - L - R);
    const Y = (y) => H - B - ((y - y0) / (y1 - y0)) * (H - T - B);
    g.strokeStyle = "#d5dae0";
    g.fillStyle = "#5b6470";
    g.font = "12px system-ui, sans-serif";
    g.lineWidth = 1;
    g.textAlign = "right";
    g.textBaseline = "middle";
    for (const t of niceTicks(y0, y1, 5)) {
      g.beginPath(); g.moveTo(L, Y(t)); g.lineTo(W - R, Y(t)); g.stroke();
      g.fillText(Number(t.toPrecision(4)).toString(), L - 6, Y(t));
    }
    g.textAlign = "center";
    g.textBaseline = "top";
    for (const t of niceTicks(x0, x1, 8)) {
      if (!Number.isInteger(t)) continue;
      g.fillText(String(t), X(t), H - B + 6);
    }
    g.fillText("iteration", L + (W - L - R) / 2, H - 16);
    g.save();
    g.translate(14, T + (H - T - B) / 2);
    g.rotate(-Math.PI / 2);
    g.fillText(axisLabel(metric), 0, 0);
    g.restore();
    g.strokeStyle = "#1d4e89";
    g.lineWidth = 2;
    g.beginPath();
    pts.forEach((p, i) => (i ? g.lineTo(X(p[0]), Y(p[1])) : g.moveTo(X(p[0]), Y(p[1]))));
    g.stroke();
    g.fillStyle = "#1d4e89";
    for (const p of pts) { g.beginPath(); g.arc(X(p[0]), Y(p[1]), 2.5, 0, 2 * Math.PI); g.fill(); }
    const last = pts[pts.length - 1];
    s.caption.textContent = axisLabel(metric) + " per iteration: " +
      Number(last[1].toPrecision(5)) + " at iteration " + last[0];
  }

  function onProgress(ev) {
    const p = JSON.parse(ev.data);
    const s = seriesFor(p.metric);
    if (s.attempt !== p.attempt) { s.attempt = p.attempt; s.points = []; } // a retry starts over
    s.points.push([p.iteration, p.value]);
    draw(p.metric, s);
    bar.value = Math.min(budget, p.iteration);
    iterText.textContent = "iteration " + p.iteration + " of at most " + budget;
  }

  function onStatus(ev, source) {
    const st = JSON.parse(ev.data).status;
    statusEl.textContent = st;
    statusEl.className = "status status-" + st;
    root.dataset.status = st;
    if (!TERMINAL.has(st)) return;
    source.close(); // the stream ends here; EventSource would reconnect otherwise
    if (st === "succeeded") bar.value = bar.max;
    const cancel = document.getElementById("cancel-form");
    if (cancel) cancel.hidden = true;
    // the finished job's page shows its result or error: load it once
    if (loadedTerminal) root.dataset.stream = "ended";
    else window.setTimeout(() => window.location.reload(), 400);
  }

  const source = new EventSource(root.dataset.events);
  source.addEventListener("progress", onProgress);
  source.addEventListener("status", (ev) => onStatus(ev, source));
})();
