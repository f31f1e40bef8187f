"""Trajectory and occupancy metrics: hand-built cases with exact values, and av2 / keras formulas as references."""

from __future__ import annotations

import math

import numpy as np
import pytest
from av2.datasets.motion_forecasting.eval import metrics as av2_metrics

from stopnet.errors import PredictionError, SceneError
from stopnet.metrics import (
    binary_cross_entropy,
    horizon_step,
    occupancy_metrics,
    occupancy_report,
    pr_auc,
    soft_iou,
    trajectory_errors,
    trajectory_metrics,
)


def _line(T: int = 5) -> np.ndarray:
    t = np.arange(1, T + 1, dtype=np.float64)
    return np.stack([t, 0.5 * t], -1)  # [T, 2]


# ---------------------------------------------------------------------- trajectories
def test_perfect_prediction_is_zero():
    gt = np.stack([_line(), _line() + 3.0])  # [2, T, 2]
    pred = gt[:, None]
    m = trajectory_metrics(pred, np.ones((2, 1)), gt, np.ones((2, 5), bool))
    assert m["minADE"] == 0.0 and m["minFDE"] == 0.0
    assert m["MR@1m"] == 0.0 and m["MR@2m"] == 0.0
    assert m["num_agents"] == 2 and m["num_agents_final"] == 2


def test_one_metre_shift_is_exactly_one():
    gt = _line()[None]
    pred = (gt + np.array([0.0, 1.0]))[:, None]
    m = trajectory_metrics(pred, np.ones((1, 1)), gt, np.ones((1, 5), bool), miss_thresholds=(0.5, 1.0, 2.0))
    assert m["minADE"] == 1.0 and m["minFDE"] == 1.0
    assert m["MR@0.5m"] == 1.0  # 1 > 0.5
    assert m["MR@1m"] == 0.0  # a miss is strictly more than the threshold
    assert m["MR@2m"] == 0.0


def test_invalid_steps_are_excluded():
    gt = _line()[None].copy()
    valid = np.array([[True, True, False, True, True]])
    gt[0, 2] = np.nan  # invalid entries may hold anything
    pred = (_line() + 0.0)[None, None].copy()
    pred[0, 0, 2] += 100.0  # the error at the invalid step must not count
    pred[0, 0, 4] += np.array([3.0, 4.0])  # 5 m error at the final step
    m = trajectory_metrics(pred, np.ones((1, 1)), gt, valid)
    assert m["minADE"] == pytest.approx(5.0 / 4)  # mean over the 4 valid steps
    assert m["minFDE"] == pytest.approx(5.0)


def test_agent_without_final_step_leaves_fde_and_mr():
    gt = np.stack([_line(), _line()])
    valid = np.ones((2, 5), bool)
    valid[1, -1] = False
    pred = (gt + np.array([[0.0, 1.0]], np.float64)[:, None])[:, None]  # both 1 m off everywhere
    pred[1, 0, -1] += 50.0  # agent 1's final prediction is way off but has no ground truth
    m = trajectory_metrics(pred, np.ones((2, 1)), gt, valid)
    assert m["num_agents"] == 2 and m["num_agents_final"] == 1
    assert m["minADE"] == pytest.approx(1.0)
    assert m["minFDE"] == pytest.approx(1.0)


def test_agent_without_any_valid_step_is_excluded_from_everything():
    gt = np.stack([_line(), _line()])
    valid = np.ones((2, 5), bool)
    valid[1] = False
    pred = gt[:, None].copy()
    pred[1] += 10.0
    m = trajectory_metrics(pred, np.ones((2, 1)), gt, valid)
    assert m["num_agents"] == 1 and m["minADE"] == 0.0 and m["minFDE"] == 0.0
    none = trajectory_metrics(pred, np.ones((2, 1)), gt, np.zeros((2, 5), bool))
    assert none["num_agents"] == 0 and math.isnan(none["minADE"]) and math.isnan(none["MR@2m"])


def test_k_selects_the_most_probable_modes():
    gt = _line()[None]
    good = gt[0]
    bad = gt[0] + np.array([0.0, 4.0])
    pred = np.stack([bad, bad, good])[None]  # [1, 3, T, 2]
    # The perfect mode is the least probable: with k = 2 it is not scored.
    prob = np.array([[0.5, 0.3, 0.2]])
    assert trajectory_metrics(pred, prob, gt, np.ones((1, 5), bool), k=2)["minADE"] == pytest.approx(4.0)
    assert trajectory_metrics(pred, prob, gt, np.ones((1, 5), bool), k=3)["minADE"] == 0.0
    prob2 = np.array([[0.2, 0.3, 0.5]])
    assert trajectory_metrics(pred, prob2, gt, np.ones((1, 5), bool), k=1)["minADE"] == 0.0


def test_min_ade_and_min_fde_are_minimised_independently():
    gt = np.zeros((1, 2, 2))
    # Mode 0: errors (0, 3) -> ADE 1.5, FDE 3. Mode 1: errors (2, 2) -> ADE 2, FDE 2.
    pred = np.array([[[[0.0, 0.0], [3.0, 0.0]], [[2.0, 0.0], [2.0, 0.0]]]])
    m = trajectory_metrics(pred, np.array([[0.5, 0.5]]), gt, np.ones((1, 2), bool))
    assert m["minADE"] == pytest.approx(1.5) and m["minFDE"] == pytest.approx(2.0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_av2_on_random_data(seed):
    rng = np.random.default_rng(seed)
    A, K, T, k = 40, 8, 12, 6
    pred = rng.normal(0, 3, (A, K, T, 2))
    prob = rng.dirichlet(np.ones(K), A)
    gt = rng.normal(0, 3, (A, T, 2))
    valid = rng.random((A, T)) > 0.2
    valid[:5] = True
    valid[5] = False
    ade, fde = trajectory_errors(pred, prob, gt, valid, k=k)
    m = trajectory_metrics(pred, prob, gt, valid, k=k)
    ref_ade, ref_fde, miss1, miss2 = [], [], [], []
    for a in range(A):
        if not valid[a].any():
            assert np.isnan(ade[a]) and np.isnan(fde[a])
            continue
        top = np.argsort(-prob[a])[:k]
        steps = valid[a]
        ref_ade.append(av2_metrics.compute_ade(pred[a, top][:, steps], gt[a, steps]).min())
        assert ade[a] == pytest.approx(ref_ade[-1], rel=1e-12)
        if valid[a, -1]:
            ref_fde.append(av2_metrics.compute_fde(pred[a, top], gt[a]).min())
            miss1.append(av2_metrics.compute_is_missed_prediction(pred[a, top], gt[a], 1.0).all())
            miss2.append(av2_metrics.compute_is_missed_prediction(pred[a, top], gt[a], 2.0).all())
            assert fde[a] == pytest.approx(ref_fde[-1], rel=1e-12)
        else:
            assert np.isnan(fde[a])
    assert m["minADE"] == pytest.approx(np.mean(ref_ade), rel=1e-12)
    assert m["minFDE"] == pytest.approx(np.mean(ref_fde), rel=1e-12)
    assert m["MR@1m"] == pytest.approx(np.mean(miss1)) and m["MR@2m"] == pytest.approx(np.mean(miss2))
    assert m["num_agents"] == len(ref_ade) and m["num_agents_final"] == len(ref_fde)


def test_bad_trajectory_inputs_raise_clear_errors():
    gt, valid = _line()[None], np.ones((1, 5), bool)
    pred = gt[:, None].copy()
    with pytest.raises(PredictionError, match="pred_xy"):
        trajectory_metrics(pred[0], np.ones((1, 1)), gt, valid)
    with pytest.raises(PredictionError, match="pred_prob"):
        trajectory_metrics(pred, np.ones((1, 2)), gt, valid)
    with pytest.raises(SceneError, match="gt_xy"):
        trajectory_metrics(pred, np.ones((1, 1)), gt[:, :4], valid)
    with pytest.raises(SceneError, match="gt_valid"):
        trajectory_metrics(pred, np.ones((1, 1)), gt, valid.astype(int))
    nan = pred.copy()
    nan[0, 0, 1, 0] = np.nan
    with pytest.raises(PredictionError, match="NaN"):
        trajectory_metrics(nan, np.ones((1, 1)), gt, valid)
    gt_nan = gt.copy()
    gt_nan[0, 1, 0] = np.nan
    with pytest.raises(SceneError, match="NaN"):
        trajectory_metrics(pred, np.ones((1, 1)), gt_nan, valid)


# ---------------------------------------------------------------------- occupancy
def _keras_pr_auc_reference(pred: np.ndarray, gt: np.ndarray, n: int = 100) -> float:
    """keras' general path written out: tiled pred > threshold comparison, then interpolate_pr_auc."""
    thresholds = np.array([0.0 - 1e-7] + [(i + 1) / (n - 1) for i in range(n - 2)] + [1.0 + 1e-7])
    y = np.asarray(pred, np.float32).reshape(1, -1).astype(np.float64)
    lab = np.asarray(gt).reshape(1, -1).astype(bool)
    pos = y > thresholds[:, None]  # [n, N]
    tp = (pos & lab).sum(1).astype(np.float64)
    fp = (pos & ~lab).sum(1).astype(np.float64)
    fn = (~pos & lab).sum(1).astype(np.float64)
    area = 0.0
    for i in range(n - 1):
        p_a, p_b = tp[i] + fp[i], tp[i + 1] + fp[i + 1]
        dtp, dp = tp[i] - tp[i + 1], max(p_a - p_b, 0.0)
        slope = dtp / dp if dp > 0 else 0.0
        intercept = tp[i + 1] - slope * p_b
        ratio = p_a / p_b if (p_a > 0 and p_b > 0) else 1.0
        den = tp[i + 1] + fn[i + 1]
        area += slope * (dtp + intercept * math.log(ratio)) / den if den > 0 else 0.0
    return area


def test_pr_auc_perfect_predictor_is_one():
    rng = np.random.default_rng(0)
    gt = rng.random((50, 50)) > 0.9
    assert pr_auc(gt.astype(np.float32), gt) == pytest.approx(1.0, abs=1e-12)


def test_pr_auc_hand_computed_three_thresholds():
    # Thresholds [-eps, 0.5, 1 + eps]: tp = [2, 1, 0], fp = [2, 0, 0], fn = [0, 1, 2], P = [4, 1, 0].
    # Interval 0: slope 1/3, intercept 1 - 1/3 = 2/3, area (1/3)(1 + (2/3) ln 4) / 2.
    # Interval 1: slope 1, intercept 0, P_B = 0 so no log term, area 1 * 1 / 2.
    expected = (1 + (2 / 3) * math.log(4)) / 6 + 0.5
    got = pr_auc(np.array([0.0, 0.5, 0.3, 0.9]), np.array([0, 0, 1, 1]), num_thresholds=3)
    assert got == pytest.approx(expected, rel=1e-12)


def test_pr_auc_hand_computed_constant_prediction():
    # All cells at 0.7 with 1 positive in 4: positive at every threshold below 0.7, precision 1/4
    # throughout; only the jump at the last threshold below 0.7 adds area: slope 1/4 * 1 / 1.
    got = pr_auc(np.full(4, 0.7), np.array([1, 0, 0, 0]))
    assert got == pytest.approx(0.25, rel=1e-12)


def test_pr_auc_empty_ground_truth_is_zero_like_keras():
    assert pr_auc(np.full((4, 4), 0.3), np.zeros((4, 4), bool)) == 0.0


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_pr_auc_matches_the_keras_formula(seed):
    rng = np.random.default_rng(seed)
    gt = rng.random(3000) > 0.7
    pred = np.clip(0.3 * gt + rng.random(3000) * 0.8, 0, 1)
    pred[:5] = [0.0, 1.0, 0.0, 1.0, 0.5]
    # (Values within float32 rounding of a threshold i / 99 may land on either side of it, as they do
    # between keras' own two paths; random values are not there.)
    assert pr_auc(pred, gt) == pytest.approx(_keras_pr_auc_reference(pred, gt), rel=1e-9)


def test_soft_iou_hand_built():
    pred = np.array([[1.0, 0.5], [0.0, 0.0]])
    gt = np.array([[1, 1], [0, 0]], bool)
    # inter = 1 + 0.5 = 1.5; sum p = 1.5, sum t = 2, union = 2 -> 0.75
    assert soft_iou(pred, gt) == pytest.approx(0.75)
    assert soft_iou(gt.astype(float), gt) == 1.0
    assert soft_iou(1.0 - gt, gt) == 0.0


def test_cross_entropy_hand_built():
    pred = np.array([0.5, 0.5, 1.0, 0.0])
    gt = np.array([1, 0, 1, 1], float)
    # ln 2, ln 2, 0 (clipped: -ln(1 - 1e-7)), -ln(1e-7)
    expected = (2 * math.log(2) - math.log1p(-1e-7) - math.log(1e-7)) / 4
    assert binary_cross_entropy(pred, gt) == pytest.approx(expected, rel=1e-12)


def test_occupancy_metrics_skip_empty_steps():
    gt = np.zeros((3, 4, 4), bool)
    gt[0, 1, 1] = True
    gt[2, 2:, 2:] = True
    pred = np.zeros((3, 4, 4))
    pred[0] = gt[0]  # perfect at step 0
    pred[1, 0, 0] = 0.9  # step 1 has empty ground truth: skipped whatever is predicted
    pred[2, 2, 2] = 1.0  # 1 of 4 cells at step 2
    m = occupancy_metrics(pred, gt)
    assert m["valid_steps"] == 2
    assert m["SoftIoU"] == pytest.approx((1.0 + 0.25) / 2)
    assert m["AUC"] == pytest.approx((1.0 + pr_auc(pred[2], gt[2])) / 2)
    expected_ce = (binary_cross_entropy(pred[0], gt[0]) + binary_cross_entropy(pred[2], gt[2])) / 2
    assert m["CE"] == pytest.approx(expected_ce)
    empty = occupancy_metrics(pred, np.zeros_like(gt))
    assert empty["valid_steps"] == 0 and math.isnan(empty["CE"]) and math.isnan(empty["AUC"])


def test_occupancy_bad_inputs():
    gt = np.zeros((2, 3, 3), bool)
    with pytest.raises(PredictionError, match="shape|equal"):
        occupancy_metrics(np.zeros((2, 3, 4)), gt)
    with pytest.raises(PredictionError, match="NaN"):
        occupancy_metrics(np.full((2, 3, 3), np.nan), gt)
    with pytest.raises(PredictionError, match=r"\[0, 1\]"):
        occupancy_metrics(np.full((2, 3, 3), 1.5), gt)


def test_occupancy_report_per_class_and_horizon():
    times = (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    gt = np.zeros((2, 6, 4, 4), bool)
    gt[0, :, 0, 0] = True  # vehicles present at every step
    gt[1, 2, 3, 3] = True  # pedestrians only at 3 s
    pred = gt.astype(np.float32)
    pred[0, 5] = 0.0  # vehicle prediction empty at 6 s
    rep = occupancy_report(pred, gt, ("vehicle", "pedestrian"), times)
    assert rep["vehicle"]["3s"]["SoftIoU"] == 1.0 and rep["vehicle"]["3s"]["time_s"] == 3.0
    assert rep["vehicle"]["6s"]["SoftIoU"] == 0.0
    assert rep["vehicle"]["overall"]["valid_steps"] == 6
    assert rep["vehicle"]["overall"]["SoftIoU"] == pytest.approx(5 / 6)
    assert rep["pedestrian"]["3s"]["AUC"] == pytest.approx(1.0)
    assert rep["pedestrian"]["6s"]["valid_steps"] == 0 and math.isnan(rep["pedestrian"]["6s"]["CE"])


def test_horizon_step_nearest():
    assert horizon_step((0.6, 1.2, 3.0, 6.0), 3.0) == 2
    assert horizon_step((0.4, 2.8, 3.2, 4.8), 6.0) == 3
    assert horizon_step((0.4, 2.8, 3.2, 4.8), 3.0) == 1  # tie -> the earlier step


def test_permutation_and_padding_change_nothing():
    rng = np.random.default_rng(7)
    A, K, T = 10, 4, 6
    pred, prob = rng.normal(0, 2, (A, K, T, 2)), rng.dirichlet(np.ones(K), A)
    gt, valid = rng.normal(0, 2, (A, T, 2)), rng.random((A, T)) > 0.3
    ref = trajectory_metrics(pred, prob, gt, valid)
    perm = rng.permutation(A)
    assert trajectory_metrics(pred[perm], prob[perm], gt[perm], valid[perm]) == pytest.approx(ref)
    pad = 3  # padded agents: garbage predictions, no valid ground truth
    padded = trajectory_metrics(
        np.concatenate([pred, rng.normal(0, 50, (pad, K, T, 2))]),
        np.concatenate([prob, np.full((pad, K), 1 / K)]),
        np.concatenate([gt, np.full((pad, T, 2), np.nan)]),
        np.concatenate([valid, np.zeros((pad, T), bool)]),
    )
    assert padded == pytest.approx(ref)
