"""A synthetic pass folder entered into a real logbook and data directory as the capture daemon leaves
them (acquisition closed, captures with their interpolated fix and sunshine, five downloaded files each
with sha256), so worker tests start where the daemon ends without driving the virtual tractor."""

from __future__ import annotations

import hashlib
import json
import shutil
import uuid as uuidlib
from pathlib import Path

from logbook import Logbook, jobs
from logbook.acquisitions import AcquisitionState


def record_pass(book: Logbook, pass_dir: Path, data_dir: Path, *, row: str | None = "1", role: str = "target") -> int:
    pass_dir, data_dir = Path(pass_dir), Path(data_dir)
    captures = json.loads((pass_dir / "captures.json").read_text())
    uid = str(uuidlib.uuid4())
    acq_id = book.insert("acquisitions", {
        "uuid": uid, "row": row, "role": role, "state": AcquisitionState.CLOSED, "data_dir": uid,
        "started_at": captures[0]["time"], "stopped_at": captures[-1]["time"], "closed_at": jobs.now_iso(),
    }).result()
    (data_dir / uid).mkdir(parents=True, exist_ok=True)
    for cap in captures:
        gps = cap.get("gps") or {}
        cap_id = book.insert("captures", {
            "acquisition_id": acq_id, "seq": cap["seq"], "trigger_wall": cap["time"], "trigger_mono": float(cap["seq"]),
            "trigger_reason": "distance", "lat": gps.get("lat"), "lon": gps.get("lon"), "alt": gps.get("alt"),
            "fix_quality": gps.get("quality"), "sunshine": json.dumps(cap.get("sunshine")), "objects": 5,
            "state": "downloaded",
        }).result()
        for band, name in {"RGB": cap["rgb"], **cap["bands"]}.items():
            dest = data_dir / uid / name
            shutil.copyfile(pass_dir / "images" / name, dest)
            book.insert("images", {
                "capture_id": cap_id, "acquisition_id": acq_id, "band": band, "name": name,
                "path": f"{uid}/{name}", "size": dest.stat().st_size, "bytes_done": dest.stat().st_size,
                "sha256": hashlib.sha256(dest.read_bytes()).hexdigest(), "downloaded": 1,
                "downloaded_at": jobs.now_iso(),
            })
    book.flush()
    return acq_id
