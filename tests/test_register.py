"""Stock registration on small generated rows (sim/stockrows.py)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from processing.registration import DeformationField, RegistrationError, Stock, register, register_stocks
from processing.registration.assign import AssignParams
from sim.stockrows import Drift, make_pair

TARGET_KEYS = {
    "id",
    "centroid",
    "points",
    "match",
    "status",
    "transform",
    "fitness",
    "inlier_rmse",
    "inliers",
}


def rigid(yaw_deg: float, t: tuple[float, float, float], about: np.ndarray) -> np.ndarray:
    a = np.radians(yaw_deg)
    m = np.eye(4)
    m[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    m[:3, 3] = about + np.asarray(t) - m[:3, :3] @ about
    return m


def apply(m: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ np.asarray(m)[:3, :3].T + np.asarray(m)[:3, 3]


def foot_residuals(result: dict, truth) -> list[float]:
    out = []
    for t in result["target"]:
        refs = truth.reference_ids[t["id"]]
        if t["transform"] is not None and refs:
            out.append(
                float(
                    np.linalg.norm(
                        apply(t["transform"], truth.target_base[t["id"]]) - truth.reference_base[refs[0]]
                    )
                )
            )
    return out


@pytest.fixture(scope="module")
def clean_row():
    """Reference of 14 stocks, every one seen in both passes."""
    return make_pair(
        11,
        14,
        points_per_stock=500,
        dead_frac=0,
        new_frac=0,
        merged_pair=False,
        start_shift=(0, 0),
        end_shift=(0, 0),
    )


def test_exact_recovery_of_a_known_rigid_transform(clean_row) -> None:
    ref, _, _ = clean_row
    m = rigid(2.0, (5.0, 3.0, 0.4), ref.points.mean(axis=0))  # 5.8 m along the row, 0.1 m across
    relabel = {
        int(i): 900 + k for k, i in enumerate(np.random.default_rng(0).permutation(np.unique(ref.stock_id)))
    }
    tgt_ids = np.array([relabel[int(i)] for i in ref.stock_id])
    result = register(ref.points, ref.stock_id, apply(m, ref.points), tgt_ids)
    inv = np.linalg.inv(m)
    assert len(result["target"]) == 14 and result["unmatched_reference"] == []
    for t in result["target"]:
        assert set(t) == TARGET_KEYS
        assert t["status"] == "matched" and relabel[t["match"]] == t["id"]
        pts = ref.points[ref.stock_id == t["match"]]
        err = np.abs(apply(t["transform"], apply(m, pts)) - pts).max()
        assert err < 1e-4, err  # the same points: ICP lands on the exact transform
        assert np.allclose(np.array(t["transform"])[:3, :3], inv[:3, :3], atol=1e-5)
        assert t["fitness"] > 0.99 and t["inlier_rmse"] < 1e-4 and t["inliers"] > 100


@pytest.fixture(scope="module")
def drifted():
    """40 stocks, 10 % dead and 10 % new, a merged pair, 8 m along and 1.5 m across, yaw, roll, wander."""
    drift = Drift(along_m=8, across_m=1.5, up_m=0.4, yaw_deg=2, roll_deg=2, bend_m=0.2, bend_deg=0.5)
    ref, tgt, truth = make_pair(5, 40, drift=drift, points_per_stock=600)
    return ref, tgt, truth, register(ref.points, ref.stock_id, tgt.points, tgt.stock_id)


def test_missing_and_new_stocks_stay_unmatched(drifted) -> None:
    _, _, truth, result = drifted
    by_id = {t["id"]: t for t in result["target"]}
    assert truth.new and truth.missing
    for tid in truth.new:
        assert (
            by_id[tid]["status"] == "new" and by_id[tid]["match"] is None and by_id[tid]["transform"] is None
        )
    assert sorted(result["unmatched_reference"]) == truth.missing
    for tid, refs in truth.reference_ids.items():
        if len(refs) == 1:
            assert by_id[tid]["match"] == refs[0] and by_id[tid]["status"] == "matched", tid
    res = foot_residuals(result, truth)
    assert np.median(res) < 0.02 and max(res) < 0.05


def test_merged_pair_is_reported_with_both_ids(drifted) -> None:
    _, _, truth, result = drifted
    (tid,) = truth.merged
    t = next(t for t in result["target"] if t["id"] == tid)
    assert t["status"] == "merged"
    assert sorted([t["match"], *t["merged_with"]]) == sorted(truth.reference_ids[tid])
    assert all(r not in result["unmatched_reference"] for r in truth.reference_ids[tid])


def test_utm_coordinates_match_a_local_row() -> None:
    """The same row near the UTM origin and at 0: same identities, same millimetres."""
    drift = Drift(along_m=3, across_m=1, yaw_deg=1.5, roll_deg=1)
    out = []
    for origin in ((540_000.0, 5_180_000.0, 430.0), (0.0, 0.0, 0.0)):
        ref, tgt, truth = make_pair(3, 16, drift=drift, points_per_stock=500, origin=origin)
        result = register(ref.points, ref.stock_id, tgt.points, tgt.stock_id)
        out.append((result, foot_residuals(result, truth)))
    (utm, utm_res), (local, local_res) = out
    assert [t["match"] for t in utm["target"]] == [t["match"] for t in local["target"]]
    assert np.median(utm_res) < 0.01 and max(utm_res) < 0.03
    assert abs(np.median(utm_res) - np.median(local_res)) < 0.003
    assert abs(utm["target"][0]["centroid"][1] - 5_180_000) < 100  # centroids stay in the input CRS


def test_empty_and_one_stock_inputs() -> None:
    rng = np.random.default_rng(1)
    ref, tgt, _ = make_pair(
        2,
        6,
        points_per_stock=300,
        dead_frac=0,
        new_frac=0,
        merged_pair=False,
        start_shift=(0, 0),
        end_shift=(0, 0),
    )
    empty = np.zeros((0, 3))
    none = np.zeros(0, dtype=np.int64)
    r = register(ref.points, ref.stock_id, empty, none)
    assert r["target"] == [] and len(r["unmatched_reference"]) == len(r["reference"]) == 6
    r = register(empty, none, tgt.points, tgt.stock_id)
    assert r["reference"] == [] and all(t["status"] == "new" for t in r["target"]) and len(r["target"]) == 6
    r = register(empty, none, empty, none)
    assert r["reference"] == r["target"] == r["unmatched_reference"] == []
    # one stock on each side: the same stock moved by 30 cm is found
    one = ref.points[ref.stock_id == ref.stock_id[0]]
    r = register(
        one,
        np.full(len(one), 7),
        one + [0.3, 0.1, 0.0] + rng.normal(0, 0.001, one.shape),
        np.full(len(one), 9),
    )
    (t,) = r["target"]
    assert t["match"] == 7 and t["status"] == "matched"
    assert np.allclose(apply(t["transform"], one[:1] + [0.3, 0.1, 0.0]), one[:1], atol=0.01)


def test_bad_input_is_refused_clearly() -> None:
    pts = np.zeros((5, 3))
    with pytest.raises(ValueError, match="points must be"):
        register(np.zeros((5, 2)), None, pts, None)
    with pytest.raises(ValueError, match="ids must be"):
        register(pts, np.zeros(4), pts, np.zeros(5))
    bad = pts.copy()
    bad[2, 1] = np.nan
    with pytest.raises(RegistrationError, match="NaN"):
        register(bad, np.zeros(5), pts, np.zeros(5))
    with pytest.raises(ValueError, match="unknown method"):
        register(pts, np.zeros(5), pts, np.zeros(5), method="magic")  # type: ignore[arg-type]
    with pytest.raises(RegistrationError, match="not unique"):
        register_stocks([Stock(1, pts), Stock(1, pts + 1)], [])


def test_clusters_when_there_is_no_stock_id() -> None:
    ref, tgt, truth = make_pair(
        4, 10, points_per_stock=400, dead_frac=0, new_frac=0, merged_pair=False, spacing_m=1.6, drift=Drift(along_m=1.0),
        start_shift=(0, 0), end_shift=(0, 0),
    )  # fmt: skip
    result = register(ref.points, None, tgt.points, None)
    assert len(result["reference"]) == len(np.unique(ref.stock_id))
    assert len(result["target"]) == len(np.unique(tgt.stock_id))
    assert all(t["status"] == "matched" for t in result["target"])
    # cluster ids follow the row: matched ids keep their order
    matches = [t["match"] for t in result["target"]]
    assert matches == sorted(matches)


def test_deformation_field_equals_stock_transforms_at_stocks(drifted) -> None:
    _, tgt, _, result = drifted
    field = DeformationField.from_result(result)
    got = [t for t in result["target"] if t["transform"] is not None]
    for t in got:
        c = np.array(t["centroid"])
        assert np.allclose(field.transform_at(c), t["transform"], atol=1e-9)
        assert np.allclose(field(c[None])[0], apply(t["transform"], c), atol=1e-9)
    # between two stocks: between their images; a new stock (no transform of its own) lands near its neighbours'
    a, b = np.array(got[3]["centroid"]), np.array(got[4]["centroid"])
    mid = field((0.5 * (a + b))[None])[0]
    ends = 0.5 * (apply(got[3]["transform"], 0.5 * (a + b)) + apply(got[4]["transform"], 0.5 * (a + b)))
    assert np.allclose(mid, ends, atol=1e-9)
    for t in result["target"]:
        if t["status"] == "new":
            moved = field(tgt.points[tgt.stock_id == t["id"]])
            assert np.all(np.isfinite(moved)) and np.linalg.norm(moved.mean(axis=0) - t["centroid"]) < 12
    with pytest.raises(ValueError):
        DeformationField(np.zeros((0, 3)), np.zeros((0, 4, 4)))


def test_paper_method_works_only_when_the_passes_line_up() -> None:
    kw: dict[str, Any] = {"points_per_stock": 400, "dead_frac": 0, "new_frac": 0, "merged_pair": False}
    ref, tgt, truth = make_pair(
        6, 15, drift=Drift(along_m=0.5, across_m=0.5), start_shift=(0, 0), end_shift=(0, 0), **kw
    )
    result = register(ref.points, ref.stock_id, tgt.points, tgt.stock_id, method="paper")
    assert result["method"] == "paper"
    assert all(t["match"] == truth.reference_ids[t["id"]][0] for t in result["target"])
    assert np.median(foot_residuals(result, truth)) < 0.02
    # the passes start at different stocks and GNSS is 6 m off: groups no longer line up
    ref, tgt, truth = make_pair(6, 15, drift=Drift(along_m=6), **kw)
    result = register(ref.points, ref.stock_id, tgt.points, tgt.stock_id, method="paper")
    wrong = sum(t["match"] != next(iter(truth.reference_ids[t["id"]]), None) for t in result["target"])
    assert wrong > len(result["target"]) // 2
    assert register(ref.points, ref.stock_id, tgt.points, tgt.stock_id)["target"][0]["match"] is not None


def test_a_split_stock_keeps_its_identity_on_its_largest_piece() -> None:
    ref, tgt, truth = make_pair(
        5, 20, drift=Drift(along_m=4, across_m=1), points_per_stock=600, dead_frac=0, new_frac=0,
        merged_pair=False, start_shift=(0, 0), end_shift=(0, 0),
    )  # fmt: skip
    ids = tgt.stock_id.copy()
    victim = int(ids[len(ids) // 2])
    sel = ids == victim
    ids[sel] = np.where(tgt.points[sel, 2] > np.percentile(tgt.points[sel, 2], 60), 9999, victim)  # top apart
    result = register(ref.points, ref.stock_id, tgt.points, ids)
    parts = [t for t in result["target"] if t["id"] in (victim, 9999)]
    by_id = {t["id"]: t for t in parts}  # the bottom 60 % of its points, and the top 40 %
    assert by_id[victim]["status"] == "matched" and by_id[9999]["status"] == "fragment"
    assert {t["match"] for t in parts} == set(truth.reference_ids[victim])
    assert result["unmatched_reference"] == []
    assert all(t["status"] == "matched" for t in result["target"] if t["id"] not in (victim, 9999))


def test_a_young_stock_replanted_where_an_old_one_died_is_new() -> None:
    ref, tgt, truth = make_pair(
        12, 24, drift=Drift(along_m=5, across_m=1, yaw_deg=1), points_per_stock=600, dead_frac=0.0,
        new_frac=0.0, replant_frac=0.2, merged_pair=False, start_shift=(0, 0), end_shift=(0, 0),
    )  # fmt: skip
    assert len(truth.new) >= 4 and len(truth.missing) >= 4
    result = register(ref.points, ref.stock_id, tgt.points, tgt.stock_id)
    by_id = {t["id"]: t for t in result["target"]}
    assert all(by_id[t]["status"] == "new" for t in truth.new)
    assert sorted(result["unmatched_reference"]) == truth.missing


def test_icp_refuses_what_the_shape_score_let_through() -> None:
    """With a permissive shape threshold the DP assigns young stocks to the dead ones; ICP coverage refuses."""
    ref, tgt, truth = make_pair(
        12, 24, drift=Drift(along_m=5, across_m=1, yaw_deg=1), points_per_stock=600, dead_frac=0.0,
        new_frac=0.0, replant_frac=0.2, merged_pair=False, start_shift=(0, 0), end_shift=(0, 0),
    )  # fmt: skip
    lax = AssignParams(threshold=0.3, min_coverage=0.0, min_fitness=0.0)
    forced = register(ref.points, ref.stock_id, tgt.points, tgt.stock_id, params=lax)
    assert all(t["match"] is not None for t in forced["target"] if t["id"] in truth.new)
    checked = register(ref.points, ref.stock_id, tgt.points, tgt.stock_id, params=AssignParams(threshold=0.3))
    by_id = {t["id"]: t for t in checked["target"]}
    assert all(by_id[t]["match"] is None for t in truth.new)
    assert all(by_id[t]["match"] == refs[0] for t, refs in truth.reference_ids.items() if refs)


def test_a_long_stretch_missing_from_the_target_splits_no_identity() -> None:
    """9 consecutive stocks lost (more than ``max_gap``): both sides of the hole keep their identities."""
    ref, tgt, truth = make_pair(
        13, 30, drift=Drift(along_m=7, across_m=1, yaw_deg=1, bend_m=0.1), points_per_stock=500, dead_frac=0.0,
        new_frac=0.0, merged_pair=False, start_shift=(0, 0), end_shift=(0, 0),
    )  # fmt: skip
    hole = set(range(110, 119))
    lost = [t for t, refs in truth.reference_ids.items() if set(refs) & hole]
    keep = ~np.isin(tgt.stock_id, lost)
    result = register(ref.points, ref.stock_id, tgt.points[keep], tgt.stock_id[keep])
    assert len(result["target"]) == 21
    assert all(t["match"] == truth.reference_ids[t["id"]][0] for t in result["target"])
    assert sorted(result["unmatched_reference"]) == sorted(hole)


def test_stray_points_and_a_sparse_target_keep_identities() -> None:
    ref, tgt, truth = make_pair(14, 24, drift=Drift(along_m=9, across_m=2, roll_deg=2), points_per_stock=900)
    rng = np.random.default_rng(3)
    keep = rng.random(len(tgt.points)) < 0.3  # a third of the density
    pts, ids = tgt.points[keep].copy(), tgt.stock_id[keep]
    stray = rng.random(len(pts)) < 0.05  # 5 % of points thrown up to 25 cm off
    pts[stray] += rng.uniform(-0.25, 0.25, (int(stray.sum()), 3))
    result = register(ref.points, ref.stock_id, pts, ids)
    for t in result["target"]:
        want = truth.reference_ids[t["id"]]
        assert sorted([t["match"], *t.get("merged_with", [])] if t["match"] is not None else []) == sorted(
            want
        )
    assert np.median(foot_residuals(result, truth)) < 0.01


def test_an_offset_beyond_the_search_bound_is_flagged(caplog: pytest.LogCaptureFixture) -> None:
    ref, tgt, truth = make_pair(15, 24, drift=Drift(along_m=25.0), points_per_stock=400)
    with caplog.at_level("WARNING", logger="processing.registration"):
        narrow = register(ref.points, ref.stock_id, tgt.points, tgt.stock_id)
    assert "search bound" in caplog.text
    assert sum(t["match"] is not None for t in narrow["target"]) < len(narrow["target"]) // 2
    wide = register(ref.points, ref.stock_id, tgt.points, tgt.stock_id, params=AssignParams(max_along_m=30.0))
    assert all(
        t["match"] == next(iter(truth.reference_ids[t["id"]]), None)
        for t in wide["target"]
        if t["status"] != "merged"
    )


def test_generator_truth_is_consistent() -> None:
    ref, tgt, truth = make_pair(
        16, 30, drift=Drift(along_m=10, across_m=2, yaw_deg=3, roll_deg=2, bend_m=0.3)
    )
    assert set(np.unique(tgt.stock_id)) == set(truth.reference_ids) and ref.points.dtype == np.float64
    for tid, refs in truth.reference_ids.items():
        if refs:  # the truth transform puts the target foot on the reference foot
            moved = apply(truth.transforms[tid], truth.target_base[tid])
            assert np.linalg.norm(moved - truth.reference_base[refs[0]]) < 1e-6
    assert len(truth.merged) == 1 and len(truth.reference_ids[truth.merged[0]]) == 2
    assert truth.new and truth.missing
    # the passes start and end at different stocks, and the target is 10 m off
    assert np.linalg.norm(tgt.points.mean(axis=0) - ref.points.mean(axis=0)) > 5


def test_a_stock_seen_only_in_part_keeps_its_identity(clean_row) -> None:
    """Leaves (or a weak mask) hid the upper half of one target stock: its points still lie on the
    reference stock, so it is that stock, though it covers only part of it."""
    ref, tgt, truth = clean_row
    sid = int(np.unique(tgt.stock_id)[5])
    own = tgt.stock_id == sid
    z = tgt.points[own, 2]
    keep = ~own | (tgt.points[:, 2] <= np.percentile(z, 45))
    result = register(ref.points, ref.stock_id, tgt.points[keep], tgt.stock_id[keep])
    by_id = {t["id"]: t for t in result["target"]}
    assert by_id[sid]["match"] == truth.reference_ids[sid][0]
    strict = AssignParams(partial_fitness=1.01)  # the coverage rule alone refuses it
    refused = register(ref.points, ref.stock_id, tgt.points[keep], tgt.stock_id[keep], params=strict)
    assert {t["id"]: t for t in refused["target"]}[sid]["match"] is None


def _reference_saw_in_part(clean_row, index: int, percent: float):  # type: ignore[no-untyped-def]
    """(target stock id, its reference id, register(params=None) -> target entries by id) with the reference
    keeping only the lowest ``percent`` % of that stock's points."""
    ref, tgt, truth = clean_row
    sid = int(np.unique(tgt.stock_id)[index])
    rid = truth.reference_ids[sid][0]
    own = ref.stock_id == rid
    keep = ~own | (ref.points[:, 2] <= np.percentile(ref.points[own, 2], percent))

    def run(params: AssignParams | None = None) -> dict:
        result = register(ref.points[keep], ref.stock_id[keep], tgt.points, tgt.stock_id, params=params)
        return {t["id"]: t for t in result["target"]}

    return sid, rid, run


def test_a_stock_the_reference_saw_only_in_part_keeps_its_identity(clean_row) -> None:
    """The reference saw only the lower 30 % of one stock: the whole target stock covers it, though few of
    the target's points land on it."""
    sid, rid, run = _reference_saw_in_part(clean_row, 6, 30)
    assert run()[sid]["match"] == rid
    assert run(AssignParams(seen_in_part_coverage=1.01, partial_fitness=1.01, placed_coverage=1.01))[sid]["match"] is None


def test_a_stock_its_neighbours_place_needs_only_to_cover_its_reference(clean_row) -> None:
    """The reference saw only the foot of one stock (12 %): so few of the target's points land on it that
    no shape rule confirms the pair, but it lies where its matched neighbours put the one free reference
    stock between them and covers it; a young stock replanted in a dead one's place covers far less
    (``test_a_young_stock_replanted_where_an_old_one_died_is_new``)."""
    sid, rid, run = _reference_saw_in_part(clean_row, 5, 12)
    got = run()[sid]
    assert got["match"] == rid and got["fitness"] < AssignParams().seen_in_part_fitness
    assert run(AssignParams(placed_coverage=1.01))[sid]["match"] is None


def test_given_positions_are_the_stocks_centroids_and_move_with_their_transforms(clean_row) -> None:
    """Where the stocks stage says a stock stands (its trunk axis) is what the result carries: the same
    identities and transforms as without, and each position mapped by its transform onto its reference's."""
    ref, _, _ = clean_row
    m = rigid(1.0, (2.0, 1.0, 0.2), ref.points.mean(axis=0))
    at = {int(i): ref.points[ref.stock_id == i].mean(axis=0) + [0.0, 0.03, 0.1] for i in np.unique(ref.stock_id)}
    moved = {k: apply(m, v[None])[0] for k, v in at.items()}
    plain = register(ref.points, ref.stock_id, apply(m, ref.points), ref.stock_id)
    placed = register(ref.points, ref.stock_id, apply(m, ref.points), ref.stock_id,
                      reference_positions=at, target_positions=moved)  # fmt: skip
    assert [(t["id"], t["match"]) for t in placed["target"]] == [(t["id"], t["match"]) for t in plain["target"]]
    for r in placed["reference"]:
        assert r["centroid"] == pytest.approx(at[r["id"]].tolist())
    for t in placed["target"]:
        assert t["centroid"] == pytest.approx(moved[t["id"]].tolist())
        assert apply(t["transform"], np.array([t["centroid"]]))[0] == pytest.approx(at[t["match"]], abs=1e-4)
