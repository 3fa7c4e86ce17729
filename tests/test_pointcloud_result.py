"""The one way from points to clusters (processing/pointcloud.py) and the typed registration result."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from processing.errors import MissingInput, ProcessingError, RegistrationError
from processing.pointcloud import voxel_downsample, voxel_downsample_each
from processing.registration.result import MatchStatus, ReferenceStock, RegistrationResult, TargetStock


def test_many_clouds_in_one_pass_are_each_clouds_own_voxels() -> None:
    rng = np.random.default_rng(3)
    clouds = [rng.normal(size=(n, 3)) * 0.2 + [5.0 * k, 0.0, 0.0] for k, n in enumerate((300, 1, 0, 2000))]
    origin = np.concatenate(clouds).min(axis=0)
    got = voxel_downsample_each(clouds, 0.05)
    assert [len(g) for g in got][1:3] == [1, 0]
    for cloud, means in zip(clouds, got, strict=True):
        want = voxel_downsample(cloud, 0.05, origin=origin)[0] if len(cloud) else np.zeros((0, 3))
        assert np.allclose(means, want, atol=1e-12)


def test_voxel_means_and_counts_add_up() -> None:
    pts = np.array([[0.01, 0.01, 0.0], [0.03, 0.01, 0.0], [0.11, 0.0, 0.0]])
    means, inverse, counts = voxel_downsample(pts, 0.1)
    assert counts.tolist() == [2, 1] and inverse.tolist() == [0, 0, 1]
    assert np.allclose(means[0], [0.02, 0.01, 0.0])


def test_result_round_trips_through_its_json(tmp_path: Path) -> None:
    merged = TargetStock(4, [1.0, 2.0, 3.0], 10, 7, MatchStatus.MERGED, np.eye(4).tolist(), 0.9, 0.001, 8, [8])
    new = TargetStock(5, [2.0, 2.0, 3.0], 3, None, MatchStatus.NEW, None, 0.0, None, 0)
    result = RegistrationResult([ReferenceStock(7, [1.0, 2.0, 3.0], 12)], [merged, new], [9], 0.5, "global")
    doc = result.to_json()
    assert doc["target"][0]["merged_with"] == [8] and "merged_with" not in doc["target"][1]
    assert doc["target"][0]["status"] == "merged" and "role" not in doc
    path = tmp_path / "result.json"
    path.write_text(json.dumps(doc))
    back = RegistrationResult.load(path)
    assert back == result and back.matched() == 1
    assert back["target"][1].get("merged_with", []) == [] and set(back["reference"][0]) == {"id", "centroid", "points"}


def test_errors_are_one_tree(tmp_path: Path) -> None:
    with pytest.raises(MissingInput):
        RegistrationResult.load(tmp_path / "absent.json")
    assert issubclass(MissingInput, ProcessingError) and issubclass(RegistrationError, ProcessingError)
