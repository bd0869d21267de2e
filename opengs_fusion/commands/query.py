"""``opengs-fusion query MAP "text" [--mode adaptive|fixed|topk] [--judge offline|openai] [--save]``.

MAP is the folder written by ``opengs-fusion map --out`` or the checkpoint file inside it (``OUT/map.ckpt``).
Prints one JSON object on stdout::

    {"query": "chair", "mode": "adaptive", "objects": [{"id", "query", "center": [x, y, z], "size": [l, w, h],
     "rotation_rpy": [r, p, y], "num_gaussians", "threshold", "score", "confidence", "threshold_source"}],
     "reason": "", "reading": "", "judge_calls": ...}

``reading`` is "" when the phrase was queried as typed, else what was queried in its place when the text encoder does
not relate the phrase to anything in the map (``reading_source``): its WordNet definition ("settee" is read as "small
sofa") or its head noun ("potted plant" as "plant"); stderr says so.

When the query finds no object, ``objects`` is empty, ``reason`` says why (where the engine gives one) and stderr
says "no <query> found in this map" -- no boxes for what is not there; the exit status is still 0.

Boxes are in the world frame (metres, radians). ``--save`` adds the objects to the checkpoint's object registry
(re-running a query replaces that query's earlier objects) and rewrites the checkpoint atomically, so
``opengs-fusion edit MAP "move the chair 1 m left"`` finds them.

Text encoder: the same family as the map's region embeddings. It is read from the checkpoint's
``extra["semantics"]`` (``{"kind": "oracle", "prompt": ...}``, ``{"kind": "onnx", "clip_dir": ...}`` or
``{"kind": "open_clip", "clip_dir": ..., "model": ...}``); when nothing is recorded the label oracle's encoder
(all-MiniLM-L6-v2 with the default prompt) is assumed. ``--clip-dir`` overrides the recorded folder. The encoder's
dimension must equal the map's embedding dimension.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from opengs_fusion.commands.common import error_line, load_map
from opengs_fusion.io.checkpoint import Checkpoint, save_checkpoint
from opengs_fusion.query.engine import MODES, QueryResult
from opengs_fusion.query.judges.base import Judge
from opengs_fusion.query.judges.factory import JUDGES, build_judge
from opengs_fusion.query.judges.openai import OpenAIJudgeConfig
from opengs_fusion.query.lexicon import reading_label
from opengs_fusion.semantics.base import TextEncoder

log = logging.getLogger(__name__)



def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("map", help="the folder written by `opengs-fusion map --out`, or its map.ckpt")
    parser.add_argument("text", help='the object to find, e.g. "chair", "the bins"')
    add_query_options(parser)
    parser.add_argument("--save", action="store_true", help="add the objects to MAP's object registry (atomic)")


def add_query_options(parser: argparse._ActionsContainer) -> None:
    """The options of how objects are found (shared by ``query`` and ``edit``, so both find the same objects)."""
    parser.add_argument("--mode", choices=MODES, default="adaptive",
                        help="adaptive (MLLM-assisted thresholds, default), fixed (--threshold) or topk (--k)")
    parser.add_argument("--judge", choices=JUDGES, default="offline",
                        help="who picks thresholds in adaptive mode: offline (no network) or an OpenAI-compatible "
                             "MLLM (--base-url, --model, --api-key-env)")
    parser.add_argument("--threshold", type=float, default=None, help="threshold of --mode fixed (default 0.6)")
    parser.add_argument("--k", type=int, default=None, help="Gaussians kept by --mode topk (default 2000)")
    parser.add_argument("--base-url", default=OpenAIJudgeConfig.base_url, help="OpenAI-compatible API root")
    parser.add_argument("--model", default=OpenAIJudgeConfig.model, help="MLLM model name")
    parser.add_argument("--api-key-env", default=OpenAIJudgeConfig.api_key_env,
                        help="NAME of the environment variable holding the API key (unset -> no key sent)")
    parser.add_argument("--mllm-timeout", type=float, default=OpenAIJudgeConfig.timeout,
                        help="seconds per MLLM request")
    parser.add_argument("--mllm-retries", type=int, default=OpenAIJudgeConfig.max_retries,
                        help="retries of a failing MLLM request")
    parser.add_argument("--clip-dir", default=None, help="CLIP model location (overrides the one recorded in MAP)")


def semantics_record(ckpt: Checkpoint) -> dict:
    """The extractor record of a checkpoint (``extra["semantics"]``), default ``{"kind": "oracle"}``."""
    extra = ckpt.extra if isinstance(ckpt.extra, dict) else {}
    rec = extra.get("semantics")
    if isinstance(rec, str):
        rec = {"kind": rec}
    if not isinstance(rec, dict) or not rec.get("kind"):
        return {"kind": "oracle"}
    return dict(rec)


def build_query_encoder(record: dict, clip_dir: str | None = None) -> TextEncoder:
    """The query-side text encoder matching the map's region embeddings (see the module docstring)."""
    from opengs_fusion.semantics.factory import build_text_encoder
    from opengs_fusion.semantics.oracle import OracleConfig

    kind = str(record.get("kind"))
    if kind == "none":
        raise ValueError("the map was built without semantics (--semantics none): nothing to query")
    if kind == "oracle":
        prompt = record.get("prompt")
        cfg = OracleConfig(prompt=prompt) if isinstance(prompt, str) else OracleConfig()
        return build_text_encoder("oracle", oracle_config=cfg)
    if kind in ("onnx", "open_clip"):
        folder = clip_dir or record.get("clip_dir")
        if not folder:
            raise ValueError(f"the map was built with {kind} embeddings but no CLIP location is recorded: "
                             "pass --clip-dir")
        model = record.get("model")
        kw = {"open_clip_model": str(model)} if kind == "open_clip" and model else {}
        return build_text_encoder(kind, clip_dir=folder, **kw)  # type: ignore[arg-type]
    raise ValueError(f"unknown semantics kind {kind!r} recorded in the map")


def judge_of(args: argparse.Namespace) -> Judge:
    """The adaptive mode's judge from ``--judge`` and the MLLM flags (through ``query.judges.factory``)."""
    return build_judge(args.judge, base_url=args.base_url, model=args.model, api_key_env=args.api_key_env,
                       timeout=args.mllm_timeout, max_retries=args.mllm_retries)


def query_map(ckpt: Checkpoint, path: Path, text: str, args: argparse.Namespace) -> QueryResult:
    """Run one query on a loaded map with the options of :func:`add_query_options` (mode, judge, encoder).

    Raises:
        ValueError: a map without semantic voxels or Gaussians, an encoder of another dimension, a failing judge
            (one line naming ``path``).
    """
    from opengs_fusion.query.engine import QueryEngine
    from opengs_fusion.query.judges import JudgeError

    snap = ckpt.hmap.snapshot()
    if len(snap.semantics) == 0:
        raise ValueError(f"{path}: the map has no semantic voxels (mapped with --semantics none?): nothing to query")
    if len(snap.gaussians) == 0:
        raise ValueError(f"{path}: the map has no Gaussians")
    encoder = build_query_encoder(semantics_record(ckpt), args.clip_dir)
    d_map = int(snap.semantics.embeddings.shape[1])
    if int(encoder.dim) != d_map:
        raise ValueError(f"{path}: the map's embeddings have D={d_map} but the query encoder "
                         f"({semantics_record(ckpt)['kind']}) has D={encoder.dim}; map and query need the same model")
    engine = QueryEngine(encoder, judge=judge_of(args) if args.mode == "adaptive" else None)
    try:
        return engine.query(snap, text, mode=args.mode, threshold=args.threshold, k=args.k)
    except JudgeError as e:
        raise ValueError(f"judge failed: {error_line(e, 'unreachable')}") from None


def result_reason(result: QueryResult) -> str:
    """The engine's reason for what it returned (``QueryResult.reason``; "" where it gives none)."""
    return str(getattr(result, "reason", "") or "")


def reading_note(result: QueryResult) -> str:
    """Where the text queried in place of the phrase came from ("its WordNet definition", "its head noun")."""
    return reading_label(result.reading_source)


def not_found_message(text: str, result: QueryResult) -> str:
    """The message for a result without objects: "no <text> found in this map", plus the engine's reason."""
    reason = result_reason(result)
    return f"no {text} found in this map" + (f" ({reason})" if reason else "")


def result_json(result: QueryResult) -> dict:
    """The result's JSON (see the module docstring): each object with its threshold source and confidence."""
    from opengs_fusion.edit.registry import confidence_of

    out = result.to_json()
    for o, j in zip(result.objects, out["objects"]):
        j["threshold_source"] = o.threshold_source
        j["confidence"] = confidence_of(o)
    out["reason"] = result_reason(result)
    return out


def run(args: argparse.Namespace) -> int:
    from opengs_fusion.commands.export import registry_of

    text = (args.text or "").strip()
    if not text:
        raise ValueError("empty query text")
    path, ckpt = load_map(args.map)
    result = query_map(ckpt, path, text, args)
    out = result_json(result)
    if result.reading:
        print(f"{text!r} read as {result.reading!r} ({reading_note(result)})", file=sys.stderr)
    if not result.objects:
        print(not_found_message(text, result), file=sys.stderr)
    if args.save:
        registry = registry_of(ckpt)
        ids = registry.add_result(result.objects)
        for j, oid in zip(out["objects"], ids):
            j["id"] = int(oid)
        save_checkpoint(path, ckpt.hmap, mapper_config=ckpt.mapper_config, mapper_state=ckpt.mapper_state,
                        objects=registry, history=ckpt.history, extra=ckpt.extra)
        print(f"saved {len(ids)} object(s) to {path}", file=sys.stderr)
    print(json.dumps(out))
    return 0


__all__ = ["add_arguments", "add_query_options", "run", "query_map", "result_json", "result_reason",
           "not_found_message", "reading_note", "semantics_record", "build_query_encoder", "judge_of"]
