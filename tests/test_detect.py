"""Detection stage: the model contract, both output paths, the mask files the SfM stage reads."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from processing.model_contract import ModelContract, ModelContractError, load_contract
from processing.stages import detect
from processing.stages.detect import Detector, detect_images, mask_name, read_mask, read_rgb
from tests.detect_models import (
    H,
    W,
    bare_model,
    channel_instances_model,
    probability_contract,
    red_blobs,
    red_green_grouping_model,
    red_probability_model,
)

# -- contract parsing ---------------------------------------------------------------------------------


def test_contract_round_trips_through_metadata() -> None:
    c = probability_contract(
        mean=(0.485, 0.456, 0.406), std=(0.229, 0.224, 0.225), layout="NHWC", threshold=0.4
    )
    again = ModelContract.from_metadata(c.to_metadata())
    assert again == c
    assert again.mean == (0.485, 0.456, 0.406) and again.layout == "NHWC" and again.threshold == 0.4


def test_model_without_metadata_is_refused_naming_the_keys(tmp_path: Path) -> None:
    path = bare_model(tmp_path / "bare.onnx")
    with pytest.raises(ModelContractError) as err:
        Detector(path)
    msg = str(err.value)
    assert "declares no vinemap model contract" in msg and str(path) in msg
    for key in ("vinemap.contract", "vinemap.input_size", "vinemap.mean", "vinemap.std", "vinemap.output"):
        assert key in msg


def test_incomplete_contract_names_only_what_is_missing() -> None:
    props = probability_contract().to_metadata()
    del props["vinemap.threshold"], props["vinemap.layout"]
    with pytest.raises(ModelContractError, match="incomplete") as err:
        ModelContract.from_metadata(props)
    assert "vinemap.threshold" in str(err.value) and "vinemap.layout" in str(err.value)
    assert "vinemap.mean" not in str(err.value)


@pytest.mark.parametrize(
    ("key", "value", "needle"),
    [
        ("vinemap.input_size", "320", "WxH"),
        ("vinemap.channels", "RGBA", "RGB"),
        ("vinemap.mean", "0.5,0.5", "3 comma-separated"),
        ("vinemap.std", "0,1,1", "> 0"),
        ("vinemap.output", "boxes", "probability"),
        ("vinemap.threshold", "1.5", "[0.0, 1.0]"),
        ("vinemap.contract", "7", "unsupported version"),
        ("vinemap.flip_average", "yes", "'0' or '1'"),
    ],
)
def test_bad_contract_values_are_refused(key: str, value: str, needle: str) -> None:
    props = probability_contract().to_metadata()
    props[key] = value
    with pytest.raises(ModelContractError) as err:
        ModelContract.from_metadata(props)
    assert key in str(err.value) and needle in str(err.value)


def test_tiling_an_instance_model_is_refused() -> None:
    props = probability_contract().to_metadata()
    props.update({"vinemap.output": "instances", "vinemap.score_threshold": "0.5", "vinemap.resize": "tile"})
    with pytest.raises(ModelContractError, match="tiling"):
        ModelContract.from_metadata(props)


def test_wrong_shapes_are_refused(tmp_path: Path) -> None:
    props = probability_contract().to_metadata()
    four = red_probability_model(tmp_path / "four.onnx", props, channels=4)
    with pytest.raises(ModelContractError, match="4 channels"):
        load_contract(four)
    other_size = red_probability_model(tmp_path / "size.onnx", props, size=(W * 2, H))
    with pytest.raises(ModelContractError, match="differs from vinemap.input_size"):
        Detector(other_size)
    flat = red_probability_model(tmp_path / "flat.onnx", props, out_rank=2)
    with pytest.raises(ModelContractError, match="rank 2"):
        load_contract(flat)
    nhwc = dict(props, **{"vinemap.layout": "NHWC"})  # the graph is NCHW: channels read as 32
    with pytest.raises(ModelContractError, match="channels"):
        load_contract(red_probability_model(tmp_path / "nhwc.onnx", nhwc))


def test_not_an_onnx_file_is_a_contract_error(tmp_path: Path) -> None:
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"\x00not a model at all" * 10)
    with pytest.raises(ModelContractError, match="not a readable ONNX"):
        load_contract(junk)
    with pytest.raises(ModelContractError, match="not found"):
        load_contract(tmp_path / "absent.onnx")


# -- the probability path -----------------------------------------------------------------------------


def test_flip_average_is_for_resized_probability_models() -> None:
    props = probability_contract(flip_average=True).to_metadata()
    assert ModelContract.from_metadata(props).flip_average
    props["vinemap.resize"] = "tile"
    with pytest.raises(ModelContractError, match="mirror averaging"):
        ModelContract.from_metadata(props)


def test_flip_average_averages_an_image_with_its_mirror(tmp_path: Path) -> None:
    """A model that is not mirror-symmetric (its output ramps up left to right): averaged with the
    prediction on the mirrored image, flipped back, a blob gets the same probability on either side."""
    full = (W * 4, H * 4)
    img = red_blobs(*full, [(8, 20, 24, 40)])
    plain = Detector(red_probability_model(tmp_path / "plain.onnx", ramp=True))
    props = probability_contract(flip_average=True).to_metadata()
    flip = Detector(red_probability_model(tmp_path / "flip.onnx", props, ramp=True))
    p, m = plain.probabilities([img, np.ascontiguousarray(img[:, ::-1])])
    both = flip.probabilities([img])[0]
    np.testing.assert_allclose(both, 0.5 * (p + m[:, ::-1]), atol=1e-6)
    assert p[10, 4] < 0.3 and both[10, 4] == pytest.approx(0.5, abs=0.02)  # the ramp averaged out


def test_probability_path_gives_full_size_mask_and_instances(tmp_path: Path) -> None:
    det = Detector(red_probability_model(tmp_path / "red.onnx"))
    full = (W * 8, H * 8)
    boxes = [(16, 16, 48, 120), (160, 40, 64, 96)]
    img = red_blobs(*full, boxes)
    (d,) = det.detect([img])
    assert d.mask.shape == (full[1], full[0]) and d.mask.dtype == np.uint8
    assert set(np.unique(d.mask)) == {0, 255}
    truth = np.zeros(d.mask.shape, bool)
    for x, y, w, h in boxes:
        truth[y : y + h, x : x + w] = True
    iou = (truth & (d.mask > 0)).sum() / (truth | (d.mask > 0)).sum()
    assert iou > 0.9
    assert len(d.instances) == 2
    by_x = sorted(d.instances, key=lambda i: i.bbox[0])
    for inst, (x, y, w, h) in zip(by_x, boxes, strict=True):
        bx, by, bw, bh = inst.bbox
        assert abs(bx - x) <= 8 and abs(by - y) <= 8 and abs(bw - w) <= 16 and abs(bh - h) <= 16
        assert inst.score > 0.9
        assert d.labels is not None
        assert abs((d.labels == inst.label).sum() - inst.area) < 0.1 * inst.area


def test_reduced_decode_gives_the_same_masks_at_full_size(tmp_path: Path) -> None:
    det = Detector(red_probability_model(tmp_path / "red.onnx"))
    full = (W * 8, H * 8)
    img = red_blobs(*full, [(20, 30, 60, 100)])
    path = tmp_path / "IMG_0001_RGB.JPG"
    cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
    small, size = read_rgb(path, det.input_size)
    assert size == full and small.shape[1] == full[0] // 8  # decoded at 1/8
    (a,) = det.detect([small], [size])
    (b,) = det.detect([read_rgb(path)[0]])
    assert a.mask.shape == b.mask.shape == (full[1], full[0])
    assert ((a.mask > 0) != (b.mask > 0)).mean() < 0.01


def test_tiling_policy_runs_native_tiles(tmp_path: Path) -> None:
    props = probability_contract(resize="tile", tile_overlap=4).to_metadata()
    det = Detector(red_probability_model(tmp_path / "tile.onnx", props))
    img = red_blobs(100, 70, [(3, 5, 10, 40), (60, 20, 30, 30)])
    (d,) = det.detect([img])
    truth = np.zeros((70, 100), bool)
    truth[5:45, 3:13] = True
    truth[20:50, 60:90] = True
    assert ((d.mask > 0) == truth).all()  # native resolution: exact
    assert len(d.instances) == 2


def test_small_components_are_dropped(tmp_path: Path) -> None:
    det = Detector(red_probability_model(tmp_path / "red.onnx"))  # min_instance_px 2 at 32x24
    img = red_blobs(W * 4, H * 4, [(8, 8, 40, 60), (100, 70, 3, 3)])  # 3x3 = 0.56 working pixels
    (d,) = det.detect([img])
    assert len(d.instances) == 1 and d.mask[71, 101] == 0


def test_centre_grouping_splits_touching_stocks(tmp_path: Path) -> None:
    det = Detector(red_green_grouping_model(tmp_path / "group.onnx"))
    assert det.contract.grouping
    full = (W * 8, H * 8)
    img = red_blobs(*full, [(16, 16, 160, 96)])  # one red blob: two stocks side by side
    img[40:48, 40:48, 1] = 255  # centre peaks (one grid pixel each) in the green channel
    img[40:48, 136:144, 1] = 255
    (d,) = det.detect([img])
    assert len(d.instances) == 2 and d.labels is not None
    left, right = sorted(d.instances, key=lambda i: i.centroid[0])
    assert left.centroid[0] < 96 < right.centroid[0]
    assert d.labels[60, 30] == left.label and d.labels[60, 160] == right.label
    # the plain probability model sees one blob
    (one,) = Detector(red_probability_model(tmp_path / "red.onnx")).detect([img])
    assert len(one.instances) == 1


def test_grouping_contract_is_checked(tmp_path: Path) -> None:
    props = probability_contract(center_output="center", offset_output="offset").to_metadata()
    with pytest.raises(ModelContractError, match="centre output 'center' not in the graph"):
        load_contract(red_probability_model(tmp_path / "g.onnx", props))
    del props["vinemap.offset_output"]
    with pytest.raises(ModelContractError, match="come together"):
        ModelContract.from_metadata(props)


# -- the instance path --------------------------------------------------------------------------------


def test_instance_path_keeps_scored_masks(tmp_path: Path) -> None:
    det = Detector(channel_instances_model(tmp_path / "inst.onnx"))
    assert det.contract.output == "instances" and det.batch == 1
    full = (W * 4, H * 4)
    img = np.zeros((full[1], full[0], 3), np.uint8)
    img[8:40, 8:40, 0] = 255  # R instance, score 0.9
    img[50:90, 60:100, 1] = 255  # G instance, score 0.3: below the threshold
    img[20:60, 70:120, 2] = 255  # B instance, score 0.7, overlaps nothing of R
    (d,) = det.detect([img])
    assert [round(i.score, 2) for i in d.instances] == [0.9, 0.7]
    r, b = d.instances
    assert r.label == 1 and b.label == 2
    assert abs(r.area - 32 * 32) < 200 and abs(b.area - 40 * 50) < 300
    assert d.mask[70, 80] == 0  # the dropped G instance is not stock
    assert d.labels is not None and d.mask[30, 20] == 255
    assert (d.labels[30, 20], d.labels[40, 100]) == (1, 2)
    with pytest.raises(detect.DetectError, match="instance model"):
        det.probabilities([img])


# -- files for the SfM stage --------------------------------------------------------------------------


def _write_jpegs(folder: Path, n: int, size: tuple[int, int]) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(1)
    paths = []
    for i in range(n):
        img = (rng.random((size[1], size[0], 3)) * 80).astype(np.uint8)  # texture for SIFT
        img[:, : size[0] // 2, 0] = np.clip(
            img[:, : size[0] // 2, 0].astype(int) + 200, 0, 255
        )  # left half red
        p = folder / f"IMG_260504_101112_{i:04d}_RGB.JPG"
        cv2.imwrite(str(p), cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
        band = folder / f"IMG_260504_101112_{i:04d}_NIR.TIF"
        band.write_bytes(b"II*\x00")  # band files sit beside the RGB ones and are not segmented
        paths.append(p)
    return paths


def test_stage_writes_colmap_masks_and_resumes(tmp_path: Path) -> None:
    acq = tmp_path / "acq"
    paths = _write_jpegs(acq / "images", 3, (W * 10, H * 10))
    model = red_probability_model(tmp_path / "red.onnx")
    seen: list[float] = []
    ctx = SimpleNamespace(acq_dir=acq, work_dir=tmp_path / "work", settings=SimpleNamespace(model=model),
                          progress=lambda f, m: seen.append(f))  # fmt: skip
    out = detect.run(ctx)  # type: ignore[arg-type]
    assert out == tmp_path / "work" / "detect" / "masks"
    assert sorted(p.name for p in out.glob("*.png")) == sorted(mask_name(p) for p in paths)
    assert mask_name(paths[0]) == paths[0].name + ".png"
    for p in paths:
        m = cv2.imread(str(out / mask_name(p)), cv2.IMREAD_UNCHANGED)
        assert m is not None
        assert m.dtype == np.uint8 and m.ndim == 2 and m.shape == (H * 10, W * 10)
        assert set(np.unique(m)) <= {0, 255}
        assert m[:, : W * 5 - 8].min() == 255 and m[:, W * 5 + 8 :].max() == 0
    doc = json.loads((tmp_path / "work" / "detect" / "instances.json").read_text())
    assert doc["model"]["name"] == "red-is-stock" and len(doc["model"]["sha256"]) == 64
    rec = doc["images"][paths[0].name]
    assert rec["width"] == W * 10 and rec["mask"] == mask_name(paths[0]) and len(rec["instances"]) == 1
    assert seen[-1] == 1.0
    # resumable: a second run detects nothing; a lost mask is redone alone
    before = (out / mask_name(paths[1])).stat().st_mtime_ns
    (out / mask_name(paths[0])).unlink()
    summary = detect_images(paths, model, out, instances_path=tmp_path / "work" / "detect" / "instances.json")
    assert summary.skipped == 2 and (out / mask_name(paths[0])).exists()
    assert (out / mask_name(paths[1])).stat().st_mtime_ns == before


def test_masks_are_what_pycolmap_reads(tmp_path: Path) -> None:
    """Keypoints of SIFT extraction with our masks as mask_path fall only on stock pixels."""
    pycolmap = pytest.importorskip("pycolmap")
    images = tmp_path / "images"
    paths = _write_jpegs(images, 1, (W * 10, H * 10))
    masks = tmp_path / "masks"
    detect_images(paths, red_probability_model(tmp_path / "red.onnx"), masks)
    assert read_mask(masks / mask_name(paths[0]))[:, :100].all()
    db = tmp_path / "db.db"
    opts = pycolmap.ImageReaderOptions()
    opts.mask_path = str(masks)
    pycolmap.extract_features(db, images, image_names=[paths[0].name], reader_options=opts,
                              device=pycolmap.Device.cpu)  # fmt: skip
    with pycolmap.Database.open(str(db)) as database:
        (image,) = database.read_all_images()
        kps = database.read_keypoints(image.image_id)
    assert len(kps) > 20
    assert kps[:, 0].max() < W * 5 + 2  # every keypoint lies on the masked (stock) half


def test_bad_images_fail_clearly(tmp_path: Path) -> None:
    bad = tmp_path / "IMG_0001_RGB.JPG"
    bad.write_bytes(b"not a jpeg")
    with pytest.raises(detect.DetectError, match="cannot read image"):
        detect_images([bad], red_probability_model(tmp_path / "red.onnx"), tmp_path / "out")
    with pytest.raises(detect.DetectError, match="share a file name"):
        detect_images([tmp_path / "a" / "x.jpg", tmp_path / "b" / "x.jpg"], None, tmp_path / "out")
    with pytest.raises(detect.DetectError, match="no images"):
        ctx = SimpleNamespace(acq_dir=tmp_path / "empty", work_dir=tmp_path, settings=SimpleNamespace(model=None),
                              progress=lambda f, m: None)  # fmt: skip
        (tmp_path / "empty" / "images").mkdir(parents=True)
        detect.run(ctx)  # type: ignore[arg-type]
