"""The batch driver: plan the jobs, run them on an engine with the progress board, write the report."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

from opengs_fusion.batch.engines import ENGINES, Plan, plan_jobs, run_local, run_ray
from opengs_fusion.batch.job import JobConfig
from opengs_fusion.batch.progress import ProgressBoard
from opengs_fusion.batch.report import write_report
from opengs_fusion.batch.spec import BatchSpec


@dataclasses.dataclass
class BatchResult:
    """What :func:`run_batch` did: the result rows (spec order), the summary written, the plan, wall seconds."""

    rows: list[dict[str, Any]]
    summary: dict[str, Any]
    plan: Plan
    seconds: float

    @property
    def failed(self) -> list[dict[str, Any]]:
        return [r for r in self.rows if r.get("status") != "ok"]


def run_batch(spec: BatchSpec, out: Path | str, engine: str = "local", jobs: int | None = None,
              threads: int | None = None, address: str | None = None, max_retries: int = 2,
              checkpoint_every: int | None = None, gpus_per_job: float = 0.0,
              progress: bool = True) -> BatchResult:
    """Run every scene of ``spec`` into ``out/scenes/<name>`` and write the report into ``out``.

    Args:
        spec: the parsed SPEC. out: the batch folder (shared storage on a Ray cluster).
        engine: "local" or "ray". jobs, threads: see :func:`plan_jobs`. address: Ray cluster ("auto", "ray://...";
            None starts a local instance). max_retries: re-runs of a scene whose worker died. checkpoint_every:
            frames between checkpoints (None: :class:`JobConfig`'s frames and seconds). gpus_per_job: Ray
            ``num_gpus`` of an actor. progress: draw the bars.
    Raises:
        ValueError: an unknown engine, bad jobs / threads, ray missing or unreachable.
    """
    if engine not in ENGINES:
        raise ValueError(f"--engine must be one of {', '.join(ENGINES)}, got {engine!r}")
    out = Path(out)
    (out / "scenes").mkdir(parents=True, exist_ok=True)
    plan = plan_jobs(len(spec.scenes), jobs, threads)
    if checkpoint_every is None:
        config = JobConfig(threads=plan.threads)
    else:
        config = JobConfig(threads=plan.threads, checkpoint_every=checkpoint_every, checkpoint_seconds=0.0)
    board = ProgressBoard(out, spec.scenes, enabled=progress)
    t0 = time.perf_counter()
    try:
        if engine == "local":
            rows = run_local(spec.scenes, out, plan, config, board, max_retries)
        else:
            rows = run_ray(spec.scenes, out, plan, config, board, max_retries, address, gpus_per_job, jobs)
    finally:
        board.close()
    seconds = time.perf_counter() - t0
    return BatchResult(rows, write_report(out, rows), plan, seconds)


__all__ = ["BatchResult", "run_batch"]
