"""A finished `vinemap demo` run: recorded when a bench needs one and none is given, and re-processed."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any


def run_demo(out: Path, seed: int = 0) -> Path:
    """Run the demo into ``out`` (its progress on stderr, so a bench's stdout stays one JSON line)."""
    cmd = [sys.executable, "-m", "vinemap", "demo", "--seed", str(seed), "--serve", "0", "--out", str(out)]
    subprocess.run(cmd, check=True, stdout=sys.stderr)
    return out


def reprocess(demo: Path, scratch: Path, *, first: str = "detect", update: dict[str, Any] | None = None) -> dict[str, Any]:
    """One demo folder's passes processed again under ``scratch`` from stage ``first`` to register, with
    the demo's settings changed by ``update``; the stages before ``first`` are the demo's own (symlinked),
    the target is registered onto the reference's new map. Returns ``vinemap.demo.judge``'s summary.

    The same captures for every variant, so a comparison is not the run-to-run spread of live demos."""
    from processing.context import StageContext
    from processing.pipeline import STAGES, run_pipeline, stages_between
    from processing.publish import registered_position
    from sim.scenario import Scenario
    from vinemap import config
    from vinemap import demo as demo_mod

    uuids = demo_mod.acquisitions_by_role(demo)
    os.environ["VINEMAP_CONFIG"] = str(demo / "vinemap.toml")
    base = config.load().processing
    settings = type(base).model_validate({**base.model_dump(), **(update or {})})  # values as a config file gives them
    run = stages_between(first, "register")
    kept = list(STAGES)[: list(STAGES).index(first)]
    for role, uuid in uuids.items():  # the reference first: the target registers onto its new map
        src, work = demo / "work" / uuid, scratch / "work" / uuid
        (work / "ingest").mkdir(parents=True)
        for entry in (src / "ingest").iterdir():  # the prepared acquisition, its plan pointed at scratch
            if entry.name != "acquisition.json":
                (work / "ingest" / entry.name).symlink_to(entry.resolve())
        plan = json.loads((src / "ingest" / "acquisition.json").read_text())
        plan.update(acq_dir=str(work / "ingest"), work_dir=str(work))
        if role == "target":
            plan["reference_stocks"] = str(scratch / "work" / uuids["reference"] / "stocks" / "stocks.ply")
        (work / "ingest" / "acquisition.json").write_text(json.dumps(plan))
        for stage in kept:
            (work / stage).symlink_to((src / stage).resolve())
        run_pipeline(StageContext(acq_dir=work / "ingest", work_dir=work, settings=settings), stages=run)
    result = json.loads((scratch / "work" / uuids["target"] / "register" / "result.json").read_text())
    placed = [{"target_index": int(t["id"]), "status": t["status"], "ordinal": t["match"], "transform": t.get("transform"),
               "xyz": registered_position(t) if t.get("transform") is not None else None}
              for t in result["target"]]  # fmt: skip
    scenarios = {k: Scenario.load(demo / "sim" / f"scenario-{k}.json") for k in uuids}
    return demo_mod.judge(scratch, uuids, scenarios, placed)
