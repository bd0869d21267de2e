"""A built-in grammar for common edit phrasings (offline; the LLM mode handles the rest).

``parse_instruction("move the chair 1 m to the left and rotate it by 90 degrees")`` ->
``[EditOp("translate", "the chair", vector=(-1, 0, 0)), EditOp("rotate", "the chair", angle_deg=90)]``.

Covered:

- translate: move / shift / push / pull / slide / drag / put / bring / lift / raise / lower + distance + direction,
  in either order ("1 m to the left", "to the left by 1 m", "30 cm up", "left 1m"); several pairs per clause
  ("1 m left and 20 cm up"). Units m / cm / mm / ft / in (metres when a bare number is given); number words
  one..ten, "a", "half a". Directions left / right / forward(s) / ahead / back / backward(s) / up(ward(s)) /
  down(ward(s)); "raise"/"lift" imply up and "lower" down. Vectors are (right, forward, up) of the op's frame
  (see :mod:`opengs_fusion.edit.operations`).
- rotate: rotate / turn / spin / twist + angle (degrees, "deg", "°", radians) + clockwise / counterclockwise /
  anticlockwise / "to the left" (= counterclockwise) / "to the right" (= clockwise), "a quarter turn" (90),
  "a half turn" / "around" (180); axis "about the x/y/z axis" (default: up). Counterclockwise seen from above is
  positive. A direction without an angle means 90 degrees.
- scale: "make the table 20% bigger / smaller / larger", "twice as big", "half as big", "3 times bigger",
  "taller" (height axis), "wider" (box w axis), "longer" (box l axis), "shorter" (height), "narrower";
  "scale / resize the table by 1.5 / by 150% / to 50% / by a factor of 2 [along the z axis]", "scale up/down by
  20%", "enlarge / grow / shrink the table by 20%", "double / halve the table". A comparative without an amount
  means 20% (assumption).
- delete: delete / remove / erase / discard / get rid of / take away / throw away / throw out.
- clauses joined by "and", "then", ",", ";" when the next clause starts with a verb; "it" / "them" / "that" /
  "those" refer to the previous clause's target.

Unparseable text raises :class:`EditError` naming the clause. Bounded work: an instruction longer than
``MAX_INSTRUCTION_CHARS`` or with more than ``MAX_OPERATIONS`` clauses is refused with an EditError before any
parsing, and every pattern here runs in time linear in the text (the trailing punctuation is stripped with
``str.rstrip``, not a ``[...]+$`` regex, which backtracks quadratically on a long run of "!" not at the end).
"""

from __future__ import annotations

import dataclasses
import math
import re

from opengs_fusion.edit.operations import EditError, EditOp

DEFAULT_STEP = 0.2  # comparative without an amount ("bigger"): 20 % (assumption)
MAX_INSTRUCTION_CHARS = 1000  # assumption: ten times a long spoken instruction; the GUI and LLM mode share it
MAX_OPERATIONS = 20  # assumption: clauses per instruction; one undo step holds a copy of every touched row

_DELETE = r"delete|remove|erase|discard|get rid of|take away|throw away|throw out"
_ROTATE = r"rotate|turn|spin|twist"
_SCALE = r"scale|resize|enlarge|grow|shrink|make|double|halve"
_MOVE = r"move|shift|push|pull|slide|drag|put|bring|lift|raise|lower|translate"
_VERBS = f"{_DELETE}|{_ROTATE}|{_SCALE}|{_MOVE}"
_SPLIT = re.compile(rf"\s*(?:,\s*and\s+then|,\s*then|,\s*and|\band\s+then|\bthen|\band|,|;)\s+(?=(?:{_VERBS})\b)")

_WORDNUM = {"a": 1.0, "an": 1.0, "one": 1.0, "two": 2.0, "three": 3.0, "four": 4.0, "five": 5.0, "six": 6.0,
            "seven": 7.0, "eight": 8.0, "nine": 9.0, "ten": 10.0, "half a": 0.5, "half an": 0.5, "half": 0.5}
_UNITS = {"mm": 1e-3, "millimeter": 1e-3, "millimetre": 1e-3, "cm": 1e-2, "centimeter": 1e-2, "centimetre": 1e-2,
          "m": 1.0, "meter": 1.0, "metre": 1.0, "ft": 0.3048, "feet": 0.3048, "foot": 0.3048, "in": 0.0254,
          "inch": 0.0254, "inche": 0.0254}
_UNIT_RE = r"(?:mm|millimet(?:er|re)s?|cm|centimet(?:er|re)s?|met(?:er|re)s?|m|ft|feet|foot|inch(?:es)?|in)"
_NUM_RE = r"(?:\d+(?:\.\d+)?|\.\d+)"
_WORD_RE = r"(?:half an?|half|an?|one|two|three|four|five|six|seven|eight|nine|ten)"
_DIST = (
    rf"(?:(?P<{{p}}n>{_NUM_RE})\s*(?P<{{p}}u>{_UNIT_RE})?|(?P<{{p}}w>{_WORD_RE})\s+(?P<{{p}}wu>{_UNIT_RE}))"
    r"(?![a-z])"
)
_DIR = r"(?P<{p}d>left|right|forwards?|ahead|backwards?|back|upwards?|up|downwards?|down)"
_DIRS = {"left": (-1.0, 0.0, 0.0), "right": (1.0, 0.0, 0.0), "forward": (0.0, 1.0, 0.0),
         "forwards": (0.0, 1.0, 0.0), "ahead": (0.0, 1.0, 0.0), "back": (0.0, -1.0, 0.0),
         "backward": (0.0, -1.0, 0.0), "backwards": (0.0, -1.0, 0.0), "up": (0.0, 0.0, 1.0),
         "upward": (0.0, 0.0, 1.0), "upwards": (0.0, 0.0, 1.0), "down": (0.0, 0.0, -1.0),
         "downward": (0.0, 0.0, -1.0), "downwards": (0.0, 0.0, -1.0)}
_PAIR_DIST_DIR = re.compile(
    r"(?<![a-z0-9.])" + _DIST.format(p="a") + r"\s+(?:further\s+|more\s+)?(?:(?:to|towards)\s+the\s+|to\s+)?"
    + _DIR.format(p="a") + r"\b"
)
_PAIR_DIR_DIST = re.compile(
    r"(?:(?:to|towards)\s+the\s+)?\b" + _DIR.format(p="b") + r"\s+(?:by\s+)?(?<![a-z0-9.])" + _DIST.format(p="b")
)
_DIST_ONLY = re.compile(r"(?:by\s+)?(?<![a-z0-9.])" + _DIST.format(p="c"))
_PRONOUNS = {"it", "them", "that", "those", "this", "these", "they"}
_AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0), "vertical": (0.0, 0.0, 1.0),
         "up": (0.0, 0.0, 1.0)}
_BOX_AXES = {"x": 0, "length": 0, "l": 0, "y": 1, "width": 1, "w": 1, "z": 2, "height": 2, "h": 2, "vertical": 2}


def _normalize(text: str) -> str:
    t = text.lower().replace("°", " degrees ").replace("%", " percent ")
    t = re.sub(r"\b(?:please|can you|could you|would you|kindly)\b", " ", t)
    t = t.strip().rstrip("!?.")
    t = re.sub(r"(\d)\s*x\b", r"\1 times", t)  # "2x bigger"
    t = re.sub(r"\bx\s*(\d)", r"\1 times", t) if re.search(r"\bby\s+x\s*\d", t) else t
    return re.sub(r"\s+", " ", t).strip()


def _distance(m: re.Match, p: str) -> float:
    n, u, w, wu = m.group(f"{p}n"), m.group(f"{p}u"), m.group(f"{p}w"), m.group(f"{p}wu")
    value = float(n) if n is not None else _WORDNUM[re.sub(r"\s+", " ", w)]
    unit = (u if n is not None else wu) or "m"
    unit = unit[:-1] if unit.endswith("s") and unit not in ("s",) else unit
    return value * _UNITS[unit]


def _target(text: str, clause: str) -> str:
    t = re.sub(r"\s+(?:by|to the|to|towards the|towards|of|along the|along|about the|about|around the|around|"
               r"further|more)$", "", text.strip())
    t = re.sub(r"^(?:the size of|the scale of)\s+", "", t).strip(" ,")
    if not t:
        raise EditError(f"no object named in {clause!r}")
    return t


_OBJECT_REF = re.compile(r"(?:\b(?:objects?|obj|id)\s*#?\s*|#\s*)\d+(?:\s*(?:,\s*and|,|and)\s*(?:object\s+)?#?\d+)*\b")
"""An object named by its id ("object 2", "obj 2", "#2"; as ``registry`` resolves them): its number is never a
distance."""


def _translate(verb: str, rest: str, clause: str, frame: str) -> tuple[EditOp, str]:
    vec = [0.0, 0.0, 0.0]
    spans: list[int] = []
    work = _OBJECT_REF.sub(lambda m: " " * len(m.group(0)), rest)  # same length: spans index ``rest``
    found = False
    for pat, p in ((_PAIR_DIST_DIR, "a"), (_PAIR_DIR_DIST, "b")):
        for m in pat.finditer(work):
            d = _distance(m, p)
            v = _DIRS[m.group(f"{p}d")]
            vec = [a + d * b for a, b in zip(vec, v)]
            spans.append(m.start())
            found = True
        work = pat.sub(lambda m: " " * len(m.group(0)), work)
    if verb in ("lift", "raise", "lower"):
        sign = -1.0 if verb == "lower" else 1.0
        for m in _DIST_ONLY.finditer(work):
            vec[2] += sign * _distance(m, "c")
            spans.append(m.start())
            found = True
    if not found:
        raise EditError(f"no distance and direction in {clause!r} (e.g. 'move the chair 1 m to the left')")
    target = _target(rest[: min(spans)], clause)
    return EditOp("translate", target, vector=tuple(vec), frame=frame), target


_ANGLE = re.compile(rf"(?P<n>-?{_NUM_RE})\s*(?P<u>degrees?|degs?|radians?|rads?)?(?![a-z0-9])")
_ROT_WORDS = re.compile(
    r"\b(?:by\b|counter[- ]?clockwise|anti[- ]?clockwise|clockwise|ccw|cw|a quarter turn|quarter turn|"
    r"a half turn|half a turn|half turn|a full turn|around\b|about\b|to the left|to the right|left\b|right\b)"
)


def _rotate(rest: str, clause: str, frame: str) -> tuple[EditOp, str]:
    axis = (0.0, 0.0, 1.0)
    work = rest
    m_axis = re.search(r"\b(?:about|around|along)\s+(?:the\s+)?(x|y|z|vertical|up)(?:[- ]?axis)?\b", work)
    if m_axis:
        axis = _AXES[m_axis.group(1)]
        work = work[: m_axis.start()] + " " * (m_axis.end() - m_axis.start()) + work[m_axis.end() :]
    m_id = _OBJECT_REF.match(work)  # "object 3", "objects 1 and 2": their numbers are no angle
    skip = m_id.end() if m_id else 0
    stops = [m.start() for m in (_ANGLE.search(work, skip), _ROT_WORDS.search(work, skip)) if m is not None]
    if m_axis:
        stops.append(m_axis.start())
    if not stops:
        raise EditError(f"no angle or direction in {clause!r} (e.g. 'rotate the lamp by 90 degrees')")
    head, tail = work[: min(stops)], work[min(stops) :]
    angle: float | None = None
    m = _ANGLE.search(tail)
    if m:
        unit = m.group("u") or "degrees"
        angle = float(m.group("n")) * (180.0 / math.pi if unit.startswith("rad") else 1.0)
    elif re.search(r"quarter turn", tail):
        angle = 90.0
    elif re.search(r"half (?:a )?turn|half turn|\baround\b", tail):
        angle = 180.0
    elif re.search(r"full turn", tail):
        angle = 360.0
    sign = 1.0
    if re.search(r"\b(?:counter[- ]?clockwise|anti[- ]?clockwise|ccw)\b", tail):
        sign = 1.0
    elif re.search(r"\b(?:clockwise|cw)\b", tail) or re.search(r"\bright\b", tail):
        sign = -1.0
    has_dir = bool(re.search(r"clockwise|\bcc?w\b|\bleft\b|\bright\b", tail))
    if angle is None:
        if not has_dir:
            raise EditError(f"no angle in {clause!r} (e.g. 'rotate the lamp by 90 degrees')")
        angle = 90.0
    target = _target(head, clause)
    return EditOp("rotate", target, angle_deg=sign * angle, axis=axis, frame=frame), target


_COMPARATIVE = {"bigger": (None, 1), "larger": (None, 1), "greater": (None, 1), "smaller": (None, -1),
                "tinier": (None, -1), "taller": (2, 1), "higher": (2, 1), "shorter": (2, -1), "wider": (1, 1),
                "broader": (1, 1), "narrower": (1, -1), "thinner": (1, -1), "longer": (0, 1)}
_AMOUNT = re.compile(
    rf"(?:by\s+)?(?:(?P<pct>{_NUM_RE})\s*percent|(?P<times>{_NUM_RE}|two|three|four|five|ten)\s*times|"
    r"(?P<twice>twice)|(?P<half>half))"
)


def _factors(axis: int | None, f: float) -> tuple[float, float, float]:
    if axis is None:
        return (f, f, f)
    out = [1.0, 1.0, 1.0]
    out[axis] = f
    return tuple(out)  # type: ignore[return-value]


def _num(s: str) -> float:
    return _WORDNUM.get(s, None) or float(s)


_SCALE_AXIS = re.compile(r"\b(?:along|in)\s+(?:the\s+)?(x|y|z|length|width|height|vertical)(?:[- ]?(?:axis|direction))?"
                         r"\b")
_AS_BIG = re.compile(r"\b(?:(?P<k>twice|half|\d+(?:\.\d+)?\s*times|two times|three times)\s+(?:as\s+)?"
                     r"(?:big|large|tall|wide|long)(?:\s+as\s+(?:before|now|it is))?|half the size)\b")
_BY_FACTOR = re.compile(rf"\b(?:by|to)\s+(?:a\s+factor\s+of\s+)?(?P<n>{_NUM_RE})\s*(?P<pct>percent)?|\bby\s+half\b")


def _scale_axis(rest: str) -> tuple[int | None, str]:
    """An "along the z axis" phrase -> (box axis index, text before it); (None, rest) when there is none."""
    m = _SCALE_AXIS.search(rest)
    if not m:
        return None, rest
    return _BOX_AXES[m.group(1)], rest[: m.start()].rstrip()


def _comparative_amount(pre: str, sign: int) -> tuple[float, int]:
    """The factor of a comparative ("20% bigger", "3 times smaller", "twice bigger", bare "bigger") and where the
    target text in ``pre`` (the words before the comparative) ends."""
    amounts = list(_AMOUNT.finditer(pre))
    am = amounts[-1] if amounts else None
    f = 1.0 + sign * DEFAULT_STEP
    if am is None or am.end() != len(pre):
        return f, len(pre)
    if am.group("pct"):
        f = 1.0 + sign * float(am.group("pct")) / 100.0
    elif am.group("times"):
        k = _num(am.group("times"))
        f = k if sign > 0 else 1.0 / k
    elif am.group("twice"):
        f = 2.0 if sign > 0 else 0.5
    return f, am.start()


def _scale_make(rest: str, axis: int | None, clause: str) -> tuple[EditOp, str]:
    """The "make" phrasings: "make the table 20% bigger / taller / twice as big / half the size"."""
    m = re.search(r"\b(" + "|".join(_COMPARATIVE) + r")\b", rest)
    if m:
        ax, sign = _COMPARATIVE[m.group(1)]
        pre = rest[: m.start()].rstrip()
        f, cut = _comparative_amount(pre, sign)
        target = _target(pre[:cut], clause)
        if f <= 0:
            raise EditError(f"{clause!r} would shrink the object to nothing")
        return EditOp("scale", target, factors=_factors(axis if ax is None else ax, f)), target
    m = _AS_BIG.search(rest)
    if m:
        k = m.group("k") or "half"
        f = 2.0 if k == "twice" else 0.5 if k == "half" else _num(k.split()[0])
        target = _target(rest[: m.start()], clause)
        return EditOp("scale", target, factors=_factors(axis, f)), target
    raise EditError(f"cannot read a size change in {clause!r} (e.g. 'make the table 20% bigger')")


def _scale_by(verb: str, rest: str, axis: int | None, clause: str) -> tuple[EditOp, str]:
    """scale / resize / enlarge / grow / shrink [up|down] the table by 1.5 / by 150% / to 50% / by half."""
    direction = {"enlarge": 1, "grow": 1, "shrink": -1}.get(verb, 0)
    m_ud = re.match(r"^(up|down)\s+", rest)
    if m_ud:
        direction = 1 if m_ud.group(1) == "up" else -1
        rest = rest[m_ud.end() :]
    m = _BY_FACTOR.search(rest)
    if m is None:
        times = _TIMES_AFTER.search(_OBJECT_REF.sub(lambda r: " " * len(r.group(0)), rest))  # "scale the table 2x"
        if times is not None:
            target = _target(rest[: times.start()], clause)
            k = float(times.group("k"))
            f = 1.0 / k if direction < 0 and k > 1 else k
            if f <= 0:
                raise EditError(f"scale factor must be positive in {clause!r}")
            return EditOp("scale", target, factors=_factors(axis, f)), target
        if direction:
            target = _target(rest, clause)
            return EditOp("scale", target, factors=_factors(axis, 1.0 + direction * DEFAULT_STEP)), target
        raise EditError(f"no scale factor in {clause!r} (e.g. 'scale the table by 1.5')")
    target = _target(rest[: m.start()], clause)
    is_to = m.group(0).startswith("to")
    if m.group("n") is None:  # by half
        f = 0.5
    elif m.group("pct"):
        p = float(m.group("n")) / 100.0
        f = p if is_to or direction == 0 else 1.0 + direction * p
    else:
        k = float(m.group("n"))
        f = 1.0 / k if direction < 0 and k > 1 else k
    if f <= 0:
        raise EditError(f"scale factor must be positive in {clause!r}")
    return EditOp("scale", target, factors=_factors(axis, f)), target


_TIMES_AFTER = re.compile(rf"(?<![a-z0-9.])(?P<k>{_NUM_RE})\s*times\s*$")
"""A bare factor after the object: "scale the table 2 times" (what "2x" reads as)."""

_ID_LIST = re.compile(r"^objects?\s+#?\d+(?:\s*(?:,\s*and|,|and)\s*(?:object\s+)?#?\d+)+$")
"""Several objects by id in one target: "objects 1 and 2", "object 1, object 2 and object 3"."""


def _expand_ids(op: EditOp) -> list[EditOp]:
    """One op per object of an id-list target ("delete objects 1 and 2" -> object 1, object 2); else [op]."""
    if not _ID_LIST.match(op.target):
        return [op]
    ids = list(dict.fromkeys(re.findall(r"\d+", op.target)))
    return [dataclasses.replace(op, target=f"object {i}") for i in ids]


def _scale(verb: str, rest: str, clause: str) -> tuple[EditOp, str]:
    """A scale clause: an optional box axis, then double / halve, make ..., or scale ... by."""
    axis, rest = _scale_axis(rest)
    if verb in ("double", "halve"):
        target = _target(rest, clause)
        return EditOp("scale", target, factors=_factors(axis, 2.0 if verb == "double" else 0.5)), target
    if verb == "make":
        return _scale_make(rest, axis, clause)
    return _scale_by(verb, rest, axis, clause)


def check_instruction_length(text: str) -> None:
    """Raise EditError when ``text`` is longer than ``MAX_INSTRUCTION_CHARS`` characters."""
    if len(text) > MAX_INSTRUCTION_CHARS:
        raise EditError(f"instruction too long ({len(text)} characters; at most {MAX_INSTRUCTION_CHARS})")


def parse_instruction(text: str, frame: str = "world") -> list[EditOp]:
    """Instruction text -> edit ops (see the module docstring). Raises EditError when a clause is not understood."""
    if frame not in ("world", "camera"):
        raise EditError(f"unknown frame {frame!r} (expected 'world' or 'camera')")
    check_instruction_length(text)
    t = _normalize(text)
    if not t:
        raise EditError("empty instruction")
    ops: list[EditOp] = []
    previous: str | None = None
    clauses = _SPLIT.split(t)
    if len(clauses) > MAX_OPERATIONS:
        raise EditError(f"too many operations in one instruction ({len(clauses)}; at most {MAX_OPERATIONS}): "
                        f"split it into several instructions")
    for clause in clauses:
        clause = clause.strip(" ,;")
        if not clause:
            continue
        m = re.match(rf"^({_VERBS})\b\s*(.*)$", clause)
        if not m:
            raise EditError(f"cannot understand {clause!r} (start with move / rotate / scale / make / delete)")
        verb, rest = m.group(1), m.group(2)
        # pronouns refer to the previous target
        pm = re.match(r"^(it|them|that|those|this|these|they)\b", rest)
        if pm and previous is not None and pm.group(1) in _PRONOUNS:
            rest = previous + rest[pm.end() :]
        elif pm and previous is None and not re.match(r"^(that|those|this|these)\s+\w", rest):
            raise EditError(f"{pm.group(1)!r} in {clause!r} refers to no earlier object")
        if re.fullmatch(_DELETE, verb):
            target = _target(rest, clause)
            op = EditOp("delete", target, frame=frame)
        elif re.fullmatch(_ROTATE, verb):
            op, target = _rotate(rest, clause, frame)
        elif re.fullmatch(_SCALE, verb):
            op, target = _scale(verb, rest, clause)
        else:
            op, target = _translate(verb, rest, clause, frame)
        if op.kind == "scale":
            op = EditOp("scale", op.target, factors=op.factors, frame=frame)
        ops += _expand_ids(op)
        previous = target
    if not ops:
        raise EditError("empty instruction")
    return ops
