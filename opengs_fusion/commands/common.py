"""Rules shared by the command-line commands and the viewer: "WxH" sizes, one-line error messages, and the MAP
argument (the folder that ``opengs-fusion map --out`` wrote, or the checkpoint file inside it)."""

from __future__ import annotations

import re
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the checkpoint module imports torch: loaded only by load_map
    from opengs_fusion.io.checkpoint import Checkpoint

#: The checkpoint file that ``opengs-fusion map --out DIR`` writes into DIR.
CHECKPOINT_NAME = "map.ckpt"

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


def resolve_map_path(text: str) -> Path:
    """The MAP argument of every command -> the checkpoint file.

    Accepts a checkpoint file (any name) or a folder holding :data:`CHECKPOINT_NAME` (what ``map --out`` wrote).
    Raises:
        ValueError naming the argument and what was looked for.
    """
    p = Path(text)
    if p.is_dir():
        if not (p / CHECKPOINT_NAME).is_file():
            raise ValueError(f"{text}: folder has no {CHECKPOINT_NAME} (MAP is the folder written by "
                             f"`opengs-fusion map --out` or the checkpoint file inside it)")
        return p / CHECKPOINT_NAME
    if not p.exists():
        raise ValueError(f"{text}: no such map (MAP is the folder written by `opengs-fusion map --out` or the "
                         f"{CHECKPOINT_NAME} checkpoint file inside it)")
    return p


def load_map(text: str) -> tuple[Path, Checkpoint]:
    """Resolve the MAP argument (:func:`resolve_map_path`) and load it: (checkpoint path, checkpoint).

    Raises:
        ValueError: no such map, or the file cannot be read (one line; CheckpointError is a ValueError too).
    """
    from opengs_fusion.io.checkpoint import CheckpointError, load_checkpoint

    path = resolve_map_path(text)
    try:
        return path, load_checkpoint(path)
    except CheckpointError:
        raise
    except (OSError, EOFError) as e:
        raise ValueError(f"{path}: cannot read the map checkpoint ({type(e).__name__})") from None


__all__ = ["CHECKPOINT_NAME", "parse_size", "error_line", "resolve_map_path", "load_map"]
