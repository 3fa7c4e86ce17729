"""The virtual camera's side of a scenario: :class:`ScenarioCamera` renders each capture at the scenario time
of the wall clock and writes the truth records; :func:`make_camera` joins it to a ``VirtualSequoia``
(what ``sim://sequoia?scenario=PATH`` opens, ``sim.urls``). See ``sim.scenario`` for clocks and truth.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from sim import acquire, lighting
from sim.metadata import yaw_pitch_roll
from sim.render import Renderer
from sim.scenario import Scenario, ScenarioError, _iso, _write_bytes, read_truth
from sim.sequoia import VirtualSequoia

logger = logging.getLogger(__name__)


@dataclass
class _AtCapture(acquire.PassPlan):
    """The pass plan of one live capture: its EXIF/GPS time is the camera clock, not the planned date."""

    camera_time: dt.datetime | None = None

    def when(self, t_s: float) -> dt.datetime:
        return self.camera_time if self.camera_time is not None else super().when(t_s)


class ScenarioCamera:
    """``image_source``, ``sunshine_source`` and ``files_listener`` of a :class:`~sim.sequoia.VirtualSequoia`
    that films the scenario: each capture renders the pose at the scenario time of the wall clock.

    The renderer is built in a thread at construction; the first capture waits for it. Truth records are
    written by :meth:`on_files` (when the camera names the files); used without it (no listener wired),
    :meth:`__call__` writes them at once, without file names.
    """

    def __init__(self, scenario: Scenario, *, clock: Callable[[], dt.datetime] | None = None) -> None:
        self.scenario = scenario
        self.plan = scenario.plan()
        self.clock = clock or (lambda: dt.datetime.now(dt.UTC))
        self.truth_dir = scenario.truth_path
        for sub in ("ids", "masks"):
            (self.truth_dir / sub).mkdir(parents=True, exist_ok=True)
        self.records_path = self.truth_dir / "captures.jsonl"
        self._write_headers()
        self._next_index = _next_index(self.records_path)
        self._lock = threading.Lock()
        self._pending: dict[int, dict[str, Any]] = {}
        self._last_t: float | None = None
        self.camera: VirtualSequoia | None = None
        self.listening = False
        # a seed per scenario, so two passes with one seed still get distinct CaptureUUIDs and noise
        digest = hashlib.sha256(json.dumps([scenario.seed, scenario.start, scenario.kind, scenario.row]).encode())
        self._capture_seed = int.from_bytes(digest.digest()[:7], "little")
        self._renderer: Renderer | None = None
        self._renderer_error: BaseException | None = None
        self._ready = threading.Event()
        threading.Thread(target=self._build, name="scenario-renderer", daemon=True).start()

    # -- the three hooks --------------------------------------------------------------------------------
    def __call__(self, seq_index: int, when: dt.datetime) -> dict[str, bytes]:
        """Render the capture the camera's InitiateCapture ``seq_index`` asks for, at the wall clock's now
        (``when`` is the camera clock: it dates the files, it does not place the tractor)."""
        wall = self.clock()
        t_s = self.scenario.sim_time(wall)
        renderer = self._wait_renderer()
        started = time.monotonic()
        with self._lock:
            prev = self._last_t if self._last_t is not None and self._last_t < t_s else t_s - 1.0
            self._last_t = t_s
        # render_capture draws capture ``seq`` at plan.times[seq]; seq keys its noise and CaptureUUID
        times = np.full(seq_index + 1, prev)
        times[seq_index] = t_s
        at = _AtCapture(**{f.name: getattr(self.plan, f.name) for f in fields(acquire.PassPlan)},
                        camera_time=when)
        at.times = times
        # the camera's seq restarts with the process: the wall time keeps CaptureUUIDs and noise distinct
        at.seed = self._capture_seed ^ (int(wall.timestamp() * 1e6) & ((1 << 56) - 1))
        cap = acquire.render_capture(at, renderer, seq_index)
        files = {name.rsplit("_", 1)[1].split(".")[0]: blob for name, blob in cap["files"].items()}
        cam = cap["record"]["camera"]
        record = {
            "camera_seq": seq_index, "t_s": round(t_s, 4), "wall_time": _iso(wall), "camera_time": _iso(when),
            "uuid": cap["record"]["capture"]["uuid"], "rgb": None, "files": {},
            "center": cam["center"], "R_world_to_cam": cam["R_world_to_cam"],
            "intrinsics": self.plan.intrinsics.to_json(), "visible": sorted(cap["record"]["pixels"]),
            "pixels": {str(k): v for k, v in sorted(cap["record"]["pixels"].items())},
            "speed_mps": cam["speed_mps"], "sun_transmission": cam["sun_transmission"],
            "render_s": round(time.monotonic() - started, 3),
        }
        self._update_camera(t_s, np.asarray(cam["R_world_to_cam"]))
        pending = {"record": record, "ids": cap["ids"], "mask": cap["mask"]}
        if self.listening:
            with self._lock:
                self._pending[seq_index] = pending
        else:
            self._commit(pending, {})
        logger.debug("scenario capture %d at t=%.2f s rendered in %.2f s", seq_index, t_s, record["render_s"])
        return files

    def on_files(self, seq_index: int, names: dict[str, str]) -> None:
        """The camera stored capture ``seq_index`` under ``names`` ({band: file name}): write its truth."""
        with self._lock:
            pending = self._pending.pop(seq_index, None)
        if pending is None:
            logger.warning("scenario camera: files of capture %d without a render record", seq_index)
            return
        self._commit(pending, names)

    def sunshine(self, when: dt.datetime) -> list[int]:
        """The 8 raw sunshine values (GRE CH0, CH1, RED ..., NIR CH1) at the scenario time of now."""
        t_s = self.scenario.sim_time(self.clock())
        e_h = lighting.horizontal_irradiance(self.plan.sky, t_s, self.plan.sun_az_el[1])
        rng = np.random.default_rng([self._capture_seed, int(round(t_s * 1000)) + (1 << 40), 0x5A5])
        out: list[int] = []
        for b in acquire.BANDS:
            gain = lighting.pick_gain(lighting.E0[b] * e_h, acquire.SUNSHINE_INTEGRATION_MS)
            rec = acquire._irradiance_list(self.plan, b, t_s, t_s, gain, rng)[-1]
            out += [int(rec[1]), int(rec[2])]
        return out

    # -- internals -----------------------------------------------------------------------------------------
    def _build(self) -> None:
        try:
            self._renderer = acquire.make_renderer(self.plan)
            self.plan.intrinsics.ray_directions()  # fill the ray cache once
        except BaseException as err:  # noqa: BLE001 -- handed to the capture that waits for it
            self._renderer_error = err
        finally:
            self._ready.set()

    def _wait_renderer(self) -> Renderer:
        self._ready.wait()
        if self._renderer is None:
            raise ScenarioError(f"the scenario's renderer could not be built: {self._renderer_error}") from (
                self._renderer_error)
        return self._renderer

    def _update_camera(self, t_s: float, r: np.ndarray) -> None:
        """What the camera's own sensors say at the capture: attitude (GetAngleValues), position (GetGPSValues)."""
        if self.camera is None:
            return
        self.camera.attitude = yaw_pitch_roll(r, self.plan.north_deg)
        lat, lon, alt = self.scenario.antenna(t_s)
        self.camera.set_position(lat, lon, alt)

    def _commit(self, pending: dict[str, Any], names: dict[str, str]) -> None:
        with self._lock:
            index = self._next_index
            self._next_index += 1
            record = {"index": index, **pending["record"], "rgb": names.get("RGB"), "files": dict(names),
                      "ids": f"ids/{index:05d}.png", "mask": f"masks/{index:05d}.png"}
            _write_bytes(self.truth_dir / record["ids"], pending["ids"])
            _write_bytes(self.truth_dir / record["mask"], pending["mask"])
            with open(self.records_path, "a", encoding="utf-8") as fh:
                fh.write(json.dumps(record) + "\n")
                fh.flush()
                os.fsync(fh.fileno())

    def _write_headers(self) -> None:
        header = acquire._truth(self.plan, [])
        header["scenario"] = {**self.scenario.to_dict(), "path": str(self.scenario.path or ""),
                              "wall_start": self.scenario.start, "time_scale": self.scenario.time_scale,
                              "duration_wall_s": round(self.scenario.duration_wall_s, 3)}
        header["world"] = str(self.scenario.world_path)
        _write_bytes(self.truth_dir / "pass.json", json.dumps(header, indent=1).encode())
        _write_bytes(self.truth_dir / "camera.json", json.dumps(self.plan.intrinsics.to_json(), indent=1).encode())


_CAMERAS: dict[str, VirtualSequoia] = {}  # keeps named scenario cameras alive across the driver's reopens
_CAMERAS_LOCK = threading.Lock()


def make_camera(scenario: Scenario | str | Path, *, name: str | None = None, **kwargs: Any) -> VirtualSequoia:
    """A :class:`~sim.sequoia.VirtualSequoia` filming ``scenario`` (a Scenario or its file); ``kwargs`` go to
    VirtualSequoia (capture_latency_s, usb_mb_per_s, geotag, ...). A named camera is kept for the process's
    life (``release_camera``), so the driver's reopens find it, its files and its capture count."""
    sc = scenario if isinstance(scenario, Scenario) else Scenario.load(scenario)
    source = ScenarioCamera(sc)
    cam = VirtualSequoia(image_source=source, sunshine_source=source.sunshine, files_listener=source.on_files,
                         name=name, **kwargs)
    source.camera = cam
    source.listening = True
    cam.scenario_camera = source  # type: ignore[attr-defined]  # for tests and tools
    if name is not None:
        with _CAMERAS_LOCK:
            _CAMERAS[name] = cam
    return cam


def release_camera(name: str) -> None:
    """Forget the named scenario camera (a later URL with this id makes a fresh one)."""
    with _CAMERAS_LOCK:
        _CAMERAS.pop(name, None)


def _next_index(path: Path) -> int:
    recs = read_truth(path.parent)
    return max((int(r.get("index", -1)) for r in recs), default=-1) + 1


__all__ = ["ScenarioCamera", "make_camera", "release_camera"]
