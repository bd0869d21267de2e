"""The batch SPEC file: a small TOML list of scenes and what to run on each.

::

    run = ["map", "metrics", "segmentation"]   # optional; default: everything the scene's ground truth allows

    [defaults]                                  # optional; any scene field, used where a scene does not set it
    iters = 4

    [[scene]]
    name = "room11"
    data = "rooms/room11"      # relative to the spec file
    format = "synthetic"
    semantics = "oracle"       # optional, as map --semantics (default "none")
    queries = ["chair", "sofa"]  # optional: the GT classes to query (default: every class with enough points)
    poses = "track"            # optional, as map --poses
    stride = 2                 # optional, as map --stride / --max-frames / --resize / --iters / --keyframe-every
    max_frames = 100
    resize = "160x120"
    labels = "scannet20"       # optional, ScanNet: "scannet20" or "nyu40" label set of the labelled mesh
    class_names = [...]        # optional, ScanNet: 41 names by NYU40 id (the query texts)
    gt_mesh = "scene0000_00_vh_clean_2.labels.ply"   # optional, ScanNet: default the scan folder's *.labels.ply

Errors name the file and the field (``spec.toml: scene[2] "room3".stride: must be an integer >= 1, got 0``);
:class:`SpecError` is a ValueError, so the CLI prints it in one line.
"""

from __future__ import annotations

import dataclasses
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # Python 3.10: the same parser as a package (a dependency there)
    import tomli as tomllib

#: The steps a scene can run: "map" (always: mesh, checkpoint, trajectory), "metrics" (PSNR / SSIM / depth L1 on
#: the keyframes, FPS, ATE when tracking ran) and "segmentation" (fixed / adaptive mIoU and mAcc, where ground
#: truth and semantics exist).
STEPS: tuple[str, ...] = ("map", "metrics", "segmentation")
SEMANTICS: tuple[str, ...] = ("oracle", "onnx", "none")
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,99}")


class SpecError(ValueError):
    """A SPEC file that cannot be used; the message names the file and the field."""


@dataclasses.dataclass(frozen=True)
class SceneSpec:
    """One scene of the batch (the fields mirror ``opengs-fusion map``'s flags).

    Attributes:
        name: folder name of the scene's results (letters, digits, ``. _ -``; unique in the spec).
        data: dataset folder (absolute; relative paths in the file are relative to the spec file).
        format: dataset layout (``opengs_fusion.datasets.registry.FORMATS``).
        semantics: "oracle", "onnx" or "none" (default "none", as ``map``).
        run: the steps to run (None: every step the ground truth allows, see :func:`resolve_steps`).
        queries: GT class names to query (None: every class with enough GT points).
        poses: "dataset" or "track" (None: as ``map`` decides).
        stride, max_frames, resize, iters, keyframe_every, refine: as ``map``'s flags (defaults 1, None, None,
            None, None, 0).
        clip_dir, sam_dir: model folders of ``semantics = "onnx"``.
        labels, class_names, gt_mesh: ScanNet labelled-mesh ground truth (``eval.scannet_labels``): label set
            (default "scannet20"), names by NYU40 id, the PLY (default: found in the scan folder).
    """

    name: str
    data: Path
    format: str
    semantics: str = "none"
    run: tuple[str, ...] | None = None
    queries: tuple[str, ...] | None = None
    poses: str | None = None
    stride: int = 1
    max_frames: int | None = None
    resize: str | None = None
    iters: int | None = None
    keyframe_every: int | None = None
    refine: int = 0
    clip_dir: str | None = None
    sam_dir: str | None = None
    labels: str = "scannet20"
    class_names: tuple[str, ...] | None = None
    gt_mesh: Path | None = None

    def to_json(self) -> dict[str, Any]:
        """The fields as JSON values (paths as strings); a finished scene stores it to detect a changed spec."""
        d = dataclasses.asdict(self)
        return {k: (str(v) if isinstance(v, Path) else list(v) if isinstance(v, tuple) else v) for k, v in d.items()}


@dataclasses.dataclass(frozen=True)
class BatchSpec:
    """A parsed SPEC file: its path and its scenes in file order."""

    path: Path
    scenes: tuple[SceneSpec, ...]


def _int(lo: int) -> Callable[[object], int]:
    def check(v: object) -> int:
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise TypeError(f"must be an integer >= {lo}")
        return int(v)

    return check


def _str(v: object) -> str:
    if not isinstance(v, str) or not v.strip():
        raise TypeError("must be a non-empty string")
    return v


def _choice(options: tuple[str, ...]) -> Callable[[object], str]:
    def check(v: object) -> str:
        if not isinstance(v, str) or v.lower() not in options:
            raise TypeError(f"must be one of {', '.join(options)}")
        return v.lower()

    return check


def _str_list(v: object) -> tuple[str, ...]:
    if not isinstance(v, list) or not all(isinstance(x, str) and x.strip() for x in v):
        raise TypeError("must be a list of non-empty strings")
    return tuple(v)


def _steps(v: object) -> tuple[str, ...]:
    steps = _str_list(v)
    bad = [s for s in steps if s not in STEPS]
    if bad:
        raise TypeError(f"unknown step {bad[0]!r}; valid steps: {', '.join(STEPS)}")
    return steps


def _size(v: object) -> str:
    from opengs_fusion.commands.common import parse_size

    try:
        parse_size(_str(v), "resize")
    except ValueError as e:
        raise TypeError("must look like WIDTHxHEIGHT (e.g. 320x240)") from e
    return str(v)


def _fields(base: Path) -> dict[str, Callable[[object], object]]:
    """Field name -> checker (raises TypeError with what the field must be)."""
    from opengs_fusion.commands.map import POSE_MODES
    from opengs_fusion.datasets.registry import FORMATS
    from opengs_fusion.eval.scannet_labels import LABEL_SETS

    def path(v: object) -> Path:
        p = Path(_str(v)).expanduser()
        return p if p.is_absolute() else (base / p).resolve()

    def name(v: object) -> str:
        if not isinstance(v, str) or not _NAME.fullmatch(v):
            raise TypeError("must be 1-100 letters, digits, '.', '_' or '-' (it names the scene's folder)")
        return v

    return {
        "name": name, "data": path, "format": _choice(FORMATS), "semantics": _choice(SEMANTICS), "run": _steps,
        "queries": _str_list, "poses": _choice(POSE_MODES), "stride": _int(1), "max_frames": _int(1),
        "resize": _size, "iters": _int(0), "keyframe_every": _int(1), "refine": _int(0), "clip_dir": _str,
        "sam_dir": _str, "labels": _choice(LABEL_SETS), "class_names": _str_list, "gt_mesh": path,
    }  # fmt: skip


def _scene(table: object, where: str, defaults: dict[str, object], checks: dict[str, Callable]) -> SceneSpec:
    if not isinstance(table, dict):
        raise SpecError(f"{where}: must be a table ([[scene]])")
    merged = {**defaults, **table}
    if isinstance(merged.get("name"), str) and _NAME.fullmatch(merged["name"]):
        where = f'{where} "{merged["name"]}"'
    unknown = sorted(set(merged) - set(checks))
    if unknown:
        raise SpecError(f"{where}.{unknown[0]}: unknown field (valid: {', '.join(checks)})")
    for key in ("name", "data", "format"):
        if key not in merged:
            raise SpecError(f"{where}.{key}: missing (every scene needs name, data and format)")
    values: dict[str, object] = {}
    for key, value in merged.items():
        try:
            values[key] = checks[key](value)
        except TypeError as e:
            raise SpecError(f"{where}.{key}: {e}, got {str(value)[:60]!r}") from None
    return SceneSpec(**values)  # type: ignore[arg-type]


def parse_spec(text: str, path: Path) -> BatchSpec:
    """Parse SPEC text (``path`` names it in errors and is the base of relative paths)."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SpecError(f"{path}: not valid TOML ({e})") from None
    checks = _fields(path.parent.resolve())
    unknown = sorted(set(doc) - {"run", "defaults", "scene"})
    if unknown:
        raise SpecError(f"{path}: {unknown[0]}: unknown top-level field (valid: run, defaults, scene)")
    defaults = doc.get("defaults", {})
    if not isinstance(defaults, dict) or "name" in defaults:
        raise SpecError(f"{path}: defaults: must be a table of scene fields other than name")
    unknown = sorted(set(defaults) - set(checks))
    if unknown:
        valid = ", ".join(k for k in checks if k != "name")
        raise SpecError(f"{path}: defaults.{unknown[0]}: unknown field (valid: {valid})")
    if "run" in doc:
        defaults = {"run": doc["run"], **defaults}
    scenes = doc.get("scene")
    if isinstance(scenes, dict):  # [scene] (one table) where [[scene]] (an array of tables) was meant
        raise SpecError(f"{path}: scene: write each scene as [[scene]] (double brackets: a list of scenes), not "
                        "[scene]")
    if not isinstance(scenes, list) or not scenes:
        raise SpecError(f"{path}: scene: at least one [[scene]] table is needed")
    parsed = [_scene(t, f"{path}: scene[{i}]", defaults, checks) for i, t in enumerate(scenes)]
    seen: set[str] = set()
    for i, s in enumerate(parsed):
        if s.name.lower() in seen:
            raise SpecError(f"{path}: scene[{i}].name: {s.name!r} is used twice (each scene has its own folder)")
        seen.add(s.name.lower())
    return BatchSpec(path, tuple(parsed))


def load_spec(path: Path | str) -> BatchSpec:
    """Read and parse a SPEC file (:class:`SpecError` naming the file and field)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise SpecError(f"{p}: cannot read the spec ({type(e).__name__})") from None
    return parse_spec(text, p)


__all__ = ["STEPS", "SEMANTICS", "SpecError", "SceneSpec", "BatchSpec", "parse_spec", "load_spec"]
