// driftnav status page: fetches api/state and draws it; no library, no network beyond the agent.
"use strict";
(function () {
  const SVG = "http://www.w3.org/2000/svg";
  const W = 1000, H = 700, PAD = 40;
  const M_PER_DEG_LAT = 110540, M_PER_DEG_LON = 111320;  // spherical approximations, enough for a picture
  const refreshMs = Number(document.body.dataset.refreshMs) || 3000;
  const view = { drawn: 0, cycles: 0, updates: 0, lastError: null };
  window.driftnavView = view;

  const fmt = (x, d = 1) => (x === null || x === undefined || Number.isNaN(x)) ? "–" : Number(x).toFixed(d);
  const utc = (s) => (s === null || s === undefined) ? "–" : new Date(s * 1000).toISOString().slice(5, 19).replace("T", " ");

  function el(name, attrs, parent) {
    const e = document.createElementNS(SVG, name);
    for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
    if (parent) parent.appendChild(e);
    return e;
  }

  function fillDl(id, rows) {
    const dl = document.getElementById(id);
    dl.replaceChildren();
    for (const [k, v, cls] of rows) {
      const dt = document.createElement("dt"); dt.textContent = k;
      const dd = document.createElement("dd"); dd.textContent = v; if (cls) dd.className = cls;
      dl.append(dt, dd);
    }
  }

  function coordsOf(geom, out) {
    if (!geom) return out;
    const walk = (c) => { if (typeof c[0] === "number") out.push(c); else c.forEach(walk); };
    walk(geom.coordinates);
    return out;
  }

  function projection(points) {
    let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
    for (const [lon, lat] of points) {
      if (lon === null || lat === null) continue;
      x0 = Math.min(x0, lon); x1 = Math.max(x1, lon); y0 = Math.min(y0, lat); y1 = Math.max(y1, lat);
    }
    if (!Number.isFinite(x0)) return null;
    const k = Math.cos((y0 + y1) / 2 * Math.PI / 180);
    const wm = Math.max((x1 - x0) * k * M_PER_DEG_LON, 1), hm = Math.max((y1 - y0) * M_PER_DEG_LAT, 1);
    const s = Math.min((W - 2 * PAD) / wm, (H - 2 * PAD) / hm);  // px per metre
    const ox = (W - wm * s) / 2, oy = (H - hm * s) / 2;
    const p = ([lon, lat]) => [ox + (lon - x0) * k * M_PER_DEG_LON * s, H - oy - (lat - y0) * M_PER_DEG_LAT * s];
    p.pxPerM = s;
    return p;
  }

  const path = (p, pts) => pts.map((c, i) => (i ? "L" : "M") + p(c).map((v) => v.toFixed(1)).join(" ")).join("");
  const style = (f) => (f.properties && f.properties.style) || {};

  function drawFeature(g, p, f, extra) {
    const st = style(f), geom = f.geometry, cls = (f.properties && f.properties.kind) || "";
    const stroke = st.color || "#333", width = st.weight || 1.5;
    const common = { stroke, "stroke-width": width, "stroke-opacity": st.opacity ?? 1, class: cls };
    if (st.dashArray) common["stroke-dasharray"] = st.dashArray;
    if (geom.type === "LineString") {
      el("path", { ...common, d: path(p, geom.coordinates), fill: "none" }, g);
    } else if (geom.type === "MultiLineString") {
      el("path", { ...common, d: geom.coordinates.map((l) => path(p, l)).join(""), fill: "none",
        "stroke-linecap": "round", "stroke-linejoin": "round" }, g);
    } else if (geom.type === "Polygon") {
      el("path", { ...common, d: geom.coordinates.map((r) => path(p, r) + "Z").join(""),
        fill: st.fillColor || stroke, "fill-opacity": st.fillOpacity ?? 0.2 }, g);
    } else if (geom.type === "Point") {
      const [x, y] = p(geom.coordinates), r = (extra && extra.r) || 4;
      if (extra && extra.diamond) {
        el("path", { ...common, d: `M${x} ${y - r}L${x + r} ${y}L${x} ${y + r}L${x - r} ${y}Z`,
          fill: st.fillColor || stroke }, g);
      } else {
        el("circle", { ...common, cx: x, cy: y, r, fill: st.fillColor || stroke }, g);
      }
    } else {
      return 0;
    }
    return 1;
  }

  function niceLength(m) {
    const e = Math.pow(10, Math.floor(Math.log10(m)));
    for (const f of [5, 2, 1]) if (f * e <= m) return f * e;
    return e;
  }

  function drawScale(svg, p, field) {
    const g = el("g", { class: "scale" }, svg);
    const m = niceLength((W / 5) / p.pxPerM), px = m * p.pxPerM;
    el("rect", { x: 12, y: H - 52, width: Math.max(px, 90) + 16, height: 46, fill: "#fff", "fill-opacity": 0.8, rx: 4 }, g);
    el("path", { d: `M20 ${H - 16}h${px}M20 ${H - 21}v10M${20 + px} ${H - 21}v10`, stroke: "#000", "stroke-width": 2 }, g);
    el("text", { x: 20, y: H - 26, "font-size": 20 }, g).textContent = m >= 1000 ? `${m / 1000} km` : `${m} m`;
    const arrows = field.filter((f) => f.properties && f.properties.kind === "current");
    if (!arrows.length) return;
    const sc = arrows[0].properties.arrow_scale_s, peak = Math.max(...arrows.map((f) => f.properties.speed_mps));
    if (!(sc > 0 && peak > 0)) return;
    const v = niceLength(peak), len = v * sc * p.pxPerM, box = Math.max(len, 90) + 20, x = W - 22 - len, y = H - 16;
    el("rect", { x: W - 12 - box, y: H - 52, width: box, height: 46, fill: "#fff", "fill-opacity": 0.8, rx: 4 }, g);
    el("path", { d: `M${x} ${y}h${len}m-8 -5l8 5l-8 5`, stroke: "#21918c", "stroke-width": 2, fill: "none" }, g);
    el("text", { x: W - 22, y: H - 26, "font-size": 20, "text-anchor": "end" }, g).textContent = `${v} m/s`;
  }

  function drawMap(m, vehicle) {
    const svg = document.getElementById("map");
    svg.replaceChildren();
    const fixes = m.fixes.filter((f) => f.lat !== null && f.lon !== null)
      .map((f) => ({ type: "Feature", geometry: { type: "Point", coordinates: [f.lon, f.lat] },
        properties: { kind: "fix", style: { color: "#d62728", fillColor: "#d62728" } } }));
    const pos = vehicle.position && vehicle.position.lat !== null ? vehicle.position : null;
    const layers = [m.field, m.tracks, m.intended, m.compensated, fixes];
    const pts = pos ? [[pos.lon, pos.lat]] : [];
    for (const layer of layers) for (const f of layer) coordsOf(f.geometry, pts);
    const p = projection(pts);
    if (!p) {
      el("text", { x: W / 2, y: H / 2, "text-anchor": "middle", fill: "#667", "font-size": 22 }, svg).textContent = "no position yet";
      view.drawn = 0;
      return;
    }
    let n = 0;
    const groups = {};
    for (const name of ["uncertainty", "tracks", "current", "fixes", "waypoints", "labels"]) groups[name] = el("g", { id: `layer-${name}` }, svg);
    for (const f of m.field) n += drawFeature(f.properties.kind === "uncertainty" ? groups.uncertainty : groups.current, p, f);
    for (const f of m.tracks) {
      const kind = f.properties && f.properties.kind;
      n += drawFeature(groups.tracks, p, f, { r: kind === "start fix" ? 6 : 4 });
      if (kind === "surfacing fix") {
        const [x, y] = p(f.geometry.coordinates);
        el("text", { x: x + 7, y: y - 7, "font-size": 20, "font-weight": 600, fill: "#222", class: "cycle-label" }, groups.labels).textContent = String(f.properties.cycle);
      }
    }
    for (const f of fixes) n += drawFeature(groups.fixes, p, f, { r: 2.5 });
    for (const f of m.intended) n += drawFeature(groups.waypoints, p, f, { r: 7 });
    for (const f of m.compensated) n += drawFeature(groups.waypoints, p, f, { r: 7, diamond: true });
    if (pos) {
      const [x, y] = p([pos.lon, pos.lat]), g = el("g", { id: "vehicle-marker" }, groups.labels);
      el("circle", { cx: x, cy: y, r: 9, fill: "#ff6f00", stroke: "#000", "stroke-width": 2 }, g);
      n += 1;
    }
    const fix = vehicle.last_fix, phase = vehicle.phase ? (PHASES[vehicle.phase] || vehicle.phase) : null;
    const caption = [phase, fix ? `last fix ${ago(fix.age_s)}` : "no fix yet"].filter(Boolean).join(" · ");
    el("rect", { x: 8, y: 8, width: 16 + 11 * caption.length, height: 34, fill: "#fff", "fill-opacity": 0.8, rx: 4 }, svg);
    el("text", { x: 16, y: 32, "font-size": 20, id: "map-caption" }, svg).textContent = caption;
    drawScale(svg, p, m.field);
    view.drawn = n;
  }

  // a person's units: speeds in cm/s, lengths in m or km, ages in s / min / h (host time)
  const cms = (mps, d = 1) => (mps === null || mps === undefined) ? "–" : `${fmt(mps * 100, d)} cm/s`;
  const km = (m) => (m === null || m === undefined) ? "–" : (m >= 1000 ? `${fmt(m / 1000, 1)} km` : `${fmt(m, 0)} m`);
  const ago = (s) => (s === null || s === undefined) ? "–" :
    (s < 120 ? `${fmt(s, 0)} s ago` : (s < 7200 ? `${fmt(s / 60, 0)} min ago` : `${fmt(s / 3600, 1)} h ago`));
  const toward = (e, n) => `${String(Math.round(((Math.atan2(e, n) * 180 / Math.PI) + 360) % 360)).padStart(3, "0")}°`;
  const PHASES = { waiting: "waiting for the first fix", surface: "at the surface", diving: "diving",
    confirming: "surfacing (confirming the fix)" };
  const LINK_CLASS = { up: "up", quiet: "quiet", reconnecting: "reconnecting", waiting: "waiting", down: "down" };

  function renderLink(s) {
    const l = s.link || {};
    fillDl("link", [
      ["state", l.state || "unknown", LINK_CLASS[l.state] || ""],
      ["connect", l.connect || "–"],
      ["last packet", ago(l.last_packet_age_s)],
      ["heartbeat", ago(l.heartbeat_age_s)],
      ["target system", l.target_system ?? "not latched"],
      ["packets in / out", `${l.packets_in ?? 0} / ${l.packets_out ?? 0}`],
      ["reconnects", String(l.reconnects ?? 0)],
      ["mode", l.passive ? "passive (never uploads)" : "steering"],
      ["signed", l.signed ? "yes" : "no"],
      ["lag", l.lag_s === undefined ? "–" : `${fmt(l.lag_s, 1)} s`],
    ]);
    const a = s.autopilot;
    fillDl("autopilot", a ? [
      ["system", `${a.system}/${a.component}`], ["type", a.type], ["autopilot", a.autopilot],
      ["armed", a.armed ? "yes" : "no"], ["status", a.system_status], ["heartbeat", ago(a.heartbeat_age_s)],
    ] : [["seen", "not yet"]]);
  }

  function renderVehicle(s) {
    const v = s.vehicle || {}, fix = v.last_fix, pos = v.position;
    const where = (p) => p && p.lat !== null ? `${fmt(p.lat, 5)}, ${fmt(p.lon, 5)}` : "–";
    fillDl("vehicle", [
      ["state", v.phase ? (PHASES[v.phase] || v.phase) : "not heard yet"],
      ["position", where(pos)],
      ["last GPS fix", fix ? `${ago(fix.age_s)} at ${where(fix)}` : "none yet"],
      ["surfacings", String(v.surfacings ?? 0)],
      ["acceptance radius", v.accept_radius_m === undefined ? "–" :
        `${fmt(v.accept_radius_m, 0)} m (${v.accept_radius_source === "configured" ? "configured" :
          "from the autopilot's " + v.accept_radius_source})`],
      ...(v.dropped && v.dropped.length ? [["last dropped", v.dropped[v.dropped.length - 1]]] : []),
    ]);
  }

  function renderEstimate(s) {
    const e = s.estimate, hp = s.hyperparameters || {}, w = s.weights || {};
    const rows = [["cycles", String(s.cycles.length ? s.cycles[s.cycles.length - 1].index + 1 : 0)]];
    if (e) {
      const sd = Math.sqrt((e.std_east_mps ** 2 + e.std_north_mps ** 2) / 2);
      rows.push(["current", `${cms(Math.hypot(e.east_mps, e.north_mps))} toward ${toward(e.east_mps, e.north_mps)}`],
        ["± (1σ)", cms(sd)], ["east / north", `${cms(e.east_mps)} / ${cms(e.north_mps)}`]);
    }
    if (hp.length_m !== undefined) rows.push(["length scale", km(hp.length_m)]);
    if (hp.tau_s !== undefined) rows.push(["time scale", `${fmt(hp.tau_s / 3600, 1)} h`]);
    const models = Object.entries(w).sort((x, y) => y[1] - x[1]);
    if (models.length) rows.push(["models", models.map(([m, x]) => `${m} ${fmt(100 * x, 0)} %`).join(", ")]);
    fillDl("estimate", rows);
    fillDl("internals", Object.entries(hp).map(([k, v]) => [k, Number(v).toPrecision(4)]));
  }

  function renderCycles(s) {
    const body = document.querySelector("#cycles tbody");
    body.replaceChildren();
    const wide = new Set([5, 6, 7]);
    for (const c of s.cycles.slice().reverse()) {
      const tr = document.createElement("tr");
      [c.index, utc(c.surface_time_s), fmt(c.duration_s / 60, 1), fmt(c.drift_m, 0), fmt(c.forecast_error_m, 0),
        fmt(c.predicted_drift_std_m, 0), c.em_iterations, fmt(c.update_ms, 1)].forEach((v, i) => {
        const td = document.createElement("td"); td.textContent = String(v);
        if (wide.has(i)) td.className = "wide";
        tr.appendChild(td);
      });
      body.appendChild(tr);
    }
    view.cycles = s.cycles.length;
  }

  function renderEvents(s) {
    const ev = document.getElementById("events");
    ev.replaceChildren();
    const hms = (ns) => (ns ? new Date(ns / 1e6).toISOString().slice(11, 19) : "–");
    const items = [...s.uploads.map((u) => ({ t: u.heard_ns, cls: u.ok ? "" : "WARNING",
      text: `upload ${u.ok ? "ok" : "failed"}: ${u.count} waypoints${u.reason ? ` (${u.reason})` : ""}` })),
      ...s.log.map((x) => ({ t: x.time_ns, cls: x.level, text: `${x.level}: ${x.message}` }))]
      .sort((x, y) => (y.t || 0) - (x.t || 0)).slice(0, 30);
    for (const it of items) {
      const li = document.createElement("li"); li.className = it.cls; li.textContent = `${hms(it.t)}  ${it.text}`;
      ev.appendChild(li);
    }
    if (!items.length) { const li = document.createElement("li"); li.className = "muted"; li.textContent = "none yet"; ev.appendChild(li); }
  }

  function renderSpeedScale(m) {
    const box = document.getElementById("speed-scale");
    const arrows = m.field.filter((f) => f.properties && f.properties.kind === "current");
    box.replaceChildren();
    if (!arrows.length || !m.speed_colors) return;
    const peak = Math.max(...arrows.map((f) => f.properties.speed_mps));
    const bar = document.createElement("span"); bar.className = "bar";
    bar.style.background = `linear-gradient(to right, ${m.speed_colors.join(", ")})`;
    const lo = document.createElement("span"); lo.textContent = "0";
    const hi = document.createElement("span"); hi.className = "peak"; hi.textContent = cms(peak);
    box.append(lo, bar, hi);
  }

  function render(s) {
    renderLink(s);
    renderVehicle(s);
    renderEstimate(s);
    renderCycles(s);
    renderEvents(s);
    drawMap(s.map, s.vehicle || {});
    renderSpeedScale(s.map);
  }

  async function refresh() {
    try {
      const r = await fetch("api/state", { cache: "no-store" });
      if (!r.ok) throw new Error(`api/state: HTTP ${r.status}`);
      render(await r.json());
      view.updates += 1;
      view.lastError = null;
      document.getElementById("updated").textContent = `updated ${new Date().toISOString().slice(11, 19)} UTC`;
    } catch (err) {
      view.lastError = String(err);
      document.getElementById("updated").textContent = `agent unreachable (${err.message}); retrying`;
    }
  }

  refresh();
  setInterval(refresh, refreshMs);
})();
