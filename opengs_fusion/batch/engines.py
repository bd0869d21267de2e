"""Where batch jobs run: ``local`` (a spawn process pool on this machine) or ``ray`` (Ray actors on a local instance
or an existing cluster). Both call :func:`opengs_fusion.batch.job.run_scene` once per scene and return its result
rows in spec order; neither schedules beyond handing the next scene to a free worker.

Both keep their worker processes for the whole batch: a worker sets its thread limits before it imports torch,
open3d or numba, imports them and loads the scenes' text model once (:func:`~opengs_fusion.batch.job.warm_up`),
then runs one scene after another.

* ``local``: ``ProcessPoolExecutor`` with the ``spawn`` start method (no forked torch state), ``jobs`` workers, each
  limited to ``threads`` torch / OpenMP / numba threads so that ``jobs x threads <= cores``. A worker that dies
  (killed, out of memory) breaks the pool; the scenes it was running are resubmitted to a new pool, up to
  ``max_retries`` times each, and resume from their checkpoints.
* ``ray``: ``jobs`` long-lived actors (default: the cluster's CPUs / ``threads``, at most one per scene), each
  declaring ``num_cpus=threads`` (and ``num_gpus``), with Ray's own ``max_restarts`` / ``max_task_retries`` for a
  worker that dies (the restarted actor runs the scene again, which resumes from the checkpoint). ``address="auto"``
  (or ``ray://...``) joins a running cluster; no address starts a local instance without dashboard and with a small
  object store (the jobs pass only file names and small dicts). On a cluster, ``--out`` must be a folder every node
  sees (shared storage).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

from opengs_fusion.batch.job import PROGRESS_NAME, JobConfig, partial_dir, run_scene, set_threads, warm_up
from opengs_fusion.batch.spec import SceneSpec

log = logging.getLogger(__name__)

ENGINES: tuple[str, ...] = ("local", "ray")
RAY_OBJECT_STORE_BYTES = 100 * 1024**2  # local Ray's object store (its minimum is 75 MiB): jobs pass small dicts
POLL_SECONDS = 0.5  # how often the engines look at the jobs' progress files (assumption: smooth bars, no load)

#: Called with each finished scene's result row (the CLI's progress board), and periodically with None.
Listener = Callable[[dict[str, Any] | None], None]


@dataclasses.dataclass(frozen=True)
class Plan:
    """How many jobs run at once and how many threads each gets (``jobs * threads <= cores``)."""

    jobs: int
    threads: int
    cores: int


def cpu_cores() -> int:
    """CPU cores this process may use (the affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def plan_jobs(scenes: int, jobs: int | None = None, threads: int | None = None, cores: int | None = None) -> Plan:
    """Jobs at once and threads per job, so that ``jobs * threads <= cores`` unless both are given.

    Default jobs: one per core (one per ``threads`` cores when ``threads`` is given), at most one per scene. Default
    threads: the cores shared evenly, at least 1. An explicit ``jobs`` above the cores is kept (1 thread each).

    Raises:
        ValueError: ``jobs`` or ``threads`` below 1.
    """
    cores = cores or cpu_cores()
    if jobs is not None and jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {jobs}")
    if threads is not None and threads < 1:
        raise ValueError(f"--threads must be >= 1, got {threads}")
    n = jobs or max(1, min(scenes, cores // (threads or 1)))
    return Plan(n, threads or max(1, cores // n), cores)


def _failed(scene: SceneSpec, reason: str) -> dict[str, Any]:
    return {"name": scene.name, "status": "failed", "reason": reason}


def _semantics_of(scenes: Sequence[SceneSpec]) -> tuple[str, ...]:
    """The semantics kinds the scenes use (what a worker's warm-up loads)."""
    return tuple(sorted({s.semantics for s in scenes}))


def _init_worker(threads: int, semantics: tuple[str, ...]) -> None:
    """Process-pool initializer: the thread limits before anything imports torch, then the imports and the text
    model (once per worker; a warm-up error is left for the scene's job to report)."""
    set_threads(threads)
    try:
        log.info("worker %d warmed up in %.1f s", os.getpid(), warm_up(semantics))
    except Exception:  # noqa: BLE001 - an initializer that raises would break the whole pool
        log.exception("worker warm-up failed")


def _started_since(out: Path, scene: SceneSpec, t0: float) -> bool:
    """Whether the scene's job wrote progress after ``t0`` (it was running, not just queued, when the pool broke)."""
    try:
        return (partial_dir(out, scene.name) / PROGRESS_NAME).stat().st_mtime >= t0 - 1.0
    except OSError:
        return False


def _local_round(scenes: Sequence[SceneSpec], out: Path, plan: Plan, config: JobConfig,
                 listener: Listener) -> tuple[dict[str, dict[str, Any]], list[SceneSpec], list[SceneSpec]]:
    """One process pool over ``scenes``: (results, scenes whose worker died while running them, scenes that never
    started because the pool broke)."""
    import multiprocessing

    results: dict[str, dict[str, Any]] = {}
    died: list[SceneSpec] = []
    queued: list[SceneSpec] = []
    t0 = time.time()
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(plan.jobs, len(scenes)), mp_context=ctx, initializer=_init_worker,
                             initargs=(config.threads, _semantics_of(scenes))) as pool:
        futures: dict[Future, SceneSpec] = {pool.submit(run_scene, s, out, config): s for s in scenes}
        pending = set(futures)
        while pending:
            done, pending = wait(pending, timeout=POLL_SECONDS, return_when=FIRST_COMPLETED)
            listener(None)
            for fut in done:
                scene = futures[fut]
                try:
                    results[scene.name] = fut.result()
                except BrokenProcessPool:
                    (died if _started_since(out, scene, t0) else queued).append(scene)
                    continue
                except Exception as e:  # noqa: BLE001 - e.g. a result that cannot be pickled
                    results[scene.name] = _failed(scene, f"{type(e).__name__}: {e}")
                listener(results[scene.name])
    return results, died, queued


def run_local(scenes: Sequence[SceneSpec], out: Path, plan: Plan, config: JobConfig, listener: Listener,
              max_retries: int = 2) -> list[dict[str, Any]]:
    """Run the scenes in local worker processes (see the module docstring); result rows in spec order."""
    results: dict[str, dict[str, Any]] = {}
    tries: dict[str, int] = {}
    todo = list(scenes)
    while todo:
        got, died, queued = _local_round(todo, out, plan, config, listener)
        results.update(got)
        todo = list(queued)
        for scene in died:
            tries[scene.name] = tries.get(scene.name, 0) + 1
            if tries[scene.name] > max_retries:
                results[scene.name] = _failed(scene, f"its worker process died {tries[scene.name]} times "
                                                     f"(killed or out of memory)")
                listener(results[scene.name])
            else:
                todo.append(scene)
    for name, n in tries.items():
        if results.get(name, {}).get("status") == "ok":
            results[name]["retries"] = n
    return [results[s.name] for s in scenes]


class _SceneWorker:
    """A Ray actor that runs scenes one after another in one worker process (imports and models loaded once)."""

    def __init__(self, threads: int, semantics: tuple[str, ...]) -> None:
        _init_worker(threads, semantics)

    def run(self, scene: SceneSpec, out: str, config: JobConfig) -> dict[str, Any]:
        return run_scene(scene, out, config)


def start_ray(address: str | None, cores: int) -> bool:
    """Connect to Ray (``address``) or start a local instance; True when this call started it.

    Raises:
        ValueError: ray is not installed (``pip install 'opengs-fusion[ray]'``) or the cluster cannot be reached.
    """
    try:
        import ray
    except ImportError:
        raise ValueError("--engine ray needs ray: pip install 'opengs-fusion[ray]'") from None
    if ray.is_initialized():
        return False
    try:
        if address:
            ray.init(address=address, log_to_driver=False)
            return True
        ray.init(num_cpus=cores, object_store_memory=RAY_OBJECT_STORE_BYTES, include_dashboard=False,
                 log_to_driver=False)
    except ConnectionError as e:
        raise ValueError(f"cannot reach the Ray cluster at {address!r}: {e}") from None
    return True


def ray_workers(scenes: int, threads: int, jobs: int | None) -> int:
    """Actors to start: ``jobs`` when given, else as many as the Ray instance's CPUs hold at ``threads`` each; at
    least 1, at most one per scene."""
    import ray

    if jobs is None:
        jobs = int(ray.cluster_resources().get("CPU", 1) // max(1, threads))
    return max(1, min(scenes, jobs))


def run_ray(scenes: Sequence[SceneSpec], out: Path, plan: Plan, config: JobConfig, listener: Listener,
            max_retries: int = 2, address: str | None = None, gpus: float = 0.0,
            jobs: int | None = None) -> list[dict[str, Any]]:
    """Run the scenes on Ray actors (see the module docstring); result rows in spec order.

    ``jobs``: the actors (None: :func:`ray_workers` from the instance's CPUs; ``plan.jobs`` is the local plan).
    """
    import ray

    started = start_ray(address, plan.cores)
    try:
        worker = ray.remote(_SceneWorker).options(num_cpus=config.threads, num_gpus=gpus, max_restarts=max_retries,
                                                  max_task_retries=max_retries)
        kinds = _semantics_of(scenes)
        todo = deque(scenes)
        running: dict[Any, tuple[SceneSpec, Any]] = {}

        def hand_out(actor: Any) -> None:
            if todo:
                scene = todo.popleft()
                running[actor.run.remote(scene, str(out), config)] = (scene, actor)

        for _ in range(ray_workers(len(scenes), config.threads, jobs if address else plan.jobs)):
            hand_out(worker.remote(config.threads, kinds))
        results: dict[str, dict[str, Any]] = {}
        while running:
            ready, _ = ray.wait(list(running), num_returns=1, timeout=POLL_SECONDS)
            listener(None)
            for ref in ready:
                scene, actor = running.pop(ref)
                try:
                    results[scene.name] = ray.get(ref)
                except ray.exceptions.RayError as e:  # the actor died more than max_retries times, ...
                    results[scene.name] = _failed(scene, f"{type(e).__name__}: {str(e).splitlines()[0][:300]}")
                    if isinstance(e, ray.exceptions.RayActorError):  # gone for good: a new one for the rest
                        actor = worker.remote(config.threads, kinds)
                listener(results[scene.name])
                hand_out(actor)
        return [results[s.name] for s in scenes]
    finally:
        if started:
            ray.shutdown()


__all__ = ["ENGINES", "RAY_OBJECT_STORE_BYTES", "Listener", "Plan", "cpu_cores", "plan_jobs", "run_local",
           "start_ray", "ray_workers", "run_ray"]
