"""``opengs-fusion``: the command-line entry point.

Each sub-command lives in its own module with ``add_arguments(parser)`` and ``run(args) -> int``. Errors in the
user's input (bad arguments, bad data, bad model folders, unreachable MLLM) print one line ``error: <reason>`` and
exit 2 -- never a traceback. ``serve`` and ``demo`` live in the ``app`` package (the only one that imports viser)
and are imported only when run.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
import warnings

from opengs_fusion.commands.common import error_line

# name -> (module, help)
COMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("opengs_fusion.commands.synth", "generate a synthetic room with ground truth"),
    "map": ("opengs_fusion.commands.map", "fuse an RGB-D sequence into a hybrid map"),
    "query": ("opengs_fusion.commands.query", "open-vocabulary 3D object query on a saved map"),
    "export": ("opengs_fusion.commands.export", "export splats, mesh or objects from a saved map"),
    "edit": ("opengs_fusion.commands.edit", "edit a saved map with a language instruction"),
    "eval-traj": ("opengs_fusion.commands.eval_traj", "ATE / RPE of an estimated trajectory against ground truth"),
    "batch": ("opengs_fusion.commands.batch", "map and evaluate many scenes (local processes or Ray) with a report"),
    "export-clip": ("opengs_fusion.commands.export_clip", "write a CLIP ONNX model folder from open_clip"),
    "serve": ("app.commands", "start the live web viewer on a dataset or on live input (--ingest)"),
    "demo": ("app.commands", "start the live web viewer on the synthetic room"),
    "view": ("app.commands", "open a saved map in the web viewer (queries, edits, exports; no mapping)"),
    "stream": ("opengs_fusion.commands.stream", "push a dataset folder's frames into a running serve --ingest"),
}


class UserError(Exception):
    """An error caused by the user's input; reported in one line."""


# Errors caused by the user's input (DatasetError, ModelError, CheckpointError, EditError are ValueErrors).
USER_ERRORS: tuple[type[BaseException], ...] = (UserError, ValueError, FileNotFoundError, PermissionError,
                                                IsADirectoryError)


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, object]]:
    parser = argparse.ArgumentParser(prog="opengs-fusion", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    modules: dict[str, object] = {}
    for name, (modname, help_) in COMMANDS.items():
        try:
            mod = importlib.import_module(modname)
        except ModuleNotFoundError as e:
            if e.name and (e.name == modname or modname.startswith(e.name + ".")):
                continue  # command not available in this build
            raise
        p = sub.add_parser(name, help=help_, description=help_)
        add = getattr(mod, f"add_{name.replace('-', '_')}_arguments", None) or mod.add_arguments
        add(p)
        modules[name] = mod
    return parser, modules


def main(argv: list[str] | None = None) -> int:
    parser, modules = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(message)s")
    if not args.command:
        parser.print_help()
        return 2
    mod = modules[args.command]
    runner = getattr(mod, f"run_{args.command.replace('-', '_')}", None) or mod.run  # type: ignore[attr-defined]
    try:
        with warnings.catch_warnings():
            # a skipped frame is logged and warned (``datasets.base.warn_skip``); here the log line says it once
            warnings.filterwarnings("ignore", message=r".*: skipping ", category=UserWarning)
            return int(runner(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader went away (``query ... | head``): stop quietly, as shell tools do
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at interpreter exit
        return 141
    except USER_ERRORS as e:
        print(f"error: {error_line(e)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
