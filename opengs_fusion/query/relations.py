"""Spatial relations in a query: "pictures on the wall", "the chair next to the table", "lamp near the sofa".

A text encoder embeds such a phrase as one sentence, so "picture on the wall" lands between "picture" and "wall"
and its best regions are often the wall itself. The engine instead answers the phrase in three steps
(:meth:`~opengs_fusion.query.engine.QueryEngine.query`): the *target* ("pictures") is queried on its own (in the
query's mode), the *anchor* ("the wall") by a fixed-threshold query of its core regions
(``RelationConfig.anchor_threshold``), and the target's objects are kept when the relation holds with some anchor
object:

* "touching" (on, against): some Gaussian of the target lies within ``RelationConfig.touch_m`` of one of the
  anchor's (assumption: 0.10 m, two 5 cm voxels: a picture hangs on the wall's surface, a lamp stands on the
  table's top);
* "near" (near, next to, beside, by): within ``RelationConfig.near_m`` (assumption: 1.0 m, within reach).

Only these two kinds are parsed; words such as "under" or "above" need a gravity direction the map does not always
have, and stay part of the phrase the encoder reads.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from opengs_fusion.query.phrase import DETERMINERS

RELATION_WORDS: dict[tuple[str, ...], str] = {
    ("next", "to"): "near",
    ("close", "to"): "near",
    ("near",): "near",
    ("beside",): "near",
    ("by",): "near",
    ("on",): "touching",
    ("against",): "touching",
}
"""Relation words (as word tuples, longest first when matched) -> relation kind."""


@dataclasses.dataclass(frozen=True)
class RelationConfig:
    """Spatial relations in queries.

    Attributes:
        enabled: parse relations (False: the whole phrase goes to the encoder, as before).
        touch_m: largest gap between target and anchor Gaussians for "touching", metres (assumption: 0.10).
        near_m: ... for "near", metres (assumption: 1.0).
        anchor_threshold: the anchor is found by a fixed-threshold query at this normalised similarity, its
            core regions (assumption: 0.8; the relation needs where the anchor is, not its instances, and an
            adaptive query of "wall", a large class, took 3-7 s on the synthetic rooms). None = the query's own
            mode for the anchor too.
    """

    enabled: bool = True
    touch_m: float = 0.10
    near_m: float = 1.0
    anchor_threshold: float | None = 0.8


@dataclasses.dataclass(frozen=True)
class Relation:
    """A parsed relation: ``target`` (typed words before it), ``word`` (as typed, e.g. "next to"), ``kind``
    ("touching" or "near") and ``anchor`` (typed words after it)."""

    target: str
    word: str
    kind: str
    anchor: str


def parse_relation(text: str) -> Relation | None:
    """The first relation of ``text`` with words on both sides, or None ("something to sit on", "table").

    The anchor must hold a word besides determiners and pronouns ("the chair on the" is no relation); the target
    keeps its words as typed. "X with Y on it" (or "on top", "against it", "next to it") puts the pronoun's
    referent first: the target is X, the anchor Y.
    """
    words = text.strip().split()
    lower = [w.lower() for w in words]
    back = _with_pronoun(words, lower)
    if back is not None:
        return back
    for i in range(1, len(words) - 1):
        for key in sorted(RELATION_WORDS, key=len, reverse=True):
            if tuple(lower[i:i + len(key)]) != key:
                continue
            anchor = words[i + len(key):]
            if not [w for w in anchor if w.lower() not in DETERMINERS and w.lower() not in PRONOUN_ENDS]:
                continue  # nothing to find after it ("the chair on the", "a shelf with books on it")
            return Relation(" ".join(words[:i]), " ".join(words[i:i + len(key)]), RELATION_WORDS[key],
                            " ".join(anchor))
    return None


PRONOUN_ENDS: tuple[str, ...] = ("it", "top", "them")
"""Last words of "X with Y <relation> it / top / them": the relation points back at X."""


def _with_pronoun(words: list[str], lower: list[str]) -> Relation | None:
    """ "the table with a monitor on it" -> Relation("the table", "on", "touching", "a monitor"), else None."""
    if len(words) < 5 or lower[-1] not in PRONOUN_ENDS or "with" not in lower[1:-3]:
        return None
    w = lower.index("with", 1)
    for key in sorted(RELATION_WORDS, key=len, reverse=True):
        if tuple(lower[len(words) - 1 - len(key):-1]) != key:
            continue
        anchor = words[w + 1:len(words) - 1 - len(key)]
        if [x for x in anchor if x.lower() not in DETERMINERS]:
            return Relation(" ".join(words[:w]), " ".join(words[len(words) - 1 - len(key):-1]), RELATION_WORDS[key],
                            " ".join(anchor))
    return None


def relation_limit(kind: str, config: RelationConfig) -> float:
    """The largest target-anchor gap of relation ``kind``, metres: ``touch_m`` ("touching") or ``near_m``."""
    return config.touch_m if kind == "touching" else config.near_m


def relation_holds(target: np.ndarray, anchor: cKDTree, kind: str, config: RelationConfig) -> bool:
    """Whether ``target`` (float [P, 3] Gaussian means, world metres) is in relation ``kind`` with the anchor
    points (a KD-tree over them): the nearest pair is within :func:`relation_limit`."""
    if target.shape[0] == 0 or anchor.n == 0:
        return False
    d, _ = anchor.query(np.asarray(target, np.float64), k=1, distance_upper_bound=relation_limit(kind, config))
    return bool(np.isfinite(d).any())


__all__ = ["PRONOUN_ENDS", "RELATION_WORDS", "Relation", "RelationConfig", "parse_relation", "relation_holds",
           "relation_limit"]
