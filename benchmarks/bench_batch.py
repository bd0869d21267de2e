"""Benchmark: ``opengs-fusion batch`` on 4 synthetic rooms of 150 frames: sequential vs ``--jobs 2`` local vs Ray.

Rooms (seeds 0-3, 150 frames, 160x120) are written once; each run maps and scores them (steps map + metrics,
oracle semantics, 4 iterations per keyframe: reduced for time) into a fresh folder:

* ``sequential``: ``--jobs 1`` with all cores' threads (one job at a time, torch using every core);
* ``jobs2``: ``--engine local --jobs 2`` (two worker processes, cores / 2 threads each);
* ``ray``: ``--engine ray --jobs 2`` on a local Ray instance started by the run (its start-up included);
* ``ray_running``: the same on a local instance started before the timing (as when joining a running cluster with
  ``--address auto``): Ray's start-up and shutdown left out, its actors' start-up kept.

Prints the per-run lines on stderr and ONE JSON line last: wall seconds of each run, ``speedup_jobs2`` (sequential
/ jobs2; target >= 1.6 on 2 cores), ``ray_overhead_pct`` ((ray - jobs2) / jobs2; target <= 10),
``ray_overhead_per_scene_s`` and ``ray_running_overhead_pct`` (the same for ``ray_running``), the largest PSNR
difference between the runs (the same figures), the CPU seconds of the local runs' workers and the load average
around each run (on a shared machine the wall times follow the load). ``--quick``: 4 rooms of 30 frames at 96x72
(a before/after check).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch is imported (here and in the spawned workers)

import argparse  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

SPEC = """[defaults]
format = "synthetic"
semantics = "oracle"
run = ["map", "metrics"]
iters = {iters}
"""


def write_rooms(root: Path, seeds: list[int], frames: int, size: tuple[int, int], iters: int) -> Path:
    """The rooms (kept when already written) and the spec file; returns the spec path."""
    from opengs_fusion.datasets.synthetic import SyntheticConfig, SyntheticSource, write_synthetic

    text = SPEC.format(iters=iters)
    for s in seeds:
        room = root / "rooms" / f"room{s}"
        if not (room / "meta.json").is_file():
            write_synthetic(SyntheticSource(SyntheticConfig(seed=s, num_frames=frames, width=size[0],
                                                            height=size[1])), room)
        text += f'\n[[scene]]\nname = "room{s}"\ndata = "rooms/room{s}"\n'
    spec = root / "spec.toml"
    spec.write_text(text)
    return spec


def timed_run(spec_path: Path, out: Path, engine: str, jobs: int, threads: int | None) -> dict:
    import resource

    from opengs_fusion.batch import load_spec, run_batch

    shutil.rmtree(out, ignore_errors=True)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    res = run_batch(load_spec(spec_path), out, engine=engine, jobs=jobs, threads=threads, progress=False)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    bad = [r for r in res.rows if r["status"] != "ok"]
    if bad:
        raise SystemExit(f"{engine} run failed: {bad}")
    cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)  # the exited pool workers
    row = {"engine": engine, "jobs": res.plan.jobs, "threads": res.plan.threads, "wall_s": round(res.seconds, 2),
           "cpu_s": round(cpu, 1) if engine == "local" else None, "loadavg_1m": round(os.getloadavg()[0], 2),
           "psnr": [r["psnr"] for r in res.rows], "job_s": [r["job_seconds"] for r in res.rows]}
    print(json.dumps(row), file=sys.stderr, flush=True)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="4 rooms of 30 frames at 96x72")
    ap.add_argument("--rooms", type=int, default=4)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--iters", type=int, default=4)
    ap.add_argument("--no-ray", action="store_true", help="skip the Ray run")
    ap.add_argument("--work", default=None, help="folder for rooms and outputs (default: a temporary one)")
    args = ap.parse_args()
    frames, size = (30, (96, 72)) if args.quick else (args.frames, (160, 120))
    from opengs_fusion.batch.engines import cpu_cores

    cores = cpu_cores()
    load0 = os.getloadavg()
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="bench_batch_"))
    work.mkdir(parents=True, exist_ok=True)
    spec = write_rooms(work, list(range(args.rooms)), frames, size, args.iters)
    seq = timed_run(spec, work / "out_seq", "local", 1, cores)
    par = timed_run(spec, work / "out_jobs2", "local", 2, None)
    ray = ray_running = None
    if not args.no_ray:
        try:
            import ray as _ray  # noqa: F401

            ray = timed_run(spec, work / "out_ray", "ray", 2, None)
            from opengs_fusion.batch.engines import start_ray

            start_ray(None, cores)  # run_batch finds it running: it neither starts nor stops it
            try:
                ray_running = timed_run(spec, work / "out_ray_running", "ray", 2, None)
            finally:
                _ray.shutdown()
        except ImportError:
            print("ray not installed: no Ray run", file=sys.stderr)
    runs = [r for r in (seq, par, ray, ray_running) if r]
    psnr_diff = max(abs(a - b) for r in runs for a, b in zip(r["psnr"], seq["psnr"]))
    out: dict[str, object] = {
        "rooms": args.rooms, "frames": frames, "size": f"{size[0]}x{size[1]}", "iters": args.iters, "cores": cores,
        "sequential_s": seq["wall_s"], "jobs2_s": par["wall_s"], "ray_s": ray["wall_s"] if ray else None,
        "speedup_jobs2": round(seq["wall_s"] / par["wall_s"], 3),
        "ray_overhead_pct": round(100 * (ray["wall_s"] - par["wall_s"]) / par["wall_s"], 2) if ray else None,
        "ray_overhead_per_scene_s": round((ray["wall_s"] - par["wall_s"]) / args.rooms, 2) if ray else None,
        "ray_running_s": ray_running["wall_s"] if ray_running else None,
        "ray_running_overhead_pct": (round(100 * (ray_running["wall_s"] - par["wall_s"]) / par["wall_s"], 2)
                                     if ray_running else None),
        "max_psnr_diff_db": round(psnr_diff, 4),
        "threads": {"sequential": seq["threads"], "jobs2": par["threads"]},
        "cpu_s": {"sequential": seq["cpu_s"], "jobs2": par["cpu_s"]},
        "loadavg_1m_after_each": [r["loadavg_1m"] for r in runs],
        "loadavg_before": [round(x, 2) for x in load0], "loadavg_after": [round(x, 2) for x in os.getloadavg()],
    }  # fmt: skip
    out["targets"] = {"speedup_jobs2>=1.6": out["speedup_jobs2"] >= 1.6,  # type: ignore[operator]
                      "ray_overhead<=10%": None if ray is None else out["ray_overhead_pct"] <= 10}  # type: ignore[operator]
    if not args.work:
        shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
