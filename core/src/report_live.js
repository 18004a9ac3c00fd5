// The live view's script (report.rs live_page, served by services/src/stages/view/): draws each fix
// as the `/events` stream (server-sent events) delivers it. The server sends map pixels, so this
// script knows nothing of coordinates. Events: `hello` (a new connection: start over), `fix` (one
// frame's result, the recent history first with live = false), `health` (the MAVLink bridge's state
// and its filtered position, or that no bridge is heard).
"use strict";
(function () {
  const NS = "http://www.w3.org/2000/svg";
  // Marks and table rows kept on the page (the oldest go first: a long flight stays light).
  const KEEP = 2000;
  const $ = (id) => document.getElementById(id);
  let counts = { frames: 0, ok: 0, live: 0 };
  let track = [];

  function mark(tag, attrs, parent) {
    const e = document.createElementNS(NS, tag);
    for (const k in attrs) e.setAttribute(k, attrs[k]);
    parent.appendChild(e);
    return e;
  }
  function fmt(v, d) {
    return v === null || v === undefined ? "" : Number(v).toFixed(d);
  }
  function trim(parent, keep) {
    while (parent.children.length > keep) parent.removeChild(parent.firstElementChild);
  }
  function reset() {
    for (const id of ["live-truth", "live-fixes", "live-filtered"]) $(id).replaceChildren();
    $("live-track").setAttribute("points", "");
    const table = $("frames");
    while (table.rows.length > 1) table.deleteRow(1);
    counts = { frames: 0, ok: 0, live: 0 };
    track = [];
  }
  function summary() {
    $("summary").textContent =
      counts.frames + " frames, " + counts.ok + " accepted, " + (counts.frames - counts.ok) +
      " rejected (" + counts.live + " arrived while this page was open).";
  }

  function onFix(f) {
    counts.frames += 1;
    if (f.live) counts.live += 1;
    const fixes = $("live-fixes");
    if (f.tx !== null) {
      mark("circle", { class: "truth", cx: f.tx, cy: f.ty, r: 2, fill: TRUTH_COLOUR }, $("live-truth"));
      trim($("live-truth"), KEEP);
    }
    if (f.status === "ok") {
      counts.ok += 1;
      const g = mark("g", { "data-image": f.image, "data-live": f.live ? "1" : "0", class: "live-fix" }, fixes);
      if (f.r !== null) {
        mark("circle", { class: "sigma", cx: f.x, cy: f.y, r: f.r, fill: "none", stroke: "#ffffff", "stroke-width": 1, "stroke-opacity": 0.8 }, g);
      }
      const dot = mark("circle", { class: "fix", "data-image": f.image, cx: f.x, cy: f.y, r: 4, fill: FIX_COLOUR }, g);
      mark("title", {}, dot).textContent = f.image + ": sigma_h " + fmt(f.sigma_h, 2) + " m";
      track.push(f.x.toFixed(1) + "," + f.y.toFixed(1));
      if (track.length > KEEP) track.shift();
      $("live-track").setAttribute("points", track.join(" "));
    } else if (f.tx !== null) {
      const g = mark("g", { class: "rejected", "data-image": f.image, "data-live": f.live ? "1" : "0" }, fixes);
      mark("title", {}, g).textContent = f.image + ": rejected (" + f.status + ")";
      for (const [a, b, c, d] of [[-5, -5, 5, 5], [-5, 5, 5, -5]]) {
        mark("line", { x1: f.tx + a, y1: f.ty + b, x2: f.tx + c, y2: f.ty + d, stroke: REJECTED_COLOUR, "stroke-width": 3 }, g);
      }
    }
    trim(fixes, KEEP);
    const table = $("frames");
    const row = table.insertRow(1);
    row.className = f.status === "ok" ? "ok" : "rejected";
    row.dataset.live = f.live ? "1" : "0";
    for (const v of [f.image, f.status, fmt(f.lat, 7), fmt(f.lon, 7), fmt(f.alt, 1), fmt(f.sigma_h, 2),
                     fmt(f.sigma_v, 2), fmt(f.err_h, 2), f.inliers === null ? "" : f.inliers, fmt(f.latency_ms, 1)]) {
      row.insertCell().textContent = v;
    }
    while (table.rows.length > KEEP + 1) table.deleteRow(table.rows.length - 1);
    const st = $("stages");
    st.replaceChildren();
    const head = st.insertRow();
    for (const h of ["stage", "p50 ms", "p90 ms", "max ms"]) head.insertCell().textContent = h;
    for (const [name, p50, p90, max] of f.stages) {
      const r = st.insertRow();
      for (const v of [name, fmt(p50, 1), fmt(p90, 1), fmt(max, 1)]) r.insertCell().textContent = v;
    }
    summary();
  }

  function onHealth(h) {
    const box = $("health");
    box.dataset.health = h.health;
    if (!h.bridge) {
      box.textContent = "No MAVLink bridge heard (none in this pipeline, or it is not running).";
    } else {
      box.textContent =
        "MAVLink bridge: " + h.health + ", link " + (h.link_up ? "up" : "down") + ", " + h.messages +
        " messages received, " + h.bad_frames + " bytes skipped; GNSS check: " + h.gnss +
        (h.gnss_offset_m === null ? "" : " (offset " + fmt(h.gnss_offset_m, 1) + " m)") + ".";
    }
    const layer = $("live-filtered");
    layer.replaceChildren();
    if (h.filtered) {
      const g = mark("g", { class: "filtered" }, layer);
      mark("circle", { cx: h.filtered.x, cy: h.filtered.y, r: Math.max(h.filtered.r, 6), fill: "none", stroke: "#00ffff", "stroke-width": 2 }, g);
      mark("title", {}, g).textContent =
        "filtered position " + fmt(h.filtered.lat, 7) + ", " + fmt(h.filtered.lon, 7) + " (sigma_h " + fmt(h.filtered.sigma_h, 2) + " m)";
    }
  }

  const events = new EventSource("events");
  events.addEventListener("hello", reset);
  events.addEventListener("fix", (e) => onFix(JSON.parse(e.data)));
  events.addEventListener("health", (e) => onHealth(JSON.parse(e.data)));
  events.addEventListener("error", () => {
    $("health").dataset.stream = "reconnecting";
  });
})();
