"""Objects JSON: the scene's objects with their 9-DoF boxes (world frame, metres, radians).

Document layout::

    {"format": "opengs-fusion-objects", "version": 1, "frame": "world", "units": "metres",
     "box_convention": "...", "metadata": {...},
     "objects": [QueryObject.to_json(), ...]}

Each object is ``QueryObject.to_json()``: id, query, center [3], size [3] (l, w, h along the box axes),
rotation_rpy [3] (roll, pitch, yaw; R = Rz(yaw) Ry(pitch) Rx(roll), box-to-world), num_gaussians, threshold, score.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path

from opengs_fusion.io.atomic import atomic_write_json
from opengs_fusion.query.objects import QueryObject

BOX_CONVENTION = (
    "center + R @ x_local, R = Rz(yaw) @ Ry(pitch) @ Rx(roll) (box-to-world); size = full extents (l, w, h) "
    "along R's columns 0, 1, 2"
)


def objects_document(objects: Iterable[QueryObject], metadata: dict | None = None) -> dict:
    """The JSON document (a dict) for objects; ``metadata`` must be JSON-compatible."""
    return {
        "format": "opengs-fusion-objects",
        "version": 1,
        "frame": "world",
        "units": "metres",
        "box_convention": BOX_CONVENTION,
        "metadata": dict(metadata or {}),
        "objects": [o.to_json() for o in objects],
    }


def write_objects_json(path: str | os.PathLike, objects: Iterable[QueryObject], metadata: dict | None = None) -> int:
    """Write the objects document atomically; returns the number of objects."""
    doc = objects_document(objects, metadata)
    atomic_write_json(path, doc, indent=2)
    return len(doc["objects"])


def read_objects_json(path: str | os.PathLike) -> dict:
    """Read an objects document (the dict above).

    Raises:
        ValueError: not JSON (deep nesting included) or not an OpenGS-Fusion objects document.
    """
    path = Path(path)
    try:
        doc = json.loads(path.read_text("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not a JSON file ({e})") from None
    except RecursionError:
        raise ValueError(f"{path}: not a JSON file (nested too deeply)") from None
    if not isinstance(doc, dict) or doc.get("format") != "opengs-fusion-objects":
        raise ValueError(f"{path}: not an OpenGS-Fusion objects document")
    return doc
