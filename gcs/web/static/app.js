// FireField plan view: draws what the ground station believes, from its WebSocket frames
// (live) or from /api/frame (replay). Read-only: nothing here commands a vehicle.
"use strict";
(function () {
  const PHASE_COLOURS = {
    explore: "#ffd24d", transit: "#4dd2ff", wait: "#4da6ff", landing: "#c27dff",
    station: "#2f6fdf", return: "#b0b0b0", home_landing: "#9a9a9a", parked: "#6f6f6f",
    lost: "#ff4d4d",
  };
  const CODE_COLOURS = [null, [74, 77, 85], [201, 204, 210], [139, 58, 42], [127, 191, 127]];
  const TRAIL_POINTS = 40;
  const TRACK_POINTS = 300;
  const EVENTS_KEPT = 500;
  const HB_STALE_S = 1.5;

  // Exposed for the tests and for a curious operator's console.
  const ff = (window.ff = {
    static: null, frame: null, map: null, frames: 0, maps: 0,
    drawn: { vehicles: 0, stations: 0, station_ellipses: 0, tags: 0, sites: 0, hazards: 0 },
    hazardLabels: [],
  });
  const trails = new Map(); // sysid → [[x, y], ...] (live: built from frames)
  const tracks = new Map(); // tag → [[x, y], ...]
  const events = new Map(); // seq → row
  ff.events = events;
  const $ = (id) => document.getElementById(id);
  const canvas = $("map");
  const ctx = canvas.getContext("2d");
  const mapImage = document.createElement("canvas");
  let view = null; // world → canvas transform

  // ----- transport --------------------------------------------------------------------------
  function connect() {
    const scheme = location.protocol === "https:" ? "wss:" : "ws:";
    const ws = new WebSocket(`${scheme}//${location.host}/ws${location.search}`);
    ws.onopen = () => setConn(true);
    ws.onclose = () => { setConn(false); setTimeout(connect, 2000); };
    ws.onmessage = (msg) => {
      let doc;
      try { doc = JSON.parse(msg.data); } catch (e) { return; }
      if (doc.type === "static") onStatic(doc);
      else if (doc.type === "map" && !replaying()) onMap(doc);
      else if (doc.type === "frame" && !replaying()) onFrame(doc);
      else if (doc.type === "events" && !replaying()) onEvents(doc.rows);
    };
  }
  function setConn(ok) {
    const el = $("conn");
    el.textContent = ok ? "connected" : "offline";
    el.className = "badge " + (ok ? "ok" : "bad");
  }
  const replaying = () => ff.static && ff.static.mode === "replay";

  function onStatic(doc) {
    const first = ff.static === null;
    ff.static = doc;
    $("name").textContent = doc.name + (doc.mode === "replay" ? ` (replay ${doc.run_dir})` : "");
    layout();
    if (doc.mode === "replay" && first) startReplay(doc.replay);
  }

  function onMap(doc) {
    ff.map = doc;
    ff.maps += 1;
    const [ny, nx] = doc.shape;
    const bytes = Uint8Array.from(atob(doc.codes), (c) => c.charCodeAt(0));
    mapImage.width = nx;
    mapImage.height = ny;
    const mctx = mapImage.getContext("2d");
    const img = mctx.createImageData(nx, ny);
    for (let iy = 0; iy < ny; iy++) {
      for (let ix = 0; ix < nx; ix++) {
        const c = CODE_COLOURS[bytes[iy * nx + ix]];
        const o = ((ny - 1 - iy) * nx + ix) * 4; // row 0 is south: north up
        if (c) { img.data[o] = c[0]; img.data[o + 1] = c[1]; img.data[o + 2] = c[2]; img.data[o + 3] = 255; }
      }
    }
    mctx.putImageData(img, 0, 0);
    draw();
  }

  function onFrame(doc) {
    ff.frame = doc;
    ff.frames += 1;
    for (const v of doc.vehicles) {
      if (v.trail) { trails.set(v.sysid, v.trail); continue; }
      if (v.x === null || v.y === null) continue;
      const tr = trails.get(v.sysid) || [];
      const last = tr[tr.length - 1];
      if (!last || Math.hypot(last[0] - v.x, last[1] - v.y) > 0.2) tr.push([v.x, v.y]);
      if (tr.length > TRAIL_POINTS) tr.shift();
      trails.set(v.sysid, tr);
    }
    for (const t of doc.tags) {
      if (t.track) { tracks.set(t.tag, t.track); continue; }
      if (t.x === undefined || t.x === null || t.state !== "located") continue;
      const tr = tracks.get(t.tag) || [];
      tr.push([t.x, t.y]);
      if (tr.length > TRACK_POINTS) tr.shift();
      tracks.set(t.tag, tr);
    }
    if (doc.events) { // a replay frame carries the log up to its time
      events.clear();
      onEvents(doc.events, false);
    }
    updatePanels(doc);
    draw();
  }

  function onEvents(rows, render = true) {
    for (const e of rows) events.set(e.seq, e);
    while (events.size > EVENTS_KEPT) events.delete(events.keys().next().value);
    if (render) renderEvents();
  }

  // ----- replay -----------------------------------------------------------------------------
  let replayT = 0, playing = false, pending = false, wanted = null;
  function startReplay(range) {
    $("replay").hidden = false;
    const slider = $("slider");
    slider.min = range.t0;
    slider.max = range.t1;
    slider.value = range.t0;
    slider.addEventListener("input", () => { playing = false; $("play").textContent = "play"; seek(+slider.value); });
    $("play").addEventListener("click", () => {
      playing = !playing;
      $("play").textContent = playing ? "pause" : "play";
      if (playing && replayT >= range.t1) seek(range.t0);
    });
    let lastTick = performance.now();
    setInterval(() => {
      const now = performance.now();
      if (playing) {
        const t = Math.min(replayT + ((now - lastTick) / 1000) * +$("speed").value, range.t1);
        if (t >= range.t1) { playing = false; $("play").textContent = "play"; }
        slider.value = t;
        seek(t);
      }
      lastTick = now;
    }, 200);
    ff.seek = seek; // the tests scrub through this, as the slider does
    seek(range.t0);
  }
  function seek(t) {
    replayT = t;
    $("slider").value = t;
    wanted = t;
    if (!pending) fetchFrame();
  }
  async function fetchFrame() {
    pending = true;
    while (wanted !== null) {
      const t = wanted;
      wanted = null;
      const have = ff.map ? ff.map.index : "";
      try {
        const r = await fetch(`api/frame?t=${t}&map=${have}${location.search.replace("?", "&")}`);
        const doc = await r.json();
        if (doc.map) onMap(doc.map);
        else if ("map" in doc && doc.map === null) { ff.map = null; mapImage.width = 0; }
        onFrame(doc.frame);
        ff.replayT = doc.frame.t;
        $("replay-t").textContent = `${doc.frame.t.toFixed(1)} s`;
      } catch (e) {
        console.warn("replay frame", e);
      }
    }
    pending = false;
  }

  // ----- panels -----------------------------------------------------------------------------
  const fmt = (v, d = 1) => (v === null || v === undefined ? "-" : v.toFixed(d));
  function updatePanels(f) {
    $("clock").textContent = f.t === null ? "launch" : `${f.t.toFixed(1)} s`;
    $("cover").textContent = f.cover === null ? "-" : `${(100 * f.cover).toFixed(1)} %`;
    $("stations").textContent = String(f.stations.length);
    $("late").textContent = f.late === null ? "-" : `${(100 * f.late).toFixed(1)} %`;
    $("stage").textContent = f.stage + (f.cover_time !== null && f.cover_time !== undefined ? ` (cover met at ${f.cover_time.toFixed(1)} s)` : "");
    const rows = f.vehicles.map((v) => {
      const stale = v.hb !== null && v.hb > HB_STALE_S;
      return `<tr data-sysid="${v.sysid}"${stale ? ' class="stale"' : ""}><td>${v.sysid}</td><td>${v.state || "-"}</td>` +
        `<td>${v.phase || "-"}</td><td>${esc(v.mode || "-")}</td><td>${fmt(v.x)}</td><td>${fmt(v.y)}</td>` +
        `<td>${fmt(v.z)}</td><td>${fmt(v.hb)}</td><td>${v.link === null ? "-" : Math.round(100 * v.link) + " %"}</td></tr>`;
    });
    $("fleet").tBodies[0].innerHTML = rows.join("");
    $("tags").innerHTML = f.tags.length
      ? f.tags.map((t) => `<div data-tag="${t.tag}" data-state="${t.state}">tag ${t.tag}: ${t.state}` +
          (t.x !== undefined ? ` (${fmt(t.x, 2)}, ${fmt(t.y, 2)}) m ±${fmt(t.std, 2)} m, ${t.los_anchors}/${t.anchors} LOS anchors, fix ${fmt(t.age)} s ago` : ` for ${fmt(t.age)} s`) +
          "</div>").join("")
      : "none located";
    renderEvents();
  }
  function renderEvents() {
    const needle = $("filter").value.trim().toLowerCase();
    const out = [];
    const rows = Array.from(events.values()).reverse();
    for (const e of rows) {
      const text = `${fmt(e.t)} ${e.source} ${e.event}${e.sysid !== null ? " sysid " + e.sysid : ""} ${e.detail}`;
      if (needle && !text.toLowerCase().includes(needle)) continue;
      const bad = /fail|fault|lost|silent|refused/.test(e.event || "");
      out.push(`<li${bad ? ' class="fault"' : ""}>${esc(text)}</li>`);
      if (out.length >= 200) break;
    }
    $("events").innerHTML = out.join("");
  }
  $("filter").addEventListener("input", renderEvents);
  function esc(s) {
    return String(s).replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" })[c]);
  }

  // ----- drawing ----------------------------------------------------------------------------
  function layout() {
    const box = canvas.parentElement.getBoundingClientRect();
    const dpr = window.devicePixelRatio || 1;
    canvas.width = Math.max(1, Math.round(box.width * dpr));
    canvas.height = Math.max(1, Math.round(box.height * dpr));
    if (!ff.static) return;
    const xs = ff.static.area.map((p) => p[0]), ys = ff.static.area.map((p) => p[1]);
    const x0 = Math.min(...xs), x1 = Math.max(...xs), y0 = Math.min(...ys), y1 = Math.max(...ys);
    const margin = 30 * dpr;
    const s = Math.min((canvas.width - 2 * margin) / (x1 - x0), (canvas.height - 2 * margin) / (y1 - y0));
    const ox = (canvas.width - s * (x1 - x0)) / 2, oy = (canvas.height - s * (y1 - y0)) / 2;
    view = { s, dpr, px: (x) => ox + (x - x0) * s, py: (y) => canvas.height - oy - (y - y0) * s };
    draw();
  }
  window.addEventListener("resize", layout);

  function draw() {
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    if (!view || !ff.static) return;
    const { s, dpr, px, py } = view;
    const st = ff.static, f = ff.frame;
    if (ff.map && mapImage.width) {
      const g = st.grid;
      ctx.imageSmoothingEnabled = false;
      const [ny, nx] = ff.map.shape;
      ctx.drawImage(mapImage, px(g.origin[0]), py(g.origin[1] + ny * g.resolution), nx * g.resolution * s, ny * g.resolution * s);
    }
    // Hazard zones over the map, under everything that flies: no-go from their time on.
    const hazards = f && f.hazards ? f.hazards : [];
    const labels = [];
    for (const h of hazards) {
      ctx.beginPath();
      h.polygon.forEach((p, k) => (k ? ctx.lineTo(px(p[0]), py(p[1])) : ctx.moveTo(px(p[0]), py(p[1]))));
      ctx.closePath();
      ctx.fillStyle = "rgba(255,40,40,0.22)";
      ctx.fill();
      ctx.fillStyle = hatch();
      ctx.fill();
      ctx.strokeStyle = "#ff4040";
      ctx.lineWidth = 1.5 * dpr;
      ctx.stroke();
      const label = `hazard, t = ${h.t.toFixed(1)} s`;
      const top = h.polygon.reduce((a, p) => (p[1] > a[1] || (p[1] === a[1] && p[0] < a[0]) ? p : a));
      ctx.fillStyle = "#ffb0b0";
      ctx.font = `${11 * dpr}px sans-serif`;
      ctx.fillText(label, px(top[0]) + 3 * dpr, py(top[1]) + 13 * dpr); // inside, below its top
      labels.push(label);
    }
    ff.hazardLabels = labels;
    ctx.strokeStyle = "#e8e8e8";
    ctx.lineWidth = 1.5 * dpr;
    ctx.beginPath();
    st.area.forEach((p, k) => (k ? ctx.lineTo(px(p[0]), py(p[1])) : ctx.moveTo(px(p[0]), py(p[1]))));
    ctx.closePath();
    ctx.stroke();
    scaleBar();
    const drawn = { vehicles: 0, stations: 0, station_ellipses: 0, tags: 0, sites: 0, hazards: hazards.length };
    if (f) {
      const at = new Map(f.vehicles.map((v) => [v.sysid, v]));
      // Relay edges: stations within relay range of each other.
      ctx.strokeStyle = "rgba(80,140,255,0.55)";
      ctx.lineWidth = 1 * dpr;
      for (let a = 0; a < f.stations.length; a++) {
        for (let b = a + 1; b < f.stations.length; b++) {
          const p = f.stations[a], q = f.stations[b];
          if (Math.hypot(p.x - q.x, p.y - q.y) <= st.relay_m) {
            ctx.beginPath(); ctx.moveTo(px(p.x), py(p.y)); ctx.lineTo(px(q.x), py(q.y)); ctx.stroke();
          }
        }
      }
      // Planned sites, and a dashed line to the vehicle assigned to each.
      for (const site of (ff.map ? ff.map.sites : [])) {
        if (site.status === "registered") continue;
        ctx.strokeStyle = site.status === "committed" ? "#c27dff" : "#4dd2ff";
        ctx.lineWidth = 1.5 * dpr;
        ctx.beginPath(); ctx.arc(px(site.x), py(site.y), 6 * dpr, 0, 2 * Math.PI); ctx.stroke();
        const v = site.sysid !== null ? at.get(site.sysid) : null;
        if (v && v.x !== null) {
          ctx.setLineDash([4 * dpr, 4 * dpr]);
          ctx.beginPath(); ctx.moveTo(px(site.x), py(site.y)); ctx.lineTo(px(v.x), py(v.y)); ctx.stroke();
          ctx.setLineDash([]);
        }
        drawn.sites += 1;
      }
      for (const b of f.stations) {
        ctx.fillStyle = "#2f6fdf";
        ctx.strokeStyle = "#fff";
        ctx.lineWidth = 1 * dpr;
        const r = 6 * dpr;
        ctx.beginPath();
        ctx.moveTo(px(b.x), py(b.y) - r); ctx.lineTo(px(b.x) + r, py(b.y) + r * 0.8); ctx.lineTo(px(b.x) - r, py(b.y) + r * 0.8);
        ctx.closePath(); ctx.fill(); ctx.stroke();
        drawn.stations += 1;
        // The network solve: where it puts the station, with its 95 % ellipse; a line from
        // the registered position when they differ. Start-box stations are fixed (no cov).
        if (b.cov && !b.fixed && b.sx !== null && b.sx !== undefined) {
          ctx.strokeStyle = "rgba(120,170,255,0.9)"; ctx.lineWidth = 1 * dpr;
          ctx.beginPath(); ctx.moveTo(px(b.x), py(b.y)); ctx.lineTo(px(b.sx), py(b.sy)); ctx.stroke();
          ellipse(b.sx, b.sy, b.cov, "#9cc0ff");
          drawn.station_ellipses += 1;
        }
      }
      for (const v of f.vehicles) {
        if (v.x === null || v.y === null || v.phase === "station") continue;
        const tr = trails.get(v.sysid);
        if (tr && tr.length > 1) {
          ctx.strokeStyle = "rgba(255,210,77,0.45)";
          ctx.lineWidth = 1 * dpr;
          ctx.beginPath();
          tr.forEach((p, k) => (k ? ctx.lineTo(px(p[0]), py(p[1])) : ctx.moveTo(px(p[0]), py(p[1]))));
          ctx.stroke();
        }
      }
      for (const v of f.vehicles) {
        if (v.x === null || v.y === null) continue;
        if (v.phase === "station" && f.stations.some((b) => b.sysid === v.sysid)) { drawn.vehicles += 1; continue; }
        const x = px(v.x), y = py(v.y), r = 5 * dpr;
        ctx.fillStyle = PHASE_COLOURS[v.phase] || "#dddddd";
        ctx.beginPath(); ctx.arc(x, y, r, 0, 2 * Math.PI); ctx.fill();
        if (v.hb !== null && v.hb > HB_STALE_S) { // link health: a silent vehicle gets a red ring
          ctx.strokeStyle = "#ff3030"; ctx.lineWidth = 2 * dpr;
          ctx.beginPath(); ctx.arc(x, y, r + 3 * dpr, 0, 2 * Math.PI); ctx.stroke();
        }
        if (v.heading !== null) { // yaw: clockwise from north
          ctx.strokeStyle = "#111"; ctx.lineWidth = 2 * dpr;
          ctx.beginPath(); ctx.moveTo(x, y);
          ctx.lineTo(x + Math.sin(v.heading) * r * 1.8, y - Math.cos(v.heading) * r * 1.8); ctx.stroke();
        }
        ctx.fillStyle = "#fff";
        ctx.font = `${10 * dpr}px sans-serif`;
        ctx.fillText(String(v.sysid), x + r + 1, y - r);
        drawn.vehicles += 1;
      }
      for (const t of f.tags) {
        const tr = tracks.get(t.tag);
        if (tr && tr.length > 1) {
          ctx.strokeStyle = "rgba(255,61,139,0.6)"; ctx.lineWidth = 1.2 * dpr;
          ctx.beginPath();
          tr.forEach((p, k) => (k ? ctx.lineTo(px(p[0]), py(p[1])) : ctx.moveTo(px(p[0]), py(p[1]))));
          ctx.stroke();
        }
        if (t.x === undefined || t.x === null) continue;
        const lost = t.state !== "located";
        if (t.cov) ellipse(t.x, t.y, t.cov, lost ? "#888" : "#ff3d8b");
        const x = px(t.x), y = py(t.y), r = 6 * dpr;
        ctx.fillStyle = lost ? "#777" : "#ff3d8b";
        ctx.beginPath(); ctx.moveTo(x, y - r); ctx.lineTo(x + r, y); ctx.lineTo(x, y + r); ctx.lineTo(x - r, y); ctx.closePath(); ctx.fill();
        ctx.fillStyle = "#fff";
        ctx.fillText(`tag ${t.tag}${lost ? " (lost)" : ""}`, x + r + 2, y + 4 * dpr);
        drawn.tags += 1;
      }
    }
    ff.drawn = drawn;
  }

  let hatchPattern = null;
  function hatch() {
    // Red diagonal hatching, one tile made once (device pixels: a fixed look at any zoom).
    if (hatchPattern) return hatchPattern;
    const dpr = window.devicePixelRatio || 1, n = Math.round(8 * dpr);
    const tile = document.createElement("canvas");
    tile.width = tile.height = n;
    const t = tile.getContext("2d");
    t.strokeStyle = "rgba(255,60,60,0.7)";
    t.lineWidth = Math.max(1, dpr);
    t.beginPath(); t.moveTo(0, n); t.lineTo(n, 0); t.moveTo(-1, 1); t.lineTo(1, -1); t.moveTo(n - 1, n + 1); t.lineTo(n + 1, n - 1); t.stroke();
    hatchPattern = ctx.createPattern(tile, "repeat");
    return hatchPattern;
  }

  function ellipse(x, y, cov, colour) {
    // The 95 % error ellipse of a covariance [xx, xy, yy] (χ²₂ = 5.99).
    const [a, b, c] = cov;
    const tr = (a + c) / 2, d = Math.sqrt(Math.max(((a - c) / 2) ** 2 + b * b, 0));
    const l1 = tr + d, l2 = Math.max(tr - d, 0);
    const angle = 0.5 * Math.atan2(2 * b, a - c);
    const k = Math.sqrt(5.991);
    const { s, px, py, dpr } = view;
    ctx.save();
    ctx.translate(px(x), py(y));
    ctx.rotate(-angle); // canvas y points down
    ctx.strokeStyle = colour;
    ctx.lineWidth = 1.2 * dpr;
    ctx.beginPath();
    ctx.ellipse(0, 0, Math.max(k * Math.sqrt(l1) * s, 2), Math.max(k * Math.sqrt(l2) * s, 2), 0, 0, 2 * Math.PI);
    ctx.stroke();
    ctx.restore();
  }

  function scaleBar() {
    const { s, dpr } = view;
    const metres = [1, 2, 5, 10, 20, 50].find((m) => m * s >= 60 * dpr) || 100;
    const x = canvas.width - 20 * dpr - metres * s, y = canvas.height - 14 * dpr;
    ctx.strokeStyle = "#fff"; ctx.fillStyle = "#fff"; ctx.lineWidth = 2 * dpr;
    ctx.beginPath(); ctx.moveTo(x, y); ctx.lineTo(x + metres * s, y); ctx.stroke();
    ctx.font = `${11 * dpr}px sans-serif`;
    ctx.fillText(`${metres} m`, x, y - 4 * dpr);
    ctx.fillText("N ↑", canvas.width - 40 * dpr, 18 * dpr);
  }

  layout();
  connect();
})();
