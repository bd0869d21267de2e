"""The scene's object list: QueryObjects by scene-unique id, found by id or by name with plural handling.

An object's name is its query text ("chair", "office chair"). A target phrase resolves lexically:

- "object 3", "#3", "id 3" -> that id.
- articles are dropped ("the", "a", "an", "this", "that"); "all", "every", "each", "both", "these", "those" and a
  plural head noun ("chairs", "bins", "shelves", "boxes") make the phrase plural.
- the phrase matches objects whose name, with the last word singularised, equals it or ends with it
  ("chair" matches "office chair").
- singular phrase with several matches -> :class:`EditError` (ambiguous, nothing changes); plural -> all matches;
  no match -> :class:`EditError` listing the known names.

Synonyms are the query engine's business; the registry is lexical. When no stored object matches a phrase,
:func:`ground_targets` asks the query engine (through a ``find`` callable: text -> objects) for the phrase's
name -- articles and quantifiers dropped, last word singularised ("the bins" -> "bin") -- and stores what it
chose:

- plural phrase ("the bins", "all chairs") -> every object the query returned;
- singular phrase ("the chair") -> the one with the highest confidence (``QueryObject.confidence``, or ``score``
  where a result carries none), not an "ambiguous" error: the user named one object and the query ranked them;
- nothing returned -> :class:`EditError` "no <phrase> found in this map", and the registry is unchanged.

A superlative picks one object of those a phrase matches, stored or found: "the smallest chair" / "the biggest
(largest) box" by box volume, "the tallest / shortest lamp" by vertical extent, "the highest / lowest picture" by
the box centre's height (world z, metres); the superlative is not part of the name or of the query text.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable, Iterable, Iterator, Sequence

import numpy as np

from opengs_fusion.edit.operations import EditError, EditOp
from opengs_fusion.query.engine import QueryResult
from opengs_fusion.query.objects import QueryObject
from opengs_fusion.query.phrase import singular
from opengs_fusion.query.relations import parse_relation

#: text -> what a query found: a QueryResult (its ``reason`` is quoted when it found nothing) or its objects.
Finder = Callable[[str], "QueryResult | Sequence[QueryObject]"]

_ARTICLES = {"the", "a", "an", "this", "that", "my", "our"}
_SUPERLATIVES = {"smallest": ("volume", -1), "biggest": ("volume", 1), "largest": ("volume", 1),
                 "tallest": ("height", 1), "shortest": ("height", -1), "highest": ("z", 1), "lowest": ("z", -1)}


def _superlative(words: list[str]) -> tuple[str | None, list[str]]:
    """(the superlative among ``words`` or None, the words without it)."""
    sup = next((w for w in words if w in _SUPERLATIVES), None)
    return sup, [w for w in words if w != sup]


def _extreme(objects: Sequence[QueryObject], superlative: str) -> QueryObject:
    """The object a superlative picks (box volume, vertical extent or centre height; ties: lowest id)."""
    key, sign = _SUPERLATIVES[superlative]

    def value(o: QueryObject) -> float:
        size = np.asarray(o.box.size, np.float64)
        if key == "volume":
            return float(np.prod(size))
        if key == "height":  # the box's extent along world z, whatever its rotation
            return float(np.abs(np.asarray(o.box.rotation, np.float64)[2]) @ size)
        return float(o.box.center[2])

    return max(objects, key=lambda o: (sign * value(o), -int(o.id)))
_PLURAL_QUANT = {"all", "every", "each", "both", "these", "those"}
_ID_RE = re.compile(r"^(?:object|obj|id|#)\s*#?\s*(\d+)$")


def confidence_of(obj: QueryObject) -> float:
    """The object's confidence in [0, 1] (``QueryObject.confidence``; its ``score`` where it has none)."""
    return float(getattr(obj, "confidence", obj.score))


def _words(text: str) -> list[str]:
    return re.findall(r"[a-z0-9]+", text.lower())


def normalize_name(text: str) -> list[str]:
    """Lowercase words without articles, last word singularised."""
    w = [x for x in _words(text) if x not in _ARTICLES and x not in _PLURAL_QUANT]
    if w:
        w[-1] = singular(w[-1])
    return w


class ObjectRegistry:
    """QueryObjects by scene-unique int id (the object's ``id`` field is rewritten to it)."""

    def __init__(self, objects: Iterable[QueryObject] = ()) -> None:
        self._objects: dict[int, QueryObject] = {}
        self.next_id = 0
        for o in objects:
            self.add(o, keep_id=True)

    def __len__(self) -> int:
        return len(self._objects)

    def __iter__(self) -> Iterator[QueryObject]:
        return iter(sorted(self._objects.values(), key=lambda o: o.id))

    def __contains__(self, oid: object) -> bool:
        return oid in self._objects

    def names(self) -> list[str]:
        """Distinct object names (query texts), sorted."""
        return sorted({o.query for o in self._objects.values()})

    # ------------------------------------------------------------------------------------------------------------
    def add(self, obj: QueryObject, *, keep_id: bool = False) -> int:
        """Store an object; returns its registry id (a fresh one unless ``keep_id`` and that id is free)."""
        oid = int(obj.id) if keep_id and int(obj.id) not in self._objects and int(obj.id) >= 0 else self.next_id
        self._objects[oid] = dataclasses.replace(obj, id=oid)
        self.next_id = max(self.next_id, oid + 1)
        return oid

    def add_result(self, objects: Iterable[QueryObject], replace: bool = True) -> list[int]:
        """Add the objects of a query result (``QueryResult.objects``); ``replace`` drops earlier objects with the
        same query text first (re-running a query refreshes its objects). Returns the new ids."""
        objs = list(objects)
        if replace:
            for q in {o.query for o in objs}:
                for o in [x for x in self._objects.values() if x.query == q]:
                    del self._objects[o.id]
        return [self.add(o) for o in objs]

    def put(self, obj: QueryObject) -> None:
        """Store ``obj`` under its own id (update after an edit, or re-insert on undo)."""
        self._objects[int(obj.id)] = obj
        self.next_id = max(self.next_id, int(obj.id) + 1)

    def get(self, oid: int) -> QueryObject:
        try:
            return self._objects[int(oid)]
        except KeyError:
            raise EditError(f"no object with id {oid}") from None

    def remove(self, oid: int) -> QueryObject:
        obj = self.get(oid)
        del self._objects[int(oid)]
        return obj

    def discard(self, ids: Iterable[int]) -> None:
        """Remove these ids where present (roll back objects added for an edit that then failed)."""
        for oid in ids:
            self._objects.pop(int(oid), None)

    # ------------------------------------------------------------------------------------------------------------
    def find(self, text: str) -> tuple[list[QueryObject], bool]:
        """(matching objects sorted by id, whether the phrase is plural). See the module docstring."""
        t = text.strip().lower()
        m = _ID_RE.match(t)
        if m:
            oid = int(m.group(1))
            return ([self._objects[oid]] if oid in self._objects else []), False
        sup, words = _superlative(_words(t))
        plural = any(w in _PLURAL_QUANT for w in words)
        content = [w for w in words if w not in _ARTICLES and w not in _PLURAL_QUANT]
        if not content:
            return [], plural
        last = content[-1]
        raw_names = [_words(o.query) for o in self._objects.values()]
        if singular(last) != last and not any(n and n[-1] == last for n in raw_names):
            plural = True
        target = normalize_name(" ".join(content))
        hits = []
        for o in self._objects.values():
            name = normalize_name(o.query)
            if name[-len(target):] == target and len(name) >= len(target):
                hits.append(o)
        if sup is not None and hits:  # "the smallest chair": one of them
            return [_extreme(hits, sup)], False
        return sorted(hits, key=lambda o: o.id), plural

    def resolve(self, text: str) -> list[QueryObject]:
        """Objects an edit on ``text`` applies to.

        Raises:
            EditError: no match, or a singular phrase matching several objects.
        """
        hits, plural = self.find(text)
        if not hits:
            if _ID_RE.match(text.strip().lower()):  # "object 5": list the ids there are
                known = ", ".join(f"{o.id} {o.query}" for o in sorted(self._objects.values(), key=lambda o: o.id))
                known = known or "none; run a query first"
                raise EditError(f"no object matches {text.strip()!r} (object ids: {known})")
            known = ", ".join(self.names()) or "none; run a query first"
            raise EditError(f"no object matches {text.strip()!r} (known objects: {known})")
        if len(hits) > 1 and not plural:
            ids = ", ".join(str(o.id) for o in hits)
            noun = normalize_name(text)[-1] if normalize_name(text) else text
            raise EditError(
                f"{text.strip()!r} is ambiguous: {len(hits)} objects match (ids {ids}); "
                f"say 'all {noun}s' or name one as 'object <id>'"
            )
        return hits

    # ------------------------------------------------------------------------------------------------------------
    def __checkpoint_state__(self) -> dict:
        return {"objects": list(self), "next_id": self.next_id}

    @classmethod
    def __from_checkpoint_state__(cls, state: dict) -> ObjectRegistry:
        reg = cls()
        for o in state["objects"]:
            reg.put(o)
        reg.next_id = max(reg.next_id, int(state["next_id"]))
        return reg


# ----------------------------------------------------------------------------------------------------------------
# Phrases the registry does not know: ask the query engine


def target_query(text: str) -> tuple[str, str, bool] | None:
    """How an object phrase is looked up by a query: (phrase as said, query text, plural), or None for an id
    phrase ("object 3") or a phrase without content words.

    "the bins" -> ("bins", "bin", True); "the office chair" -> ("office chair", "office chair", False);
    "all chairs" -> ("chairs", "chair", True); with a spatial relation (``query.relations``) the target's noun
    decides the number: "the bins next to the sofa" -> ("bins next to sofa", "bin next to sofa", True).
    """
    t = text.strip().lower()
    if _ID_RE.match(t):
        return None
    sup, words = _superlative(_words(t))
    content = [w for w in words if w not in _ARTICLES and w not in _PLURAL_QUANT]
    if not content:
        return None
    said = " ".join(content)
    rel = parse_relation(said)
    head = _words(rel.target) if rel is not None else content
    plural = sup is None and (any(w in _PLURAL_QUANT for w in words) or singular(head[-1]) != head[-1])
    if rel is not None:
        query = f"{' '.join(normalize_name(rel.target))} {rel.word} {' '.join(normalize_name(rel.anchor))}"
    else:
        query = " ".join(normalize_name(said))
    return (said if sup is None else f"{sup} {said}"), query, plural


@dataclasses.dataclass
class Grounded:
    """Objects a query found for one target phrase of an edit.

    Attributes:
        target: the op's target as written ("the bins"). query: the query text that was run ("bin").
        plural: whether the phrase means every match. found: how many objects the query returned.
        objects: the chosen objects, with their new registry ids (all for a plural phrase, the most confident
            one for a singular phrase).
        reading: what the query read in place of a phrase the text encoder did not know ("small sofa" for
            "settee", ``QueryResult.reading``; "" when it read the phrase as typed).
    """

    target: str
    query: str
    plural: bool
    found: int
    objects: list[QueryObject]
    reading: str = ""

    def describe(self) -> str:
        """One line: which objects were chosen (ids, names, confidences, box centres in world metres)."""
        parts = [f"object {o.id} {o.query} {confidence_of(o):.2f} at "
                 f"({', '.join(f'{x:.2f}' for x in o.box.center)})" for o in self.objects]
        sup, _ = _superlative(_words(self.target.lower()))
        how = "all" if self.plural else f"the {sup} of {self.found}" if sup else f"the most confident of {self.found}"
        read = f" (read as {self.reading!r})" if self.reading else ""
        return f"{self.target!r}: query {self.query!r}{read} found {self.found}; using {how}: " + "; ".join(parts)


def ground_targets(
    registry: ObjectRegistry, ops: Sequence[EditOp], find: Finder
) -> tuple[list[EditOp], list[Grounded]]:
    """Make every op's target resolvable: phrases no stored object matches are looked up with ``find`` (see the
    module docstring); the chosen objects are added to ``registry``.

    Args:
        registry: the scene's objects (the chosen objects are added to it).
        ops: the parsed edit.
        find: query text -> the query's result (``QueryEngine.query``) or its objects, any order.
    Returns:
        (ops, groundings): the ops, a singular phrase's target rewritten to ``object <id>`` of the chosen object;
        one :class:`Grounded` per looked-up phrase. Call ``registry.discard`` on their objects' ids to roll back.
    Raises:
        EditError: "no <phrase> found in this map" (and the result's ``reason``, if any) when a query returns
            nothing; ``registry`` is then unchanged.
    """
    out: list[EditOp] = []
    done: dict[str, Grounded] = {}
    try:
        for op in ops:
            key = op.target.strip().lower()
            spec = target_query(op.target)
            if key not in done and (spec is None or registry.find(op.target)[0]):
                out.append(op)
                continue
            if key not in done:
                done[key] = _ground_one(registry, op.target, spec, find)  # type: ignore[arg-type]
            g = done[key]
            out.append(op if g.plural else dataclasses.replace(op, target=f"object {g.objects[0].id}"))
    except BaseException:
        registry.discard(o.id for g in done.values() for o in g.objects)
        raise
    return out, list(done.values())


def _ground_one(registry: ObjectRegistry, target: str, spec: tuple[str, str, bool], find: Finder) -> Grounded:
    said, query, plural = spec
    answer = find(query)
    objects = answer.objects if isinstance(answer, QueryResult) else answer
    found = sorted(objects, key=confidence_of, reverse=True)
    if not found:
        reason = str(getattr(answer, "reason", "") or "")
        raise EditError(f"no {said} found in this map" + (f" ({reason})" if reason else ""))
    sup, _ = _superlative(_words(said))
    chosen = found if plural else [_extreme(found, sup)] if sup is not None else found[:1]
    ids = registry.add_result(chosen, replace=False)
    return Grounded(target=target.strip(), query=query, plural=plural, found=len(found),
                    objects=[registry.get(i) for i in ids], reading=str(getattr(answer, "reading", "") or ""))
