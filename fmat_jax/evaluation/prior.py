"""The ``PriorF`` row: one constant F of the mean training geometry (:func:`compute_prior`), chosen
on the val split, never the test split; the score a network reaches by memorizing the training
distribution without looking at the images."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import ml_collections
import numpy as np

from fmat_jax.data.manifest import PairRecord, load_matches
from fmat_jax.data.npgeom import (
    enforce_rank2_np,
    normalize_maxabs_np,
    rescale_fundamental_np,
    resize_matrix_np,
    skew_np,
    symmetric_epipolar_sq,
)
from fmat_jax.data.sources import load_splits
from fmat_jax.evaluation.pairs import image_file_size

__all__ = ["PriorF", "chordal_mean_rotation", "compute_prior", "build_prior"]


def chordal_mean_rotation(Rs: Sequence[np.ndarray]) -> np.ndarray:
    """Chordal L2 mean of rotations: the projection of ``Σ R_i`` onto SO(3) (Hartley et al. 2013).

    ``R = U diag(1, 1, det(U Vᵀ)) Vᵀ`` with ``U S Vᵀ = Σ R_i``. Args: ``(K, 3, 3)``. Returns ``(3, 3)``.
    """
    A = np.sum(np.asarray(Rs, np.float64).reshape(-1, 3, 3), axis=0)
    U, _, Vt = np.linalg.svd(A)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt


@dataclasses.dataclass(frozen=True)
class PriorF:
    """The constant F of the mean training geometry, in the pixel frame of the first train pair.

    Attributes:
      F: ``(3, 3)`` float64 max-abs normalized, ``x2ᵀ F x1 = 0`` in the frame ``(size1, size2)``.
      size1, size2: ``(W, H)`` of that frame (every train pair is mapped into it first).
      choice: ``"mean_pose"`` (candidate A) or ``"mean_F"`` (candidate B).
      candidates: name -> ``(3, 3)`` or None when not computable (no train pair with a pose).
      val_median_M_ED: name -> median M_ED (px²) on the val split (NaN when not computed).
      num_train, num_train_pose, num_val: pairs used.
      reason: why this candidate was chosen.
    """

    F: np.ndarray
    size1: tuple[int, int]
    size2: tuple[int, int]
    choice: str
    candidates: dict[str, np.ndarray | None]
    val_median_M_ED: dict[str, float]
    num_train: int
    num_train_pose: int
    num_val: int
    reason: str

    def at(self, size1: Sequence[int], size2: Sequence[int]) -> np.ndarray:
        """The prior in the pixels of a pair of sizes ``(W, H)``: ``F' = S2⁻ᵀ F S1⁻¹``, max-abs normalized."""
        return _prior_at(self.F, self.size1, self.size2, size1, size2)

    def to_json(self) -> dict[str, Any]:
        return {
            "choice": self.choice, "reason": self.reason, "F": self.F.tolist(),
            "frame_size1": list(self.size1), "frame_size2": list(self.size2),
            "candidates": {k: (v.tolist() if v is not None else None) for k, v in self.candidates.items()},
            "val_median_M_ED": dict(self.val_median_M_ED), "num_train": self.num_train,
            "num_train_pose": self.num_train_pose, "num_val": self.num_val,
        }


def _prior_at(F: np.ndarray, f1: Sequence[int], f2: Sequence[int], s1: Sequence[int], s2: Sequence[int]) -> np.ndarray:
    if tuple(f1) == tuple(s1) and tuple(f2) == tuple(s2):
        return F.copy()
    return normalize_maxabs_np(rescale_fundamental_np(F, resize_matrix_np(f1, s1), resize_matrix_np(f2, s2)))


def _prior_candidates(train: Sequence[PairRecord]) -> tuple[dict[str, np.ndarray | None], tuple, tuple, int]:
    """Candidates A (mean intrinsics + mean pose) and B (mean F) in the frame of ``train[0]``."""
    ref1, ref2 = image_file_size(train[0].image1), image_file_size(train[0].image2)
    Ks1, Ks2, Rs, ts, Fs = [], [], [], [], []
    for r in train:
        S1 = resize_matrix_np(image_file_size(r.image1), ref1)
        S2 = resize_matrix_np(image_file_size(r.image2), ref2)
        Fs.append(normalize_maxabs_np(rescale_fundamental_np(r.F, S1, S2)))
        if r.has_pose and np.linalg.norm(r.t) > 0:
            Ks1.append(S1 @ r.K1)
            Ks2.append(S2 @ r.K2)
            Rs.append(r.R)
            ts.append(r.t / np.linalg.norm(r.t))
    cands: dict[str, np.ndarray | None] = {"mean_pose": None, "mean_F": None}
    if Rs:
        K1m, K2m = np.mean(Ks1, axis=0), np.mean(Ks2, axis=0)
        Rm = chordal_mean_rotation(Rs)
        tm = np.mean(ts, axis=0)
        if np.linalg.norm(tm) > 1e-12:
            tm = tm / np.linalg.norm(tm)
            cands["mean_pose"] = normalize_maxabs_np(np.linalg.inv(K2m).T @ skew_np(tm) @ Rm @ np.linalg.inv(K1m))
    # F and -F are the same geometry: align every sign to a reference, twice (first F, then the mean)
    Fs = np.asarray(Fs)
    ref = Fs[0]
    for _ in range(2):
        signs = np.where(np.einsum("kij,ij->k", Fs, ref) < 0, -1.0, 1.0)
        ref = np.mean(signs[:, None, None] * Fs, axis=0)
    cands["mean_F"] = normalize_maxabs_np(enforce_rank2_np(ref))
    return cands, ref1, ref2, len(Rs)


def _val_points(record: PairRecord, num_points: int) -> tuple[np.ndarray, np.ndarray] | None:
    if record.matches is None:
        return None
    m = load_matches(record)
    p1, p2 = np.asarray(m["points1"], np.float64)[:num_points], np.asarray(m["points2"], np.float64)[:num_points]
    return (p1, p2) if len(p1) else None


def compute_prior(train: Sequence[PairRecord], val: Sequence[PairRecord], num_points: int = 40) -> PriorF:
    """The PriorF row: the better of two constant F's of the mean training geometry.

    Candidate A (``"mean_pose"``): mean intrinsics (K1, K2 averaged over the train pairs with a
    pose) with the mean relative pose — rotation: chordal mean (SVD projection of ``Σ R``);
    translation: mean of the unit directions ``t/|t|`` — giving ``F = K2⁻ᵀ [t]ₓ R K1⁻¹``.
    Candidate B (``"mean_F"``): the sign-aligned mean of the max-abs normalized train F's,
    projected to rank 2 (SVD). Both live in the pixel frame of the first train pair (other train
    pairs are mapped into it with ``resize_matrix``). The one with the lower median M_ED over the
    first ``num_points`` GT points of the **val** pairs is chosen; the test split is never read.

    Args:
      train: the train split (at least one pair).
      val: the val split (may be empty: then A is chosen when it exists, else B).
      num_points: GT points per val pair.
    Raises:
      ValueError: ``train`` is empty.
    """
    train = list(train)
    if not train:
        raise ValueError("compute_prior: the train split is empty; PriorF needs training pairs")
    cands, ref1, ref2, n_pose = _prior_candidates(train)
    meds: dict[str, float] = {}
    n_val = 0
    per: dict[str, list[float]] = {k: [] for k, v in cands.items() if v is not None}
    for r in val:
        pts = _val_points(r, int(num_points))
        if pts is None:
            continue
        n_val += 1
        s1, s2 = image_file_size(r.image1), image_file_size(r.image2)
        for k in per:
            F = _prior_at(cands[k], ref1, ref2, s1, s2)
            per[k].append(float(np.mean(symmetric_epipolar_sq(F, *pts))))
    for k in cands:
        meds[k] = float(np.median(per[k])) if per.get(k) else float("nan")
    available = [k for k in ("mean_pose", "mean_F") if cands[k] is not None]
    if n_val == 0:
        choice = available[0]
        reason = "no val pair with GT points: the first available candidate"
    else:
        choice = min(available, key=lambda k: meds[k] if math.isfinite(meds[k]) else math.inf)
        reason = f"lower median M_ED on {n_val} val pairs"
    if cands["mean_pose"] is None:
        reason += " (mean_pose not available: no train pair with K1/K2/R/t)"
    return PriorF(F=cands[choice], size1=ref1, size2=ref2, choice=choice, candidates=cands,
                  val_median_M_ED=meds, num_train=len(train), num_train_pose=n_pose, num_val=n_val,
                  reason=reason)


def build_prior(config: ml_collections.ConfigDict, splits: Mapping[str, list[PairRecord]] | None = None) -> PriorF:
    """:func:`compute_prior` from the train and val splits of ``config.data`` (never test)."""
    splits = splits if splits is not None else load_splits(config.data)
    return compute_prior(splits["train"], splits.get("val", []), int(config.data.num_points))
