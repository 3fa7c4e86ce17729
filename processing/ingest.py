"""Turn a recorded acquisition (logbook rows + files in the data directory) into an acquisition folder.

The folder looks like one made by ``vinemap sim pass`` (``images/``, ``captures.json``, ``geo.txt``,
``camera.json``), so every stage reads the same layout whether the images came from the tractor or from
the synthetic vineyard. ``acquisition.json`` beside them says what the register stage needs: the row,
whether this acquisition is the row's reference, and where the reference's stocks are.
"""

from __future__ import annotations

import json
import logging
import shutil
import sqlite3
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from processing import rows
from processing.context import MissingInput, StageContext
from processing.geo import WGS84, GeoEntry, GeoFile, transform, utm_crs, write_geo
from processing.settings import ProcessingSettings

logger = logging.getLogger(__name__)

BANDS = ("RGB", "GRE", "RED", "REG", "NIR")


@dataclass
class Plan:
    acquisition_id: int
    uuid: str
    row: str | None
    row_assigned_by: str  # driver, track or new
    role: str  # "reference" or "target" (as processed; may differ from the driver's choice)
    acq_dir: Path  # the prepared folder
    work_dir: Path
    reference_acquisition_id: int | None
    reference_stocks: str | None  # stocks.ply of the reference acquisition
    row_margin_m: float | None
    row_needs_confirmation: bool
    gnss_grade: str

    def context(self, settings: ProcessingSettings) -> StageContext:
        return StageContext(acq_dir=self.acq_dir, work_dir=self.work_dir, settings=settings)

    @classmethod
    def load(cls, acq_dir: Path) -> Plan:
        doc = json.loads((Path(acq_dir) / "acquisition.json").read_text())
        doc["acq_dir"], doc["work_dir"] = Path(doc["acq_dir"]), Path(doc["work_dir"])
        return cls(**doc)


def work_dir_of(settings: ProcessingSettings, uuid: str) -> Path:
    return Path(settings.work_dir) / uuid


def prepare(conn: sqlite3.Connection, acquisition_id: int, data_dir: Path, settings: ProcessingSettings) -> Plan:
    """Write (or refresh) the acquisition folder under the work directory and return the plan."""
    acq = conn.execute("SELECT * FROM acquisitions WHERE id=?", (acquisition_id,)).fetchone()
    if acq is None:
        raise MissingInput(f"no acquisition {acquisition_id} in the logbook")
    work = work_dir_of(settings, acq["uuid"])
    folder = work / "ingest"
    captures = _captures(conn, acquisition_id, Path(data_dir))
    if not captures:
        raise MissingInput(f"acquisition {acquisition_id} has no capture with a downloaded RGB image")
    _link_images(folder / "images", captures)
    (folder / "captures.json").write_text(json.dumps([c["record"] for c in captures], indent=1))
    grade = _write_geo(folder / "geo.txt", captures)
    if settings.camera is not None:
        shutil.copyfile(settings.camera, folder / "camera.json")

    assignment = rows.assign(conn, acq, [(c["lon"], c["lat"]) for c in captures if c["lat"] is not None], grade)
    reference = rows.reference_of(conn, assignment.row) if assignment.row else None
    is_reference = reference is None and (acq["role"] == "reference" or grade == "rtk")
    if reference is not None and reference["id"] == acquisition_id:
        is_reference = True
    ref_stocks = None
    if reference is not None and not is_reference:
        ref_uuid = conn.execute("SELECT uuid FROM acquisitions WHERE id=?", (reference["id"],)).fetchone()[0]
        ref_stocks = str(work_dir_of(settings, ref_uuid) / "stocks" / "stocks.ply")
    plan = Plan(
        acquisition_id=acquisition_id,
        uuid=acq["uuid"],
        row=assignment.row,
        row_assigned_by=assignment.by,
        role="reference" if is_reference else "target",
        acq_dir=folder,
        work_dir=work,
        reference_acquisition_id=None if is_reference or reference is None else reference["id"],
        reference_stocks=ref_stocks,
        row_margin_m=assignment.margin_m,
        row_needs_confirmation=assignment.needs_confirmation,
        gnss_grade=grade,
    )
    doc: dict[str, Any] = asdict(plan)
    doc["acq_dir"], doc["work_dir"] = str(plan.acq_dir), str(plan.work_dir)
    (folder / "acquisition.json").write_text(json.dumps(doc, indent=1))
    return plan


def _captures(conn: sqlite3.Connection, acquisition_id: int, data_dir: Path) -> list[dict[str, Any]]:
    out = []
    for cap in conn.execute("SELECT * FROM captures WHERE acquisition_id=? ORDER BY seq", (acquisition_id,)):
        files = {
            r["band"]: data_dir / r["path"]
            for r in conn.execute(
                "SELECT band, path FROM images WHERE capture_id=? AND downloaded=1 AND path IS NOT NULL", (cap["id"],)
            )
        }
        if "RGB" not in files or not files["RGB"].is_file():
            logger.warning("capture %d has no downloaded RGB image: left out", cap["seq"])
            continue
        record = {
            "seq": cap["seq"],
            "time": cap["trigger_wall"],
            "rgb": files["RGB"].name,
            "bands": {b: p.name for b, p in files.items() if b != "RGB"},
            "sunshine": json.loads(cap["sunshine"]) if cap["sunshine"] else None,
            "fix_quality": cap["fix_quality"],
            "distance_m": cap["distance_m"],  # the daemon's odometry (GNSS speed): sets the model's scale
        }
        out.append({"record": record, "files": files, "lat": cap["lat"], "lon": cap["lon"], "alt": cap["alt"],
                    "quality": cap["fix_quality"], "sigma": cap["sigma_h_m"]})
    return out


def _link_images(folder: Path, captures: list[dict[str, Any]]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for cap in captures:
        for path in cap["files"].values():
            link = folder / path.name
            if link.is_symlink() or link.exists():
                if link.resolve() == path.resolve():
                    continue
                link.unlink()
            link.symlink_to(path.resolve())


def _write_geo(path: Path, captures: list[dict[str, Any]]) -> str:
    """geo.txt in the track's UTM zone; return the acquisition's GNSS grade (rtk, dgps, gps, none)."""
    placed = [c for c in captures if c["lat"] is not None and c["lon"] is not None]
    if not placed:
        raise MissingInput("no capture of this acquisition has a GNSS position")
    mid = placed[len(placed) // 2]
    crs = utm_crs(mid["lon"], mid["lat"])
    lonlatalt = np.array([[c["lon"], c["lat"], c["alt"] or 0.0] for c in placed], dtype=float)
    xyz = transform(lonlatalt, WGS84, crs)
    entries = []
    for cap, p in zip(placed, xyz, strict=True):
        h = cap["sigma"] if cap["sigma"] else rows.sigma_for_quality(cap["quality"])
        entries.append(GeoEntry(cap["record"]["rgb"], float(p[0]), float(p[1]), float(p[2]), h_acc=h, v_acc=1.5 * h))
    write_geo(path, GeoFile(crs, entries))
    qualities = [c["quality"] or 0 for c in placed]
    rtk_share = sum(q == 4 for q in qualities) / len(qualities)
    if rtk_share >= 0.9:
        return "rtk"
    if sum(q in (2, 4, 5) for q in qualities) / len(qualities) >= 0.9:
        return "dgps"
    return "gps"
