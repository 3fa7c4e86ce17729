"""The reconstruction chain end to end: a small synthetic pass (``small_pass``, conftest), the CLI, real photos."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from processing import geo, recon_eval
from processing.calibration import Calibration, write_calibration
from processing.context import StageContext, StageError
from processing.plyio import read_ply
from processing.reconstruct import LiveRow, process_acquisition
from processing.settings import ProcessingSettings


def _truth_centroids(acq: Path) -> tuple[recon_eval.TruthCentroids, list[int]]:
    truth = json.loads((acq / "truth.json").read_text())
    row = recon_eval.truth_stocks(recon_eval.load_world(acq / "world.json"), truth["row"])
    seen = recon_eval.seen_surfaces(row, truth, json.loads((acq / "camera.json").read_text()), acq / "ids")
    centres = np.array([c["center"] for c in truth["cameras"]])
    return recon_eval.truth_centroids(row, recon_eval.lane_direction(row, centres), seen=seen), [s.id for s in row]


def test_acquisition_to_ordered_stocks(small_pass: Path, tmp_path: Path) -> None:
    work = tmp_path / "work"
    result = process_acquisition(small_pass, work, masks=small_pass / "masks")
    cams = json.loads((work / "georef" / "cameras.json").read_text())
    assert cams["registered"] == cams["images"] == 12 and cams["georeferenced"] and cams["crs"] == "EPSG:32632"
    assert cams["levelling"]["method"] == "imu" and "travelled_m" in cams["fit"]
    assert (work / "sfm" / "geo.txt").is_file()  # written from gnss.nmea at the capture times
    doc = json.loads(result.stocks_json.read_text())
    tc, ids = _truth_centroids(small_pass)
    score = recon_eval.score_stocks(doc["stocks"], tc, ids)
    assert score.recall == 1.0 and score.precision == 1.0, score.summary()
    assert max(score.errors_m) < 0.06, score.summary()
    assert [s["id"] for s in doc["stocks"]] == [1, 2, 3, 4]
    along = [s["along_m"] for s in doc["stocks"]]
    assert along == sorted(along)
    for s in doc["stocks"]:
        assert 0.3 < s["height_m"] < 1.3 and s["axis"][2] > 0.5 and s["points"] > 500
    ply = read_ply(work / "stocks" / "stocks.ply")
    assert ply.stock_id is not None and set(np.unique(ply.stock_id)) == {1, 2, 3, 4} and ply.points[:, 1].min() > 5e6  # UTM, double
    # resumable: a second run does no stage again
    stamps = {p: p.stat().st_mtime_ns for p in work.rglob("*.json")}
    again = process_acquisition(small_pass, work, masks=small_pass / "masks")
    assert {p: p.stat().st_mtime_ns for p in work.rglob("*.json")} == stamps
    assert again.stocks_json == result.stocks_json


def test_live_row_then_mapping(small_pass: Path, tmp_path: Path) -> None:
    """Features extracted and matched as the images arrive; the sfm stage then only adds priors and maps."""
    work = tmp_path / "work"
    caps = geo.read_captures(small_pass / "captures.json")
    with LiveRow(work, camera=small_pass / "camera.json") as row:
        for c in caps:
            row.add(small_pass / "images" / c["rgb"])
        row.finish()
        assert row.images == 12
    from processing.stages import sfm

    out = sfm.run(StageContext(acq_dir=small_pass, work_dir=work))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["registered"] == 12 and summary["priors"] == 12
    assert summary["seconds"]["match"] < 1e-3  # nothing left to match: the live row did it


def test_a_live_row_cut_short_is_continued_by_the_sfm_stage(small_pass: Path, tmp_path: Path) -> None:
    """The live row stops after half the images (the row closed, the worker restarted): the sfm stage adds
    the rest and matches the first of them with the last stored ones, so the chain does not break."""
    import pycolmap

    from processing.stages import sfm

    work = tmp_path / "work"
    caps = geo.read_captures(small_pass / "captures.json")
    with LiveRow(work, camera=small_pass / "camera.json") as row:
        for c in caps[:6]:
            row.add(small_pass / "images" / c["rgb"])
    out = sfm.run(StageContext(acq_dir=small_pass, work_dir=work))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["registered"] == 12
    db = pycolmap.Database.open(str(out / "database.db"))
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        assert len(db.read_two_view_geometry(ids[caps[5]["rgb"]], ids[caps[6]["rgb"]]).inlier_matches) >= 15
    finally:
        db.close()


def test_cli_reconstruct_folder(small_pass: Path, tmp_path: Path) -> None:
    from vinemap.cli import main

    images = tmp_path / "photos"
    shutil.copytree(small_pass / "images", images, ignore=shutil.ignore_patterns("*.TIF"))
    g = geo.write_geo(tmp_path / "geo.txt", geo.geo_from_acquisition(small_pass))
    out = tmp_path / "out"
    args = ["reconstruct", str(images), "--geo", str(g), "--masks", str(small_pass / "masks"),
            "--camera", str(small_pass / "camera.json"), "--out", str(out), "-q"]
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 0, r.output
    summary = json.loads(r.output.strip().splitlines()[-1])
    assert summary["stocks"] == 4 and summary["registered"] == 12
    assert (out / "model" / "images.bin").is_file() and (out / "stocks.ply").is_file()
    cams = json.loads((out / "cameras.json").read_text())
    truth = {c["name"]: np.array(c["center"]) for c in json.loads((small_pass / "truth.json").read_text())["cameras"]}
    err = [np.linalg.norm(np.array(c["center"]) - truth[c["name"]]) for c in cams["cameras"]]
    assert np.median(err) < 0.05  # RTK priors: centimetres, in the geo.txt CRS
    stocks = json.loads((out / "stocks.json").read_text())
    assert stocks["crs"] == "EPSG:32632" and len(stocks["stocks"]) == 4


def test_bad_inputs_are_clear_errors(small_pass: Path, tmp_path: Path) -> None:
    from vinemap.cli import main

    g = tmp_path / "geo.txt"
    g.write_text("EPSG:32632\nsomeone_else.jpg 322400 5189800 480\n")
    r = CliRunner().invoke(main, ["reconstruct", str(small_pass / "images"), "--geo", str(g), "--out", str(tmp_path / "o"), "-q"])
    assert r.exit_code != 0 and "none of the 12 images is named" in r.output
    bad = tmp_path / "cam.json"
    bad.write_text('{"model": "PINHOLE", "width": 640}')
    r = CliRunner().invoke(main, ["reconstruct", str(small_pass / "images"), "--geo", str(g), "--camera", str(bad), "--out", str(tmp_path / "o"), "-q"])
    assert r.exit_code != 0 and "needs model, width, height, params" in r.output
    with pytest.raises(StageError, match="not an acquisition folder"):
        process_acquisition(tmp_path, tmp_path / "w")


def test_sceaux_castle_registers(fixtures: Path, tmp_path: Path) -> None:
    """Real photographs (openMVG's Sceaux castle): at least 10 of the 11 images posed with their K."""
    from processing.stages import sfm

    folder = fixtures / "sceaux_castle" / "images"
    K = np.loadtxt(folder / "K.txt")
    cal = write_calibration(tmp_path / "cam.json", Calibration("PINHOLE", 2832, 2128, (K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5)))
    ctx = StageContext(acq_dir=tmp_path, work_dir=tmp_path / "work", images_dir=folder, camera_path=cal,
                       settings=ProcessingSettings())  # type: ignore[call-arg]
    out = sfm.run(ctx)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["images"] == 11 and summary["registered"] >= 10, summary
    assert summary["mean_reprojection_px"] < 2.5


def test_ground_control_points_fix_a_metre_off_track(small_pass: Path, tmp_path: Path) -> None:
    """Positions 2.2 m off (a metric receiver) plus four ground control points (on two posts, 0.1 and 0.9 m
    up): the georeferenced cameras land within centimetres of the truth (8 mm with RTK positions; here the
    cameras sit 1.5 m in front of the only four points that hold them)."""
    import cv2

    from processing.stages import georef, sfm

    truth = json.loads((small_pass / "truth.json").read_text())
    world = recon_eval.load_world(small_pass / "world.json")
    cam = json.loads((small_pass / "camera.json").read_text())
    fx, fy, cx, cy, *dist = cam["params"]
    K = np.array([[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1]])
    posts = [p for p in world["posts"] if p["row"] == truth["row"]][:2]
    points = [np.array(p["base"]) + [0, 0, dz] for p in posts for dz in (0.1, 0.9)]
    lines = ["EPSG:32632"]
    for k, X in enumerate(points):
        for c in truth["cameras"]:
            R, C = np.array(c["R_world_to_cam"]), np.array(c["center"])
            xc = R @ (X - C)
            if xc[2] <= 0.3:
                continue
            uv, _ = cv2.projectPoints(X[None], cv2.Rodrigues(R)[0], -R @ C, K, np.array(dist))
            u, v = uv.ravel() + 0.5  # to the COLMAP/ODM pixel convention
            if 0 <= u < cam["width"] and 0 <= v < cam["height"]:
                lines.append(f"{X[0]:.4f} {X[1]:.4f} {X[2]:.4f} {u:.2f} {v:.2f} {c['name']} gcp{k}")
    (tmp_path / "gcp_list.txt").write_text("\n".join(lines) + "\n")
    g = geo.geo_from_acquisition(small_pass)
    g.entries = [geo.GeoEntry(e.name, e.x + 1.5, e.y - 1.3, e.z + 0.8, h_acc=2.0, v_acc=3.0) for e in g.entries]
    geo.write_geo(tmp_path / "geo.txt", g)
    ctx = StageContext(acq_dir=small_pass, work_dir=tmp_path / "w", geo_path=tmp_path / "geo.txt",
                       gcp_path=tmp_path / "gcp_list.txt", images_dir=small_pass / "images",
                       camera_path=small_pass / "camera.json")
    sfm.run(ctx)
    out = georef.run(ctx)
    cams = json.loads((out / "cameras.json").read_text())
    assert cams["fit"]["observations"]["gcp"] == 4
    tc = {c["name"]: np.array(c["center"]) for c in truth["cameras"]}
    err = [np.linalg.norm(np.array(c["center"]) - tc[c["name"]]) for c in cams["cameras"]]
    assert np.median(err) < 0.08, np.median(err)
    sim = georef.Similarity.from_json(cams["transform_model_to_local"])
    frame = sfm.read_frame(tmp_path / "w" / "sfm")
    assert frame is not None
    for o in georef.triangulate_gcps(sfm.read_model(tmp_path / "w" / "sfm"), geo.read_gcp(tmp_path / "gcp_list.txt"), frame):
        assert np.linalg.norm(sim.apply(o.model)[0] - o.world) < 0.025


def test_the_same_input_gives_the_same_georeference(small_pass: Path, tmp_path: Path) -> None:
    """Two runs of sfm + georef on the same images and positions: the same cameras to the last bit (the
    mapper runs on one thread; measured on the 11 real castle photographs by bench/reconstruct_repeat.py)."""
    from processing.stages import georef, sfm

    runs = []
    for k in range(2):
        ctx = StageContext(acq_dir=small_pass, work_dir=tmp_path / f"run{k}", images_dir=small_pass / "images",
                           camera_path=small_pass / "camera.json")
        sfm.run(ctx)
        runs.append(json.loads((georef.run(ctx) / "cameras.json").read_text()))
    a, b = ({c["name"]: c["center_local"] for c in r["cameras"]} for r in runs)
    assert len(a) == 12 and a == b
    assert runs[0]["transform_model_to_local"] == runs[1]["transform_model_to_local"]


def test_a_row_split_in_two_models_is_joined(small_pass: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """No image of the row's first half matches one of its second (a missed trigger, a long step): the
    mapper makes two models; both are kept, joined through the positions and the mount's attitude, and the
    whole row's cameras and stocks come out where they are."""
    import pycolmap

    from processing.stages import sfm

    match = sfm.FeatureStore._match

    def cut(self: sfm.FeatureStore, a: object, b: object) -> None:
        if a.image_id <= 6 < b.image_id:  # type: ignore[attr-defined]
            return
        match(self, a, b)  # type: ignore[arg-type]

    monkeypatch.setattr(sfm.FeatureStore, "_match", cut)
    work = tmp_path / "work"
    result = process_acquisition(small_pass, work, masks=small_pass / "masks")
    summary = json.loads((work / "sfm" / "summary.json").read_text())
    assert summary["registered"] == 12 and summary["models"] == [6, 6]
    parts = sfm.read_models(work / "sfm")
    # the mapper may pose an image in two models: it keeps the first one's pose, and a model with nothing new goes
    twice = sfm.join_models([parts[0], parts[0]])
    assert twice.num_reg_images() == parts[0].num_reg_images() and twice.num_points3D() == parts[0].num_points3D()
    assert len(sfm.distinct_models([parts[0], parts[0], parts[1]])) == 2
    truth = {c["name"]: c for c in json.loads((small_pass / "truth.json").read_text())["cameras"]}
    model = pycolmap.Reconstruction(str(work / "georef" / "model"))
    frame = sfm.read_frame(work / "sfm")
    assert frame is not None
    for image in model.images.values():
        t = truth[image.name]
        centre = frame.to_local(np.array([t["center"]]))[0]
        assert np.linalg.norm(image.projection_center() - centre) < 0.05, image.name
        rel = image.cam_from_world().rotation.matrix() @ np.array(t["R_world_to_cam"]).T
        # the second model came out of the mapper rolled by some 58 degrees; each 6-image model bends by up
        # to 1.7 degrees at its far end (the unbroken row: 0.3)
        assert np.degrees(np.arccos(np.clip((np.trace(rel) - 1) / 2, -1, 1))) < 2.5, image.name
    doc = json.loads(result.stocks_json.read_text())
    tc, ids = _truth_centroids(small_pass)
    score = recon_eval.score_stocks(doc["stocks"], tc, ids)
    assert score.recall == 1.0 and score.precision == 1.0, score.summary()
    # the stock at the break is seen by no pair across it (their relative pose is unmeasured): a third of
    # its points, so its centroid is off (20 cm); the others as in the unbroken row
    assert sorted(score.errors_m)[2] < 0.07 and max(score.errors_m) < 0.25, score.summary()
