// powersvc overlay page: renders the server's view model (powersvc/overlay/view.py) pushed over /ws.
// Every decision (levels, alerts, reasons, the headline scenario) is the server's; this file only draws.
// Unknown figures are shown as "unknown" with their reason, never as 0.
"use strict";

(function () {
  const fleetEl = document.getElementById("fleet");
  const emptyEl = document.getElementById("empty");
  const connEl = document.getElementById("connection");
  const template = document.getElementById("card-template");
  const cards = new Map();   // vehicle -> {el, chart, data: [t, p50, p05, p95, ideal], maxRotorW}
  // Render log for diagnostics and the latency benchmark: [vehicle, t_s, rendered unix ms, message received
  // unix ms, message sent by the server unix ms (null for a snapshot)], bounded.
  const RENDER_LOG_MAX = 5000;
  const renders = [];
  window.powersvcOverlay = { renders: renders, cards: cards };

  function fmtDuration(s) {
    if (s === null || s === undefined) return null;
    let a = Math.round(Math.abs(s));
    // the sign of what rounds to a whole second: -0.4 s reads 0:00, not "-0:00"
    const sign = s < 0 && a > 0 ? "\u2212" : "";
    const h = Math.floor(a / 3600); a -= h * 3600;
    const m = Math.floor(a / 60); const sec = a - m * 60;
    const ss = String(sec).padStart(2, "0");
    return h > 0 ? `${sign}${h}:${String(m).padStart(2, "0")}:${ss}` : `${sign}${m}:${ss}`;
  }
  function fmtNum(x, digits, unit) {
    return x === null || x === undefined ? null : `${x.toFixed(digits)}${unit}`;
  }
  function setFigure(el, text, reason) {
    // A known figure, or "unknown" with its reason (the reason is the tooltip too).
    if (text === null) {
      el.textContent = `unknown: ${reason || "no reason given"}`;
      el.classList.add("unknown");
      el.dataset.known = "false";
      el.title = reason || "";
    } else {
      el.textContent = text;
      el.classList.remove("unknown");
      el.dataset.known = "true";
      el.title = "";
    }
  }
  function role(card, name) { return card.querySelector(`[data-role="${name}"]`); }

  // ------------------------------------------------------------------------------------- chart
  function makeChart(entry) {
    const host = role(entry.el, "chart");
    const width = Math.max(280, host.clientWidth || 440);
    const opts = {
      width: width, height: 170,
      scales: { x: { time: false } },
      axes: [
        { label: "vehicle time t (s)", size: 36, font: "14px sans-serif", labelFont: "bold 14px sans-serif" },
        { label: "time left", size: 62, font: "14px sans-serif", labelFont: "bold 14px sans-serif",
          values: (u, vals) => vals.map((v) => fmtDuration(v)) },
      ],
      series: [
        {},
        { label: "predicted (p50)", stroke: "#000", width: 3, points: { show: false } },
        { label: "p05", stroke: "#1d4ed8", width: 1, points: { show: false } },
        { label: "p95", stroke: "#1d4ed8", width: 1, points: { show: false } },
        { label: "ideal countdown", stroke: "#c00000", width: 2, dash: [8, 6], points: { show: false } },
      ],
      bands: [{ series: [3, 2], fill: "rgba(29, 78, 216, 0.18)" }],
      legend: { show: true, live: false },
      cursor: { show: false },
    };
    entry.chart = new uPlot(opts, entry.data, host);
  }
  // The ideal countdown: one second of flight takes one second of time left, from the first point of the
  // scenario shown now (the first "keep flying" point once it is known; "this maneuver" before).
  function idealAt(a, t) { return a ? a.p50 - (t - a.t_s) : null; }
  function addPoints(entry, points) {
    for (const p of points) {
      if (!entry.anchors[p.scenario]) entry.anchors[p.scenario] = p;
      const a = entry.anchors[p.scenario];
      entry.data[0].push(p.t_s); entry.data[1].push(p.p50); entry.data[2].push(p.p05); entry.data[3].push(p.p95);
      if (a !== entry.anchor) {  // the scenario shown changed: the whole line from its own first point
        entry.anchor = a;
        entry.data[4] = entry.data[0].map((t) => (t >= a.t_s ? idealAt(a, t) : null));
      } else {
        entry.data[4].push(idealAt(a, p.t_s));
      }
    }
  }
  function resetPoints(entry) {
    entry.anchor = null;
    entry.anchors = {};
    entry.data = [[], [], [], [], []];
  }
  // Charts are redrawn at most every CHART_REDRAW_MS, one at a time with the event loop free in between: the
  // numbers above them are written at once, and a WebSocket message never waits for 20 charts drawn in a row
  // (benchmarks/overlay_latency.py). A strip chart over a whole flight needs no more than that.
  const CHART_REDRAW_MS = 1000;
  const dirtyCharts = new Set();
  let chartTimer = null;
  function redrawNext() {
    const it = dirtyCharts.values().next();
    if (it.done) { chartTimer = null; return; }
    const entry = it.value;
    dirtyCharts.delete(entry);
    if (!entry.chart) makeChart(entry);
    else entry.chart.setData(entry.data);
    chartTimer = setTimeout(redrawNext, 0);
  }
  function redrawChart(entry) {
    dirtyCharts.add(entry);
    if (chartTimer === null) chartTimer = setTimeout(redrawNext, entry.chart ? CHART_REDRAW_MS : 0);
  }

  // ------------------------------------------------------------------------------------- cards
  function card(vehicle) {
    let entry = cards.get(vehicle);
    if (!entry) {
      const el = template.content.firstElementChild.cloneNode(true);
      el.dataset.vehicle = vehicle;
      el.querySelector(".vid").textContent = `Vehicle ${vehicle}`;
      fleetEl.appendChild(el);
      entry = { el: el, chart: null, data: [[], [], [], [], []], anchor: null, anchors: {}, maxRotorW: 1,
                maxPowerW: 1 };
      cards.set(vehicle, entry);
      emptyEl.hidden = true;
    }
    return entry;
  }
  function renderHeadline(el, v) {
    const h = v.headline;
    role(el, "headline-label").textContent = `time left: ${h.label}`;
    const big = role(el, "time-left");
    setFigure(big, fmtDuration(h.band.p50), h.band.reason);
    el.dataset.timeLeftS = h.band.p50 === null ? "" : String(h.band.p50);
    el.dataset.headline = h.name;
    const band = role(el, "band");
    if (h.band.p50 === null) { band.textContent = ""; band.dataset.known = "false"; }
    else {
      const lo = fmtDuration(h.band.p05), hi = fmtDuration(h.band.p95);
      band.textContent = lo !== null && hi !== null ? `${lo} \u2013 ${hi} (5\u201395 %)` : "band unknown";
      band.dataset.known = String(lo !== null && hi !== null);
    }
    role(el, "headline-note").textContent = v.headline_note || "";
  }
  // Boxes and bars are made once per card (and again only when their set changes), then written in place:
  // 20 cards at 2 Hz must not rebuild the page's layout 40 times a second.
  function keyed(box, keys, make) {
    const want = keys.join("\u0000");
    if (box.dataset.keys !== want) {
      box.textContent = "";
      for (const k of keys) box.appendChild(make(k));
      box.dataset.keys = want;
    }
    return Array.from(box.children);
  }
  function renderScenarios(el, v) {
    const shown = v.scenarios.filter((s) => s.name !== v.headline.name);
    const boxes = keyed(role(el, "scenarios"), shown.map((s) => s.name), (name) => {
      const d = document.createElement("div");
      d.className = "scn"; d.dataset.scenario = name;
      const k = document.createElement("span"); k.className = "k";
      const val = document.createElement("span"); val.className = "v";
      d.append(k, val);
      return d;
    });
    shown.forEach((s, i) => {
      boxes[i].firstChild.textContent = s.label;
      setFigure(boxes[i].lastChild, fmtDuration(s.band.p50), s.band.reason);
    });
  }
  function renderReturn(el, v) {
    const r = role(el, "return");
    const codes = v.alerts.map((a) => a.code);
    let state = "ok";
    if (codes.includes("return_infeasible")) state = "infeasible";
    else if (codes.includes("return_at_risk")) state = "at_risk";
    else if (v.return_margin_s.value === null) state = "unknown";
    r.dataset.state = state;
    const words = { ok: "Return OK", at_risk: "RETURN AT RISK", infeasible: "RETURN NOT POSSIBLE", unknown: "Return margin" };
    if (v.return_margin_s.value === null) {
      r.textContent = `${words[state]}: unknown: ${v.return_margin_s.reason}`;
    } else {
      const m = v.return_margin_s.value;
      const wh = v.return_margin_wh.value === null ? "" : `, ${v.return_margin_wh.value.toFixed(1)} Wh`;
      r.textContent = `${words[state]}: margin ${m >= 0 ? "+" : ""}${fmtDuration(m)}${wh}`;
    }
  }
  function renderAlerts(el, v) {
    const ul = role(el, "alerts");
    const shown = v.alerts.filter((a) => a.code !== "return_infeasible" && a.code !== "return_at_risk");  // the return line says it
    const sig = shown.map((a) => `${a.level}|${a.text}`).join("\u0000");
    if (ul.dataset.sig === sig) return;
    ul.dataset.sig = sig;
    ul.textContent = "";
    for (const a of shown) {
      const li = document.createElement("li");
      li.dataset.level = a.level; li.dataset.code = a.code; li.textContent = a.text;
      ul.appendChild(li);
    }
  }
  function renderBattery(el, v) {
    const soc = v.soc.value === null ? null
      // the sigma in percentage points beside the value, so "89 ± 0.7 %" reads as one figure with its spread
      : `${(v.soc.value * 100).toFixed(0)}` + (v.soc_sigma.value === null ? "" : ` \u00b1 ${(v.soc_sigma.value * 100).toFixed(v.soc_sigma.value < 0.01 ? 1 : 0)}`) + " %";
    setFigure(role(el, "soc"), soc, v.soc.reason);
    setFigure(role(el, "energy"), fmtNum(v.energy_wh.value, 1, " Wh"), v.energy_wh.reason);
  }
  function renderPower(entry, v) {
    const el = entry.el;
    const meas = v.power_measured_w.value, model = v.power_model_w.value;
    entry.maxPowerW = Math.max(entry.maxPowerW, meas || 0, model || 0);
    const scale = entry.maxPowerW * 1.1;
    role(el, "bar-measured").style.width = meas === null ? "0" : `${Math.max(0, meas) / scale * 100}%`;
    role(el, "bar-model").style.width = model === null ? "0" : `${Math.max(0, model) / scale * 100}%`;
    // an unknown power is a hatched bar, never an empty one that reads as 0 W
    role(el, "bar-measured").parentElement.dataset.unknown = String(meas === null);
    role(el, "bar-model").parentElement.dataset.unknown = String(model === null);
    setFigure(role(el, "p-measured"), fmtNum(meas, 0, " W"), v.power_measured_w.reason);
    setFigure(role(el, "p-model"), fmtNum(model, 0, " W"), v.power_model_w.reason);
    for (const r of v.rotors) entry.maxRotorW = Math.max(entry.maxRotorW, r.power_w.value || 0);
    const bars = keyed(role(el, "rotors"), v.rotors.map((r) => String(r.index)), (index) => {
      const d = document.createElement("div");
      d.className = "rotor"; d.dataset.rotor = index;
      const bar = document.createElement("div"); bar.className = "rbar";
      const fill = document.createElement("div"); fill.className = "rfill";
      bar.appendChild(fill);
      const lab = document.createElement("span"); lab.className = "rlab";
      d.append(bar, lab);
      return d;
    });
    v.rotors.forEach((r, i) => {
      const d = bars[i];
      d.dataset.saturated = String(r.saturated);
      d.dataset.unknown = String(r.power_w.value === null);
      d.firstChild.firstChild.style.height = r.power_w.value === null ? "0"
        : `${Math.max(0, r.power_w.value) / (entry.maxRotorW * 1.1) * 100}%`;
      const lab = d.lastChild;
      lab.textContent = `M${r.index + 1} ` + (r.power_w.value === null ? "unknown" : `${r.power_w.value.toFixed(0)} W`)
        + (r.saturated ? " SAT" : "");
      lab.title = r.power_w.value === null ? (r.power_w.reason || "") : "";
    });
  }
  function renderFoot(el, v) {
    const t = v.t_s === null ? "unknown" : `${v.t_s.toFixed(0)} s`;
    const age = v.age_s === null ? "no record yet" : `last record ${v.age_s.toFixed(0)} s ago`;
    role(el, "foot").textContent = `t = ${t} \u00b7 ${age}` + (v.stale_reason ? ` \u00b7 ${v.stale_reason}` : "");
  }
  function render(v, receivedMs, sentMs) {
    const entry = card(v.vehicle);
    const el = entry.el;
    el.dataset.level = v.level;
    el.dataset.stale = String(v.stale);
    el.dataset.converged = String(v.converged);
    const status = role(el, "status");
    status.textContent = v.level === "stale" ? "STALE" : v.level === "gone" ? "GONE" : v.status_text;
    status.title = v.status_text;
    renderHeadline(el, v); renderScenarios(el, v); renderReturn(el, v); renderAlerts(el, v);
    renderBattery(el, v); renderPower(entry, v); renderFoot(el, v);
    const now = Date.now();
    el.dataset.tS = v.t_s === null ? "" : String(v.t_s);
    el.dataset.renderedUnixMs = String(now);
    renders.push([v.vehicle, v.t_s, now, receivedMs, sentMs === undefined ? null : sentMs]);
    if (renders.length > RENDER_LOG_MAX) renders.splice(0, renders.length - RENDER_LOG_MAX);
  }
  function reorder(order) {
    // Worst first (the server's order); move only when it changed.
    const now = Array.from(fleetEl.querySelectorAll(".card")).map((c) => c.dataset.vehicle);
    if (now.join("\u0000") === order.join("\u0000")) return;
    for (const vid of order) { const e = cards.get(vid); if (e) fleetEl.appendChild(e.el); }
  }

  // ------------------------------------------------------------------------------------- messages
  function onSnapshot(msg, rx) {
    for (const v of msg.vehicles) {
      const entry = card(v.vehicle);
      resetPoints(entry);
      addPoints(entry, (msg.history || {})[v.vehicle] || []);
      render(v, rx);
      redrawChart(entry);
    }
    reorder(msg.vehicles.map((v) => v.vehicle));
  }
  function onUpdate(msg, rx) {
    for (const vid of msg.reset || []) { const e = cards.get(vid); if (e) resetPoints(e); }
    for (const v of msg.vehicles) render(v, rx, msg.sent_unix_ms);
    for (const [vid, pts] of Object.entries(msg.points || {})) {
      const entry = card(vid);
      addPoints(entry, pts);
      redrawChart(entry);
    }
    reorder(msg.order || []);
  }
  function connect() {
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    const ws = new WebSocket(`${proto}//${location.host}/ws`);
    ws.onopen = () => { connEl.dataset.state = "open"; connEl.textContent = "live"; };
    ws.onmessage = (ev) => {
      const rx = Date.now();
      const msg = JSON.parse(ev.data);
      if (msg.type === "snapshot") onSnapshot(msg, rx);
      else if (msg.type === "update") onUpdate(msg, rx);
    };
    ws.onclose = () => {
      connEl.dataset.state = "closed";
      connEl.textContent = "NO CONNECTION to the overlay server: every figure below is old";
      for (const e of cards.values()) { e.el.dataset.level = "stale"; role(e.el, "status").textContent = "STALE"; }
      setTimeout(connect, 1000);
    };
  }
  connect();
})();
