// The office page: rows, their acquisitions with job progress and reports, the block map (every row's stocks
// from above), a stock's card (its crops per date, NDVI and trunk diameter over time, its history).
"use strict";

(() => {
  const $ = (id) => document.getElementById(id);
  const STATUS_COLOURS = {
    matched: "#2e7d32", reference: "#2e7d32", active: "#2e7d32", new: "#1565c0", unmatched: "#1565c0", missing: "#c62828",
    dead: "#1d1d1b", merged: "#ef6c00", fragment: "#9e9e9e",
  };
  const view = { row: null, acquisition: null, block: [], blockKey: "", rows: [], selected: null, urls: [] };

  function message(text) { $("message").textContent = text || ""; }

  // -- rows -------------------------------------------------------------------------------------------
  async function loadRows() {
    const rows = await VM.api("/api/v1/rows");
    view.rows = rows.features;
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
    await Promise.all([loadAcquisitions(), loadBlock()]);
  }

  // The report opens in a new tab from a blob: a plain link could not carry the token.
  function reportButton(id) {
    const b = VM.el("button", { type: "button", class: "link report", "data-report": String(id) }, "report");
    b.addEventListener("click", async (ev) => {
      ev.stopPropagation();
      const tab = window.open("", "_blank"); // opened in the click itself, so no popup blocker stops it
      try {
        const blob = await VM.api("/api/v1/acquisitions/" + id + "/report");
        const url = URL.createObjectURL(blob);
        if (tab) tab.location = url; else window.location = url;
      } catch (err) {
        if (tab) tab.close();
        message(err.message);
      }
    });
    return b;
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
        VM.el("td", {}, job ? bar : "", jobText),
        VM.el("td", {}, job && job.state === "done" ? reportButton(a.id) : ""));
      if (a.id === view.acquisition) tr.classList.add("selected");
      tr.addEventListener("click", () => {
        view.acquisition = view.acquisition === a.id ? null : a.id;
        loadAcquisitions();
        loadBlock();
      });
      body.append(tr);
    }
  }

  // -- the block map ------------------------------------------------------------------------------------
  // Every persistent stock with its latest observation; the selected acquisition's view of its own row.
  async function loadBlock() {
    const features = [];
    for (let offset = 0; ; offset += 1000) {
      const page = await VM.api("/api/v1/stocks?limit=1000&offset=" + offset);
      features.push(...page.features);
      if (!page.features.length || features.length >= page.total) break;
    }
    let shown = features;
    if (view.acquisition !== null && view.row !== null) {
      const fc = await VM.api("/api/v1/rows/" + encodeURIComponent(view.row) + "/stocks?acquisition_id=" + view.acquisition);
      shown = features.filter((f) => f.properties.row !== view.row).concat(fc.features);
    }
    const key = JSON.stringify(shown);
    if (key === view.blockKey) return; // unchanged: keep the drawing (and what the user points at)
    view.blockKey = key;
    view.block = shown;
    const hasDiameter = shown.some((f) => diameterOf(f.properties) !== null);
    $("colour-by").querySelector("option[value=diameter]").classList.toggle("hidden", !hasDiameter);
    drawBlock();
  }

  function diameterOf(p) {
    const v = p.diameter_m ?? (p.reflectance ? p.reflectance.diameter_m : undefined);
    return Number.isFinite(v) ? v : null;
  }

  function rampColour(t) { // 0 red .. 0.5 yellow .. 1 green
    if (t === null || !Number.isFinite(t)) return "#bdbdbd";
    t = Math.max(0, Math.min(1, t));
    const r = t < 0.5 ? 220 : Math.round(220 - (t - 0.5) * 2 * 174);
    const g = t < 0.5 ? Math.round(60 + t * 2 * 150) : Math.round(210 - (t - 0.5) * 2 * 85);
    return "rgb(" + r + "," + g + ",50)";
  }

  function ndviColour(v) { return rampColour(v === null || v === undefined ? null : (v - 0.2) / 0.6); }

  function diameterRange() {
    const ds = view.block.map((f) => diameterOf(f.properties)).filter((d) => d !== null);
    return ds.length ? [Math.min(...ds), Math.max(...ds)] : [0, 1];
  }

  function colourOf(f) {
    const p = f.properties;
    const by = $("colour-by").value;
    if (by === "ndvi") return ndviColour(p.ndvi);
    if (by === "diameter") {
      const d = diameterOf(p), [lo, hi] = diameterRange();
      return rampColour(d === null ? null : (hi > lo ? (d - lo) / (hi - lo) : 0.5));
    }
    return STATUS_COLOURS[p.observation_status || p.status] || "#9e9e9e";
  }

  function drawBlock() {
    const drawn = BlockMap.draw($("block-map"), view.block, {
      colourOf, selected: view.selected,
      onPick: (f) => (f.id === null ? showUnmatched(f) : showStock(f.id).catch((err) => message(err.message))),
    });
    const rows = new Set(view.block.map((f) => f.properties.row)).size;
    const crs = (view.rows.find((r) => r.properties.crs) || { properties: {} }).properties.crs;
    $("map-info").textContent = drawn.stocks + " stocks in " + rows + " row(s) · plan view, north up"
      + (crs ? " · metres in " + crs : "")
      + (view.acquisition !== null ? " · row " + view.row + " as seen by acquisition " + view.acquisition : "");
    legend();
  }

  function legend() {
    const box = $("legend");
    box.replaceChildren();
    const by = $("colour-by").value;
    let items;
    if (by === "ndvi") {
      items = [["NDVI 0.2", ndviColour(0.2)], ["0.5", ndviColour(0.5)], ["0.8", ndviColour(0.8)], ["none", ndviColour(null)]];
    } else if (by === "diameter") {
      const [lo, hi] = diameterRange();
      items = [["diameter " + fmt(lo * 100, 1) + " cm", rampColour(0)], [fmt(hi * 100, 1) + " cm", rampColour(1)],
        ["none", rampColour(null)]];
    } else {
      items = [["reference, matched", STATUS_COLOURS.matched], ["new", STATUS_COLOURS.new], ["missing", STATUS_COLOURS.missing],
        ["merged", STATUS_COLOURS.merged], ["fragment", STATUS_COLOURS.fragment]];
    }
    for (const [label, colour] of items) {
      const dot = VM.el("i");
      dot.style.background = colour;
      box.append(VM.el("span", {}, dot, label));
    }
  }

  // -- a stock's card ---------------------------------------------------------------------------------
  function fmt(v, digits) { return v === null || v === undefined ? "–" : Number(v).toFixed(digits); }
  function day(iso) { return iso ? new Date(iso).toLocaleDateString() : "?"; }

  function clearCard() {
    for (const url of view.urls) URL.revokeObjectURL(url);
    view.urls = [];
    $("crops").replaceChildren();
    $("stock-status").classList.add("hidden");
    $("history").classList.add("hidden");
    $("ndvi-figure").classList.add("hidden");
    $("diameter-figure").classList.add("hidden");
  }

  function showUnmatched(f) {
    view.selected = null;
    drawBlock();
    clearCard();
    $("stock-title").textContent = "Unmatched stock (new in acquisition " + f.properties.acquisition_id + ")";
    $("stock-hint").textContent = "Not matched to any stock of the reference: no history yet.";
  }

  // Its status now, and since when: the first date of the latest run of that same status.
  function statusLine(observations) {
    const seen = observations.filter((o) => o.status);
    if (!seen.length) return "no observation yet";
    const now = seen[seen.length - 1].status;
    let i = seen.length - 1;
    while (i > 0 && seen[i - 1].status === now) i--;
    const before = i > 0 ? " (was " + seen[i - 1].status + " on " + day(seen[i - 1].observed_at) + ")" : "";
    return now + " since " + day(seen[i].observed_at) + before;
  }

  async function showStock(stockId) {
    view.selected = stockId;
    drawBlock();
    const [h, images] = await Promise.all([
      VM.api("/api/v1/stocks/" + stockId + "/history"), VM.api("/api/v1/stocks/" + stockId + "/images")]);
    if (view.selected !== stockId) return; // another stock was clicked meanwhile
    clearCard();
    const p = h.stock.properties;
    $("stock-title").textContent = "Stock " + stockId + " · row " + p.row + (p.ordinal !== null ? " · #" + p.ordinal : "")
      + " · " + p.status;
    $("stock-hint").textContent = h.observations.length + " observation(s), " + images.items.length + " view(s)";
    $("stock-status").textContent = "Status: " + statusLine(h.observations);
    $("stock-status").classList.remove("hidden");
    await showCrops(images.items);
    historyTable(h.observations);
    chart($("ndvi-figure"), $("history-chart"), h.observations, (o) => o.ndvi, [0, 1], 1);
    chart($("diameter-figure"), $("diameter-chart"), h.observations, (o) => diameterOf(o), null, 100);
  }

  // Crops per date side by side, best view first; the stock's outline drawn over each.
  async function showCrops(items) {
    const box = $("crops");
    const dates = new Map();
    for (const v of items) {
      if (!dates.has(v.acquisition_id)) dates.set(v.acquisition_id, []);
      dates.get(v.acquisition_id).push(v);
    }
    if (!dates.size) box.append(VM.el("p", { class: "muted" }, "No crops of this stock."));
    const loads = [];
    for (const [acq, views] of dates) {
      const first = views[0];
      const col = VM.el("figure", { class: "crop-date", "data-acquisition": String(acq) },
        VM.el("figcaption", {}, VM.el("b", {}, day(first.observed_at)), " · " + (first.acquisition_role || "")
          + " · " + (first.observation_status || "")));
      for (const v of views) {
        const tile = VM.el("div", { class: "crop-views" }, cropImage(v, v.rgb_url, "rgb", loads));
        if (v.ndvi_url) tile.append(cropImage(v, v.ndvi_url, "ndvi", loads));
        col.append(tile, VM.el("div", { class: "muted crop-caption" },
          "capture " + (v.capture_seq ?? v.capture_id ?? "?") + " · " + (v.image_name || "") + " · "
          + Math.round((v.score || 0) * 100) + "% of its points seen"));
      }
      box.append(col);
    }
    await Promise.all(loads);
  }

  function cropImage(v, url, kind, loads) {
    const wrap = VM.el("div", { class: "crop " + kind, "data-view": String(v.id) });
    const img = VM.el("img", { alt: kind + " crop of stock, view " + v.id, width: v.width, height: v.height });
    const map = $("block-map");
    const svg = BlockMap.svgEl(map, "svg", { viewBox: "0 0 " + v.width + " " + v.height, class: "outline" });
    svg.append(BlockMap.svgEl(map, "polygon", { points: v.outline.map((q) => q[0] + "," + q[1]).join(" ") }));
    wrap.append(img, svg);
    loads.push(VM.api(url).then((blob) => {
      const src = URL.createObjectURL(blob);
      view.urls.push(src);
      return new Promise((resolve) => { img.onload = resolve; img.onerror = resolve; img.src = src; });
    }).catch((err) => message(err.message)));
    return wrap;
  }

  function historyTable(observations) {
    const body = $("history-body");
    body.replaceChildren();
    for (const o of observations) {
      body.append(VM.el("tr", {},
        VM.el("td", {}, VM.when(o.observed_at)), VM.el("td", {}, o.acquisition_role || ""),
        VM.el("td", {}, o.status || ""), VM.el("td", {}, fmt(o.ndvi, 3)), VM.el("td", {}, fmt(o.ndre, 3)),
        VM.el("td", {}, diameterOf(o) === null ? "–" : fmt(diameterOf(o) * 100, 1) + " cm"),
        VM.el("td", {}, o.residual_m === null ? "–" : fmt(o.residual_m * 100, 1) + " cm"),
        VM.el("td", {}, o.inlier_rmse === null ? "–" : fmt(o.inlier_rmse * 1000, 1) + " mm"),
        VM.el("td", {}, o.inliers === null ? "–" : o.inliers)));
    }
    $("history").classList.remove("hidden");
  }

  // A value over time (one point per dated observation that has it); hidden when none has.
  function chart(figure, canvas, observations, valueOf, range, factor) {
    const points = observations.map((o) => ({ o, v: valueOf(o) })).filter((p) => p.v !== null && p.v !== undefined);
    figure.classList.toggle("hidden", points.length === 0);
    if (!points.length) return;
    const values = points.map((p) => p.v * factor);
    const [lo, hi] = range || [Math.min(...values) * 0.9, Math.max(...values) * 1.1 || 1];
    const dpr = window.devicePixelRatio || 1;
    const w = canvas.clientWidth, h = canvas.clientHeight;
    canvas.width = Math.round(w * dpr);
    canvas.height = Math.round(h * dpr);
    const ctx = canvas.getContext("2d");
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, w, h);
    const pad = 28;
    const x = (i) => pad + (points.length === 1 ? (w - 2 * pad) / 2 : i * (w - 2 * pad) / (points.length - 1));
    const y = (v) => h - pad - Math.max(0, Math.min(1, (v - lo) / (hi - lo || 1))) * (h - 2 * pad);
    ctx.strokeStyle = "#d9d4c7";
    ctx.fillStyle = "#6b6a64";
    ctx.font = "11px system-ui, sans-serif";
    for (const v of [lo, (lo + hi) / 2, hi]) {
      ctx.beginPath(); ctx.moveTo(pad, y(v)); ctx.lineTo(w - pad, y(v)); ctx.stroke();
      ctx.fillText(v.toFixed(hi - lo < 5 ? 2 : 0), 2, y(v) + 4);
    }
    ctx.strokeStyle = "#2e7d32";
    ctx.lineWidth = 2;
    ctx.beginPath();
    values.forEach((v, i) => (i ? ctx.lineTo(x(i), y(v)) : ctx.moveTo(x(i), y(v))));
    ctx.stroke();
    values.forEach((v, i) => {
      ctx.beginPath(); ctx.arc(x(i), y(v), 4, 0, 2 * Math.PI); ctx.fillStyle = "#2e7d32"; ctx.fill();
      ctx.fillStyle = "#6b6a64";
      ctx.fillText(day(points[i].o.observed_at), x(i) - 28, h - 8);
    });
  }

  async function refresh() {
    try {
      await loadRows();
      await Promise.all([loadAcquisitions(), loadBlock()]);
      message("");
    } catch (err) {
      message(err.message);
    }
  }

  $("colour-by").addEventListener("change", drawBlock);
  // redraw when the map's width changes (window, layout filling in): its height and dot sizes follow it
  let mapWidth = 0;
  new ResizeObserver(() => {
    const w = $("block-map").clientWidth;
    if (w !== mapWidth) { mapWidth = w; drawBlock(); }
  }).observe($("block-map"));
  let polling = false;
  VM.setup(() => {
    refresh();
    if (!polling) { polling = true; setInterval(refresh, 5000); }
  });
})();
