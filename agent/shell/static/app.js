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
  const ageS = (ns) => (ns === null || ns === undefined) ? null : Date.now() / 1000 - ns / 1e9;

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

  function drawMap(m) {
    const svg = document.getElementById("map");
    svg.replaceChildren();
    const fixes = m.fixes.filter((f) => f.lat !== null && f.lon !== null)
      .map((f) => ({ type: "Feature", geometry: { type: "Point", coordinates: [f.lon, f.lat] },
        properties: { kind: "fix", style: { color: "#d62728", fillColor: "#d62728" } } }));
    const layers = [m.field, m.tracks, m.intended, m.compensated, fixes];
    const pts = [];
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
    drawScale(svg, p, m.field);
    view.drawn = n;
  }

  function render(s) {
    const l = s.link || {}, age = ageS(l.last_in_ns);
    fillDl("link", [
      ["state", l.state || "unknown", l.state === "up" ? "up" : (l.state === "down" ? "down" : "")],
      ["connect", l.connect || "–"],
      ["packets in / out", `${l.packets_in || 0} / ${l.packets_out || 0}`],
      ["last packet", age === null ? "–" : `${fmt(age, 0)} s ago`],
      ...Object.entries(l).filter(([k]) => !["state", "connect", "packets_in", "packets_out", "last_in_ns"].includes(k))
        .map(([k, v]) => [k.replace(/_/g, " "), typeof v === "object" ? JSON.stringify(v) : String(v)]),
    ]);
    const a = s.autopilot;
    fillDl("autopilot", a ? [
      ["system", `${a.system}/${a.component}`], ["type", a.type], ["autopilot", a.autopilot],
      ["armed", a.armed ? "yes" : "no"], ["status", a.system_status],
      ["heartbeat", a.time_ns ? `${fmt(ageS(a.time_ns), 0)} s ago` : "–"],
    ] : [["seen", "not yet"]]);
    const e = s.estimate;
    fillDl("estimate", [["cycles", String(s.cycles.length ? s.cycles[s.cycles.length - 1].index + 1 : 0)],
      ...(e ? [["here", `${fmt(e.east_mps, 3)} E, ${fmt(e.north_mps, 3)} N m/s`],
        ["speed", `${fmt(e.speed_mps, 3)} ± ${fmt(Math.hypot(e.std_east_mps, e.std_north_mps), 3)} m/s`]] : []),
      ...Object.entries(s.hyperparameters || {}).map(([k, v]) => [k.replace(/_/g, " "), Number(v).toPrecision(3)])]);
    const body = document.querySelector("#cycles tbody");
    body.replaceChildren();
    for (const c of s.cycles.slice().reverse()) {
      const tr = document.createElement("tr");
      for (const v of [c.index, utc(c.surface_time_s), fmt(c.duration_s / 60, 1), fmt(c.drift_m, 0),
        fmt(c.forecast_error_m, 0), fmt(c.predicted_drift_std_m, 0), c.em_iterations, fmt(c.update_ms, 1)]) {
        const td = document.createElement("td"); td.textContent = String(v); tr.appendChild(td);
      }
      body.appendChild(tr);
    }
    view.cycles = s.cycles.length;
    const ev = document.getElementById("events");
    ev.replaceChildren();
    const items = [...s.uploads.map((u) => ({ t: u.time_s, cls: u.ok ? "" : "WARNING",
      text: `upload ${u.ok ? "ok" : "failed"}: ${u.count} waypoints${u.reason ? ` (${u.reason})` : ""}` })),
      ...s.log.map((x) => ({ t: x.time_ns / 1e9, cls: x.level, text: `${x.level}: ${x.message}` }))]
      .sort((x, y) => (y.t || 0) - (x.t || 0)).slice(0, 30);
    for (const it of items) {
      const li = document.createElement("li"); li.className = it.cls; li.textContent = `${utc(it.t)}  ${it.text}`;
      ev.appendChild(li);
    }
    drawMap(s.map);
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
