// The driver's page: one big Start/Stop, the row number, status lights; polls /api/v1/status every second.
"use strict";

(() => {
  const $ = (id) => document.getElementById(id);
  const button = $("startstop");
  let state = "unknown";
  let busy = false;
  let timer = null;

  function setLight(name, light, detail) {
    $("light-" + name).className = "lamp " + (light || "grey");
    $("detail-" + name).textContent = detail;
  }

  function render(s) {
    state = s.daemon.state;
    const g = s.gnss;
    const gnssDetail = g.quality === null ? "no fix yet"
      : g.quality_name + (g.sats !== null ? " · " + g.sats + " sats" : "")
        + (g.sigma_h_m !== null ? " · ±" + (g.sigma_h_m * 100).toFixed(0) + " cm" : "");
    setLight("gnss", g.light, gnssDetail);
    const temps = s.camera.temperatures.filter((t) => t !== null);
    setLight("camera", s.camera.light,
      s.camera.connected === null ? "unknown" : (s.camera.connected ? "connected" : "disconnected")
        + (temps.length ? " · " + Math.max(...temps).toFixed(0) + " °C" : ""));
    setLight("disk", s.disk.light, VM.bytes(s.disk.free_bytes) + " free");
    const daemonLight = !s.daemon.reachable ? "red"
      : s.daemon.state === "error" ? "red" : s.daemon.state === "recording" ? "green" : "grey";
    const said = s.daemon.message || "";
    setLight("daemon", daemonLight, said.startsWith(s.daemon.state) ? said : s.daemon.state + (said ? " · " + said : ""));

    const recording = ["starting", "recording", "finishing"].includes(state);
    $("captures").textContent = String(s.captures);
    const prev = s.last_acquisition;
    $("last").textContent = !recording && prev
      ? "Last row " + (prev.row ?? "?") + ": " + prev.captures + " captures, " + prev.state
        + " (" + prev.images_downloaded + "/" + prev.images + " files)"
      : "";
    button.textContent = recording ? "Stop" : "Start";
    button.className = recording ? "stop" : "start";
    button.disabled = busy || !s.daemon.reachable || state === "finishing" || state === "starting";
    button.dataset.state = state;
    const rowInput = $("row");
    rowInput.disabled = recording;
    if (recording && s.acquisition && s.acquisition.row !== null) rowInput.value = s.acquisition.row;
    $("updated").textContent = "updated " + new Date().toLocaleTimeString();
  }

  async function poll() {
    clearTimeout(timer);
    try {
      render(await VM.api("/api/v1/status"));
      if (!busy) $("message").textContent = "";
    } catch (err) {
      $("message").textContent = "status: " + err.message;
      button.disabled = true;
    }
    timer = setTimeout(poll, 1000);
  }

  async function startStop() {
    if (busy) return;
    busy = true;
    button.disabled = true;
    const recording = ["starting", "recording", "finishing"].includes(state);
    try {
      if (recording) {
        await VM.api("/api/v1/acquisitions/stop", { method: "POST" });
      } else {
        const row = $("row").value.trim();
        const role = document.querySelector("input[name=role]:checked").value;
        await VM.api("/api/v1/acquisitions/start", { method: "POST", json: { row: row || null, role } });
      }
      $("message").textContent = "";
    } catch (err) {
      $("message").textContent = (recording ? "Stop" : "Start") + " failed: " + err.message;
    } finally {
      busy = false;
      poll();
    }
  }

  function stepRow(delta) {
    const input = $("row");
    const n = parseInt(input.value, 10);
    input.value = String(Math.max(1, (isNaN(n) ? 0 : n) + delta));
  }

  button.addEventListener("click", startStop);
  $("row-up").addEventListener("click", () => stepRow(1));
  $("row-down").addEventListener("click", () => stepRow(-1));
  VM.setup(poll);
})();
