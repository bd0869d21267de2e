"""Object-level evaluation (eval.objects) against hand-computed references."""

from __future__ import annotations

import math

import numpy as np
import pytest

from opengs_fusion.datasets.synthetic import InstanceBox
from opengs_fusion.eval.objects import (
    Box,
    absent_false_positives,
    ap_from_ranking,
    as_box,
    average_precision,
    best_overlap_labels,
    box_iou,
    match_pairs,
    match_scores,
    match_scores_centre,
    ranked_true_positives,
)
from opengs_fusion.query.objects import fit_oriented_box, rotation_from_rpy


def cube(center, size=(1.0, 1.0, 1.0), yaw: float = 0.0) -> Box:
    return Box(np.asarray(center, float), np.asarray(size, float), rotation_from_rpy(0.0, 0.0, yaw))


def test_iou_of_axis_aligned_boxes_matches_the_volumes():
    assert box_iou(cube((0, 0, 0)), cube((0, 0, 0))) == pytest.approx(1.0)
    # half overlap along x: intersection 0.5, union 1.5
    assert box_iou(cube((0, 0, 0)), cube((0.5, 0, 0))) == pytest.approx(1 / 3)
    # a 1 m cube inside a 2 m cube
    assert box_iou(cube((0, 0, 0), (2, 2, 2)), cube((0.2, -0.3, 0.1))) == pytest.approx(1 / 8)
    assert box_iou(cube((0, 0, 0)), cube((3, 0, 0))) == 0.0
    # touching faces have no volume in common
    assert box_iou(cube((0, 0, 0)), cube((1, 0, 0))) == pytest.approx(0.0, abs=1e-9)


def test_iou_of_a_square_and_its_45_degree_turn_is_the_octagon_ratio():
    # square [-1, 1]^2 and its 45-degree copy intersect in a regular octagon of inradius 1: area 8 (sqrt2 - 1)
    octagon = 8 * (math.sqrt(2) - 1)
    expected = octagon / (8 - octagon)
    a, b = cube((0, 0, 0), (2, 2, 1)), cube((0, 0, 0), (2, 2, 1), yaw=math.pi / 4)
    assert box_iou(a, b) == pytest.approx(expected, rel=1e-9)
    # a vertical offset of half the height halves the intersection
    b2 = cube((0, 0, 0.5), (2, 2, 1), yaw=math.pi / 4)
    assert box_iou(a, b2) == pytest.approx((octagon / 2) / (8 - octagon / 2), rel=1e-9)


def test_flat_boxes_have_no_iou_and_gt_and_query_boxes_are_accepted():
    wall = cube((0, 0, 0), (0.0, 2.0, 2.0))
    assert box_iou(wall, cube((0, 0, 0))) == 0.0
    gt = InstanceBox(1, 5, "chair", np.array([0.0, 0.0, 0.5]), np.array([1.0, 1.0, 1.0]),
                     np.array([0.0, 0.0, 0.3]), True)
    local = np.random.default_rng(0).uniform(-0.5, 0.5, size=(2000, 3))
    pts = gt.center + local @ gt.rotation().T
    fitted = fit_oriented_box(pts)
    assert box_iou(fitted, gt) > 0.9
    assert np.allclose(as_box(gt).rotation, gt.rotation())


def test_thin_boxes_are_widened_to_the_map_resolution():
    picture = cube((0, 0, 1.5), (0.04, 0.6, 0.5))
    front = cube((0.03, 0, 1.5), (0.02, 0.6, 0.5))  # the reconstructed front face, 3 cm off the GT centre
    assert box_iou(picture, front) == 0.0  # disjoint slabs
    # widened to 0.1 m deep: [-0.05, 0.05] vs [-0.02, 0.08] -> intersection 0.07, union 0.13
    assert box_iou(picture, front, min_extent=0.1) == pytest.approx(0.07 / 0.13)
    assert match_scores([front], [picture]).tp == 1  # the default widens to MIN_EXTENT = 0.1 m
    assert match_scores([front], [picture], min_extent=0.0).tp == 0


def test_fragments_of_one_instance_count_as_false_positives():
    gt = [cube((0, 0, 0), (2.0, 1.0, 1.0))]
    whole = cube((0.05, 0, 0), (2.0, 1.0, 1.0))
    left, right = cube((-0.6, 0, 0), (0.8, 1, 1)), cube((0.6, 0, 0), (0.8, 1, 1))  # IoU 0.4 each
    s = match_scores([whole, left, right], gt)
    assert (s.tp, s.num_pred, s.num_gt) == (1, 3, 1)
    assert s.pairs == ((0, 0),)
    assert s.precision == pytest.approx(1 / 3) and s.recall == 1.0 and s.f1 == pytest.approx(0.5)
    # the fragments alone: one of them matches (IoU 0.4 >= 0.25), the other is a duplicate
    s2 = match_scores([left, right], gt)
    assert (s2.tp, s2.precision, s2.recall) == (1, 0.5, 1.0)
    # nothing returned for a present class: F1 0; nothing returned for nothing: perfect
    assert match_scores([], gt).f1 == 0.0
    assert match_scores([], []).f1 == 1.0


def test_matching_maximises_the_number_of_pairs_not_greedy_iou():
    # object 0 overlaps GT 0 well and GT 1 a little; object 1 overlaps only GT 0: greedy-by-IoU would pair 0-0 and
    # leave object 1 and GT 1 unmatched; the maximum matching pairs 0-1 and 1-0.
    iou = np.array([[0.9, 0.3], [0.5, 0.0]])
    assert match_pairs(iou, iou >= 0.25) == [(0, 1), (1, 0)]
    assert match_pairs(iou, iou >= 0.95) == []


def test_centre_distance_matching():
    gts = [cube((0, 0, 0)), cube((2, 0, 0))]
    preds = [cube((0.1, 0.1, 0), (0.2, 0.2, 0.2)), cube((2.5, 0, 0)), cube((2.2, 0, 0))]
    s = match_scores_centre(preds, gts, max_distance=0.3)
    assert s.pairs == ((0, 0), (2, 1)) and s.tp == 2 and s.num_pred == 3
    with pytest.raises(ValueError):
        match_scores_centre(preds, gts, max_distance=0.0)


def test_ranked_true_positives_give_the_duplicate_to_the_lower_confidence():
    iou = np.array([[0.6], [0.8]])
    order, tp = ranked_true_positives(np.array([0.9, 0.4]), iou)
    assert order.tolist() == [0, 1] and tp.tolist() == [True, False]


def test_average_precision_follows_scannets_curve():
    # 2 GT; ranking TP (0.9), FP (0.8), TP (0.7): points (r, p) = (1, 2/3), (0.5, 0.5), (0.5, 1), (0, 1),
    # step widths 0.25 each -> AP = (2/3 + 1/2 + 1 + 1) / 4 = 19/24
    assert ap_from_ranking(np.array([0.9, 0.8, 0.7]), np.array([True, False, True]), 2) == pytest.approx(19 / 24)
    assert ap_from_ranking(np.array([0.5]), np.array([True]), 1) == pytest.approx(1.0)
    assert ap_from_ranking(np.array([0.5, 0.4]), np.array([False, False]), 1) == pytest.approx(0.0)
    assert ap_from_ranking(np.zeros(0), np.zeros(0, bool), 3) == 0.0
    assert ap_from_ranking(np.array([0.5]), np.array([False]), 0) is None


def test_average_precision_of_boxes_rewards_ranking_the_true_object_first():
    gt = [cube((0, 0, 0))]
    good, bad = cube((0.05, 0, 0)), cube((3, 0, 0))
    assert average_precision(np.array([0.9, 0.2]), [good, bad], gt) == pytest.approx(1.0)
    # the wrong box ranked first: points (r, p) = (1, 1/2), (0, 0), (0, 1) with widths 0.5, 0.5, 0 -> 0.25
    assert average_precision(np.array([0.2, 0.9]), [good, bad], gt) == pytest.approx(0.25)
    assert average_precision(np.array([0.9]), [good], []) is None
    assert average_precision(np.zeros(0), [], gt) == 0.0
    with pytest.raises(ValueError):
        average_precision(np.array([0.9, 0.1]), [good], gt)


def test_absent_false_positives_and_overlap_labels():
    assert absent_false_positives([0, 2, 0, 1]) == (0.75, 0.5)
    assert absent_false_positives([]) == (0.0, 0.0)
    gts = [cube((0, 0, 0)), cube((3, 0, 0))]
    preds = [cube((3.1, 0, 0)), cube((10, 0, 0))]
    assert best_overlap_labels(preds, gts, ["chair", "stool"]) == ["stool", None]
