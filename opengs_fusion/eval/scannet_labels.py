"""ScanNet's labelled mesh as 3D segmentation ground truth (``<scan>_vh_clean_2.labels.ply``).

The file is a binary little-endian PLY whose ``vertex`` element holds ``x y z`` (the scan's world frame, the frame
of ``pose/*.txt``, metres), colour, and ``label``: the vertex's NYU40 class id (0 = unannotated), from ScanNet's
``scannetv2-labels.combined.tsv`` mapping. The vertices are the GT points of the protocol in
:mod:`opengs_fusion.eval.protocol` (the same code as the synthetic benchmark).

Label sets:

* ``"nyu40"``: all 40 NYU40 classes (:data:`NYU40_CLASS_NAMES`, index = id).
* ``"scannet20"``: the 20 classes of the ScanNet benchmark (:data:`SCANNET20_IDS`); vertices of the other
  classes become 0 (unlabelled: ground truth of no query).

The query text of a class is its name; ``class_names`` replaces the default names (index = NYU40 id, 41 entries),
e.g. to query "shelf" instead of "bookshelf".
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from opengs_fusion.eval.protocol import LabelledPoints
from opengs_fusion.io.ply import read_ply_header

#: NYU40 class names, index = id (0 = unannotated), as in ScanNet's ``scannetv2-labels.combined.tsv``.
NYU40_CLASS_NAMES: tuple[str, ...] = (
    "none", "wall", "floor", "cabinet", "bed", "chair", "sofa", "table", "door", "window", "bookshelf", "picture",
    "counter", "blinds", "desk", "shelves", "curtain", "dresser", "pillow", "mirror", "floor mat", "clothes",
    "ceiling", "books", "refrigerator", "television", "paper", "towel", "shower curtain", "box", "whiteboard",
    "person", "night stand", "toilet", "sink", "lamp", "bathtub", "bag", "otherprop", "otherfurniture",
    "otherstructure",
)  # fmt: skip

#: NYU40 ids of the 20 ScanNet benchmark classes (ScanNet's ``VALID_CLASS_IDS``).
SCANNET20_IDS: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34, 36, 39)

LABEL_SETS: tuple[str, ...] = ("nyu40", "scannet20")
LABELS_SUFFIX = "_vh_clean_2.labels.ply"


def find_labels_ply(scan_dir: Path | str) -> Path:
    """The ``*_vh_clean_2.labels.ply`` of a scan folder (ValueError naming the folder when there is none or
    several)."""
    root = Path(scan_dir)
    found = sorted(root.glob(f"*{LABELS_SUFFIX}"))
    if len(found) != 1:
        what = "no" if not found else f"{len(found)}"
        raise ValueError(f"{root}: {what} *{LABELS_SUFFIX} file(s) found (the labelled mesh of the scan)")
    return found[0]


def read_labelled_mesh(path: Path | str) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and NYU40 labels of a ScanNet labelled mesh.

    Returns:
        (float64 [P, 3] vertex positions, world metres; int64 [P] NYU40 label per vertex).
    Raises:
        ValueError naming the file: not a binary little-endian PLY, no ``x y z`` / ``label`` vertex property, or
        shorter than its vertex count.
    """
    path = Path(path)
    n, props, off = read_ply_header(path)
    names = [p for p, _ in props]
    missing = [p for p in ("x", "y", "z", "label") if p not in names]
    if missing:
        raise ValueError(f"{path}: not a ScanNet labelled mesh, missing vertex properties {', '.join(missing)}")
    dt = np.dtype(props)
    need = off + n * dt.itemsize
    if path.stat().st_size < need:
        raise ValueError(f"{path}: PLY is truncated ({path.stat().st_size} bytes, {n} vertices need {need})")
    rec = np.fromfile(path, dtype=dt, count=n, offset=off)
    pts = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64)
    return pts, rec["label"].astype(np.int64)


def scannet_ground_truth(path: Path | str, label_set: str = "scannet20",
                         class_names: Sequence[str] | None = None) -> LabelledPoints:
    """The labelled mesh as protocol ground truth (no instances: no oracle judge).

    Args:
        path: the ``*_vh_clean_2.labels.ply`` file, or the scan folder holding it.
        label_set: one of :data:`LABEL_SETS`.
        class_names: names by NYU40 id (41 entries; default :data:`NYU40_CLASS_NAMES`).
    Raises:
        ValueError: an unknown label set, a class-name list of the wrong length, labels outside 0..40, or an
            unreadable file (the message names it).
    """
    p = Path(path)
    if p.is_dir():
        p = find_labels_ply(p)
    if label_set not in LABEL_SETS:
        raise ValueError(f"unknown label set {label_set!r}; valid: {', '.join(LABEL_SETS)}")
    names = tuple(class_names) if class_names is not None else NYU40_CLASS_NAMES
    if len(names) != len(NYU40_CLASS_NAMES):
        raise ValueError(f"class_names must list {len(NYU40_CLASS_NAMES)} names (index = NYU40 id 0..40), "
                         f"got {len(names)}")
    pts, labels = read_labelled_mesh(p)
    if labels.size and (labels.min() < 0 or labels.max() >= len(names)):
        raise ValueError(f"{p}: vertex labels must be NYU40 ids 0..40, found {int(labels.min())}..{int(labels.max())}")
    if label_set == "scannet20":
        labels = np.where(np.isin(labels, SCANNET20_IDS), labels, 0)
    return LabelledPoints(pts, labels, list(names))


def write_labelled_mesh(path: Path | str, points: np.ndarray, labels: np.ndarray,
                        faces: np.ndarray | None = None) -> Path:
    """Write a PLY in the ScanNet labelled-mesh layout (float x y z; uchar red green blue alpha; ushort label;
    optional face list). For tests and for converting other labelled scans; colours are a per-label hash.

    Args:
        points: float [P, 3] world metres. labels: int [P] NYU40 ids. faces: int [F, 3] vertex indices or None.
    """
    from opengs_fusion.io.atomic import atomic_write_bytes

    pts = np.asarray(points, np.float32).reshape(-1, 3)
    lab = np.asarray(labels, np.int64).reshape(-1)
    vdt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1"),
                    ("alpha", "u1"), ("label", "<u2")])
    v = np.zeros(pts.shape[0], vdt)
    v["x"], v["y"], v["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    v["red"], v["green"], v["blue"] = (lab * 97) % 256, (lab * 57) % 256, (lab * 31) % 256
    v["alpha"], v["label"] = 255, lab
    f = np.zeros((0, 3), np.int32) if faces is None else np.asarray(faces, np.int32).reshape(-1, 3)
    fdt = np.dtype([("n", "u1"), ("i", "<i4", (3,))])
    fr = np.zeros(f.shape[0], fdt)
    fr["n"], fr["i"] = 3, f
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {pts.shape[0]}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar alpha\n"
              "property ushort label\n"
              f"element face {f.shape[0]}\nproperty list uchar int vertex_indices\nend_header\n")
    atomic_write_bytes(Path(path), [header.encode("ascii"), memoryview(v.view(np.uint8)),
                                    memoryview(fr.view(np.uint8))])
    return Path(path)


__all__ = ["NYU40_CLASS_NAMES", "SCANNET20_IDS", "LABEL_SETS", "LABELS_SUFFIX", "find_labels_ply",
           "read_labelled_mesh", "scannet_ground_truth", "write_labelled_mesh"]
