"""``opengs-fusion edit MAP "instruction" [--frame world|camera] [--llm] [--out MAP2] [query options]``.

MAP is the folder written by ``opengs-fusion map --out`` or the checkpoint file inside it. The instruction is
parsed by the built-in grammar (or by an OpenAI-compatible LLM with ``--llm``), its object phrases are resolved
against the map's object list, applied as one undoable step and saved -- in place by default, atomically, so an
error leaves the checkpoint untouched. The instructions "undo" and "redo" step through the saved edit history.
Camera-frame directions use the pose of a keyframe (``--camera-keyframe``, default the last one) as the viewer.

An object phrase no stored object matches ("delete the bins" on a fresh map) is found by a query, with the same
path and options as ``opengs-fusion query`` (adaptive mode, offline judge unless ``--mode`` / ``--judge`` say
otherwise): a plural phrase edits every object found, a singular one the most confident (see
``opengs_fusion.edit.registry``). The chosen objects (ids, names, confidences, box centres) are printed and kept in
the map's object list. When the query finds nothing the command says "no <phrase> found in this map", exits with
status 2 and changes nothing.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from opengs_fusion.commands.common import load_map
from opengs_fusion.commands.export import history_of, registry_of
from opengs_fusion.commands.query import add_query_options, query_map
from opengs_fusion.edit.grammar import parse_instruction
from opengs_fusion.edit.history import Editor, HistoryEntry
from opengs_fusion.edit.llm import LLMEditConfig, LLMEditor
from opengs_fusion.edit.operations import EditOp
from opengs_fusion.edit.registry import ObjectRegistry, ground_targets
from opengs_fusion.io.checkpoint import Checkpoint, save_checkpoint


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("map", help="the folder written by `opengs-fusion map --out`, or its map.ckpt")
    parser.add_argument("instruction", help='e.g. "move the chair 1 m to the left", "delete the bins", "undo"')
    parser.add_argument("--frame", choices=("world", "camera"), default="world",
                        help="directions relative to the world (x right, y forward, z up) or to the camera")
    parser.add_argument("--camera-keyframe", type=int, default=-1, metavar="K",
                        help="keyframe whose pose is the camera for --frame camera (default: the last)")
    parser.add_argument("--llm", action="store_true", help="parse the instruction with an LLM instead of the grammar")
    parser.add_argument("--llm-base-url", default=LLMEditConfig.base_url, help="OpenAI-compatible API root")
    parser.add_argument("--llm-model", default=LLMEditConfig.model, help="model name")
    parser.add_argument("--llm-api-key-env", default=LLMEditConfig.api_key_env,
                        help="NAME of the environment variable holding the API key")
    parser.add_argument("--out", default=None, help="write the edited map here instead of editing MAP in place")
    group = parser.add_argument_group("finding objects", "how an object phrase without a stored object is "
                                      "looked up (the options of `opengs-fusion query`)")
    add_query_options(group)


def camera_pose(args: argparse.Namespace, ckpt: Checkpoint) -> np.ndarray | None:
    """The viewer camera (camera-to-world float64 [4, 4]) of ``--frame camera``: a keyframe's pose; None in the
    world frame."""
    if args.frame != "camera":
        return None
    kfs = ckpt.hmap.keyframes
    if not kfs:
        raise ValueError(f"{args.map} has no keyframes to take the camera pose from")
    try:
        return kfs[args.camera_keyframe].T_wc
    except IndexError:
        raise ValueError(f"--camera-keyframe {args.camera_keyframe}: the map has {len(kfs)} keyframes") from None


def parse_ops(args: argparse.Namespace, text: str, registry: ObjectRegistry) -> list[EditOp]:
    """The instruction as edit ops (grammar, or the LLM with ``--llm``)."""
    if args.llm:
        cfg = LLMEditConfig(base_url=args.llm_base_url, model=args.llm_model, api_key_env=args.llm_api_key_env)
        return LLMEditor(cfg).parse(text, registry.names(), args.frame)
    return parse_instruction(text, args.frame)


def apply_instruction(args: argparse.Namespace, path: Path, ckpt: Checkpoint, editor: Editor) -> HistoryEntry:
    """Parse, find the objects (stored, else by a query), apply as one undoable step; prints what was chosen."""
    text = args.instruction.strip()
    camera = camera_pose(args, ckpt)
    ops = parse_ops(args, text, editor.registry)
    ops, grounded = ground_targets(editor.registry, ops, lambda query: query_map(ckpt, path, query, args))
    for g in grounded:
        print(f"found {g.describe()}")
    try:
        entry = editor.apply(ops, text, camera)
    except BaseException:
        editor.registry.discard(o.id for g in grounded for o in g.objects)
        raise
    for e in entry.edits:
        print(f"{e.op.describe()} -> object {e.object_id} ({e.before.query})")
    return entry


def run(args: argparse.Namespace) -> int:
    path, ckpt = load_map(args.map)
    registry = registry_of(ckpt)
    history = history_of(ckpt)
    editor = Editor(ckpt.hmap, registry, history)
    text = args.instruction.strip()
    if text.lower() in ("undo", "redo"):
        entry = editor.undo() if text.lower() == "undo" else editor.redo()
        print(f"{text.lower()}: {entry.instruction}")
    else:
        apply_instruction(args, path, ckpt, editor)
    out = Path(args.out) if args.out else path
    save_checkpoint(out, ckpt.hmap, mapper_config=ckpt.mapper_config, mapper_state=ckpt.mapper_state,
                    objects=registry, history=history, extra=ckpt.extra)
    print(f"saved {out}")
    return 0
