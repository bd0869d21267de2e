"""``opengs-fusion eval-traj EST GT``: ATE (after Umeyama alignment) and RPE of an estimated trajectory, with evo.

Both files are TUM trajectories (``timestamp tx ty tz qx qy qz qw``, camera-to-world), e.g. the ``trajectory.txt``
that ``map`` writes and a dataset's ground truth. Poses are associated by timestamp (``--max-dt``). Prints one line
(centimetres, degrees), and the figures as JSON with ``--json``.
"""

from __future__ import annotations

import argparse
import json


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("estimate", help="estimated trajectory (TUM format), e.g. OUT/trajectory.txt")
    p.add_argument("reference", help="ground-truth trajectory (TUM format)")
    p.add_argument("--max-dt", type=float, default=0.01, help="largest timestamp difference of a match, seconds")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON line")


def run(args: argparse.Namespace) -> int:
    from opengs_fusion.tracking.trajectory import evaluate_files

    e = evaluate_files(args.estimate, args.reference, args.max_dt)  # TrajectoryError is a ValueError: one line
    if args.json:
        print(json.dumps(e.as_dict()))
    else:
        print(f"ATE RMSE {100 * e.ate_rmse_m:.2f} cm, RPE {100 * e.rpe_trans_m:.2f} cm / {e.rpe_rot_deg:.3f} deg "
              f"per frame ({e.matched} poses matched)")
    return 0


__all__ = ["add_arguments", "run"]
