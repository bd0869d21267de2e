"""The 3D segmentation protocol on hand-made points: NN label transfer within one voxel, IoU, recall, headroom."""

from __future__ import annotations

import numpy as np
import pytest

from opengs_fusion.eval.segmentation import (
    evaluate_predictions,
    headroom,
    iou_recall,
    link_points,
    predicted_points,
    threshold_sweep_iou,
    voxel_labels,
)

VS = 0.05


def _line(n: int, x0: float, cls: int) -> tuple[np.ndarray, np.ndarray]:
    pts = np.stack([x0 + np.arange(n) * 0.01, np.zeros(n), np.zeros(n)], axis=1)
    return pts, np.full(n, cls)


def test_link_points_nearest_within_one_voxel() -> None:
    gt = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])
    means = np.array([[0.03, 0, 0], [1.0, 0.04, 0], [0.0, 0.01, 0], [2.2, 0, 0]])
    link = link_points(gt, np.array([1, 2, 3]), means, VS)
    # point 0: nearest is row 2 (0.01 m) not row 0 (0.03 m); point 1: row 1; point 2: nothing within 5 cm
    assert link.gaussian_row.tolist() == [2, 1, -1]
    assert link.coverage == pytest.approx(2 / 3)
    assert link.present_classes().tolist() == [1, 2, 3]


def test_predicted_points_accepts_rows_and_masks() -> None:
    gt = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])
    means = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])
    link = link_points(gt, np.array([1, 1, 2]), means, VS)
    assert predicted_points(link, np.array([0, 2])).tolist() == [True, False, True]
    assert predicted_points(link, np.array([False, True, False])).tolist() == [False, True, False]
    assert predicted_points(link, np.zeros(0, np.int64)).tolist() == [False, False, False]


def test_iou_and_recall_reference_values() -> None:
    pred = np.array([1, 1, 1, 0, 0, 0], bool)
    gt = np.array([0, 1, 1, 1, 0, 0], bool)
    iou, rec = iou_recall(pred, gt)
    assert iou == pytest.approx(2 / 4) and rec == pytest.approx(2 / 3)
    assert iou_recall(np.zeros(3, bool), np.zeros(3, bool)) == (0.0, 0.0)


def test_evaluate_predictions_per_class_and_means() -> None:
    # class 1: 10 points on x in [0, 0.09]; class 2: 10 points on x in [1, 1.09]; one Gaussian per point,
    # plus 5 unreconstructed class-2 points far away (they count as GT, never predicted).
    p1, c1 = _line(10, 0.0, 1)
    p2, c2 = _line(10, 1.0, 2)
    far = np.array([[5.0, 5.0, 5.0 + 0.1 * i] for i in range(5)])
    gt_pts = np.concatenate([p1, p2, far])
    gt_cls = np.concatenate([c1, c2, np.full(5, 2)])
    means = np.concatenate([p1, p2]) + np.array([0.0, 0.005, 0.0])
    link = link_points(gt_pts, gt_cls, means, VS)
    # query 1 selects rows 0..7 of class 1 and rows 10, 11 of class 2; query 2 selects all class-2 rows
    preds = {1: np.r_[np.arange(8), 10, 11], 2: np.arange(10, 20)}
    s = evaluate_predictions(link, preds)
    assert s.iou[1] == pytest.approx(8 / 12) and s.recall[1] == pytest.approx(8 / 10)
    assert s.iou[2] == pytest.approx(10 / 15) and s.recall[2] == pytest.approx(10 / 15)
    assert s.miou == pytest.approx((8 / 12 + 10 / 15) / 2)
    assert s.macc == pytest.approx((0.8 + 10 / 15) / 2)
    # a class with no prediction scores 0, and JSON is in percent
    s2 = evaluate_predictions(link, {1: preds[1]})
    assert s2.iou[2] == 0.0
    j = s.to_json(["none", "a", "b"])
    assert j["per_class_iou"] == {"a": pytest.approx(66.67), "b": pytest.approx(66.67)}


def test_voxel_labels_majority_within_radius() -> None:
    gt = np.array([[0.0, 0, 0], [0.01, 0, 0], [0.02, 0, 0], [0.0, 0.02, 0], [1.0, 0, 0]])
    cls = np.array([1, 2, 2, 1, 3])
    centers = np.array([[0.0, 0.0, 0.0], [0.9, 0.0, 0.0], [3.0, 0, 0]])
    lab = voxel_labels(centers, gt, cls, VS)
    # voxel 0 sees 2x class 1 and 2x class 2 -> ties go to the lower id; voxel 1 sees nothing within 5 cm
    assert lab.tolist() == [1, -1, -1]
    lab2 = voxel_labels(np.array([[0.015, 0, 0]]), gt, cls, 0.012)
    assert lab2.tolist() == [2]


def test_threshold_sweep_matches_bruteforce() -> None:
    rng = np.random.default_rng(0)
    sim = rng.random(300)
    labels = rng.integers(-1, 4, size=300)
    grid = np.linspace(0, 1, 21)
    got = threshold_sweep_iou(sim, labels, 2, grid)
    ok = labels >= 0
    ref = [iou_recall((sim >= t)[ok], (labels == 2)[ok])[0] for t in grid]
    np.testing.assert_allclose(got, ref, atol=1e-12)


def test_headroom_per_class_thresholds_beat_a_global_one() -> None:
    # class 1's voxels score 0.9 (others 0.5), class 2's voxels score 0.5 (others 0.2): the best global threshold
    # can isolate one class only, per-class thresholds isolate both.
    labels = np.array([1] * 10 + [2] * 10)
    s1 = np.array([0.9] * 10 + [0.5] * 10)
    s2 = np.array([0.2] * 10 + [0.5] * 10)
    h = headroom({1: s1, 2: s2}, labels, np.linspace(0, 1, 11))
    assert h.miou_per_class_best == pytest.approx(1.0)
    assert h.per_class_threshold[1] > 0.5 and 0.2 < h.per_class_threshold[2] <= 0.5
    # global: t in (0.2, 0.5] gives class 1 IoU 10/20, class 2 IoU 1 -> 0.75; t > 0.5 gives 1 and 0 -> 0.5
    assert h.miou_global_best == pytest.approx(0.75)
    assert h.gap == pytest.approx(0.25)
    assert h.miou_at[0.6] == pytest.approx(0.5)
