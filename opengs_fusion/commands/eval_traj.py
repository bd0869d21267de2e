"""``opengs-fusion eval-traj EST GT``: ATE (after Umeyama alignment) and RPE of an estimated trajectory, with evo.

Both files are TUM trajectories (``timestamp tx ty tz qx qy qz qw``, camera-to-world), e.g. the ``trajectory.txt``
that ``map`` writes and a dataset's ground truth. Poses are associated by timestamp (``--max-dt``). Prints one line
(centimetres, degrees), and the figures as JSON with ``--json``. When fewer than ``MIN_MATCHED`` of the estimate's
poses find a reference pose, a warning on stderr says so: the files then do not share a time base (e.g. a folder
recording's ``trajectory.txt`` starts at 0 s, a dataset's ground truth at its own clock) and the figures describe
only the poses that matched by chance.
"""

from __future__ import annotations

import argparse
import json
import sys

MIN_MATCHED: float = 0.9
"""Share of the estimated poses that must match a reference pose before the figures print without a warning
(assumption: 0.9; a trajectory and its own ground truth match 100 %, lost frames are left out of the estimate)."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("estimate", help="estimated trajectory (TUM format), e.g. OUT/trajectory.txt")
    p.add_argument("reference", help="ground-truth trajectory (TUM format)")
    p.add_argument("--max-dt", type=float, default=0.01, help="largest timestamp difference of a match, seconds")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON line")


def run(args: argparse.Namespace) -> int:
    from opengs_fusion.tracking.trajectory import evaluate_files

    e = evaluate_files(args.estimate, args.reference, args.max_dt)  # TrajectoryError is a ValueError: one line
    if e.matched_fraction < MIN_MATCHED:
        print(f"warning: only {e.matched} of the {e.estimated} estimated poses match a reference pose within "
              f"{args.max_dt:g} s: do both files use the same time base? The figures cover the matched poses only.",
              file=sys.stderr)
    if args.json:
        print(json.dumps(e.as_dict()))
    else:
        print(f"ATE RMSE {100 * e.ate_rmse_m:.2f} cm, RPE {100 * e.rpe_trans_m:.2f} cm / {e.rpe_rot_deg:.3f} deg "
              f"per frame ({e.matched} poses matched)")
    return 0


__all__ = ["MIN_MATCHED", "add_arguments", "run"]
