"""``opengs-fusion serve``, ``opengs-fusion demo`` and ``opengs-fusion view``: the live web viewer.

``serve`` maps a dataset folder (``--data``), or with ``--ingest`` the frames other processes stream in
(``app.live``; the map starts empty), and with ``--resume MAP`` continues mapping into a saved map; ``view MAP``
shows a saved map (queries, edits, exports) without mapping; ``demo`` maps the synthetic room
(``SyntheticSource`` with its default config) with the label-oracle extractor and the offline judge (what
``make demo`` runs). All print the URL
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
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

from opengs_fusion.datasets.base import Frame, FrameSource, SourceOptions
from opengs_fusion.query.judges.openai import OpenAIJudgeConfig
from opengs_fusion.semantics.factory import SEMANTICS

if TYPE_CHECKING:
    from app.auth import AccessConfig
    from opengs_fusion.edit import ObjectRegistry
    from opengs_fusion.edit.history import EditHistory
    from opengs_fusion.ingest.server import IngestServer
    from opengs_fusion.io.checkpoint import Checkpoint
    from opengs_fusion.map.hybrid import HybridMap
    from opengs_fusion.mapping.mapper import Mapper
    from opengs_fusion.query.judges.factory import MLLMSettings
    from opengs_fusion.semantics.base import RegionExtractor, TextEncoder


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--max-frames", type=int, default=None, help="map at most this many frames")
    p.add_argument("--paused", action="store_true", help="start with the mapper paused (press Resume/Step)")
    p.add_argument("--exit-after-mapping", action="store_true", help="stop the server once all frames are mapped "
                   "(with --ingest: never; stop it with Ctrl-C / SIGTERM)")
    p.add_argument("--keyframe-every", type=int, default=None, help="mapper: a keyframe every N frames")
    p.add_argument("--iters-new", type=int, default=None, help="mapper: iterations on each new keyframe")
    p.add_argument("--iters-window", type=int, default=None, help="mapper: iterations on window keyframes")
    _add_viewer_common(p)


def _add_viewer_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1; 0.0.0.0 for the LAN)")
    p.add_argument("--port", type=int, default=8080, help="port (default 8080; the next free one if busy)")
    p.add_argument("--export-dir", type=Path, default=Path("exports"), help="folder of the export buttons")
    p.add_argument("--open-browser", action="store_true", help="open the viewer in the default web browser")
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
    from app.live import add_ingest_arguments
    from opengs_fusion.commands.map import add_format_arguments, add_poses_argument
    from opengs_fusion.datasets.registry import FORMATS

    p.add_argument("--data", type=Path, default=None, help="dataset folder (or --ingest)")
    p.add_argument("--format", dest="fmt", default=None, help=f"dataset format of --data ({', '.join(FORMATS)})")
    p.add_argument("--resume", default=None, metavar="MAP", help="continue mapping into a saved map (a map --out "
                   "folder or checkpoint); with --data the frames it has seen are skipped")
    p.add_argument("--semantics", default=None, choices=SEMANTICS,
                   help="region extractor (default oracle: needs instance masks, e.g. synthetic data; with "
                        "--ingest: none unless --class-names)")
    p.add_argument("--clip-dir", type=Path, default=None, help="CLIP model folder (onnx / open_clip)")
    p.add_argument("--sam-dir", type=Path, default=None, help="SAM ONNX model folder (onnx / open_clip)")
    p.add_argument("--stride", type=int, default=1, help="use every N-th frame")
    p.add_argument("--resize", default=None, help="resize frames to WxH (as map --resize; e.g. 320x240 for "
                   "640x480 data at a usable rate in the viewer)")
    add_poses_argument(p)
    add_format_arguments(p)
    add_ingest_arguments(p)
    _add_common(p)


def add_view_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("map", metavar="MAP", help="a saved map: the folder map --out (or serve's --export-dir) wrote, "
                   "or its checkpoint file")
    p.add_argument("--clip-dir", default=None, help="CLIP model location (overrides the one recorded in MAP)")
    _add_viewer_common(p)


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


@dataclasses.dataclass
class _Session:
    """What ``serve`` / ``demo`` / ``view`` run: the frames, how to build the mapper, checkpoint metadata, and
    the ingest endpoint (None without ``--ingest``)."""

    source: FrameSource
    make_source: Callable[[], FrameSource]
    make_mapper: Callable[[], Mapper]
    extractor: RegionExtractor | None
    extra: dict
    skip_frames: int = 0
    ingest: IngestServer | None = None
    token_generated: bool = False
    text_encoder: TextEncoder | None = None
    saved_objects: tuple | None = None  # (ObjectRegistry, EditHistory) saved with the map it starts from


def _run(args: argparse.Namespace, spec, semantics: str, clip_dir=None, sam_dir=None) -> int:  # type: ignore[no-untyped-def]
    from app.memory import configure_allocator
    from app.sources import open_frames, source_factory
    from opengs_fusion.semantics.factory import build_semantics, class_names_of

    security = security_settings(args)  # unsafe flags fail here, before any data is read
    configure_allocator()  # a long-running server: big freed blocks go back to the system (app.memory)
    ingest = None
    if getattr(args, "ingest", False):
        from app.live import make_ingest

        source, ingest, generated = make_ingest(args)
        fmt, make_source = "ingest", (lambda: source)
    else:
        source = open_frames(spec)  # bad input fails here, before a server starts
        fmt, make_source, generated = (spec.fmt if spec.data is not None else "synthetic"), source_factory(spec), False
    extractor = build_semantics(semantics, class_names_of(source), clip_dir=clip_dir, sam_dir=sam_dir)
    make_mapper, skip, saved = _mapper_factory(args, fmt, extractor)
    extra = {"semantics": {"kind": semantics, "clip_dir": clip_dir, "sam_dir": sam_dir}, "format": fmt,
             "data": spec.data}
    session = _Session(source, make_source, make_mapper, extractor, extra, skip, ingest, generated,
                       None if extractor is None else extractor.text_encoder,
                       saved_objects=saved)
    return _serve(args, session, security)


def _mapper_factory(args: argparse.Namespace, fmt: str, extractor: RegionExtractor | None
                    ) -> tuple[Callable[[], Mapper], int, tuple[ObjectRegistry, EditHistory] | None]:
    """(mapper factory, frames of the source to skip, objects and edit history saved with the map or None): a new
    mapper per the flags, or (``--resume``) the saved map's mapper, reloaded on every restart (the first call uses
    the checkpoint read here to check it)."""
    from opengs_fusion.mapping.mapper import Mapper, MapperConfig

    poses = getattr(args, "resolved_poses", "dataset")
    if not getattr(args, "resume", None):
        mcfg = MapperConfig.for_format(fmt, **_mapper_overrides(args), poses=poses)
        return (lambda: Mapper(mcfg, extractor)), 0, None
    from opengs_fusion.commands.common import load_map

    path, first = load_map(args.resume)
    pending = [first]

    def make() -> Mapper:
        ck = pending.pop() if pending else load_map(str(path))[1]
        cfg = dataclasses.replace(ck.mapper_config or MapperConfig.for_format(fmt), **_mapper_overrides(args))
        if getattr(args, "poses", None):
            cfg = dataclasses.replace(cfg, poses=poses)
        mapper = Mapper(cfg, extractor, hybrid_map=ck.hmap)
        if ck.mapper_state:
            mapper.load_state(ck.mapper_state)
        return mapper

    seen = int((first.mapper_state or {}).get("frames_seen", 0))
    print(f"resuming {path} after {seen} frames", file=sys.stderr, flush=True)
    return make, (0 if getattr(args, "ingest", False) else seen), saved_objects(first)


def saved_objects(ck: Checkpoint) -> tuple[ObjectRegistry, EditHistory] | None:
    """The objects and edit history saved with a checkpoint, or None when it has neither."""
    from opengs_fusion.commands.export import history_of, registry_of

    registry, history = registry_of(ck), history_of(ck)
    return (registry, history) if len(registry) or history.entries else None


def _serve(args: argparse.Namespace, session: _Session, security: tuple[AccessConfig, MLLMSettings | None], *,
           mapping: bool = True, loaded: HybridMap | None = None) -> int:
    """Start controller, viewer, autosave (and the ingest endpoint), print the URLs, run until stopped.

    ``loaded``: the HybridMap read from a checkpoint (``view``): it counts as saved, so that an exit without edits
    writes no checkpoint, and the summary of the session that mapped it is kept (see ``write_session_summary``).
    """
    from app.live import announce, write_session_summary
    from app.mapping_thread import MappingController
    from app.viewer import ViewerApp, ViewerConfig

    access, mllm = security
    controller = MappingController(
        session.make_source, session.make_mapper, start_paused=getattr(args, "paused", False),
        max_frames=getattr(args, "max_frames", None), first_source=session.source, skip_frames=session.skip_frames,
        refine_at_end=mapping,
    )
    vcfg = ViewerConfig(host=args.host, port=args.port, export_dir=args.export_dir, access=access, mllm=mllm,
                        mapping_controls=mapping)
    app = ViewerApp(controller, session.text_encoder, vcfg)
    saver = make_autosaver(args, controller, session.extra)
    saver.editor = app.editor  # the objects shown and the edit history are saved with the map
    if session.saved_objects is not None:
        app.load_objects(*session.saved_objects)
    summary_path = saver.config.path.parent / "summary.json"
    saver.config.after_save = lambda _p: write_session_summary(app, summary_path, keep_existing=not mapping)
    if loaded is not None:
        saver.mark_saved(loaded, *(session.saved_objects or ()))
    saver.add_gui(app.server, app.roles)
    app.start()
    if session.ingest is not None:
        session.ingest.start()
        announce(session.ingest, session.token_generated)
    token_note = ("; the page asks for a token" if access.needs_token else "") + (
        "; viewer-token clients are read-only" if access.split_roles and access.token else "")
    what = "live input" if session.ingest is not None else (f"{len(session.source)} frames" if mapping else
                                                             "saved map, no mapping")
    print(f"OpenGS-Fusion viewer: {app.url}  ({what}{token_note}; Ctrl-C to stop)", flush=True)
    if mllm is not None:
        print(f"MLLM judge offered in the query panel: {mllm.describe()}", flush=True)
    if args.open_browser:
        import webbrowser

        webbrowser.open(app.url)
    try:
        return serve_until_stopped(app, saver, getattr(args, "exit_after_mapping", False), session.ingest)
    finally:
        if mapping or saver.saves:  # a view session without edits leaves the folder as it was
            write_session_summary(app, summary_path, keep_existing=not mapping)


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


def serve_until_stopped(app, saver, exit_after_mapping: bool = False,  # type: ignore[no-untyped-def]
                        ingest: IngestServer | None = None) -> int:
    """Run until Ctrl-C / SIGTERM (or the last frame with ``exit_after_mapping``), autosaving; then stop the ingest
    endpoint (frames still queued are not mapped), save the map once more (the browser's last edits included)
    and stop the server. Returns the exit code (130 on a signal)."""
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
            if ingest is not None:
                ingest.stop()
            path = saver.save_logged("exit")
            if path is not None:
                print(f"map saved to {path}", file=sys.stderr, flush=True)
            elif not saver.last_error:
                print(f"map unchanged since it was last saved or loaded; {saver.config.path} not rewritten",
                      file=sys.stderr, flush=True)
    except KeyboardInterrupt:  # a second Ctrl-C during the save: stop at once (the last checkpoint is intact)
        print("stopping", file=sys.stderr)
        code = 130
    finally:
        if ingest is not None:
            ingest.stop()
        app.stop()
    return code


def run_serve(args: argparse.Namespace) -> int:
    from app.sources import SourceSpec
    from opengs_fusion.commands.common import parse_size
    from opengs_fusion.commands.map import format_kwargs, resolve_poses

    if args.stride < 1:
        raise ValueError("--stride must be >= 1")
    if args.ingest:
        if args.data is not None:
            raise ValueError("--ingest maps the frames clients stream in: drop --data (or drop --ingest)")
        args.resolved_poses = args.poses or "dataset"  # frames without a pose are tracked either way
        semantics = args.semantics or ("oracle" if args.class_names else "none")
        if semantics == "oracle" and not args.class_names:
            raise ValueError("--semantics oracle with --ingest needs --class-names (the streamed label masks' "
                             "class names); for a real camera use --semantics onnx --sam-dir ... --clip-dir ...")
        return _run(args, SourceSpec(), semantics, args.clip_dir, args.sam_dir)
    if args.data is None or args.fmt is None:
        raise ValueError("serve needs --data DIR --format F (or --ingest for live input)")
    resize = None if args.resize is None else parse_size(args.resize, "--resize")
    as_map = argparse.Namespace(**{**vars(args), "format": args.fmt})  # the map command's flag names
    args.resolved_poses = resolve_poses(as_map)
    spec = SourceSpec(data=args.data, fmt=args.fmt, options=SourceOptions(
        stride=args.stride, max_frames=args.max_frames, resize=resize, poses=args.resolved_poses == "dataset"),
        format_args=format_kwargs(as_map))
    return _run(args, spec, args.semantics or "oracle", args.clip_dir, args.sam_dir)


def run_view(args: argparse.Namespace) -> int:
    """``view MAP``: the saved map in the viewer with queries, edits and exports, no mapping (edits are saved to
    ``--checkpoint``, default EXPORT_DIR/map.ckpt, never over MAP unless it is that file)."""
    from opengs_fusion.commands.common import load_map
    from opengs_fusion.commands.query import build_query_encoder, semantics_record
    from opengs_fusion.mapping.mapper import Mapper, MapperConfig

    security = security_settings(args)
    path, ck = load_map(args.map)
    encoder = None
    if semantics_record(ck).get("kind") != "none" and len(ck.hmap.semantics) > 0:
        encoder = build_query_encoder(semantics_record(ck), args.clip_dir)
    mapper = Mapper(ck.mapper_config or MapperConfig(), None, hybrid_map=ck.hmap)
    if ck.mapper_state:
        mapper.load_state(ck.mapper_state)
    extra = dict(ck.extra) if isinstance(ck.extra, dict) else {}
    extra.setdefault("semantics", {"kind": "none"})
    stats = ck.hmap.stats()
    print(f"{path}: {stats['gaussians']:,} Gaussians, {stats['semantic_voxels']:,} semantic voxels, "
          f"{stats['keyframes']} keyframes{'' if encoder else ' (no semantics: queries disabled)'}", flush=True)
    session = _Session(_NoFrames(), _NoFrames, lambda: mapper, None, extra, text_encoder=encoder,
                       saved_objects=saved_objects(ck))
    return _serve(args, session, security, mapping=False, loaded=ck.hmap)


class _NoFrames:
    """The empty frame source of ``view`` (the controller finishes at once; nothing is mapped)."""

    name = "saved map"
    skipped = 0

    def __len__(self) -> int:
        return 0

    def __iter__(self) -> Iterator[Frame]:
        return iter(())


def run_demo(args: argparse.Namespace) -> int:
    from app.sources import SourceSpec

    syn = {k: v for k, v in (("width", args.width), ("height", args.height), ("num_frames", args.frames),
                             ("seed", args.seed)) if v is not None}
    spec = dataclasses.replace(SourceSpec(), synthetic=syn, options=SourceOptions(max_frames=args.max_frames))
    return _run(args, spec, "oracle")
