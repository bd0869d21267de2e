"""Text that reaches the browser: escape user- and model-supplied strings before viser renders them.

viser's Markdown (``gui.add_markdown``, ``.content``) goes through react-markdown with raw HTML enabled, so a query
such as ``zz<img src=x onerror=...>`` would become a live element in every client (and be replayed on reconnect).
Everything that did not come from this code base (query text, instructions, object labels, error messages, judge
answers, file names) goes through :func:`escape_markdown` before it is put into Markdown. 3D labels
(``scene.add_label``) are rasterised onto a canvas by the client (no HTML), so :func:`escape_label` only makes them
one short line of printable text.
"""

from __future__ import annotations

import re

# CommonMark lets any ASCII punctuation be backslash-escaped; these are the ones that start markup.
_MD_PUNCT = frozenset("\\`*_{}[]()#+-.!|~=:")
_HTML = {"&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;"}
_CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f\u2028\u2029]")
MAX_LABEL_CHARS = 80  # assumption: a 3D label longer than this is unreadable anyway


def escape_markdown(text: object, max_chars: int | None = None) -> str:
    """``text`` (any object, ``str()``-ed) as Markdown that renders as exactly that text, on one line.

    HTML-significant characters become entities (``<`` -> ``&lt;``), Markdown punctuation is backslash-escaped
    (no emphasis, links, headings, tables or code spans), control characters and newlines become spaces (no new
    paragraphs or list items). ``max_chars`` (optional) shortens the input first, ending it with "...".
    """
    s = _CONTROL.sub(" ", str(text)).replace("\r", " ").replace("\n", " ")
    if max_chars is not None and len(s) > max_chars:
        s = s[: max(0, max_chars - 3)] + "..."
    out = []
    for ch in s:
        if ch in _HTML:
            out.append(_HTML[ch])
        elif ch in _MD_PUNCT:
            out.append("\\" + ch)
        else:
            out.append(ch)
    return "".join(out)


def escape_code(text: object, max_chars: int | None = None) -> str:
    """``text`` (e.g. a path) as an inline code span that renders as exactly that text, on one line.

    Nothing inside a CommonMark code span is interpreted (no HTML, no emphasis); the fence is one backtick longer
    than the longest backtick run in the text, with spaces inside, so the text cannot close it.
    """
    s = _CONTROL.sub(" ", str(text)).replace("\r", " ").replace("\n", " ")
    if max_chars is not None and len(s) > max_chars:
        s = s[: max(0, max_chars - 3)] + "..."
    longest = max((len(m) for m in re.findall(r"`+", s)), default=0)
    fence = "`" * (longest + 1)
    return f"{fence} {s} {fence}"


def escape_label(text: object, max_chars: int = MAX_LABEL_CHARS) -> str:
    """``text`` as a 3D label: one line, control characters as spaces, at most ``max_chars`` characters
    (default ``MAX_LABEL_CHARS``). Labels are drawn as glyphs by the client, so no HTML escaping is needed (an
    entity would show literally)."""
    s = " ".join(_CONTROL.sub(" ", str(text)).split())
    return s if len(s) <= max_chars else s[: max(0, max_chars - 3)] + "..."


__all__ = ["MAX_LABEL_CHARS", "escape_code", "escape_label", "escape_markdown"]
