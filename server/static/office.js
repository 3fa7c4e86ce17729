// The office page: rows, their acquisitions with job progress, the row's stocks from above, a stock's history.
"use strict";

(() => {
  const $ = (id) => document.getElementById(id);
  const STATUS_COLOURS = {
    matched: "#2e7d32", active: "#2e7d32", new: "#1565c0", unmatched: "#1565c0", missing: "#c62828",
    dead: "#1d1d1b", merged: "#ef6c00", fragment: "#9e9e9e",
  };
  const view = { row: null, acquisition: null, stocks: [], drawn: [], selected: null };

  function message(text) { $("message").textContent = text || ""; }

  // -- rows -------------------------------------------------------------------------------------------
  async function loadRows() {
    const rows = await VM.api("/api/v1/rows");
    const list = $("row-list");
    list.replaceChildren();
    for (const f of rows.features) {
      const p = f.properties;
      const li = VM.el("li", { "data-row": p.name }, VM.el("span", {}, "Row " + p.name),
        VM.el("span", { class: "muted" }, p.stocks + " stocks"));
      if (p.name === view.row) li.classList.add("selected");
      li.addEventListener("click", () => selectRow(p.name));
      list.append(li);
    }
    if (view.row === null && rows.features.length) selectRow(rows.features[0].properties.name);
  }

  async function selectRow(name) {
    view.row = name;
    view.acquisition = null;
    view.selected = null;
    for (const li of $("row-list").children) li.classList.toggle("selected", li.dataset.row === name);
    $("acq-title").textContent = "Acquisitions of row " + name;
    await Promise.all([loadAcquisitions(), loadStocks()]);
  }

  // -- acquisitions and their jobs ----------------------------------------------------------------------
  async function loadAcquisitions() {
    if (view.row === null) return;
    const page = await VM.api("/api/v1/acquisitions?limit=50&row=" + encodeURIComponent(view.row));
    const body = $("acq-body");
    body.replaceChildren();
    for (const a of page.items) {
      const job = a.job;
      const pct = job && job.progress !== null ? Math.round(job.progress * 100) : 0;
      const bar = VM.el("span", { class: "bar" + (job ? " " + job.state : "") }, VM.el("span"));
      bar.firstChild.style.width = pct + "%";
      const jobText = job ? " " + job.state + (job.stage ? " · " + job.stage : "") + " · " + pct + "%" : "no job";
      const tr = VM.el("tr", { "data-acquisition": String(a.id) },
        VM.el("td", {}, VM.when(a.started_at)),
        VM.el("td", {}, a.role + (a.is_reference ? " ★" : "")),
        VM.el("td", {}, a.state),
        VM.el("td", {}, a.captures),
        VM.el("td", {}, a.images_downloaded + "/" + a.images),
        VM.el("td", {}, a.gnss_grade || ""),
        VM.el("td", {}, job ? bar : "", jobText));
      if (a.id === view.acquisition) tr.classList.add("selected");
      tr.addEventListener("click", () => {
        view.acquisition = view.acquisition === a.id ? null : a.id;
        loadAcquisitions();
        loadStocks();
      });
      body.append(tr);
    }
  }

  // -- the row's stocks from above --------------------------------------------------------------------
  async function loadStocks() {
    if (view.row === null) return;
    let url = "/api/v1/rows/" + encodeURIComponent(view.row) + "/stocks";
    if (view.acquisition !== null) url += "?acquisition_id=" + view.acquisition;
    const fc = await VM.api(url);
    view.stocks = fc.features.filter((f) => f.properties.x !== null && f.properties.y !== null);
    $("map-title").textContent = "Stocks of row " + view.row;
    $("map-info").textContent = view.stocks.length + " stocks · "
      + (view.acquisition !== null ? "acquisition " + view.acquisition : "latest observation of each");
    draw();
  }

  function ndviColour(v) {
    if (v === null || v === undefined) return "#bdbdbd";
    const t = Math.max(0, Math.min(1, (v - 0.2) / 0.6)); // 0.2 red .. 0.5 yellow .. 0.8 green
    const r = t < 0.5 ? 220 : Math.round(220 - (t - 0.5) * 2 * 174);
    const g = t < 0.5 ? Math.round(60 + t * 2 * 150) : Math.round(210 - (t - 0.5) * 2 * 85);
    return "rgb(" + r + "," + g + ",50)";
  }

  function colourOf(f) {
    const p = f.properties;
    if ($("colour-by").value === "ndvi") return ndviColour(p.ndvi);
    const key = p.observation_status || p.status;
    return STATUS_COLOURS[key] || "#9e9e9e";
  }

  function draw() {
    const canvas = $("map");
    const dpr = window.devicePixelRatio || 1;
    const w = canvas.clientWidth, h = canvas.clientHeight;
    canvas.width = Math.round(w * dpr);
    canvas.height = Math.round(h * dpr);
    const ctx = canvas.getContext("2d");
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, w, h);
    view.drawn = [];
    const stocks = view.stocks;
    if (!stocks.length) {
      ctx.fillStyle = "#6b6a64";
      ctx.fillText("No stocks mapped in this row yet.", 16, 24);
      legend();
      return;
    }
    // Rotate so the row runs left to right: its axis from the first to the last stock by ordinal.
    const byOrdinal = stocks.filter((f) => f.properties.ordinal !== null)
      .sort((a, b) => a.properties.ordinal - b.properties.ordinal);
    const ends = byOrdinal.length >= 2 ? [byOrdinal[0], byOrdinal[byOrdinal.length - 1]] : [stocks[0], stocks[stocks.length - 1]];
    const x0 = ends[0].properties.x, y0 = ends[0].properties.y;
    let angle = Math.atan2(ends[1].properties.y - y0, ends[1].properties.x - x0);
    if (!isFinite(angle)) angle = 0;
    const cos = Math.cos(-angle), sin = Math.sin(-angle);
    const local = stocks.map((f) => {
      const dx = f.properties.x - x0, dy = f.properties.y - y0;
      return { f, u: dx * cos - dy * sin, v: dx * sin + dy * cos };
    });
    const us = local.map((p) => p.u), vs = local.map((p) => p.v);
    const umin = Math.min(...us), umax = Math.max(...us);
    const vmin = Math.min(...vs, -1), vmax = Math.max(...vs, 1);
    const margin = 24;
    const scale = Math.min((w - 2 * margin) / Math.max(umax - umin, 1e-3), (h - 2 * margin) / Math.max(vmax - vmin, 1e-3));
    const px = (u) => margin + (u - umin) * scale;
    const py = (v) => h / 2 - (v - (vmin + vmax) / 2) * scale;
    // the row line and a metre scale
    ctx.strokeStyle = "#d9d4c7";
    ctx.lineWidth = 2;
    ctx.beginPath();
    ctx.moveTo(px(umin), py(0));
    ctx.lineTo(px(umax), py(0));
    ctx.stroke();
    ctx.fillStyle = "#6b6a64";
    ctx.font = "12px system-ui, sans-serif";
    ctx.fillRect(margin, h - 10, scale, 2);
    ctx.fillText("1 m", margin, h - 14);
    const r = Math.max(4, Math.min(10, scale * 0.25));
    for (const p of local) {
      const cx = px(p.u), cy = py(p.v);
      ctx.beginPath();
      ctx.arc(cx, cy, r, 0, 2 * Math.PI);
      ctx.fillStyle = colourOf(p.f);
      ctx.fill();
      if (view.selected !== null && p.f.id === view.selected) {
        ctx.lineWidth = 3;
        ctx.strokeStyle = "#1d1d1b";
        ctx.stroke();
      }
      view.drawn.push({ f: p.f, cx, cy, r });
    }
    legend();
  }

  function legend() {
    const box = $("legend");
    box.replaceChildren();
    const items = $("colour-by").value === "ndvi"
      ? [["NDVI 0.2", ndviColour(0.2)], ["0.5", ndviColour(0.5)], ["0.8", ndviColour(0.8)], ["none", ndviColour(null)]]
      : [["matched", STATUS_COLOURS.matched], ["new", STATUS_COLOURS.new], ["missing", STATUS_COLOURS.missing],
         ["merged", STATUS_COLOURS.merged], ["fragment", STATUS_COLOURS.fragment]];
    for (const [label, colour] of items) {
      const dot = VM.el("i");
      dot.style.background = colour;
      box.append(VM.el("span", {}, dot, label));
    }
  }

  function pick(ev) {
    const rect = $("map").getBoundingClientRect();
    const x = ev.clientX - rect.left, y = ev.clientY - rect.top;
    let best = null, bestD = Infinity;
    for (const d of view.drawn) {
      const dist = Math.hypot(d.cx - x, d.cy - y);
      if (dist < bestD) { best = d; bestD = dist; }
    }
    if (best === null || bestD > best.r + 8) return;
    if (best.f.id === null) {
      showUnmatched(best.f);
    } else {
      showHistory(best.f.id);
    }
  }

  // -- a stock's history ------------------------------------------------------------------------------
  function fmt(v, digits) { return v === null || v === undefined ? "–" : Number(v).toFixed(digits); }

  function showUnmatched(f) {
    view.selected = null;
    draw();
    $("stock-title").textContent = "Unmatched stock (new in acquisition " + f.properties.acquisition_id + ")";
    $("stock-hint").textContent = "Not matched to any stock of the reference: no history yet.";
    $("history").classList.add("hidden");
    $("history-chart").classList.add("hidden");
  }

  async function showHistory(stockId) {
    view.selected = stockId;
    draw();
    const h = await VM.api("/api/v1/stocks/" + stockId + "/history");
    const p = h.stock.properties;
    $("stock-title").textContent = "Stock " + stockId + " · row " + p.row + " · #" + p.ordinal + " · " + p.status;
    $("stock-hint").textContent = h.observations.length + " observation(s)";
    const body = $("history-body");
    body.replaceChildren();
    for (const o of h.observations) {
      body.append(VM.el("tr", {},
        VM.el("td", {}, VM.when(o.observed_at)), VM.el("td", {}, o.acquisition_role || ""),
        VM.el("td", {}, o.status || ""), VM.el("td", {}, fmt(o.ndvi, 3)), VM.el("td", {}, fmt(o.ndre, 3)),
        VM.el("td", {}, o.residual_m === null ? "–" : fmt(o.residual_m * 100, 1) + " cm"),
        VM.el("td", {}, o.inlier_rmse === null ? "–" : fmt(o.inlier_rmse * 1000, 1) + " mm"),
        VM.el("td", {}, o.inliers === null ? "–" : o.inliers)));
    }
    $("history").classList.remove("hidden");
    chart(h.observations);
  }

  function chart(observations) {
    const canvas = $("history-chart");
    const points = observations.filter((o) => o.ndvi !== null);
    canvas.classList.toggle("hidden", points.length === 0);
    if (!points.length) return;
    const dpr = window.devicePixelRatio || 1;
    const w = canvas.clientWidth, h = canvas.clientHeight;
    canvas.width = Math.round(w * dpr);
    canvas.height = Math.round(h * dpr);
    const ctx = canvas.getContext("2d");
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, w, h);
    const pad = 28;
    const x = (i) => pad + (points.length === 1 ? (w - 2 * pad) / 2 : i * (w - 2 * pad) / (points.length - 1));
    const y = (v) => h - pad - Math.max(0, Math.min(1, v)) * (h - 2 * pad);
    ctx.strokeStyle = "#d9d4c7";
    ctx.fillStyle = "#6b6a64";
    ctx.font = "11px system-ui, sans-serif";
    for (const v of [0, 0.5, 1]) {
      ctx.beginPath(); ctx.moveTo(pad, y(v)); ctx.lineTo(w - pad, y(v)); ctx.stroke();
      ctx.fillText(v.toFixed(1), 2, y(v) + 4);
    }
    ctx.strokeStyle = "#2e7d32";
    ctx.lineWidth = 2;
    ctx.beginPath();
    points.forEach((o, i) => (i ? ctx.lineTo(x(i), y(o.ndvi)) : ctx.moveTo(x(i), y(o.ndvi))));
    ctx.stroke();
    points.forEach((o, i) => {
      ctx.beginPath(); ctx.arc(x(i), y(o.ndvi), 4, 0, 2 * Math.PI); ctx.fillStyle = "#2e7d32"; ctx.fill();
      ctx.fillStyle = "#6b6a64";
      ctx.fillText(new Date(o.observed_at).toLocaleDateString(), x(i) - 28, h - 8);
    });
  }

  async function refresh() {
    try {
      await loadRows();
      await loadAcquisitions();
      message("");
    } catch (err) {
      message(err.message);
    }
  }

  $("map").addEventListener("click", (ev) => pick(ev));
  $("colour-by").addEventListener("change", draw);
  // redraw whenever the canvas changes size (window, layout filling in), so stocks stay round and clickable
  new ResizeObserver(() => draw()).observe($("map"));
  let polling = false;
  VM.setup(() => {
    refresh();
    if (!polling) { polling = true; setInterval(refresh, 5000); }
  });
})();
