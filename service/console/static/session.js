// The measurement-session page's plots, drawn with the vendored uPlot (global `uPlot`):
// joint readings per pose (one chart per unit: rad, mm), platform position per pose, and
// the per-pose residuals with the flagged outliers in red. The numbers come from the
// server (robot_service.session_page) as JSON in #session-plot.
(function () {
  "use strict";
  const PALETTE = ["#1d4e89", "#d9480f", "#2b8a3e", "#862e9c", "#e67700", "#0b7285", "#c2255c", "#5c940d", "#364fc7", "#495057"];
  const data = JSON.parse(document.getElementById("session-plot").textContent);
  const statusLine = document.getElementById("plots-status");
  const n = data.joints.values.length ? data.joints.values[0].length : 0;
  const poses = Array.from({ length: n }, (_, i) => i + 1);

  function width(el) {
    return Math.max(320, Math.min(el.clientWidth || 1000, 1150));
  }

  function chart(el, title, yLabel, series, extra) {
    const opts = {
      title,
      width: width(el),
      height: 260,
      scales: { x: { time: false } },
      axes: [{ label: "pose" }, { label: yLabel }],
      series: [{ label: "pose" }].concat(
        series.map((s, i) => ({ label: s.label, stroke: PALETTE[i % PALETTE.length], width: 1.5, points: { show: n <= 120 } })),
        extra ? [extra.series] : [],
      ),
    };
    const columns = [poses].concat(series.map((s) => s.values), extra ? [extra.values] : []);
    const plot = new uPlot(opts, columns, el);
    el.dataset.drawn = "1";
    return plot;
  }

  const plots = [];
  const jointsEl = document.getElementById("plot-joints");
  for (const unit of ["rad", "mm"]) {
    const series = data.joints.labels
      .map((label, k) => ({ label: `${label} (${unit})`, values: data.joints.values[k], unit: data.joints.units[k] }))
      .filter((s) => s.unit === unit);
    if (!series.length) continue;
    const el = document.createElement("div");
    jointsEl.appendChild(el);
    const what = unit === "rad" ? "revolute joints" : "prismatic joints";
    plots.push(chart(el, `Joint readings, ${what}`, `joint value (${unit})`, series));
  }
  const platformEl = document.getElementById("plot-platform");
  const xyz = data.platform.labels.map((c, k) => ({ label: `${c} (mm)`, values: data.platform.values[k] }));
  plots.push(chart(platformEl, "Platform position in B", "position (mm)", xyz));

  const residualEl = document.getElementById("plot-residuals");
  const flagged = new Set(data.outliers);
  const first = data.residuals.values[0] || [];
  const outlierSeries = {
    label: "outlier",
    stroke: "#c92a2a",
    width: 0,
    paths: () => null,
    points: { show: true, size: 10, stroke: "#c92a2a", fill: "#c92a2a" },
  };
  const marks = first.map((v, i) => (flagged.has(i) ? v : null));
  const resSeries = data.residuals.labels.map((label, k) => ({ label, values: data.residuals.values[k] }));
  // two residuals (end-effector: mm and rad) would not share an axis: the first is plotted
  // with the outliers, the second as a chart of its own
  const unit = (label) => "residual (" + ((label.match(/\(([^)]+)\)$/) || [])[1] || "") + ")";
  plots.push(chart(residualEl, `Residual per pose (${data.model})`, unit(resSeries[0].label), resSeries.slice(0, 1), { series: outlierSeries, values: marks }));
  if (resSeries.length > 1) {
    const el = document.createElement("div");
    residualEl.appendChild(el);
    plots.push(chart(el, "Residual per pose", unit(resSeries[1].label), resSeries.slice(1)));
  }
  statusLine.textContent = `${plots.length} plots of ${n} poses; ${flagged.size} flagged as outliers.`;
  window.addEventListener("resize", () => {
    for (const p of plots) p.setSize({ width: width(p.root.parentElement), height: 260 });
  });
})();
