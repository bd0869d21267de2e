"""Loading and validating the ONNX model folders of the CLIP and SAM backends (clip_onnx.py, sam_onnx.py).

Every failure is a :class:`~opengs_fusion.semantics.base.ModelError` whose message names the offending file.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from opengs_fusion.semantics.base import ModelError


def require_model_folder(folder: Path | str, kind: str) -> Path:
    """``folder`` as a Path if it is a folder, else :class:`ModelError` "<folder>: <kind> model folder not found"."""
    path = Path(folder)
    if not path.is_dir():
        raise ModelError(f"{path}: {kind} model folder not found")
    return path


def read_config_json(path: Path, missing_hint: str, required: Sequence[str]) -> dict[str, Any]:
    """The JSON object in a model folder's config file, checked to hold the ``required`` keys.

    Args:
        path: the config file.
        missing_hint: said in brackets when the file is missing (e.g. "CLIP model folder needs config.json").
        required: keys that must be present (checked in this order).
    Raises:
        ModelError: missing file, invalid JSON, not an object, or a missing key (the message names ``path``).
    """
    if not path.is_file():
        raise ModelError(f"{path}: file not found ({missing_hint})")
    try:
        raw = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ModelError(f"{path}: not valid JSON ({e})") from e
    if not isinstance(raw, dict):
        raise ModelError(f"{path}: expected a JSON object")
    for key in required:
        if key not in raw:
            raise ModelError(f"{path}: missing field '{key}'")
    return raw


def config_json(config: Any) -> str:
    """A model-folder config dataclass (with tuple ``mean``/``std`` fields) as indented ``config.json`` text."""
    d = dataclasses.asdict(config)
    d["mean"], d["std"] = list(config.mean), list(config.std)
    return json.dumps(d, indent=2)


def open_session(path: Path, num_threads: int = 0, providers: Sequence[str] | None = None) -> Any:
    """An onnxruntime InferenceSession; :class:`ModelError` naming ``path`` if missing or unloadable.

    Args:
        path: .onnx file.
        num_threads: intra-op threads (0 = onnxruntime default).
        providers: execution providers (default: CPUExecutionProvider).
    """
    import onnxruntime as ort

    if not path.is_file():
        raise ModelError(f"{path}: file not found")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = int(num_threads)
    opts.log_severity_level = 3
    try:
        return ort.InferenceSession(str(path), sess_options=opts, providers=list(providers or ["CPUExecutionProvider"]))
    except Exception as e:  # onnxruntime raises its own exception types
        raise ModelError(f"{path}: onnxruntime cannot load the model ({e})") from e


def check_io(session: Any, path: Path, inputs: Sequence[str], outputs: Sequence[str]) -> None:
    """Require the named inputs and outputs; :class:`ModelError` naming ``path`` and listing what it has."""
    have_in = [i.name for i in session.get_inputs()]
    have_out = [o.name for o in session.get_outputs()]
    for name in inputs:
        if name not in have_in:
            raise ModelError(f"{path}: expected input '{name}', the model has inputs {have_in}")
    for name in outputs:
        if name not in have_out:
            raise ModelError(f"{path}: expected output '{name}', the model has outputs {have_out}")


def open_checked_sessions(
    models: Sequence[tuple[Path, Sequence[str], Sequence[str]]],
    num_threads: int = 0,
    providers: Sequence[str] | None = None,
) -> list[Any]:
    """Open every ``(path, inputs, outputs)`` model with :func:`open_session`, then :func:`check_io` each.

    All sessions are opened before any is checked, so a missing/unloadable file is reported before a wrong
    input/output name. Returns the sessions in the order given.
    """
    sessions = [open_session(path, num_threads, providers) for path, _, _ in models]
    for session, (path, inputs, outputs) in zip(sessions, models):
        check_io(session, path, inputs, outputs)
    return sessions


def input_meta(session: Any, name: str) -> Any:
    """onnxruntime NodeArg of the input ``name`` (``.shape``, ``.type``); the caller has checked it exists."""
    return next(i for i in session.get_inputs() if i.name == name)


def output_meta(session: Any, name: str) -> Any:
    """onnxruntime NodeArg of the output ``name`` (``.shape``, ``.type``); the caller has checked it exists."""
    return next(o for o in session.get_outputs() if o.name == name)
