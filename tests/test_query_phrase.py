"""Query phrases: the head noun, and the phrase the text encoder sees (no leading article, singular head noun)."""

from __future__ import annotations

import pytest

from opengs_fusion.query.phrase import encoder_phrase, head_noun, singular


@pytest.mark.parametrize(("text", "head"), [
    ("picture", "picture"), ("pictures on the wall", "pictures"), ("white wall", "wall"), ("floor lamp", "lamp"),
    ("the cup next to the sink", "cup"), ("something to sit on", "something"), ("Coffee  Table!", "table"),
    ("on the table", "on the table"),
])
def test_head_noun_is_the_last_word_before_the_first_preposition(text: str, head: str) -> None:
    assert head_noun(text) == head


@pytest.mark.parametrize(("text", "phrase"), [
    ("the bins", "bin"), ("chairs", "chair"), ("a chair", "chair"), ("All the Sofas", "sofa"),
    ("pictures on the wall", "picture on the wall"), ("the cups next to the sink", "cup next to the sink"),
    ("something to sit on", "something to sit on"), ("somewhere to sleep", "somewhere to sleep"),
    ("glass", "glass"), ("shelves", "shelf"), ("boxes", "box"), ("trash can", "trash can"),
    ("  potted plant ", "potted plant"), ("the", "the"), ("on the table", "on the table"),
])
def test_encoder_phrase_drops_articles_and_plurals(text: str, phrase: str) -> None:
    assert encoder_phrase(text) == phrase


def test_singular_keeps_words_that_are_not_plurals() -> None:
    words = ("bus", "cactus", "lens", "this", "glass", "sofa", "lamp", "vases", "beds", "mice", "couches", "rugs")
    assert [singular(w) for w in words] == ["bus", "cactus", "lens", "this", "glass", "sofa", "lamp", "vase", "bed",
                                            "mouse", "couch", "rug"]


def test_a_singular_query_does_not_load_inflect() -> None:
    """inflect takes about 3 s to import: a word that cannot be a plural ("plant") never loads it; "chairs" does."""
    import subprocess
    import sys

    code = ("import sys; from opengs_fusion.query.phrase import encoder_phrase; "
            "a = encoder_phrase('the potted plant'), 'inflect' in sys.modules; "
            "b = encoder_phrase('chairs'), 'inflect' in sys.modules; print(a, b)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "('potted plant', False) ('chair', True)"
