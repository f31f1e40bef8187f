"""Open-loop metrics: trajectory displacement errors and occupancy-grid scores.

Dimension letters: A agents, K modes, T future steps, H x W occupancy cells, C occupancy classes.

Trajectories (the paper's Sec. IV-B, after Argoverse):
    minADE_k = min over the k most probable modes of the mean displacement over the agent's valid
    future steps; minFDE_k = min over those modes of the displacement at the final step;
    MR@d = fraction of agents whose minFDE_k > d. minADE and minFDE are minimised over modes
    *independently*, as the paper's formulas are written. (Argoverse's own leaderboard instead
    reports the ADE of the mode with the smallest FDE; ``av2``'s ``compute_ade``/``compute_fde``
    return per-mode errors and leave that choice to the caller.) Agents whose final step has no
    ground truth are left out of minFDE and MR; agents with no valid future step at all are left
    out of everything.

Occupancy (the paper's Sec. IV-B, after the Waymo occupancy-flow reference):
    CE: mean per-cell binary cross entropy, probabilities clipped to [1e-7, 1 - 1e-7] (keras'
    ``backend.epsilon()``, as its ``binary_crossentropy`` clips).
    AUC: area under the precision-recall curve, as ``tf.keras.metrics.AUC(num_thresholds=100,
    curve="PR", summation_method="interpolation")`` computes it (see ``pr_auc``).
    SoftIoU: sum(p * t) / (sum p + sum t - sum(p * t)).
    Each is computed per future step and averaged over the steps whose ground truth is non-empty.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from stopnet.errors import PredictionError, SceneError

CE_EPS = 1e-7  # probability clip for the cross entropy (keras backend.epsilon())
KERAS_EPS = 1e-7  # keras backend.epsilon(): the outer AUC thresholds are -eps and 1 + eps
OCCUPANCY_METRICS = ("CE", "AUC", "SoftIoU")


# ---------------------------------------------------------------------- trajectories
def miss_rate_key(threshold_m: float) -> str:
    """Result key of the miss rate at ``threshold_m``: 1.0 -> "MR@1m", 0.5 -> "MR@0.5m"."""
    return f"MR@{threshold_m:g}m"


def trajectory_errors(
    pred_xy: np.ndarray,
    pred_prob: np.ndarray,
    gt_xy: np.ndarray,
    gt_valid: np.ndarray,
    k: int = 6,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-agent minADE_k and minFDE_k.

    Args:
        pred_xy: [A, K, T, 2] predicted positions [m].
        pred_prob: [A, K] mode probabilities; the ``k`` most probable modes are scored (all K if
            K <= k; ties keep the earlier mode).
        gt_xy: [A, T, 2] ground-truth positions [m] (entries where ``gt_valid`` is False may be NaN).
        gt_valid: bool [A, T].
        k: number of modes scored.

    Returns:
        (min_ade [A], min_fde [A]) float64 [m]; NaN for agents excluded from that metric.
    """
    pred_xy = np.asarray(pred_xy)
    pred_prob = np.asarray(pred_prob)
    gt_xy = np.asarray(gt_xy)
    gt_valid = np.asarray(gt_valid)
    if pred_xy.ndim != 4 or pred_xy.shape[-1] != 2:
        raise PredictionError(f"trajectory_errors: pred_xy must be [A, K, T, 2], got shape {pred_xy.shape}")
    A, K, T, _ = pred_xy.shape
    if pred_prob.shape != (A, K):
        raise PredictionError(
            f"trajectory_errors: pred_prob has shape {pred_prob.shape}, expected {(A, K)} to match pred_xy"
        )
    if gt_xy.shape != (A, T, 2):
        raise SceneError(f"trajectory_errors: gt_xy has shape {gt_xy.shape}, expected {(A, T, 2)} to match pred_xy")
    if gt_valid.shape != (A, T) or gt_valid.dtype != np.bool_:
        raise SceneError(f"trajectory_errors: gt_valid must be bool {(A, T)}, got {gt_valid.dtype} {gt_valid.shape}")
    if k < 1:
        raise PredictionError(f"trajectory_errors: k must be >= 1, got {k}")
    if not np.isfinite(pred_xy).all():
        raise PredictionError("trajectory_errors: pred_xy contains NaN or inf")
    if not np.isfinite(pred_prob).all():
        raise PredictionError("trajectory_errors: pred_prob contains NaN or inf")
    if not np.isfinite(gt_xy[gt_valid]).all():
        raise SceneError("trajectory_errors: gt_xy contains NaN or inf at a valid step")
    if A == 0 or T == 0:
        return np.full(A, np.nan), np.full(A, np.nan)

    top = np.argsort(-pred_prob, axis=1, kind="stable")[:, : min(k, K)]  # [A, k]
    modes = np.take_along_axis(pred_xy, top[:, :, None, None], axis=1).astype(np.float64)  # [A, k, T, 2]
    gt = np.where(gt_valid[..., None], gt_xy, 0.0).astype(np.float64)
    dist = np.linalg.norm(modes - gt[:, None], axis=-1)  # [A, k, T]
    n_valid = gt_valid.sum(1)  # [A]
    ade = (dist * gt_valid[:, None]).sum(-1) / np.maximum(n_valid, 1)[:, None]  # [A, k]
    min_ade = np.where(n_valid > 0, ade.min(1), np.nan)
    min_fde = np.where(gt_valid[:, -1], dist[:, :, -1].min(1), np.nan)
    return min_ade, min_fde


def summarize_trajectory_errors(
    min_ade: np.ndarray, min_fde: np.ndarray, miss_thresholds: Sequence[float] = (1.0, 2.0)
) -> dict[str, float | int]:
    """Aggregate per-agent errors (NaN = excluded) into minADE, minFDE, MR@d and agent counts.

    Returns:
        {"minADE", "minFDE", "MR@<d>m" per threshold, "num_agents" (agents in minADE),
        "num_agents_final" (agents in minFDE/MR)}; means are NaN when no agent counts.
    """
    ade = np.asarray(min_ade, np.float64).reshape(-1)
    fde = np.asarray(min_fde, np.float64).reshape(-1)
    ade, fde = ade[~np.isnan(ade)], fde[~np.isnan(fde)]
    out: dict[str, float | int] = {
        "minADE": float(ade.mean()) if ade.size else float("nan"),
        "minFDE": float(fde.mean()) if fde.size else float("nan"),
    }
    for d in miss_thresholds:
        out[miss_rate_key(d)] = float((fde > d).mean()) if fde.size else float("nan")
    out["num_agents"] = int(ade.size)
    out["num_agents_final"] = int(fde.size)
    return out


def trajectory_metrics(
    pred_xy: np.ndarray,
    pred_prob: np.ndarray,
    gt_xy: np.ndarray,
    gt_valid: np.ndarray,
    k: int = 6,
    miss_thresholds: Sequence[float] = (1.0, 2.0),
) -> dict[str, float | int]:
    """minADE_k, minFDE_k and miss rates over A agents (see the module docstring).

    Args: as ``trajectory_errors``; ``miss_thresholds`` [m] name the keys "MR@1m", "MR@2m", ...

    Returns:
        {"minADE", "minFDE", "MR@1m", "MR@2m", "num_agents", "num_agents_final"}.
    """
    return summarize_trajectory_errors(*trajectory_errors(pred_xy, pred_prob, gt_xy, gt_valid, k), miss_thresholds)


# ---------------------------------------------------------------------- occupancy
def _check_grids(pred: np.ndarray, gt: np.ndarray, ndim: int, who: str) -> tuple[np.ndarray, np.ndarray]:
    pred, gt = np.asarray(pred), np.asarray(gt)
    if pred.ndim != ndim or pred.shape != gt.shape:
        raise PredictionError(f"{who}: pred {pred.shape} and gt {gt.shape} must be equal {ndim}-d arrays")
    if not np.isfinite(pred).all():
        raise PredictionError(f"{who}: pred contains NaN or inf")
    if pred.size and (pred.min() < 0 or pred.max() > 1):
        raise PredictionError(f"{who}: pred outside [0, 1] (min {pred.min():.3g}, max {pred.max():.3g})")
    gt = gt.astype(np.float64)
    if not np.isfinite(gt).all() or (gt.size and (gt.min() < 0 or gt.max() > 1)):
        raise SceneError(f"{who}: gt must be finite and in [0, 1]")
    return pred, gt


def binary_cross_entropy(pred: np.ndarray, gt: np.ndarray, eps: float = CE_EPS) -> float:
    """Mean per-cell binary cross entropy [nats] with ``pred`` clipped to [eps, 1 - eps]."""
    p = np.clip(np.asarray(pred, np.float64), eps, 1.0 - eps)
    t = np.asarray(gt, np.float64)
    return float(-(t * np.log(p) + (1.0 - t) * np.log1p(-p)).mean())


def soft_iou(pred: np.ndarray, gt: np.ndarray) -> float:
    """sum(p t) / (sum p + sum t - sum(p t)); NaN when both grids are empty."""
    p = np.asarray(pred, np.float64)
    t = np.asarray(gt, np.float64)
    inter = float((p * t).sum())
    union = float(p.sum() + t.sum()) - inter
    return inter / union if union > 0 else float("nan")


def pr_auc(pred: np.ndarray, gt: np.ndarray, num_thresholds: int = 100) -> float:
    """PR-AUC exactly as ``tf.keras.metrics.AUC(num_thresholds, curve="PR", summation_method="interpolation")``.

    Thresholds, as keras builds them: [-eps, 1/(n-1), 2/(n-1), ..., (n-2)/(n-1), 1 + eps] with
    eps = 1e-7; a cell counts as predicted positive at a threshold when pred > threshold. Like
    keras' path for evenly spaced thresholds, each prediction (in float32) goes to bucket
    ceil(p (n-1)) - 1 (clipped at 0) and the confusion counts are reverse cumulative sums of the
    bucket counts; ``gt`` in [0, 1] weights a cell as positive by t and as negative by 1 - t.
    The area is keras' ``interpolate_pr_auc`` (Davis & Goadrich 2006, Sec. 4, in closed form):
    for each pair of neighbouring thresholds A (lower) and B,
        slope = (TP_A - TP_B) / max(P_A - P_B, 0),  intercept = TP_B - slope P_B,
        area += slope (TP_A - TP_B + intercept log(P_A / P_B)) / (TP_B + FN_B),
    with P = TP + FP, the log term 0 when P_A or P_B is 0, and x / 0 := 0 throughout.
    Counts are float64 here (keras accumulates in float32).

    Args:
        pred: predicted probabilities in [0, 1], any shape.
        gt: ground truth in [0, 1], same shape.

    Returns:
        The area in [0, 1] (0 when ``gt`` has no positive cell, as in keras).
    """
    n = int(num_thresholds)
    if n < 2:
        raise PredictionError(f"pr_auc: num_thresholds must be > 1, got {num_thresholds}")
    p32 = np.asarray(pred, np.float32).reshape(-1)
    t = np.asarray(gt, np.float64).reshape(-1)
    bucket = np.maximum(np.ceil(p32 * np.float32(n - 1)) - 1, 0).astype(np.int64)
    tp_bucket = np.bincount(bucket, weights=t, minlength=n)
    fp_bucket = np.bincount(bucket, weights=1.0 - t, minlength=n)
    tp = np.cumsum(tp_bucket[::-1])[::-1]  # [n] TP at each threshold
    fp = np.cumsum(fp_bucket[::-1])[::-1]
    fn = t.sum() - tp
    p = tp + fp
    dtp = tp[:-1] - tp[1:]
    dp = np.maximum(p[:-1] - p[1:], 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        slope = np.where(dp > 0, dtp / np.where(dp > 0, dp, 1), 0.0)
        intercept = tp[1:] - slope * p[1:]
        both = (p[:-1] > 0) & (p[1:] > 0)
        ratio = np.where(both, p[:-1] / np.where(both, p[1:], 1), 1.0)
        num = slope * (dtp + intercept * np.log(ratio))
        den = np.maximum(tp[1:] + fn[1:], 0)
        inc = np.where(den > 0, num / np.where(den > 0, den, 1), 0.0)
    return float(inc.sum())


def occupancy_step_metrics(pred: np.ndarray, gt: np.ndarray) -> dict[str, np.ndarray]:
    """Per-step CE, AUC and SoftIoU of one class.

    Args:
        pred: [T, H, W] predicted probabilities in [0, 1].
        gt: [T, H, W] ground truth (bool or float in [0, 1]).

    Returns:
        {"CE": [T], "AUC": [T], "SoftIoU": [T], "valid": bool [T]} float64; "valid" marks the
        steps with non-empty ground truth (the only ones averaged).
    """
    pred, gt = _check_grids(pred, gt, 3, "occupancy_step_metrics")
    T = pred.shape[0]
    out = {name: np.zeros(T) for name in OCCUPANCY_METRICS}
    for t in range(T):
        out["CE"][t] = binary_cross_entropy(pred[t], gt[t])
        out["AUC"][t] = pr_auc(pred[t], gt[t])
        out["SoftIoU"][t] = soft_iou(pred[t], gt[t])
    out["valid"] = gt.reshape(T, -1).sum(1) > 0
    return out


def average_step_metrics(steps: dict[str, np.ndarray], select: np.ndarray | None = None) -> dict[str, float | int]:
    """Mean of per-step metrics over the valid (and selected) steps.

    Args:
        steps: {"CE", "AUC", "SoftIoU", "valid"} arrays of one shape, e.g. [T] or [N_scenes, T].
        select: optional bool mask of that shape (e.g. one horizon's column).

    Returns:
        {"CE", "AUC", "SoftIoU", "valid_steps"}; the means are NaN when no step is valid.
    """
    mask = np.asarray(steps["valid"], bool)
    if select is not None:
        mask = mask & np.broadcast_to(select, mask.shape)
    n = int(mask.sum())
    out: dict[str, float | int] = {
        name: float(np.asarray(steps[name])[mask].mean()) if n else float("nan") for name in OCCUPANCY_METRICS
    }
    out["valid_steps"] = n
    return out


def occupancy_metrics(pred: np.ndarray, gt: np.ndarray) -> dict[str, float | int]:
    """CE, AUC and SoftIoU of one class averaged over the steps with non-empty ground truth.

    Args:
        pred: [T, H, W] in [0, 1]; gt: [T, H, W] bool or float in [0, 1].

    Returns:
        {"CE", "AUC", "SoftIoU", "valid_steps"} (NaN means and valid_steps 0 when every gt step is empty).
    """
    return average_step_metrics(occupancy_step_metrics(pred, gt))


def horizon_step(future_times: Sequence[float], horizon_s: float) -> int:
    """Index of the future step at ``horizon_s`` or, failing that, the nearest one (the earlier on ties)."""
    times = np.asarray(future_times, np.float64)
    return int(np.argmin(np.abs(times - horizon_s)))


def occupancy_report_from_steps(
    steps_by_class: dict[str, dict[str, np.ndarray]],
    future_times: Sequence[float],
    horizons: Sequence[float] = (3.0, 6.0),
) -> dict[str, dict[str, dict[str, float | int]]]:
    """Per-class report from per-step metrics, e.g. stacked over scenes as [N, T].

    Returns:
        {class: {"overall": {...}, "3s": {..., "time_s": 3.0}, "6s": {...}}} where each {...} is
        ``average_step_metrics``'s dict; "time_s" is the future time actually used for a horizon.
    """
    T = len(future_times)
    report: dict[str, dict[str, dict[str, float | int]]] = {}
    for name, steps in steps_by_class.items():
        if np.asarray(steps["valid"]).shape[-1] != T:
            raise PredictionError(
                f"occupancy report: class {name!r} has {np.asarray(steps['valid']).shape[-1]} steps, future_times {T}"
            )
        entry = {"overall": average_step_metrics(steps)}
        for h in horizons:
            idx = horizon_step(future_times, h)
            column = np.arange(T) == idx
            entry[f"{h:g}s"] = {**average_step_metrics(steps, column), "time_s": float(future_times[idx])}
        report[name] = entry
    return report


def occupancy_report(
    pred: np.ndarray,
    gt: np.ndarray,
    class_names: Sequence[str],
    future_times: Sequence[float],
    horizons: Sequence[float] = (3.0, 6.0),
) -> dict[str, dict[str, dict[str, float | int]]]:
    """Per-class occupancy metrics, overall and at each horizon, for one scene.

    Args:
        pred: [C, T, H, W] predicted probabilities; gt: [C, T, H, W] ground truth.
        class_names: C names; future_times: T times [s]; horizons: report times [s].

    Returns:
        See ``occupancy_report_from_steps``.
    """
    pred, gt = _check_grids(pred, gt, 4, "occupancy_report")
    if len(class_names) != pred.shape[0]:
        raise PredictionError(f"occupancy_report: {len(class_names)} class names for {pred.shape[0]} classes")
    steps = {name: occupancy_step_metrics(pred[c], gt[c]) for c, name in enumerate(class_names)}
    return occupancy_report_from_steps(steps, future_times, horizons)
