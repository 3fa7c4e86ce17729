"""The synthetic vineyard's world: seeded, honest rates and shapes, JSON round trip, dated mutations."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from sim.geometry import GROUND, LEAF, Canopy, build_scene
from sim.world import World, WorldError, WorldParams, generate_world, mutate


@pytest.fixture(scope="module")
def long_world() -> World:
    return generate_world(WorldParams(seed=11, rows=2, length_m=150.0, gap_rate=0.06, young_rate=0.06,
                                      pair_rate=0.06))


def test_same_seed_same_world_other_seed_other_world() -> None:
    a = generate_world(WorldParams(seed=3, rows=2, length_m=20))
    b = generate_world(WorldParams(seed=3, rows=2, length_m=20))
    c = generate_world(WorldParams(seed=4, rows=2, length_m=20))
    assert json.dumps(a.to_dict()) == json.dumps(b.to_dict())
    assert json.dumps(a.to_dict()) != json.dumps(c.to_dict())


def test_rates_and_shapes(long_world: World) -> None:
    w = long_world
    slots = sum(int(150.0 / 1.1) for _ in w.rows)
    kinds = [s.kind for s in w.stocks]
    # 272 slots: the rates come out within a few slots of what was asked
    assert abs(len(w.gaps) / slots - 0.06) < 0.04
    assert abs(kinds.count("young") / slots - 0.06) < 0.04
    assert abs(kinds.count("pair") / 2 / slots - 0.06) < 0.04
    for s in w.stocks:
        base_z = float(w.ground_height(s.base[0], s.base[1]))
        assert abs(s.base[2] - base_z) < 1e-6, "stock foot on the ground"
        if s.kind == "young":
            assert 0.2 <= s.height <= 0.45 and not s.arms
        else:
            assert 0.03 <= s.radius <= 0.06 and 0.5 <= s.height <= 1.0
            assert 1 <= len(s.arms) <= 2
            for arm in s.arms:  # arms run along the row, at about the cordon wire
                run = arm.points[-1, :2] - arm.points[0, :2]
                along = abs(float(np.dot(run, w.row(s.row).direction)))
                assert along > 0.8 * np.linalg.norm(run)
        head = s.trunk[-1]
        assert abs(head[2] - s.base[2] - s.height) < 0.03
    # every stock its own shape
    shapes = {(round(s.height, 4), round(s.radius, 4), round(float(s.trunk[4, 0]), 4)) for s in w.stocks}
    assert len(shapes) == len(w.stocks)


def test_pairs_are_close_and_posts_every_5_to_6_m(long_world: World) -> None:
    w = long_world
    by_slot: dict[tuple[str, int], list] = {}
    for s in w.stocks:
        by_slot.setdefault((s.row, s.slot), []).append(s)
    pairs = [v for v in by_slot.values() if len(v) == 2]
    assert pairs
    for a, b in pairs:
        assert a.kind == b.kind == "pair"
        assert 0.1 < np.linalg.norm(a.base[:2] - b.base[:2]) < 0.35
    for row in w.rows:
        posts = sorted(float(np.dot(p.base[:2] - row.start, row.direction)) for p in w.posts if p.row == row.name)
        gaps = np.diff(posts)
        assert np.all(gaps[:-1] >= 5.0) and np.all(gaps[:-1] <= 6.0)


def test_json_round_trip_and_bad_documents(tmp_path: Path) -> None:
    w = generate_world(WorldParams(seed=5, rows=2, length_m=8))
    path = w.save(tmp_path / "w" / "world.json")
    back = World.load(tmp_path / "w")
    assert json.dumps(back.to_dict()) == json.dumps(w.to_dict())
    doc = json.loads(path.read_text())
    assert doc["crs"] == "EPSG:32632" and 300_000 < doc["origin"][0] < 340_000 and doc["origin"][1] > 5_170_000
    assert set(doc["stocks"][0]) >= {"id", "row", "base", "height", "radius", "arms", "kind", "trunk"}

    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(WorldError, match="cannot read"):
        World.load(tmp_path / "bad.json")
    doc["stocks"].append(dict(doc["stocks"][0]))
    (tmp_path / "dup.json").write_text(json.dumps(doc))
    with pytest.raises(WorldError, match="duplicate"):
        World.load(tmp_path / "dup.json")
    del doc["ground"]
    (tmp_path / "nog.json").write_text(json.dumps(doc))
    with pytest.raises(WorldError, match="malformed"):
        World.load(tmp_path / "nog.json")
    with pytest.raises(WorldError, match="no world"):
        World.load(tmp_path / "absent.json")
    with pytest.raises(WorldError, match="no row"):
        w.row("9")


@pytest.mark.parametrize("bad", [dict(rows=0), dict(length_m=-3), dict(gap_rate=1.5),
                                 dict(gap_rate=0.5, young_rate=0.4, pair_rate=0.3), dict(row_spacing_m=0.2)])
def test_bad_params_are_value_errors(bad: dict) -> None:
    with pytest.raises(ValueError):
        generate_world(WorldParams(**bad))


def test_mutation_removes_and_replants_with_fresh_ids() -> None:
    w = generate_world(WorldParams(seed=9, rows=2, length_m=40, gap_rate=0.1))
    m = mutate(w, date="2026-07-02", seed=1, removed_rate=0.1, added_rate=0.6)
    again = mutate(w, date="2026-07-02", seed=1, removed_rate=0.1, added_rate=0.6)
    assert json.dumps(m.to_dict()) == json.dumps(again.to_dict())
    hist = m.history[-1]
    assert hist["removed"] and hist["added"]
    old = {s.id for s in w.stocks}
    new = {s.id for s in m.stocks}
    assert set(hist["removed"]) == old - new
    assert set(hist["added"]) == new - old
    assert min(hist["added"]) > max(old)
    assert all(m.stock(i).kind == "young" for i in hist["added"])
    for sid in old & new:  # survivors keep their id and their place
        assert np.allclose(w.stock(sid).base, m.stock(sid).base)
    assert len(w.stocks) == len(old)  # the input is left alone
    m2 = mutate(m, date="2026-09-01", seed=1)
    assert min(m2.history[-1]["added"] or [10**6]) > max(new | set(hist["removed"]))


def test_scene_meshes_stay_modest_and_canopy_depends_on_the_date() -> None:
    w = generate_world(WorldParams(seed=2, rows=3, length_m=30))
    on = build_scene(w, Canopy("leaf-on", 0.9, seed=1))
    off = build_scene(w, Canopy("leaf-off", seed=1))
    assert on.n_triangles < 400_000
    assert (on.material == LEAF).sum() > 20 * (off.material == LEAF).sum() + 1000
    assert (on.material == GROUND).sum() == (off.material == GROUND).sum()
    ids = set(np.unique(on.stock)) - {0}
    assert ids == {s.id for s in w.stocks}
    with pytest.raises(ValueError):
        Canopy("autumn")
