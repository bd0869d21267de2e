"""``opengs-fusion edit MAP "instruction" [--frame world|camera] [--llm] [--out MAP2]``.

The instruction is parsed by the built-in grammar (or by an OpenAI-compatible LLM with ``--llm``), resolved
against the map's object list, applied as one undoable step and saved -- in place by default, atomically, so an
error leaves the checkpoint untouched. The instructions "undo" and "redo" step through the saved edit history.
Camera-frame directions use the pose of a keyframe (``--camera-keyframe``, default the last one) as the viewer.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from opengs_fusion.commands.export import registry_of
from opengs_fusion.edit.grammar import parse_instruction
from opengs_fusion.edit.history import EditHistory, Editor
from opengs_fusion.edit.llm import LLMEditConfig, LLMEditor
from opengs_fusion.io.checkpoint import load_checkpoint, save_checkpoint


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("map", help="map checkpoint")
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


def run(args: argparse.Namespace) -> int:
    ckpt = load_checkpoint(args.map)
    hmap = ckpt.hmap
    registry = registry_of(ckpt)
    history = ckpt.history if isinstance(ckpt.history, EditHistory) else EditHistory()
    editor = Editor(hmap, registry, history)
    text = args.instruction.strip()
    if text.lower() in ("undo", "redo"):
        entry = editor.undo() if text.lower() == "undo" else editor.redo()
        print(f"{text.lower()}: {entry.instruction}")
    else:
        camera = None
        if args.frame == "camera":
            if not hmap.keyframes:
                raise ValueError(f"{args.map} has no keyframes to take the camera pose from")
            try:
                camera = hmap.keyframes[args.camera_keyframe].T_wc
            except IndexError:
                raise ValueError(f"--camera-keyframe {args.camera_keyframe}: the map has "
                                 f"{len(hmap.keyframes)} keyframes") from None
        if args.llm:
            cfg = LLMEditConfig(base_url=args.llm_base_url, model=args.llm_model, api_key_env=args.llm_api_key_env)
            ops = LLMEditor(cfg).parse(text, registry.names(), args.frame)
        else:
            ops = parse_instruction(text, args.frame)
        entry = editor.apply(ops, text, camera)
        for e in entry.edits:
            print(f"{e.op.describe()} -> object {e.object_id} ({e.before.query})")
    out = Path(args.out) if args.out else Path(args.map)
    save_checkpoint(out, hmap, mapper_config=ckpt.mapper_config, mapper_state=ckpt.mapper_state,
                    objects=registry, history=history, extra=ckpt.extra)
    print(f"saved {out}")
    return 0
