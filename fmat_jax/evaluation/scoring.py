"""Per-pair metrics of an estimate (:func:`pair_metrics`: M_EC, M_ED, M_EA, NSGD, pose error, in
float64) and the table values of one row from its per-pair rows (:func:`aggregate_rows`)."""

from __future__ import annotations

import functools
import statistics
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import numpy as np

from fmat_jax import metrics as M
from fmat_jax.evaluation.methods import Estimate
from fmat_jax.evaluation.pairs import EvalPair

__all__ = ["RECALL_THRESHOLDS", "AUC_THRESHOLDS", "NSGD_NUM", "pair_metrics", "aggregate_rows"]

RECALL_THRESHOLDS = (0.01, 0.02, 0.05)
AUC_THRESHOLDS = (5, 10, 20)
NSGD_NUM = 1000


@functools.partial(jax.jit, static_argnames=("num",))
def _metrics_jit(F, F_gt, p1, p2, mask, size1, size2, key, num):
    angle, n_in = M.inlier_epipolar_angle(F, F_gt, p1, p2, mask)
    return {
        "M_EC": M.epipolar_constraint(F, p1, p2, mask),
        "M_ED": M.symmetric_epipolar_distance(F, p1, p2, mask),
        "M_EA": angle,
        "n_inliers": n_in,
        "NSGD": M.nsgd(F_gt, F, size1, size2, key, num),
    }


def pair_metrics(est: Estimate, pair: EvalPair, num_points: int) -> dict[str, Any]:
    """Metrics of one estimate on one pair (float64), as a JSON-ready dict.

    The points are padded to ``num_points`` with a mask, so the jitted metric function compiles
    once. A failed estimate gets NSGD = 1, pose error = inf, ``n_inliers = 0`` and NaN M_EC / M_ED /
    M_EA; a pair without GT points gets NaN M_EC / M_ED / M_EA for every method.

    Returns:
      ``index``, ``label``, ``size1``, ``size2``, ``failed``, ``reason``, ``time_ms``, ``M_EC``,
      ``M_ED``, ``M_EA``, ``n_inliers``, ``n_points``, ``NSGD``, ``pose_err_R``, ``pose_err_t``,
      ``pose_err`` (None without a pose), ``F`` (the estimate, or None).
    """
    P = int(num_points)
    n = min(len(pair.points1), P)
    row: dict[str, Any] = {
        "index": pair.index, "label": pair.label, "size1": list(pair.size1), "size2": list(pair.size2),
        "failed": bool(est.failed), "reason": est.reason, "time_ms": float(est.time_ms), "n_points": int(n),
        "F": est.F.tolist() if est.F is not None else None,
    }
    nan = float("nan")
    if est.failed:
        row.update(M_EC=nan, M_ED=nan, M_EA=nan, n_inliers=0, NSGD=1.0)
    else:
        p1 = np.zeros((P, 2))
        p2 = np.zeros((P, 2))
        mask = np.zeros(P)
        p1[:n], p2[:n], mask[:n] = pair.points1[:n], pair.points2[:n], 1.0
        with jax.enable_x64(True):
            out = jax.device_get(_metrics_jit(
                np.asarray(est.F, np.float64), np.asarray(pair.F, np.float64), p1, p2, mask,
                np.asarray(pair.size1, np.float64), np.asarray(pair.size2, np.float64),
                jax.random.PRNGKey(pair.index), num=NSGD_NUM))
        row.update({k: float(out[k]) for k in ("M_EC", "M_ED", "M_EA", "NSGD")})
        row["n_inliers"] = int(out["n_inliers"])
        if n == 0:
            row.update(M_EC=nan, M_ED=nan, M_EA=nan, n_inliers=0)
            row["reason"] = (row["reason"] + "; " if row["reason"] else "") + "pair has no GT points"
    if pair.has_pose:
        if est.failed:
            er, et = float("inf"), float("inf")
        else:
            er, et = M.pose_error_from_fundamental(est.F, pair.K1, pair.K2, pair.R, pair.t,
                                                   pair.points1[:n], pair.points2[:n])
        row.update(pose_err_R=er, pose_err_t=et, pose_err=max(er, et))
    else:
        row.update(pose_err_R=None, pose_err_t=None, pose_err=None)
    return row


def aggregate_rows(rows: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    """Table values of one method at one resolution from its per-pair rows.

    :func:`fmat_jax.metrics.aggregate` (means and medians with NaN left out, EA coverage over points
    and pairs, recall at 0.01 / 0.02 / 0.05, failures), plus ``auc@5/10/20`` of the pose error over
    the pairs with a pose (``pose_pairs``) and ``ms_per_pair`` (median time per pair).
    """
    if not rows:
        raise ValueError("aggregate_rows: no pairs")
    per = {k: np.asarray([np.nan if r[k] is None else r[k] for r in rows], np.float64)
           for k in ("M_EC", "M_ED", "M_EA", "n_inliers", "n_points", "NSGD")}
    per["failed"] = np.asarray([r["failed"] for r in rows], bool)
    agg = M.aggregate(per, RECALL_THRESHOLDS)
    pose = [r["pose_err"] for r in rows if r.get("pose_err") is not None]
    agg["pose_pairs"] = float(len(pose))
    if pose:
        agg.update(M.pose_auc(pose, AUC_THRESHOLDS))
    agg["ms_per_pair"] = float(statistics.median(r["time_ms"] for r in rows))
    return agg
