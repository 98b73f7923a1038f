// Schedules page: the accuracy of each calibrated version over time (mm) for one robot,
// with its drift alarms marked, drawn with the vendored uPlot from a small JSON document.
"use strict";

(function () {
  const LINE = "#1d4e89";
  const ALARM = "#a4262c";

  function draw(fig, doc) {
    const pts = doc.points;
    const caption = document.getElementById("accuracy-caption");
    if (!pts.length && !doc.flags.length) {
      caption.textContent = `No calibrated version of ${doc.robot} has an accuracy yet.`;
      fig.dataset.drawn = "empty";
      return;
    }
    // one x axis: version times and alarm times; an alarm sits on the version it flags
    const byId = new Map(pts.map((p) => [p.id, p]));
    const marks = doc.flags.map((f) => (byId.has(f.version_id)
      ? { t: byId.get(f.version_id).t, v: byId.get(f.version_id).value }
      : { t: f.t, v: null }));
    const times = Array.from(new Set(pts.map((p) => p.t).concat(marks.map((m) => m.t)))).sort((a, b) => a - b);
    const at = new Map(pts.map((p) => [p.t, p.value]));
    const top = Math.max(...pts.map((p) => p.value), 0);
    const alarmAt = new Map(marks.map((m) => [m.t, m.v === null ? top : m.v]));
    const acc = times.map((t) => (at.has(t) ? at.get(t) : null));
    const alarm = times.map((t) => (alarmAt.has(t) ? alarmAt.get(t) : null));
    const opts = {
      width: Math.max(360, Math.min(960, (fig.parentNode.clientWidth || 800) - 24)),
      height: 300,
      scales: { x: { time: true } },
      axes: [
        { label: "time (UTC)", stroke: "#1b1f24", grid: { stroke: "#e4e7eb" } },
        { label: "accuracy (mm)", stroke: "#1b1f24", grid: { stroke: "#e4e7eb" }, size: 60 },
      ],
      series: [
        { label: "time" },
        { label: "held-out accuracy (mm)", stroke: LINE, width: 2, spanGaps: true, points: { show: true, size: 6 } },
        { label: "drift alarm", stroke: ALARM, width: 0, paths: () => null,
          points: { show: true, size: 12, stroke: ALARM, fill: ALARM } },
      ],
      tzDate: (ts) => uPlot.tzDate(new Date(ts * 1e3), "Etc/UTC"),
    };
    new uPlot(opts, [times, acc, alarm], fig);
    const last = pts.length ? pts[pts.length - 1] : null;
    caption.textContent = `Accuracy of ${doc.robot} over time: ${pts.length} versions` +
      (last ? `, latest ${last.version} ${last.value.toFixed(4)} mm (${last.set})` : "") +
      `; ${doc.flags.length} drift alarm${doc.flags.length === 1 ? "" : "s"} marked in red.`;
    fig.dataset.drawn = "yes";
  }

  function start() {
    const fig = document.getElementById("accuracy-chart");
    if (!fig || !window.uPlot) return;
    fetch(fig.dataset.src, { credentials: "same-origin", headers: { Accept: "application/json" } })
      .then((r) => (r.ok ? r.json() : Promise.reject(new Error(`the server answered ${r.status}`))))
      .then((doc) => draw(fig, doc))
      .catch((e) => {
        const caption = document.getElementById("accuracy-caption");
        caption.textContent = `The accuracy could not be loaded: ${e.message}.`;
        caption.className = "alert";
        fig.dataset.drawn = "error";
      });
  }
  if (document.readyState === "loading") document.addEventListener("DOMContentLoaded", start);
  else start();
})();
