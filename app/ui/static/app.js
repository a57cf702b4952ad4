// Live status badges: every page that lists certificates (data-live-ids) polls their statuses and updates
// the badges in place, without a reload. Pages stay fully readable without this script.
(function () {
  "use strict";
  var LABEL = { valid: "VALID", degraded: "WARN", revoked: "REVOKED", expired: "EXPIRED" };
  var holder = document.querySelector("[data-live-ids]");
  if (!holder || !window.fetch) { return; }
  var ids = holder.getAttribute("data-live-ids");
  if (!ids) { return; }
  var note = document.querySelector("[data-live-note]");
  var period = Number(document.body.getAttribute("data-live-ms")) || 1000;
  var url = "/ui/api/statuses?ids=" + encodeURIComponent(ids);

  function apply(statuses) {
    Object.keys(statuses).forEach(function (id) {
      var s = statuses[id];
      document.querySelectorAll("[data-status-of]").forEach(function (badge) {
        if (badge.getAttribute("data-status-of") !== id) { return; }
        var old = badge.getAttribute("data-current") || badge.className.replace("badge", "").trim();
        if (old === s.status) { return; }
        badge.className = "badge " + s.status;
        badge.textContent = LABEL[s.status] || s.status.toUpperCase();
        badge.setAttribute("data-current", s.status);
        badge.title = s.reason || "";
        if (note) {
          note.hidden = false;
          note.textContent = id + " is now " + s.status + (s.reason ? " (" + s.reason + ")" : "") + "." +
            (note.getAttribute("data-live-note") ? " " + note.getAttribute("data-live-note") : "");
        }
      });
      document.querySelectorAll("[data-since-of]").forEach(function (cell) {
        if (cell.getAttribute("data-since-of") === id && s.since) {
          cell.textContent = s.since.slice(0, 19).replace("T", " ");
        }
      });
      document.querySelectorAll("[data-reason-of]").forEach(function (cell) {
        if (cell.getAttribute("data-reason-of") !== id || cell.tagName !== "TD") { return; }
        cell.textContent = (s.reason || "") + (s.property_id ? " (" + s.property_id + ")" : "");
      });
    });
  }

  function poll() {
    if (document.hidden) { setTimeout(poll, period); return; }
    fetch(url, { credentials: "same-origin", cache: "no-store" })
      .then(function (r) { return r.ok ? r.json() : null; })
      .then(function (body) { if (body && body.statuses) { apply(body.statuses); } })
      .catch(function () { /* the server is restarting or unreachable: try again next period */ })
      .then(function () { setTimeout(poll, period); });
  }
  if (note) { note.hidden = false; }
  setTimeout(poll, period);
})();
