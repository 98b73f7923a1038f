// Workflow page: while the workflow is queued or running, poll its state (a few bytes)
// every 2 s and reload the page when it changed, so the step timeline stays current.
"use strict";

(function () {
  const LIVE = ["queued", "running"];
  function start() {
    const box = document.getElementById("workflow");
    if (!box || !LIVE.includes(box.dataset.status)) return;
    const live = document.getElementById("workflow-live");
    live.textContent = "Following the workflow: the page updates when a step changes.";
    const seen = box.dataset.status + "|" + box.dataset.updated;
    const tick = () => {
      fetch(box.dataset.state, { credentials: "same-origin", headers: { Accept: "application/json" } })
        .then((r) => (r.ok ? r.json() : Promise.reject(new Error(String(r.status)))))
        .then((s) => {
          if (s.status + "|" + s.updated_at !== seen) window.location.reload();
          else window.setTimeout(tick, 2000);
        })
        .catch(() => { live.textContent = "Lost contact with the server; reload the page to retry."; });
    };
    window.setTimeout(tick, 2000);
  }
  if (document.readyState === "loading") document.addEventListener("DOMContentLoaded", start);
  else start();
})();
