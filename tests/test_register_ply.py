"""PLY point clouds (processing/plyio.py) and the ``vinemap register`` command on real files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from processing.plyio import PlyError, read_ply, write_ply
from sim.stockrows import Drift, make_pair
from vinemap.cli import main

UTM = np.array([[540_123.456789, 5_180_987.654321, 431.234567], [540_124.000001, 5_180_988.000002, 430.5]])


@pytest.mark.parametrize("binary", [True, False])
def test_roundtrip_keeps_utm_millimetres_and_stock_ids(tmp_path: Path, binary: bool) -> None:
    pts = np.vstack([UTM, UTM + 0.001])
    ids = np.array([3, 3, -1, 70000])
    path = write_ply(
        tmp_path / "c.ply",
        pts,
        ids,
        properties={"red": np.array([1, 2, 3, 255], dtype=np.uint8)},
        binary=binary,
    )
    cloud = read_ply(path)
    assert np.array_equal(cloud.points, pts)  # double: exact, even at 5e6 m
    assert cloud.stock_id is not None and cloud.stock_id.tolist() == [3, 3, -1, 70000]
    assert cloud.properties["red"].tolist() == [1, 2, 3, 255]
    assert not (tmp_path / "c.ply.part").exists()


def test_reads_float_big_endian_and_skips_faces(tmp_path: Path) -> None:
    body = np.array(
        [(1.5, 2.5, 3.5), (4.0, 5.0, 6.0)], dtype=[("x", ">f4"), ("y", ">f4"), ("z", ">f4")]
    ).tobytes()
    faces = bytes([3]) + np.array([0, 1, 1], dtype=">i4").tobytes()
    header = (
        "ply\nformat binary_big_endian 1.0\ncomment made by hand\nelement vertex 2\nproperty float x\n"
        "property float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
    )
    (tmp_path / "be.ply").write_bytes(header.encode() + body + faces)
    cloud = read_ply(tmp_path / "be.ply")
    assert cloud.points.tolist() == [[1.5, 2.5, 3.5], [4.0, 5.0, 6.0]] and cloud.stock_id is None


def test_reads_ascii_from_other_tools(tmp_path: Path) -> None:
    text = (
        "ply\r\nformat ascii 1.0\r\nelement vertex 2\r\nproperty double x\r\nproperty double y\r\n"
        "property double z\r\nproperty int stock_id\r\nend_header\r\n540000.125 5180000.5 430 4\r\n1 2 3 5\r\n"
    )
    (tmp_path / "a.ply").write_text(text)
    cloud = read_ply(tmp_path / "a.ply")
    assert cloud.points[0].tolist() == [540000.125, 5180000.5, 430.0]
    assert cloud.stock_id is not None and cloud.stock_id.tolist() == [4, 5]


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"not a ply", "no 'ply' magic"),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n", "no end_header"),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n", "lacks z"),
        (b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
         b"property float z\nend_header\n" + bytes(20), "truncated"),
        (b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
         b"end_header\n1 2 3\n", "2 vertices announced"),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n"
         b"end_header\n1 2 nan\n", "non-finite"),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty quad x\nend_header\n", "malformed header"),
        (b"ply\nformat utf8 1.0\nend_header\n", "unknown format"),
    ],
)  # fmt: skip
def test_malformed_files_raise_ply_error(tmp_path: Path, content: bytes, message: str) -> None:
    (tmp_path / "bad.ply").write_bytes(content)
    with pytest.raises(PlyError, match=message):
        read_ply(tmp_path / "bad.ply")


def test_write_refuses_bad_arrays(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        write_ply(tmp_path / "x.ply", np.zeros((3, 2)))
    with pytest.raises(ValueError, match="stock_id"):
        write_ply(tmp_path / "x.ply", np.zeros((3, 3)), np.zeros(2))
    assert not (tmp_path / "x.ply").exists()


def test_cli_registers_writes_result_and_plot(tmp_path: Path) -> None:
    ref, tgt, truth = make_pair(8, 16, drift=Drift(along_m=4, across_m=1, yaw_deg=1), points_per_stock=400)
    write_ply(tmp_path / "ref.ply", ref.points, ref.stock_id)
    write_ply(tmp_path / "tgt.ply", tgt.points, tgt.stock_id, binary=False)
    args = ["register", "--reference", str(tmp_path / "ref.ply"), "--target", str(tmp_path / "tgt.ply")]
    run = CliRunner().invoke(
        main, [*args, "--out", str(tmp_path / "out" / "result.json"), "--plot", str(tmp_path / "row.png")]
    )
    assert run.exit_code == 0, run.output
    result = json.loads((tmp_path / "out" / "result.json").read_text())
    assert set(result) == {"method", "reference", "target", "unmatched_reference", "seconds"}
    assert {t["id"]: t["match"] for t in result["target"] if t["status"] == "matched"} == {
        t: r[0] for t, r in truth.reference_ids.items() if len(r) == 1
    }
    assert sorted(result["unmatched_reference"]) == truth.missing
    assert (tmp_path / "row.png").read_bytes()[:4] == b"\x89PNG"
    assert "target stocks matched" in run.output


def test_cli_without_stock_ids_clusters(tmp_path: Path) -> None:
    ref, tgt, _ = make_pair(9, 6, points_per_stock=300, spacing_m=1.6, dead_frac=0, new_frac=0, merged_pair=False,
                            start_shift=(0, 0), end_shift=(0, 0))  # fmt: skip
    write_ply(tmp_path / "ref.ply", ref.points)
    write_ply(tmp_path / "tgt.ply", tgt.points)
    out = tmp_path / "r.json"
    run = CliRunner().invoke(main, ["register", "--reference", str(tmp_path / "ref.ply"), "--target",
                                    str(tmp_path / "tgt.ply"), "--out", str(out), "--plot", str(tmp_path / "p.png")])  # fmt: skip
    assert run.exit_code == 0, run.output
    result = json.loads(out.read_text())
    assert len(result["reference"]) == len(result["target"]) == 6
    assert [t["match"] for t in result["target"]] == [0, 1, 2, 3, 4, 5]


def test_cli_bad_file_is_a_clear_error(tmp_path: Path) -> None:
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat ascii 1.0\n")
    good = tmp_path / "good.ply"
    write_ply(good, UTM, np.array([1, 1]))
    run = CliRunner().invoke(main, ["register", "--reference", str(good), "--target", str(tmp_path / "bad.ply"),
                                    "--out", str(tmp_path / "r.json")])  # fmt: skip
    assert run.exit_code != 0 and "no end_header" in run.output
    assert not (tmp_path / "r.json").exists()
