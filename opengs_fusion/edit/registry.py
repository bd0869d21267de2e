"""The scene's object list: QueryObjects by scene-unique id, found by id or by name with plural handling.

An object's name is its query text ("chair", "office chair"). A target phrase resolves lexically:

- "object 3", "#3", "id 3" -> that id.
- articles are dropped ("the", "a", "an", "this", "that"); "all", "every", "each", "both", "these", "those" and a
  plural head noun ("chairs", "bins", "shelves", "boxes") make the phrase plural.
- the phrase matches objects whose name, with the last word singularised, equals it or ends with it
  ("chair" matches "office chair").
- singular phrase with several matches -> :class:`EditError` (ambiguous, nothing changes); plural -> all matches;
  no match -> :class:`EditError` listing the known names.

Synonyms are the query engine's business (run a query for "couch" and add its objects); the registry is lexical.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Iterable, Iterator

from opengs_fusion.edit.operations import EditError
from opengs_fusion.query.objects import QueryObject

_ARTICLES = {"the", "a", "an", "this", "that", "my", "our"}
_PLURAL_QUANT = {"all", "every", "each", "both", "these", "those"}
_IRREGULAR = {
    "people": "person", "children": "child", "mice": "mouse", "feet": "foot", "teeth": "tooth",
    "leaves": "leaf", "shelves": "shelf", "knives": "knife", "wives": "wife", "lives": "life", "halves": "half",
    "glasses": "glass", "boxes": "box", "couches": "couch", "benches": "bench", "cacti": "cactus",
    "series": "series", "species": "species",
}  # fmt: skip
_ID_RE = re.compile(r"^(?:object|obj|id|#)\s*#?\s*(\d+)$")


def singular(word: str) -> str:
    """English singular of one lowercase word (rules + a few irregulars; unchanged if already singular)."""
    w = word.lower()
    if w in _IRREGULAR:
        return _IRREGULAR[w]
    if len(w) > 3 and w.endswith("ies"):
        return w[:-3] + "y"
    if len(w) > 3 and re.search(r"(ches|shes|sses|xes|zes)$", w):
        return w[:-2]
    if len(w) > 2 and w.endswith("s") and not re.search(r"(ss|us|is)$", w):
        return w[:-1]
    return w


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

    # ------------------------------------------------------------------------------------------------------------
    def find(self, text: str) -> tuple[list[QueryObject], bool]:
        """(matching objects sorted by id, whether the phrase is plural). See the module docstring."""
        t = text.strip().lower()
        m = _ID_RE.match(t)
        if m:
            oid = int(m.group(1))
            return ([self._objects[oid]] if oid in self._objects else []), False
        words = _words(t)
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
        return sorted(hits, key=lambda o: o.id), plural

    def resolve(self, text: str) -> list[QueryObject]:
        """Objects an edit on ``text`` applies to.

        Raises:
            EditError: no match, or a singular phrase matching several objects.
        """
        hits, plural = self.find(text)
        if not hits:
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
