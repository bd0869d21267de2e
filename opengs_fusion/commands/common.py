"""Rules shared by the command-line commands and the viewer: "WxH" sizes and one-line error messages."""

from __future__ import annotations

import re

_SIZE = re.compile(r"\s*(\d+)\s*[xX]\s*(\d+)\s*")


def parse_size(text: str, flag: str = "--size", min_px: int = 1, max_px: int | None = None) -> tuple[int, int]:
    """Parse "WxH" (e.g. "320x240") into (width, height) in pixels.

    Args:
        text: the option's value.
        flag: the option's name, used in the error message.
        min_px, max_px: accepted range of each side, pixels (``max_px`` None: no upper bound).
    Raises:
        ValueError naming ``flag`` unless both sides are integers in the range.
    """
    m = _SIZE.fullmatch(str(text))
    if not m:
        raise ValueError(f"{flag} must look like WIDTHxHEIGHT (e.g. 320x240), got {text!r}")
    w, h = int(m.group(1)), int(m.group(2))
    if min(w, h) < min_px or (max_px is not None and max(w, h) > max_px):
        upper = f" and {max_px}x{max_px}" if max_px is not None else ""
        raise ValueError(f"{flag} must be {'between' if upper else 'at least'} {min_px}x{min_px}{upper} pixels, "
                         f"got {w}x{h}")
    return w, h


def error_line(e: BaseException, default: str | None = None) -> str:
    """The first non-empty line of ``str(e)`` (a one-line error for the CLI or a GUI status line); ``default``
    (or the exception's type name when None) when the message is empty."""
    text = str(e).strip()
    if not text:
        return default if default is not None else type(e).__name__
    return text.splitlines()[0]


__all__ = ["parse_size", "error_line"]
