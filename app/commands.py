"""``opengs-fusion serve`` and ``opengs-fusion demo``: the live web viewer.

``serve`` maps a dataset folder; ``demo`` maps the synthetic room (``SyntheticSource`` with its default config)
with the label-oracle extractor and the offline judge (what ``make demo`` runs). Both print the URL
(``server.get_port()``: viser takes the next port when the asked one is busy) and run until Ctrl-C (or, with
``--exit-after-mapping``, until the last frame is mapped). The map is autosaved as a checkpoint (``--checkpoint``,
every ``--autosave-s`` seconds, on Ctrl-C / SIGTERM and at exit; see ``app.autosave``).

Security settings come from the command line only (see SECURITY.md): ``--host`` other than loopback needs
``--viewer-token`` (alias ``--token``, or ``OPENGS_VIEWER_TOKEN``) and/or ``--editor-token`` (or
``OPENGS_EDITOR_TOKEN``; with it, viewer-token clients are read-only) or an explicit ``--no-auth``; the MLLM judge
the browser may choose is fixed here (``--mllm --base-url --model --api-key-env``), never in the browser.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from opengs_fusion.datasets.base import SourceOptions
from opengs_fusion.query.judges.openai import OpenAIJudgeConfig
from opengs_fusion.semantics.factory import SEMANTICS

if TYPE_CHECKING:
    from app.auth import AccessConfig
    from opengs_fusion.query.judges.factory import MLLMSettings


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1; 0.0.0.0 for the LAN)")
    p.add_argument("--port", type=int, default=8080, help="port (default 8080; the next free one if busy)")
    p.add_argument("--max-frames", type=int, default=None, help="map at most this many frames")
    p.add_argument("--export-dir", type=Path, default=Path("exports"), help="folder of the export buttons")
    p.add_argument("--paused", action="store_true", help="start with the mapper paused (press Resume/Step)")
    p.add_argument("--exit-after-mapping", action="store_true", help="stop the server once all frames are mapped")
    p.add_argument("--open-browser", action="store_true", help="open the viewer in the default web browser")
    p.add_argument("--keyframe-every", type=int, default=None, help="mapper: a keyframe every N frames")
    p.add_argument("--iters-new", type=int, default=None, help="mapper: iterations on each new keyframe")
    p.add_argument("--iters-window", type=int, default=None, help="mapper: iterations on window keyframes")
    p.add_argument("--device", default="cpu", help="torch device of the Gaussians (cpu, cuda)")
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="autosave checkpoint file (default EXPORT_DIR/map.ckpt; map --resume, query, edit read it)")
    p.add_argument("--autosave-s", type=float, default=60.0,
                   help="seconds between autosaves (default 60; 0 = only on Ctrl-C / SIGTERM / exit)")
    _add_security(p)


def _add_security(p: argparse.ArgumentParser) -> None:
    p.add_argument("--viewer-token", "--token", dest="token", default=None,
                   help="access token the page asks for once (default: env OPENGS_VIEWER_TOKEN); read-only (watch, "
                   "query) when --editor-token is set, else full access. A non-loopback --host needs a token or "
                   "--no-auth")
    p.add_argument("--editor-token", default=None, metavar="TOKEN",
                   help="token of the editors (default: env OPENGS_EDITOR_TOKEN): only its clients may edit, delete, "
                   "restart, export and save")
    p.add_argument("--no-auth", action="store_true", help="serve a non-loopback --host without a token (unsafe)")
    p.add_argument("--allow-origin", action="append", default=[], metavar="ORIGIN",
                   help="extra WebSocket origin to accept, e.g. https://lab.example behind a proxy (repeatable)")
    p.add_argument("--mllm", action="store_true", help="offer the MLLM judge (--base-url, --model, --api-key-env) "
                   "in the query panel; the browser can choose it but not change it")
    p.add_argument("--base-url", default=OpenAIJudgeConfig.base_url, help="MLLM judge: OpenAI-compatible API root")
    p.add_argument("--model", default=OpenAIJudgeConfig.model, help="MLLM judge: model name")
    p.add_argument("--api-key-env", default=OpenAIJudgeConfig.api_key_env,
                   help="MLLM judge: NAME of the environment variable holding the API key (unset -> no key sent)")
    p.add_argument("--mllm-timeout", type=float, default=OpenAIJudgeConfig.timeout, help="seconds per MLLM request")
    p.add_argument("--mllm-retries", type=int, default=OpenAIJudgeConfig.max_retries,
                   help="retries of a failing MLLM request")


def add_serve_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", type=Path, required=True, help="dataset folder")
    p.add_argument("--format", dest="fmt", required=True, help="dataset format (synthetic, replica, scannet, tum, "
                   "7scenes, folder)")
    p.add_argument("--semantics", default="oracle", choices=SEMANTICS,
                   help="region extractor (default oracle: needs instance masks, e.g. synthetic data)")
    p.add_argument("--clip-dir", type=Path, default=None, help="CLIP model folder (onnx / open_clip)")
    p.add_argument("--sam-dir", type=Path, default=None, help="SAM ONNX model folder (onnx / open_clip)")
    p.add_argument("--stride", type=int, default=1, help="use every N-th frame")
    p.add_argument("--resize", default=None, help="resize frames to WxH (as map --resize; e.g. 320x240 for "
                   "640x480 data at a usable rate in the viewer)")
    from opengs_fusion.commands.map import add_poses_argument

    add_poses_argument(p)
    _add_common(p)


def add_demo_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--width", type=int, default=None, help="synthetic image width (default: SyntheticConfig's)")
    p.add_argument("--height", type=int, default=None, help="synthetic image height")
    p.add_argument("--frames", type=int, default=None, help="synthetic trajectory length in frames")
    p.add_argument("--seed", type=int, default=None, help="synthetic room seed")
    _add_common(p)


def _mapper_overrides(args: argparse.Namespace) -> dict:
    out: dict = {"device": args.device}
    for k in ("keyframe_every", "iters_new", "iters_window"):
        v = getattr(args, k)
        if v is not None:
            if v < 0 or (k == "keyframe_every" and v < 1):
                raise ValueError(f"--{k.replace('_', '-')} must be {'>= 1' if k == 'keyframe_every' else '>= 0'}")
            out[k] = v
    return out


def security_settings(args: argparse.Namespace) -> tuple[AccessConfig, MLLMSettings | None]:
    """Access and judge settings from the flags (warnings to stderr); ValueError for an unsafe or bad choice."""
    from app.auth import AccessConfig, exposure_warnings, resolve_tokens
    from opengs_fusion.query.judges.factory import MLLMSettings, build_judge

    for w in exposure_warnings(args.host, args.no_auth):
        print(w, file=sys.stderr, flush=True)
    token, editor_token = resolve_tokens(args.host, args.token, args.editor_token, args.no_auth)
    mllm = None
    if args.mllm:
        mllm = MLLMSettings(base_url=args.base_url.strip().rstrip("/"), model=args.model.strip(),
                            api_key_env=args.api_key_env.strip(), timeout=args.mllm_timeout,
                            max_retries=args.mllm_retries)
        build_judge("openai", **dataclasses.asdict(mllm))  # range checks now, before a server starts
    return AccessConfig(token=token, allowed_origins=tuple(o.strip() for o in args.allow_origin),
                        editor_token=editor_token), mllm


def _run(args: argparse.Namespace, spec, semantics: str, clip_dir=None, sam_dir=None) -> int:  # type: ignore[no-untyped-def]
    from app.mapping_thread import MappingController
    from app.memory import configure_allocator
    from app.sources import open_frames, source_factory
    from app.viewer import ViewerApp, ViewerConfig
    from opengs_fusion.mapping.mapper import Mapper, MapperConfig
    from opengs_fusion.semantics.factory import build_semantics, class_names_of

    access, mllm = security_settings(args)
    configure_allocator()  # a long-running server: big freed blocks go back to the system (app.memory)
    source = open_frames(spec)  # bad input fails here, before a server starts
    fmt = spec.fmt if spec.data is not None else "synthetic"
    extractor = build_semantics(semantics, class_names_of(source), clip_dir=clip_dir, sam_dir=sam_dir)
    mcfg = MapperConfig.for_format(fmt, **_mapper_overrides(args), poses=getattr(args, "resolved_poses", "dataset"))
    controller = MappingController(
        source_factory(spec), lambda: Mapper(mcfg, extractor), start_paused=args.paused, max_frames=args.max_frames,
        first_source=source,
    )
    vcfg = ViewerConfig(host=args.host, port=args.port, export_dir=args.export_dir, access=access, mllm=mllm)
    app = ViewerApp(controller, None if extractor is None else extractor.text_encoder, vcfg)
    saver = make_autosaver(args, controller, {"semantics": {"kind": semantics, "clip_dir": clip_dir,
                                                            "sam_dir": sam_dir}, "format": fmt, "data": spec.data})
    saver.add_gui(app.server, app.roles)
    app.start()
    token_note = ("; the page asks for a token" if access.needs_token else "") + (
        "; viewer-token clients are read-only" if access.split_roles and access.token else "")
    print(f"OpenGS-Fusion viewer: {app.url}  ({len(source)} frames{token_note}; Ctrl-C to stop)", flush=True)
    if mllm is not None:
        print(f"MLLM judge offered in the query panel: {mllm.describe()}", flush=True)
    if args.open_browser:
        import webbrowser

        webbrowser.open(app.url)
    return serve_until_stopped(app, saver, args.exit_after_mapping)


def make_autosaver(args: argparse.Namespace, controller, extra: dict):  # type: ignore[no-untyped-def]
    """The Autosaver of ``--checkpoint`` / ``--autosave-s`` (``extra``: metadata stored with the checkpoint)."""
    from app.autosave import AutosaveConfig, Autosaver

    if args.autosave_s < 0:
        raise ValueError("--autosave-s must be >= 0")
    path = args.checkpoint if args.checkpoint is not None else Path(args.export_dir) / "map.ckpt"
    path.parent.mkdir(parents=True, exist_ok=True)
    extra = {k: (str(v) if isinstance(v, Path) else v) for k, v in extra.items()}
    extra["semantics"] = {k: (str(v) if isinstance(v, Path) else v) for k, v in extra["semantics"].items()}
    return Autosaver(controller, AutosaveConfig(path=path, period_s=args.autosave_s, extra=extra))


def serve_until_stopped(app, saver, exit_after_mapping: bool = False) -> int:  # type: ignore[no-untyped-def]
    """Run until Ctrl-C / SIGTERM (or the last frame with ``exit_after_mapping``), autosaving; then save the map
    once more (the browser's last edits included) and stop the server. Returns the exit code (130 on a signal)."""
    from opengs_fusion.commands.signals import StopSignals

    code = 0
    try:
        with StopSignals() as stop:
            while not stop.event.wait(0.5):
                saver.tick()
                st = app.controller.status()
                if exit_after_mapping and st.state in ("done", "error"):
                    time.sleep(1.0 / app.config.update_hz + 0.5)  # let the last frame stream
                    print(f"mapping {st.state}: {st.frames_done}/{st.total} frames, {st.gaussians} Gaussians, "
                          f"{st.mean_fps:.2f} FPS", flush=True)
                    code = 0 if st.state == "done" else 2
                    break
            if stop.received is not None:
                print(f"{stop.name}: saving the map and stopping", file=sys.stderr, flush=True)
                code = 130
            app.query.cancel()
            path = saver.save_logged("exit")
            if path is not None:
                print(f"map saved to {path}", file=sys.stderr, flush=True)
    except KeyboardInterrupt:  # a second Ctrl-C during the save: stop at once (the last checkpoint is intact)
        print("stopping", file=sys.stderr)
        code = 130
    finally:
        app.stop()
    return code


def run_serve(args: argparse.Namespace) -> int:
    from app.sources import SourceSpec
    from opengs_fusion.commands.map import resolve_poses

    if args.stride < 1:
        raise ValueError("--stride must be >= 1")
    from opengs_fusion.commands.common import parse_size

    resize = None if args.resize is None else parse_size(args.resize, "--resize")
    args.resolved_poses = resolve_poses(argparse.Namespace(poses=args.poses, data=args.data, format=args.fmt))
    spec = SourceSpec(data=args.data, fmt=args.fmt, options=SourceOptions(
        stride=args.stride, max_frames=args.max_frames, resize=resize, poses=args.resolved_poses == "dataset"))
    return _run(args, spec, args.semantics, args.clip_dir, args.sam_dir)


def run_demo(args: argparse.Namespace) -> int:
    from app.sources import SourceSpec

    syn = {k: v for k, v in (("width", args.width), ("height", args.height), ("num_frames", args.frames),
                             ("seed", args.seed)) if v is not None}
    spec = dataclasses.replace(SourceSpec(), synthetic=syn, options=SourceOptions(max_frames=args.max_frames))
    return _run(args, spec, "oracle")
