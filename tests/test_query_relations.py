"""Spatial relations in a query ("bin near the chair"): parsing, and the engine keeping the target's objects that
are in the relation with an object of the anchor, on the hand-built query room (tests/hand_room.py)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hand_room import BIN_CENTERS, FakeTextEncoder

from opengs_fusion.map.snapshot import MapSnapshot
from opengs_fusion.query import QueryEngine
from opengs_fusion.query.engine import QueryConfig
from opengs_fusion.query.relations import Relation, RelationConfig, parse_relation


@pytest.mark.parametrize("text, expected", [
    ("pictures on the wall", Relation("pictures", "on", "touching", "the wall")),
    ("the chair next to the table", Relation("the chair", "next to", "near", "the table")),
    ("Lamp NEAR the sofa", Relation("Lamp", "NEAR", "near", "the sofa")),
    ("bin by the door", Relation("bin", "by", "near", "the door")),
    ("something to sit on", None),  # "on" with nothing after it
    ("the chair on the", None),  # determiners only after it
    ("on the table", None),  # nothing before it
    ("coffee table", None),
    ("the wooden table with a monitor on it", Relation("the wooden table", "on", "touching", "a monitor")),
    ("a wall with pictures on it", Relation("a wall", "on", "touching", "pictures")),
    ("the sofa with a lamp next to it", Relation("the sofa", "next to", "near", "a lamp")),
    ("a cabinet with a lamp on top", Relation("a cabinet", "on", "touching", "a lamp")),
    ("a table with the on it", None),  # determiners only between "with" and the relation
])
def test_parse_relation(text: str, expected: Relation | None) -> None:
    assert parse_relation(text) == expected


def test_bin_near_the_chair_keeps_the_bin_within_reach(query_room: tuple[MapSnapshot, dict[str, np.ndarray]]) -> None:
    """The bin at (1, 0) is 0.85 m from the chair's side, the one at (-1, 0.6) 1.34 m: "near" (1 m) keeps the first;
    "on the floor" keeps both (they stand on it); the objects carry the whole phrase."""
    snap, _ = query_room
    eng = QueryEngine(FakeTextEncoder())
    both = eng.query(snap, "bins", mode="fixed", threshold=0.8)
    assert len(both.objects) == 2
    near = eng.query(snap, "bins near the chair", mode="fixed", threshold=0.8)
    assert len(near.objects) == 1 and near.reason == ""
    np.testing.assert_allclose(near.objects[0].box.center[:2], BIN_CENTERS[0][:2], atol=0.1)
    assert near.objects[0].query == "bins near the chair"
    assert "target_total_ms" in near.timings and "anchor_total_ms" in near.timings
    on = eng.query(snap, "bins on the floor", mode="fixed", threshold=0.8)
    assert len(on.objects) == 2
    off = QueryEngine(FakeTextEncoder(), config=dataclasses.replace(QueryConfig(),
                                                                    relations=RelationConfig(enabled=False)))
    assert off.query(snap, "bins near the chair", mode="fixed", threshold=0.8).objects == []  # an unknown phrase


def test_no_object_in_the_relation_says_why(query_room: tuple[MapSnapshot, dict[str, np.ndarray]]) -> None:
    snap, _ = query_room
    eng = QueryEngine(FakeTextEncoder(), config=dataclasses.replace(QueryConfig(),
                                                                    relations=RelationConfig(near_m=0.5)))
    res = eng.query(snap, "bins near the chair", mode="fixed", threshold=0.8)
    assert res.objects == []
    assert res.reason == "2 bins found, none within 0.50 m of any chair (1 found)"
