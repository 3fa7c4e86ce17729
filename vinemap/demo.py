"""The whole mission on a machine without hardware.

A synthetic vineyard; a reference pass (RTK-grade GNSS) and, on a later date, a target pass (metric GNSS
with bias and drift, other light and canopy, a few stocks died or replanted). Each pass is recorded by the
real capture daemon (``vinemap capture run``, a subprocess) through the virtual Sequoia and the virtual GNSS
receiver, both fed by ``sim.scenario``; the real worker processes both; the real server serves them. The
virtual tractor drives slower than a real one (``time_scale``) so the CPU renderer keeps up with the
triggers: what the daemon sees is otherwise a tractor at 1.3-1.6 m/s.

At the end: where to look (URL, token, report) and how far the result is from the ground truth, measured
independently of the registration (target stocks are tied to truth stocks through the target's own camera
poses fitted to the true ones, never through the match being judged). A residual is a matched target
stock's registered position (its trunk's axis at a fixed height above the foot, ``processing.trunk``)
against the truth trunk's axis at the same height (``recon_eval.truth_position``; a stock placed by its
centroid, without trunk points, against the centroid of its truth surface seen in >= 2 of the pass's images).
``trunks`` in the summary: the trunk cylinders' diameters against the truth's (both passes), and their axes
as positions (registered onto the map) against the truth axis at the same height above the foot.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import logging
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

ROW = "1"
SPACING_M = 0.5
Say = Callable[[str], None]


@dataclass
class DemoOptions:
    out: Path
    seed: int = 0
    length_m: float = 10.0
    width: int = 960
    height: int = 720
    port: int = 0  # 0: a free port
    serve_s: float = 0.0  # keep serving this long at the end (inf: until Ctrl-C)
    progress: bool = True
    rolling_shutter: bool = True  # the virtual RGB's rolling shutter (the real camera's); False: global


@dataclass
class DemoResult:
    summary: dict[str, Any] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)


def run(opts: DemoOptions, say: Say = print) -> DemoResult:
    from sim.world import World, WorldParams, generate_world, mutate

    t_all = time.monotonic()
    result = DemoResult()
    out = opts.out.resolve()
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)

    t0 = time.monotonic()
    world = generate_world(WorldParams(seed=opts.seed, rows=2, length_m=opts.length_m))
    ref_world = world.save(out / "sim" / "world-reference.json")
    tgt_world = mutate(World.load(ref_world), date="2026-07-02", seed=opts.seed + 1).save(out / "sim" / "world-target.json")
    say(f"synthetic vineyard: {len(world.stocks)} stocks in {len(world.rows)} rows of {opts.length_m:.0f} m -> {out / 'sim'}")
    token = secrets.token_urlsafe(24)
    render_s, live_s = _capture_seconds(ref_world, opts)
    handler = signal.getsignal(signal.SIGTERM)
    if callable(handler):  # pycolmap's logging (glog) took SIGTERM over on its first use: give it back
        signal.signal(signal.SIGTERM, handler)
    result.seconds["setup"] = time.monotonic() - t0
    say(f"a capture takes {render_s:.1f} s to render at {opts.width}x{opts.height} and {live_s:.1f} s to process live")

    config = out / "vinemap.toml"
    os.environ["VINEMAP_CONFIG"] = str(config)  # this process's worker reads the demo's config too
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    scenarios = {}
    for kind, world_path in (("reference", ref_world), ("target", tgt_world)):
        t0 = time.monotonic()
        scenario = _scenario(kind, world_path, opts, render_s + live_s, out)
        scenarios[kind] = scenario
        _write_config(config, out, scenario, token)
        say(f"{kind} pass: the virtual tractor drives row {ROW} ({scenario.duration_wall_s:.0f} s at "
            f"time scale {scenario.time_scale:.2f}); the capture daemon records it")
        _record_pass(scenario, kind, out, env, opts.progress, say)
        result.seconds[f"capture_{kind}"] = time.monotonic() - t0

    t0 = time.monotonic()
    say("processing both acquisitions (detect, sfm, georef, dense, stocks, register, reflectance, publish)")
    states = _process(out, opts.progress, say)
    result.seconds["processing"] = time.monotonic() - t0
    if any(s != "done" for s in states.values()):
        raise RuntimeError(f"processing failed: {states}; see the jobs table in {out / 'logbook.sqlite'}")

    t0 = time.monotonic()
    port = opts.port or _free_port()
    with _serving(env, port) as base:
        geojson = _get(f"{base}/api/v1/rows/{ROW}/stocks", token)
        result.seconds["serve"] = time.monotonic() - t0
        result.summary = evaluate(out, scenarios)
        result.summary["served_stocks"] = len(geojson.get("features", []))
        result.seconds["total"] = time.monotonic() - t_all
        driving = sum(s.duration_s for s in scenarios.values())
        result.summary["rtf"] = round(result.seconds["processing"] / driving, 3)
        target_uuid = _acquisition_uuids(out)[-1]
        report = out / "work" / target_uuid / "publish" / "report.html"
        say("")
        say(f"office page: {base}/office   driver page: {base}/driver")
        say(f"API token (admin): {token}")
        say(f"target report: {report}")
        say(f"stocks GeoJSON: {base}/api/v1/rows/{ROW}/stocks (Authorization: Bearer <token>)")
        s = result.summary
        say(f"stocks in truth {s['stocks_truth']}, found {s['stocks_found']}, identities correct "
            f"{100 * s['identity_correct_rate']:.1f} %, residual median {100 * s['residual_median_m']:.1f} cm "
            f"({100 * s['residual_horizontal_median_m']:.1f} cm horizontally), p95 {100 * s['residual_p95_m']:.1f} cm, RTF {s['rtf']:.2f}")
        if opts.serve_s > 0:
            say(f"serving for {'ever (Ctrl-C to stop)' if opts.serve_s == float('inf') else f'{opts.serve_s:.0f} s'}")
            with contextlib.suppress(KeyboardInterrupt):
                threading.Event().wait(None if opts.serve_s == float("inf") else opts.serve_s)
    result.summary["seconds"] = {k: round(v, 1) for k, v in result.seconds.items()}
    return result


# -- set-up ---------------------------------------------------------------------------------------------
def _capture_seconds(world: Path, opts: DemoOptions) -> tuple[float, float]:
    """Seconds one capture takes here: to render (scene built first, then one timed capture: the RGB,
    each band through its own lens, the files encoded), and to process live (its features and, with
    ``live_detect``, its stock masks: the worker does both while the row is driven)."""
    import tempfile

    from processing.settings import ProcessingSettings
    from processing.stages.detect import Detector, read_rgb
    from processing.stages.sfm import SfmOptions, extract
    from sim.acquire import render_capture
    from sim.scenario import Scenario

    sc = Scenario.new(world, ROW, "reference", seed=opts.seed, width=opts.width, height=opts.height)
    renderer = sc.renderer()
    plan = sc.plan()
    t0 = time.monotonic()
    capture = render_capture(plan, renderer, len(plan.times) // 2)  # mid-row, stocks in view
    render_s = time.monotonic() - t0
    settings = ProcessingSettings()  # type: ignore[call-arg]
    detector = Detector(settings.model, threads=1) if settings.live_detect else None
    with tempfile.TemporaryDirectory(prefix="vinemap-demo-") as tmp:
        image = Path(tmp) / capture["rgb_name"]
        image.write_bytes(capture["files"][capture["rgb_name"]])
        t0 = time.monotonic()
        extract(image, SfmOptions.from_settings(settings))
        if detector is not None:
            rgb, size = read_rgb(image, detector.decode_size)
            detector.detect([rgb], [size], labels=False)
        live_s = time.monotonic() - t0
    return render_s, live_s


def _scenario(kind: str, world: Path, opts: DemoOptions, capture_s: float, out: Path) -> Any:
    from sim.acquire import DEFAULTS
    from sim.scenario import Scenario, write_calibration

    cruise = float(DEFAULTS[kind]["cruise_mps"])
    # a trigger every SPACING_M must leave twice the time a capture takes, rendered and processed live: a
    # capture taken late is a long step, and a few in a row split the row's model (measured: four steps of
    # 0.75-0.8 m in a demo run whose budget counted the render alone)
    scale = min(1.0, SPACING_M / (cruise * 2.0 * max(capture_s, 0.05)))
    seed = opts.seed * 10 + (1 if kind == "target" else 0)
    sc = Scenario.new(world, ROW, kind, seed=seed, start_in_s=20.0, width=opts.width, height=opts.height,
                      time_scale=scale, truth=f"truth-{kind}",
                      options={} if opts.rolling_shutter else {"rolling_shutter_s": 0.0})
    sc.save(out / "sim" / f"scenario-{kind}.json")
    write_calibration(sc, out / "sim" / "camera.json")
    return sc


def _write_config(path: Path, out: Path, scenario: Any, token: str) -> None:
    import hashlib

    from vinemap.commands.serve import _toml_str

    scale = scenario.time_scale
    text = f"""# written by vinemap demo
root = {_toml_str(str(out))}

[gnss]
port = {_toml_str(scenario.gnss_url())}

[camera]
url = {_toml_str(scenario.camera_url())}
timeout_s = 120.0

[capture]
trigger_distance_m = {SPACING_M}
standstill_mps = {0.15 * scale:.4f}
min_interval_s = 0.2
capture_timeout_s = 120.0
socket = {_toml_str(str(out / "capture.sock"))}

[processing]
camera = {_toml_str(str(out / "sim" / "camera.json"))}
poll_s = 0.5

[server]
host = "127.0.0.1"

[[server.tokens]]
name = "demo"
role = "admin"
sha256 = "{hashlib.sha256(token.encode()).hexdigest()}"
"""
    path.write_text(text)


# -- capture ----------------------------------------------------------------------------------------------
def _record_pass(scenario: Any, kind: str, out: Path, env: dict[str, str], progress: bool, say: Say) -> None:
    from capture.control import ControlClient, ControlError
    from capture.machine import State

    log = (out / f"capture-{kind}.log").open("w")
    daemon = subprocess.Popen([sys.executable, "-m", "vinemap", "-v", "capture", "run"], env=env,
                              stdout=log, stderr=subprocess.STDOUT)
    client = ControlClient(out / "capture.sock", timeout=30.0)
    try:
        _wait(lambda: _ready(client), 120.0, f"the capture daemon did not come up (see {log.name})", daemon)
        client.start(row=ROW, role=kind)
        end = scenario.end_time
        with _bar(progress, f"{kind} captures") as bar:
            while dt.datetime.now(dt.UTC) < end + dt.timedelta(seconds=1.0):
                if daemon.poll() is not None:
                    raise RuntimeError(f"the capture daemon exited ({daemon.returncode}); see {log.name}")
                status = client.status()
                acq = status.get("acquisition") or {}
                bar(acq.get("captures", 0), status.get("status", ""))
                time.sleep(0.5)  # a display refresh, not a wait for an event
        client.request("stop", wait_s=300.0)
        _wait(lambda: (client.status().get("state") == State.IDLE), 300.0, "the daemon did not close the acquisition", daemon)
        status = client.status()
        say(f"  {kind}: {(status.get('last_acquisition') or status.get('acquisition') or {}).get('captures', '?')} captures recorded")
    except ControlError as err:
        raise RuntimeError(f"capture daemon: {err} (see {out / log.name})") from err
    finally:
        daemon.send_signal(signal.SIGTERM)
        try:
            daemon.wait(30)
        except subprocess.TimeoutExpired:
            daemon.kill()
        log.close()


def _ready(client: Any) -> bool:
    from capture.control import ControlError

    try:
        return client.status().get("state") == "idle"
    except ControlError:
        return False


# -- processing and serving ---------------------------------------------------------------------------
def _process(out: Path, progress: bool, say: Say) -> dict[int, str]:
    from logbook import open_database
    from processing.dask_cluster import process_pending
    from processing.worker import WorkerConfig
    from vinemap import config as cfg

    c = cfg.load()
    wc = WorkerConfig(logbook=c.logbook.path, data_dir=c.capture.data_dir, settings=c.processing)
    states: dict[int, str] = {}
    done = threading.Event()

    def work() -> None:
        try:
            states.update(process_pending(wc, on_job=lambda j, s: None))
        finally:
            done.set()

    threading.Thread(target=work, name="demo-worker", daemon=True).start()
    with _bar(progress, "processing") as bar:
        while not done.wait(0.5):
            db = open_database(c.logbook.path, readonly=True)
            rows = db.execute("SELECT id, stage, progress, message FROM jobs ORDER BY id").fetchall()
            db.conn.close()
            if rows:
                total = sum((r[2] or 0.0) for r in rows) / len(rows)
                running = [r for r in rows if r[1]]
                msg = f"job {running[-1][0]} {running[-1][3] or ''}" if running else ""
                bar(int(total * 100), msg[:60])
    return states


@contextlib.contextmanager
def _serving(env: dict[str, str], port: int) -> Iterator[str]:
    log_path = Path(env["VINEMAP_CONFIG"]).parent / "server.log"
    with log_path.open("w") as log:
        server = subprocess.Popen([sys.executable, "-m", "vinemap", "serve", "--port", str(port)], env=env,
                                  stdout=log, stderr=subprocess.STDOUT)
        base = f"http://127.0.0.1:{port}"
        try:
            _wait(lambda: _healthy(base), 60.0, f"the server did not come up (see {log_path})", server)
            yield base
        finally:
            server.send_signal(signal.SIGTERM)
            try:
                server.wait(20)
            except subprocess.TimeoutExpired:
                server.kill()


def _healthy(base: str) -> bool:
    import httpx

    try:
        return httpx.get(f"{base}/api/v1/health", timeout=2.0).status_code == 200
    except httpx.HTTPError:
        return False


def _get(url: str, token: str) -> dict[str, Any]:
    import httpx

    r = httpx.get(url, headers={"Authorization": f"Bearer {token}"}, timeout=30.0)
    r.raise_for_status()
    return r.json()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait(cond: Callable[[], bool], timeout: float, message: str, proc: subprocess.Popen | None = None) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"{message}: process exited with {proc.returncode}")
        if time.monotonic() > deadline:
            raise RuntimeError(message)
        time.sleep(0.2)  # polling another process's state: there is no event to wait on


@contextlib.contextmanager
def _bar(enabled: bool, desc: str) -> Iterator[Callable[[int, str], None]]:
    from tqdm import tqdm

    with tqdm(desc=desc, disable=not enabled, unit="", file=sys.stderr, dynamic_ncols=True) as bar:

        def update(n: int, msg: str) -> None:
            bar.n = n
            bar.set_postfix_str(msg, refresh=False)
            bar.refresh()

        yield update


def _acquisition_uuids(out: Path) -> list[str]:
    from logbook import open_database

    db = open_database(out / "logbook.sqlite", readonly=True)
    try:
        return [r[0] for r in db.execute("SELECT uuid FROM acquisitions ORDER BY id")]
    finally:
        db.conn.close()


# -- evaluation against the ground truth -----------------------------------------------------------------
def evaluate(out: Path, scenarios: dict[str, Any]) -> dict[str, Any]:
    """Identity and position of the target's stocks against the truth of the synthetic vineyard."""
    from logbook import open_database

    db = open_database(out / "logbook.sqlite", readonly=True)
    acqs = {r["role"]: dict(r) for r in db.execute("SELECT * FROM acquisitions ORDER BY id")}
    obs = [dict(r) for r in db.execute(
        "SELECT o.*, s.ordinal FROM stock_observations o LEFT JOIN stocks s ON s.id=o.stock_id "
        "WHERE o.acquisition_id=? AND o.target_index IS NOT NULL", (acqs["target"]["id"],))]
    db.conn.close()
    placed = [{**o, "xyz": None if o["x"] is None else (o["x"], o["y"], o["z"])} for o in obs]
    return judge(out, {k: acqs[k]["uuid"] for k in ("reference", "target")}, scenarios, placed)


def acquisitions_by_role(out: Path) -> dict[str, str]:
    """Role (reference, target) -> acquisition uuid of a finished demo folder."""
    from logbook import open_database

    db = open_database(out / "logbook.sqlite", readonly=True)
    try:
        return {str(r["role"]): str(r["uuid"]) for r in db.execute("SELECT role, uuid FROM acquisitions ORDER BY id")}
    finally:
        db.conn.close()


def judge(out: Path, uuids: dict[str, str], scenarios: dict[str, Any], placed: list[dict[str, Any]]) -> dict[str, Any]:
    """``placed``: the target's stocks as registered (``target_index``, ``status``, ``ordinal`` of the
    matched reference stock, ``xyz`` on the map), judged against the truth; ``out / "work" / uuid`` holds
    each pass's ``georef`` and ``stocks`` stages. ``residuals_m`` maps truth id -> residual (3D distance
    to the truth of the stock's position, ``recon_eval.truth_position``), ``offsets_m`` truth id -> [dx, dy,
    dz] of the same (map - truth): on the map a stock is a point (x, y), so the horizontal median is
    reported beside the 3D one."""
    from processing import recon_eval as ev

    truth = {}
    for kind, sc in scenarios.items():
        world = ev.load_world(sc.world_path)
        stocks = ev.truth_stocks(world, ROW)
        records = _truth_records(sc)
        centres = np.array([r["center"] for r in records.values()])
        facing = ev.lane_direction(stocks, centres)
        truth[kind] = (stocks, ev.truth_centroids(stocks, facing, seen=_seen(sc, stocks, records)), records)
    # each pass's stocks tied to truth stocks through its own camera poses (fitted to the true ones)
    tied = {kind: _tie(out, uuids[kind], *truth[kind]) for kind in ("reference", "target")}
    ref_truth = tied["reference"]  # reference stock index (ordinal) -> truth id
    tgt_truth = tied["target"]
    ref_truth_ids = set(ref_truth.values())
    correct = judged = 0
    offsets = {}  # truth id -> map - truth
    centroids = truth["target"][1]
    by_truth_id = {s.id: s for s in truth["target"][0]}
    entries = {int(s["id"]): s for s in json.loads((out / "work" / uuids["target"] / "stocks" / "stocks.json").read_text())["stocks"]}
    for o in placed:
        t_id = tgt_truth.get(o["target_index"])
        if t_id is None:
            continue  # a target stock no truth stock explains (a fragment, a false stock)
        judged += 1
        if o["status"] in ("matched", "fragment") and o["ordinal"] is not None:  # a fragment: a piece of it
            ok = ref_truth.get(o["ordinal"]) == t_id
        else:
            ok = t_id not in ref_truth_ids  # "new" is right only for a stock the reference never had
        correct += ok
        if o["status"] == "matched" and ok and o["xyz"] is not None:
            at = ev.truth_position(by_truth_id[t_id], entries.get(o["target_index"], {}), centroids.visible[t_id])
            offsets[t_id] = np.asarray(o["xyz"], float) - at
    visible = {i for r in truth["target"][2].values() for i in r.get("visible", [])}
    off = np.array(list(offsets.values())) if offsets else np.full((1, 3), np.nan)
    res, flat = np.linalg.norm(off, axis=1), np.linalg.norm(off[:, :2], axis=1)
    return {
        "stocks_truth": len([s for s in truth["target"][0] if s.id in visible]),
        "stocks_found": len(placed),
        "identity_correct_rate": round(correct / judged, 4) if judged else 0.0,
        "identities_judged": judged,
        "residual_median_m": round(float(np.nanmedian(res)), 4),
        "residual_p95_m": round(float(np.nanpercentile(res, 95)), 4),
        "residual_horizontal_median_m": round(float(np.nanmedian(flat)), 4),
        "residuals_m": {int(k): round(float(np.linalg.norm(v)), 4) for k, v in sorted(offsets.items())},
        "offsets_m": {int(k): [round(float(x), 4) for x in v] for k, v in sorted(offsets.items())},
        "trunks": _trunks(out, uuids, {k: v[0] for k, v in truth.items()}, tied, placed, offsets),
    }


def _trunks(out: Path, uuids: dict[str, str], stocks: dict[str, list], tied: dict[str, dict[int, int]],
            placed: list[dict[str, Any]], judged: dict[int, Any]) -> dict[str, Any]:
    """The trunk cylinders (``processing.trunk``) against the truth: diameter errors of every stock of both
    passes tied to a truth stock, and the axis as a position: each judged target stock's fitted axis point
    registered onto the map (by its transform) against the truth axis at the same height above the foot."""
    from processing import recon_eval as ev
    from processing.publish import registered_position

    d_err, axis_res = [], {}
    fits: dict[str, dict[int, dict[str, Any]]] = {}
    for kind in ("reference", "target"):
        doc = json.loads((out / "work" / uuids[kind] / "stocks" / "stocks.json").read_text())
        fits[kind] = {int(s["id"]): s["trunk"] for s in doc["stocks"] if s.get("trunk")}
        by_id = {s.id: s for s in stocks[kind]}
        for sid, t_id in tied[kind].items():
            if sid in fits[kind]:
                f = fits[kind][sid]
                d_err.append(abs(f["diameter_m"] - ev.truth_trunk(by_id[t_id], f["height_m"], tuple(f["band_m"]))[1]))
    by_id = {s.id: s for s in stocks["target"]}
    for o in placed:
        tid = tied["target"].get(o["target_index"])
        fit = fits["target"].get(o["target_index"])
        if tid is None or tid not in judged or fit is None or not o.get("transform"):
            continue
        transform = json.loads(o["transform"]) if isinstance(o["transform"], str) else o["transform"]
        xyz = registered_position({"centroid": fit["axis_point"], "transform": transform})
        axis_res[tid] = np.asarray(xyz) - ev.truth_trunk(by_id[tid], fit["height_m"])[0]
    off = np.array(list(axis_res.values())) if axis_res else np.full((1, 3), np.nan)
    d = np.array(d_err) if d_err else np.array([np.nan])
    return {
        "fitted": {k: len(v) for k, v in fits.items()},
        "diameters_judged": len(d_err),
        "diameter_abs_err_median_m": round(float(np.nanmedian(d)), 4),
        "diameter_abs_err_p95_m": round(float(np.nanpercentile(d, 95)), 4),
        "axis_residuals_judged": len(axis_res),
        "axis_residual_median_m": round(float(np.nanmedian(np.linalg.norm(off, axis=1))), 4),
        "axis_residual_p95_m": round(float(np.nanpercentile(np.linalg.norm(off, axis=1), 95)), 4),
        "axis_residual_horizontal_median_m": round(float(np.nanmedian(np.linalg.norm(off[:, :2], axis=1))), 4),
    }


def _truth_records(sc: Any) -> dict[str, dict[str, Any]]:
    from sim.scenario import read_truth

    return {r["rgb"]: r for r in read_truth(sc.truth_path) if r.get("rgb")}


def _seen(sc: Any, stocks: list, records: dict[str, dict[str, Any]]) -> dict[int, np.ndarray]:
    """Per truth stock, its surface seen in >= 2 of the pass's images (the renderer's id buffers), so a
    stock is judged by the part of it the pass could reconstruct, as ``bench/reconstruct.py`` does."""
    from processing import recon_eval as ev
    from sim.acquire import row_pose_arrays

    cams = [{"name": r["ids"].removesuffix(".png"), "center": r["center"], "R_world_to_cam": r["R_world_to_cam"],
             "t_s": r["t_s"]} for r in records.values() if r.get("ids")]  # fmt: skip
    if not cams:
        return {}
    intrinsics = next(iter(records.values()))["intrinsics"]
    plan = sc.plan()
    if plan.options.rolling_shutter_s > 0:  # the ids were read row by row: each row from its own pose
        for c in cams:
            c["row_poses"] = row_pose_arrays(plan.drive, float(c["t_s"]), plan.options.rolling_shutter_s, int(intrinsics["height"]))
    return ev.seen_surfaces(stocks, {"cameras": cams}, intrinsics, sc.truth_path)


def _tie(out: Path, uuid: str, stocks: list, centroids: Any, records: dict[str, dict[str, Any]]) -> dict[int, int]:
    """Stock index of a pass -> truth stock id: its centroids moved by the rigid fit of the pass's cameras
    (attitudes and centres, ``recon_eval.pose_fit``) onto the true ones, then matched one-to-one to the
    truth's visible centroids (within 25 cm)."""
    import pycolmap

    from processing import recon_eval as ev

    work = out / "work" / uuid
    cams = json.loads((work / "georef" / "cameras.json").read_text())["cameras"]
    model = pycolmap.Reconstruction(str(work / "georef" / "model"))
    attitude = {im.name: im.cam_from_world().rotation.matrix() for im in model.images.values() if im.has_pose}
    pairs = [(c["center"], records[c["name"]]["center"], attitude[c["name"]], records[c["name"]]["R_world_to_cam"])
             for c in cams if c.get("center") and c["name"] in records and c["name"] in attitude]  # fmt: skip
    src, dst, src_R, dst_R = (np.array(x, float) for x in zip(*pairs, strict=True))
    R, t = ev.pose_fit(src_R, src, dst_R, dst)
    stocks_json = json.loads((work / "stocks" / "stocks.json").read_text())
    preds = []
    for s in stocks_json["stocks"]:
        c = np.asarray(s["centroid"], float) @ R.T + t
        preds.append({**s, "centroid": c.tolist()})
    score = ev.score_stocks(preds, centroids, [s.id for s in stocks])
    return {int(preds[i]["id"]): int(t_id) for i, t_id in score.matched.items()}
