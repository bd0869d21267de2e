"""Benchmark: generate the default synthetic sequence (300 frames, 320x240) in memory.

Prints one JSON line: frames, seconds (room generation + all frames), room_seconds, fps (frames / rendering
seconds), gt_points, gt_seconds, instances, classes.
"""

from __future__ import annotations

import json
import os
import sys
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def main() -> None:
    from opengs_fusion.datasets.synthetic import SyntheticConfig, SyntheticSource

    quick = "--quick" in sys.argv  # 60 frames (a before/after check)
    cfg = SyntheticConfig(seed=0, num_frames=60 if quick else 300, width=320, height=240)
    t0 = time.perf_counter()
    src = SyntheticSource(cfg)
    t_room = time.perf_counter() - t0
    t1 = time.perf_counter()
    n = 0
    for fr in src:
        n += int(fr.depth.shape[0] > 0)
    t_frames = time.perf_counter() - t1
    total = time.perf_counter() - t0
    t2 = time.perf_counter()
    gt = src.gt_points()
    t_gt = time.perf_counter() - t2
    out = {
        "frames": n,
        "seconds": round(total, 3),
        "room_seconds": round(t_room, 3),
        "fps": round(n / t_frames, 2),
        "gt_points": len(gt),
        "gt_seconds": round(t_gt, 3),
        "instances": len(src.instances),
        "classes": len({b.class_name for b in src.instances}),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
