// The block map: every row's stocks in plan view, in metres of the working (projected) CRS, north up, with
// a scale bar. Plain SVG drawn here: no tiles, nothing from outside.
"use strict";

const BlockMap = (() => {
  let NS = null; // the SVG namespace, read off the page's own <svg> (no URL written out in the page's code)
  const NICE_M = [0.5, 1, 2, 5, 10, 20, 50, 100, 200, 500, 1000];

  function svgEl(tag, attrs = {}, text) {
    const node = document.createElementNS(NS, tag);
    for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, String(v));
    if (text !== undefined) node.textContent = text;
    return node;
  }

  function status(f) { return f.properties.observation_status || f.properties.status || ""; }

  // A row's stocks in order along it: along the row's longer extent (east or north).
  function alongRow(stocks) {
    const xs = stocks.map((f) => f.properties.x), ys = stocks.map((f) => f.properties.y);
    const wide = Math.max(...xs) - Math.min(...xs) >= Math.max(...ys) - Math.min(...ys);
    return stocks.slice().sort((a, b) => (wide ? a.properties.x - b.properties.x : a.properties.y - b.properties.y));
  }

  // Draw `features` (GeoJSON stocks whose properties carry x, y and row) into `svg`.
  // options: colourOf(feature), selected (stock id), onPick(feature), crs (text for the caption).
  function draw(svg, features, options) {
    NS = svg.namespaceURI;
    svg.replaceChildren();
    const placed = features.filter((f) => Number.isFinite(f.properties.x) && Number.isFinite(f.properties.y));
    const width = svg.clientWidth || 600;
    if (!placed.length) {
      svg.setAttribute("viewBox", "0 0 " + width + " 60");
      svg.style.height = "60px";
      svg.append(svgEl("text", { x: 12, y: 30, class: "map-note" }, "No stocks mapped yet."));
      return { stocks: 0, metresPerPixel: null };
    }
    const xs = placed.map((f) => f.properties.x), ys = placed.map((f) => f.properties.y);
    const pad = 1.5;
    const x0 = Math.min(...xs) - pad, y1 = Math.max(...ys) + pad;
    const w = Math.max(Math.max(...xs) + pad - x0, 1), h = Math.max(y1 - (Math.min(...ys) - pad), 1);
    const height = Math.round(Math.max(220, Math.min(560, width * h / w)));
    const mpp = Math.max(w / width, h / height); // metres per screen pixel ("meet" fit)
    // extend the view to the box's aspect so the bottom-left corner is the box's (scale bar placement)
    const vw = width * mpp, vh = height * mpp;
    const ox = x0 - (vw - w) / 2, oy = y1 + (vh - h) / 2; // east/north of the view's top-left corner
    svg.setAttribute("viewBox", "0 0 " + vw + " " + vh);
    svg.setAttribute("preserveAspectRatio", "xMidYMid meet");
    svg.style.height = height + "px";
    const X = (x) => x - ox, Y = (y) => oy - y; // north up: SVG y grows southwards
    const px = (n) => n * mpp;

    const rows = new Map();
    for (const f of placed) {
      const key = f.properties.row ?? "";
      if (!rows.has(key)) rows.set(key, []);
      rows.get(key).push(f);
    }
    const rowLayer = svgEl("g", { class: "rows" }), stockLayer = svgEl("g", { class: "stocks" });
    for (const [name, stocks] of rows) {
      const ordered = alongRow(stocks);
      const points = ordered.map((f) => X(f.properties.x) + "," + Y(f.properties.y)).join(" ");
      rowLayer.append(svgEl("polyline", { points, class: "row-line", "data-row": name }));
      const first = ordered[0].properties;
      rowLayer.append(svgEl("text", { x: X(first.x) - px(12), y: Y(first.y) + px(4), "font-size": px(12),
        "text-anchor": "end", class: "row-label" }, "Row " + name));
    }
    const r = Math.max(0.12, px(6));
    // missing stocks underneath: a new stock found where one went missing stays visible on top
    const missingFirst = placed.slice().sort((a, b) => (status(b) === "missing") - (status(a) === "missing"));
    for (const f of missingFirst) {
      const p = f.properties;
      const dot = svgEl("circle", { cx: X(p.x), cy: Y(p.y), r, fill: options.colourOf(f), class: "stock",
        "data-stock-id": f.id ?? "", "data-row": p.row ?? "", "stroke-width": px(1.5) });
      if (f.id !== null && f.id === options.selected) {
        dot.classList.add("selected");
        dot.setAttribute("stroke-width", px(3));
      }
      dot.append(svgEl("title", {}, (f.id !== null ? "Stock " + f.id : "Unmatched stock") + " · row " + p.row
        + " · " + status(f)));
      dot.addEventListener("click", () => options.onPick(f));
      stockLayer.append(dot);
    }
    svg.append(rowLayer, stockLayer, scaleBar(vw, vh, px), northArrow(vw, px));
    return { stocks: placed.length, metresPerPixel: mpp };
  }

  function scaleBar(vw, vh, px) {
    const target = vw / 5;
    const metres = NICE_M.reduce((best, m) => (Math.abs(m - target) < Math.abs(best - target) ? m : best));
    const x = px(16), y = vh - px(16);
    const g = svgEl("g", { id: "scale-bar", "data-metres": metres, class: "scale-bar" });
    g.append(svgEl("rect", { x, y: y - px(4), width: metres, height: px(4) }),
      svgEl("text", { x, y: y - px(8), "font-size": px(12) }, metres + " m"));
    return g;
  }

  function northArrow(vw, px) {
    const x = vw - px(24), y = px(14);
    const g = svgEl("g", { class: "north" });
    g.append(svgEl("path", { d: "M" + x + " " + y + " l" + px(-6) + " " + px(16) + " l" + px(6) + " " + px(-4)
      + " l" + px(6) + " " + px(4) + " z" }), svgEl("text", { x, y: y + px(30), "font-size": px(12),
      "text-anchor": "middle" }, "N"));
    return g;
  }

  return { draw, svgEl: (svg, tag, attrs) => { NS = svg.namespaceURI; return svgEl(tag, attrs); } };
})();
