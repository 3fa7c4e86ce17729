"""Persistent stock ids through publish: a reference creates them, targets take them, and an admin's
promotion of a published target to reference keeps them (its stocks are the map from then on)."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np

from logbook import Logbook
from logbook.api_queries import promote_reference
from processing import publish
from processing.geo import parse_crs
from processing.ingest import Plan

CRS = parse_crs("EPSG:32632")
X0, Y0 = 322_400.0, 5_189_800.0
SHIFT = np.eye(4)
SHIFT[:3, 3] = [0.02, -0.01, 0.0]  # what a registration hands over: the stock moved onto the map


def _plan(acq: int, role: str, reference: int | None) -> Plan:
    return Plan(acquisition_id=acq, uuid=f"u{acq}", row="4", row_assigned_by="driver", role=role,
                acq_dir=Path("/nonexistent"), work_dir=Path("/nonexistent"), reference_acquisition_id=reference,
                reference_stocks=None, row_margin_m=None, row_needs_confirmation=False, gnss_grade="rtk")  # fmt: skip


def _stock(index: int, along: float, match: int | None, status: str | None = None) -> dict:
    return {"id": index, "centroid": [X0 + along, Y0, 480.5], "match": match, "status": status,
            "transform": SHIFT.tolist() if match is not None else None, "height_m": 0.9}  # fmt: skip


def _publish(conn: sqlite3.Connection, plan: Plan, stocks: list[dict]) -> dict[int, int | None]:
    publish._write(conn, plan, {"target": stocks}, {}, CRS)
    return {int(r[0]): r[1] for r in conn.execute(
        "SELECT target_index, stock_id FROM stock_observations WHERE acquisition_id=? AND target_index IS NOT NULL",
        (plan.acquisition_id,))}  # fmt: skip


def _missing(conn: sqlite3.Connection, acq: int) -> set[int]:
    return {r[0] for r in conn.execute(
        "SELECT stock_id FROM stock_observations WHERE acquisition_id=? AND status='missing'", (acq,))}  # fmt: skip


def test_identities_go_on_through_a_promotion(tmp_path: Path) -> None:
    with Logbook(tmp_path / "logbook.sqlite") as book:
        conn = book.reader().conn
        for acq, role in ((1, "reference"), (2, "target"), (3, "target")):
            conn.execute("INSERT INTO acquisitions (id, uuid, row, role, state, started_at) VALUES (?,?,?,?,?,?)",
                         (acq, f"u{acq}", "4", role, "closed", f"2026-0{acq + 4}-01T10:00:00Z"))  # fmt: skip
        conn.commit()

        # reference: stocks 1-4 along the row, 1 m apart
        ref = book.submit(lambda c: _publish(c, _plan(1, "reference", None),
                                             [_stock(i, float(i), i) for i in range(1, 5)])).result()  # fmt: skip
        assert sorted(ref) == [1, 2, 3, 4] and len(set(ref.values())) == 4

        # target 2 (its own stock numbering): sees reference stocks 2-4, one new stock at 5 m, not stock 1
        tgt2 = [_stock(1, 2.0, 2), _stock(2, 3.0, 3), _stock(3, 4.0, 4), _stock(4, 5.0, None, "new")]
        ids2 = book.submit(lambda c: _publish(c, _plan(2, "target", 1), tgt2)).result()
        assert [ids2[i] for i in (1, 2, 3)] == [ref[2], ref[3], ref[4]]
        new_id = ids2[4]
        assert new_id not in ref.values()
        assert book.submit(lambda c: _missing(c, 2)).result() == {ref[1]}

        # the admin promotes target 2: its stocks are the map, its numbering the ordinals
        assert book.submit(lambda c: promote_reference(c, 2, "2026-07-01T00:00:00Z")).result() == 1
        # target 3 registered onto acquisition 2's stocks: matches carry 2's stock numbers
        tgt3 = [_stock(1, 2.0, 1), _stock(2, 3.0, 2), _stock(3, 5.0, 4), _stock(4, 1.01, None, "new")]
        ids3 = book.submit(lambda c: _publish(c, _plan(3, "target", 2), tgt3)).result()
        assert [ids3[i] for i in (1, 2, 3)] == [ref[2], ref[3], new_id]  # the same stocks, the same ids
        # a stock the new map lacks (reference stock 1, not seen by 2) comes back under its old id
        assert ids3[4] == ref[1]
        assert book.submit(lambda c: _missing(c, 3)).result() == {ref[4]}  # on the map, not seen

        # acquisition 2 processed again, now as the row's reference: it keeps its ids, creates none
        n_stocks = conn.execute("SELECT count(*) FROM stocks").fetchone()[0]
        again = book.submit(lambda c: _publish(c, _plan(2, "reference", None),
                                               [{**s, "match": s["id"], "status": None} for s in tgt2])).result()  # fmt: skip
        assert again == ids2
        assert conn.execute("SELECT count(*) FROM stocks").fetchone()[0] == n_stocks
        x = conn.execute("SELECT x FROM stocks WHERE id=?", (ref[2],)).fetchone()[0]
        assert abs(x - (X0 + 2.0 + 0.02)) < 1e-6  # its position is now the promoted map's


def test_trunk_diameters_go_with_their_observations(tmp_path: Path) -> None:
    stocks_json = tmp_path / "stocks.json"
    stocks_json.write_text('{"stocks": [{"id": 1, "diameter_m": 0.081}, {"id": 2, "diameter_m": null}, {"id": 3}]}')
    diameters = publish.trunk_diameters(stocks_json)
    assert diameters == {1: 0.081}  # stocks without a cylinder fit have none
    assert publish.trunk_diameters(tmp_path / "absent.json") == {}
    with Logbook(tmp_path / "logbook.sqlite") as book:
        conn = book.reader().conn
        conn.execute("INSERT INTO acquisitions (id, uuid, row, role, state, started_at) VALUES (1,'u1','4','reference','closed','2026-05-01T10:00:00Z')")
        conn.commit()
        book.submit(lambda c: publish._write(c, _plan(1, "reference", None), {"target": [_stock(i, float(i), i) for i in (1, 2, 3)]},
                                             {}, CRS, diameters)).result()  # fmt: skip
        got = dict(conn.execute("SELECT target_index, diameter_m FROM stock_observations WHERE acquisition_id=1").fetchall())
    assert got == {1: 0.081, 2: None, 3: None}
