"""``opengs-fusion batch SPEC --out DIR [--engine local|ray] [--address ADDR] [--jobs N]``: map and evaluate many
scenes, one job per scene, and write ``DIR/report.html``, ``DIR/summary.json`` and ``DIR/summary.csv``.

SPEC is a TOML file (see ``opengs_fusion.batch.spec``). Each scene writes ``DIR/scenes/<name>/`` (checkpoint, mesh,
trajectory, metrics JSON); running the same command again skips complete scenes and resumes interrupted ones from
their checkpoints. A scene that fails is reported with its reason and the others finish; the exit status is then 1.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    from opengs_fusion.batch.engines import ENGINES
    from opengs_fusion.batch.job import JobConfig

    p.add_argument("spec", help="the TOML file listing the scenes")
    p.add_argument("--out", required=True, help="batch folder: scenes/<name>/, report.html, summary.json/.csv")
    p.add_argument("--engine", choices=ENGINES, default="local",
                   help="local processes (default) or Ray tasks (pip install 'opengs-fusion[ray]')")
    p.add_argument("--address", default=None,
                   help="Ray cluster to join: 'auto' (the running cluster) or ray://HOST:PORT; none starts a local "
                        "Ray instance (--engine ray)")
    p.add_argument("--jobs", type=int, default=None,
                   help="scenes at once (default: one per core, at most the scenes); with --engine ray the actors "
                        "(default: a local instance's cores, a cluster's CPUs / --threads)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch / OpenMP threads per job (default: cores / jobs, so jobs do not oversubscribe)")
    p.add_argument("--retries", type=int, default=2, help="re-runs of a scene whose worker process dies (default 2)")
    p.add_argument("--checkpoint-every", type=int, default=None,
                   help=f"frames between a job's checkpoints (default: at least {JobConfig.checkpoint_every} "
                        f"frames and {JobConfig.checkpoint_seconds:g} s)")
    p.add_argument("--gpus-per-job", type=float, default=0.0, help="GPUs a Ray task declares (default 0)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    from opengs_fusion.batch import load_spec, run_batch

    spec = load_spec(args.spec)
    if args.retries < 0 or (args.checkpoint_every is not None and args.checkpoint_every < 1):
        raise ValueError("--retries must be >= 0 and --checkpoint-every >= 1")
    if args.address and args.engine != "ray":
        raise ValueError(f"--address {args.address} names a Ray cluster: use it with --engine ray")
    res = run_batch(spec, args.out, engine=args.engine, jobs=args.jobs, threads=args.threads, address=args.address,
                    max_retries=args.retries, checkpoint_every=args.checkpoint_every,
                    gpus_per_job=args.gpus_per_job, progress=not args.no_progress)
    for r in res.failed:
        print(f"failed: {r['name']}: {r.get('reason', '')}", flush=True)
    ok = len(res.rows) - len(res.failed)
    skipped = sum(1 for r in res.rows if r.get("skipped"))
    kept = f" ({skipped} already complete, skipped)" if skipped else ""
    print(f"{ok} of {len(res.rows)} scenes done{kept} in {res.seconds:.1f} s ({args.engine}, {res.plan.jobs} jobs x "
          f"{res.plan.threads} threads) -> {Path(args.out) / 'report.html'}", flush=True)
    return 1 if res.failed else 0


__all__ = ["add_arguments", "run"]
