"""The registration result: what ``register`` returns and ``register/result.json`` holds.

``to_json`` gives the document (a field that is None and optional is left out, as ``merged_with`` is for a
stock that is not merged), ``from_json`` / ``load`` read it back. Records also read like that document
(``result["target"][0]["match"]``, ``t.get("merged_with", [])``), for code written against result.json.
"""

from __future__ import annotations

import enum
import json
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from processing.errors import MissingInput

Matrix = list[list[float]]  # row-major 4x4


class MatchStatus(enum.StrEnum):
    MATCHED = "matched"  # a reference stock of its own
    NEW = "new"  # no reference stock: planted, or outside the reference pass
    MERGED = "merged"  # one target cluster holds two reference stocks: ``match`` and ``merged_with``
    FRAGMENT = "fragment"  # a further piece of a reference stock whose largest piece is ``matched``
    REFERENCE = "reference"  # a reference acquisition, its own map
    UNREGISTERED = "unregistered"  # a target whose row has no reference map yet


class _Record(Mapping[str, Any]):
    """A dataclass that reads like its JSON document (a read-only mapping of the keys ``to_json`` writes)."""

    def _present(self) -> dict[str, Any]:
        out = {}
        for f in fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            if value is None and f.default is None:
                continue  # optional and unset: not in the document
            out[f.name] = value
        return out

    def __getitem__(self, key: str) -> Any:
        present = self._present()
        if key not in present:
            raise KeyError(key)
        return present[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._present())

    def __len__(self) -> int:
        return len(self._present())

    def to_json(self) -> dict[str, Any]:
        return {k: _json(v) for k, v in self._present().items()}


def _json(value: Any) -> Any:
    if isinstance(value, _Record):
        return value.to_json()
    if isinstance(value, list):
        return [_json(v) for v in value]
    if isinstance(value, enum.StrEnum):
        return str(value)
    return value


@dataclass
class ReferenceStock(_Record):
    id: int
    centroid: list[float]  # absolute, the input's CRS
    points: int


@dataclass
class TargetStock(_Record):
    id: int
    centroid: list[float]  # absolute, the input's CRS
    points: int
    match: int | None  # the reference stock's id
    status: MatchStatus
    transform: Matrix | None  # target stock's absolute coordinates onto the reference; None when unmatched
    fitness: float | None
    inlier_rmse: float | None
    inliers: int | None
    merged_with: list[int] | None = None  # status merged: the other reference stocks it holds
    residual_m: float | None = None  # (register stage) registered centroid to its reference stock's
    field_transform: Matrix | None = None  # (register stage) no transform of its own: the row's field's


@dataclass
class RegistrationResult(_Record):
    reference: list[ReferenceStock]
    target: list[TargetStock]  # in row order
    unmatched_reference: list[int]
    seconds: float = 0.0
    method: str | None = None  # global | paper (None: no registration ran, a map of itself)
    role: str | None = None  # (register stage) reference | target
    reference_stocks: str | None = None  # (register stage) the reference's stocks.ply it was registered on

    def matched(self) -> int:
        return sum(t.match is not None for t in self.target)

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> RegistrationResult:
        ref = [ReferenceStock(int(r["id"]), list(r["centroid"]), int(r["points"])) for r in doc["reference"]]
        names = {f.name for f in fields(TargetStock)}
        tgt = [TargetStock(**{**{k: v for k, v in t.items() if k in names}, "status": MatchStatus(t["status"])})
               for t in doc["target"]]  # fmt: skip
        return cls(ref, tgt, list(doc["unmatched_reference"]), float(doc.get("seconds", 0.0)), doc.get("method"),
                   doc.get("role"), doc.get("reference_stocks"))  # fmt: skip

    @classmethod
    def load(cls, path: Path) -> RegistrationResult:
        if not Path(path).is_file():
            raise MissingInput(f"missing stage output {path}")
        return cls.from_json(json.loads(Path(path).read_text()))
