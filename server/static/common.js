// Shared by the driver's and the office's pages: the token (kept in localStorage) and API calls.
"use strict";

const VM = (() => {
  const KEY = "vinemap.token";
  let onToken = () => {};

  function token() { return localStorage.getItem(KEY) || ""; }

  function askToken(message) {
    const panel = document.getElementById("token-panel");
    document.getElementById("token-error").textContent = message || "";
    panel.classList.remove("hidden");
    document.getElementById("token-input").focus();
  }

  function setup(callback) {
    onToken = callback;
    const form = document.getElementById("token-form");
    form.addEventListener("submit", (ev) => {
      ev.preventDefault();
      const value = document.getElementById("token-input").value.trim();
      if (!value) return;
      localStorage.setItem(KEY, value);
      document.getElementById("token-input").value = "";
      document.getElementById("token-panel").classList.add("hidden");
      onToken();
    });
    document.getElementById("token-change").addEventListener("click", () => askToken(""));
    if (token()) onToken(); else askToken("");
  }

  class ApiError extends Error {
    constructor(status, message) { super(message); this.status = status; }
  }

  // fetch with the bearer token; JSON back, or an ApiError carrying the server's error message.
  async function api(path, options = {}) {
    const headers = Object.assign({ Authorization: "Bearer " + token() }, options.headers || {});
    if (options.json !== undefined) {
      headers["Content-Type"] = "application/json";
      options = Object.assign({}, options, { body: JSON.stringify(options.json) });
    }
    const res = await fetch(path, Object.assign({}, options, { headers, cache: "no-store" }));
    if (res.status === 401) askToken("That token is not accepted; enter another.");
    if (!res.ok) {
      let message = res.status + " " + res.statusText;
      try { message = (await res.json()).error.message || message; } catch (_) { /* not JSON */ }
      throw new ApiError(res.status, message);
    }
    const type = res.headers.get("content-type") || "";
    return type.includes("json") ? res.json() : res.blob();
  }

  function el(tag, attrs = {}, ...children) {
    const node = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs)) {
      if (k === "class") node.className = v; else if (k.startsWith("data-")) node.setAttribute(k, v);
      else node[k] = v;
    }
    for (const c of children) node.append(c instanceof Node ? c : document.createTextNode(String(c)));
    return node;
  }

  function when(iso) {
    if (!iso) return "";
    const d = new Date(iso);
    return isNaN(d) ? iso : d.toLocaleString();
  }

  function bytes(n) {
    const units = ["B", "kB", "MB", "GB", "TB"];
    let i = 0;
    while (n >= 1000 && i < units.length - 1) { n /= 1000; i++; }
    return n.toFixed(i ? 1 : 0) + " " + units[i];
  }

  return { token, setup, api, el, when, bytes, ApiError };
})();
