"""Query phrases as the text encoder expects them.

People type "the bins", "chairs" or "a chair"; the prompt template of the encoder is singular and has its own
article ("a photo of a {}", as CLIP's zero-shot prompts), so "a photo of a the bins" is what the encoder would see.
:func:`encoder_phrase` drops leading determiners and puts the head noun in the singular ("bin", "chair",
"picture on the wall"); every instance is returned either way, so the plural carries no information the query
needs. The phrase as typed is kept for everything a person reads (labels, reasons) and for an MLLM judge.
"""

from __future__ import annotations

import functools
import re

PREPOSITIONS: frozenset[str] = frozenset(
    "on in at by near under over above below beside behind next against to for with of from between inside "
    "beneath along across around onto into upon".split())
"""Words that end a noun phrase: the head noun is the last word before the first of them."""

DETERMINERS: frozenset[str] = frozenset(
    "the a an all any some every each my our your his her their its this that these those".split())
"""Words dropped from the start of a phrase (assumption: articles, quantifiers, possessives, demonstratives)."""

_WORD = re.compile(r"[a-z0-9']+")


def head_noun(text: str) -> str:
    """The head noun of a query phrase: the last word before the first preposition (lower case; the whole text
    when it starts with a preposition)."""
    words = _WORD.findall(text.lower())
    for i, w in enumerate(words):
        if w in PREPOSITIONS:
            words = words[:i]
            break
    return words[-1] if words else text.strip().lower()


@functools.lru_cache(maxsize=1)
def _inflect():  # noqa: ANN202 - inflect's engine type
    import inflect

    return inflect.engine()


SINGULAR_ENDINGS: tuple[str, ...] = ("ss", "us", "is")
"""Words with these endings are left as they are (assumption: "bus", "cactus", "glass", "tennis"; inflect reads
every final s as a plural and would give "bu", "cactu")."""

KEEP_AS_TYPED: frozenset[str] = frozenset(
    "lens canvas gas atlas bias chaos cosmos pants trousers jeans shorts scissors tongs pliers glasses "
    "binoculars stairs".split())
"""Nouns ending in s that are singular, or have no singular a person would type (assumption)."""


PLURAL_ENDINGS: tuple[str, ...] = ("s", "men", "mice", "lice", "geese", "feet", "teeth", "children", "people", "oxen",
                                   "i", "ae", "ia", "ta", "na")
"""Only words with one of these endings can be English plurals (regular ones end in s; the rest are the irregular
and Latin or Greek forms); others are left as typed without asking inflect, whose import (about 3 s: it is
instrumented by typeguard) a query such as "plant" then never pays."""


def singular(word: str) -> str:
    """The singular of an English noun ("bins" -> "bin", "shelves" -> "shelf", "mice" -> "mouse"); the word
    itself when it is not a plural (inflect's rules, with :data:`SINGULAR_ENDINGS` and :data:`KEEP_AS_TYPED`;
    words without a :data:`PLURAL_ENDINGS` ending are not looked up)."""
    if word in KEEP_AS_TYPED or word.endswith(SINGULAR_ENDINGS) or not word.endswith(PLURAL_ENDINGS):
        return word
    s = _inflect().singular_noun(word)
    return s if isinstance(s, str) and s else word


def strip_determiners(text: str) -> str:
    """``text`` without its leading determiners ("the chair" -> "chair"); unchanged when it has only those."""
    words = text.strip().split()
    while len(words) > 1 and words[0].lower() in DETERMINERS:
        words = words[1:]
    return " ".join(words)


def encoder_phrase(text: str) -> str:
    """The phrase the text encoder embeds for a query: lower case, leading determiners dropped, head noun (the
    last word before the first preposition) in the singular. "The bins" -> "bin", "pictures on the wall" ->
    "picture on the wall", "something to sit on" unchanged; a phrase of determiners only is kept as it is."""
    words = strip_determiners(text.lower()).split()
    end = next((i for i, w in enumerate(words) if i > 0 and w in PREPOSITIONS), len(words))
    if end > 0 and _WORD.fullmatch(words[end - 1]):
        words[end - 1] = singular(words[end - 1])
    return " ".join(words) if words else text.strip()


__all__ = ["DETERMINERS", "KEEP_AS_TYPED", "PLURAL_ENDINGS", "PREPOSITIONS", "SINGULAR_ENDINGS", "encoder_phrase",
           "head_noun", "singular", "strip_determiners"]
