"""Evaluation: every method over the pairs of a split, the paper's tables, per-pair dumps, pictures.

    from fmat_jax.evaluation import evaluate
    results = evaluate(config, "runs/quickstart", run_name="quickstart")   # writes runs/quickstart/eval_test/

Rows ("methods") of the tables:

* the classical baselines of ``config.eval.classical`` (:func:`fmat_jax.baselines.estimate` on the
  images; a failure, ``ok=False``, is recorded as a failure, never dropped);
* every trained run: the ``workdir`` run (named ``run_name``, e.g. the config file stem) and the
  ``config.eval.checkpoints`` entries ``"name=path"``, through :func:`fmat_jax.predict.load_predictor`
  (the run's own saved config builds its model; ``"name=path@HxW"`` runs it at another input size,
  ``"name=path?consensus_hypotheses=512&consensus_threshold_px=2"`` with other values of the
  parameter-free head fields, :data:`fmat_jax.predict.INFERENCE_FIELDS`, which include the test-time
  sub-pixel refinement of :data:`fmat_jax.predict.SUBPIX_DEFAULTS`, e.g. ``?subpix_radius=7``);
* ``<run>+MAGSAC`` (``config.eval.net_magsac``): the run's putative correspondences with weight
  above ``config.eval.net_min_weight`` fed to MAGSAC++ (:func:`fmat_jax.baselines.estimate_from_matches`)
  — whether the network's *matches* are good, independently of its F head (not for entries with
  head overrides: their matches are those of the same run without them);
* ``PriorF``: one constant F of the mean *training* geometry (see :func:`compute_prior`), the
  score a network reaches by memorizing the training distribution without looking at the images;
* ``GroundTruth``: F_gt itself, the floor set by the noise of the GT points.

Per pair (the GT points are the first ``config.data.num_points`` stored GT correspondences, the same
for every method): M_EC, M_ED, M_EA with its EA-inlier count, NSGD (``jax.random.PRNGKey(pair
index)``, 1000 virtual points), pose errors when K1/K2/R/t are known, the failure flag and reason,
and the wall time. A failed pair has NSGD = 1, pose error = inf, 0 EA-inliers and NaN M_EC / M_ED /
M_EA (left out of those means, counted in the failures column).

Two resolutions (``config.eval.resolutions``): ``"native"`` (images as stored, metrics in their
pixels; learned models resize inside ``predict`` and map F back) and ``"input"`` (every method runs
on the images resized to ``config.data.image_size`` with ``cv2.INTER_AREA`` as the training
pipeline does; GT F, points and intrinsics are rescaled to that frame).

Outputs in ``out_dir`` (default ``<workdir>/eval_<split>``): ``results.md`` (tables),
``results.json`` (aggregates and every pair's metrics of every method and resolution),
``pictures/<resolution>/`` (epipolar lines of the first ``config.eval.num_pictures`` pairs, one PNG
per method and one grid per pair) and ``recall_<resolution>.png``. Beside the tables, every method
is paired against ``config.eval.paired_reference`` (SIFT + RANSAC by default) on the same pairs:
a bootstrap interval of each target column's difference, the fraction of resamples it wins, and
M_EA on the pairs both cover (:mod:`fmat_jax.compare`; ``results.json``: ``paired``).

An interrupted evaluation loses nothing: every finished pair's rows are appended to
``out_dir/partial.jsonl`` as it goes, and the same evaluation run again with the same ``out_dir``
(same pairs, rows, runs and settings: a fingerprint on the file's first line says) computes only
the pairs that are missing; the file is removed once ``results.json`` is written. Any change to the
evaluation starts it afresh (``config.eval.resume = False`` always does).

Metric definitions: :mod:`fmat_jax.metrics` and ``docs/RESULTS.md`` ("Protocol"); conventions (``x2ᵀ F x1 = 0``,
pixel centres, the resize map ``S``): ``docs/ARCHITECTURE.md``.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import math
import os
import re
import statistics
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import ml_collections
import numpy as np

from fmat_jax import baselines, compare
from fmat_jax import metrics as M
from fmat_jax.data.features import resize_gray, sift_matches
from fmat_jax.data.gt_matches import ensure_gt_matches
from fmat_jax.data.manifest import PairRecord, load_matches, pair_label, read_manifest
from fmat_jax.data.npgeom import (
    enforce_rank2_np,
    normalize_maxabs_np,
    rescale_fundamental_np,
    resize_matrix_np,
    skew_np,
    symmetric_epipolar_sq,
    transform_points_np,
)
from fmat_jax.data.examples import load_native
from fmat_jax.data.sources import SPLITS, load_splits
from fmat_jax.io import atomic_write_json, atomic_write_text, to_jsonable
from fmat_jax.predict import Predictor, load_predictor, parse_overrides

__all__ = [
    "RESOLUTIONS",
    "EvalPair",
    "Estimate",
    "PriorF",
    "chordal_mean_rotation",
    "compute_prior",
    "build_prior",
    "load_eval_records",
    "check_pairs_readable",
    "load_runs",
    "native_pair",
    "input_pair",
    "pair_metrics",
    "aggregate_rows",
    "format_tables",
    "evaluate",
]

log = logging.getLogger("fmat_jax.evaluation")

RESOLUTIONS = ("native", "input")
GROUND_TRUTH = "GroundTruth"
PRIOR = "PriorF"
RECALL_THRESHOLDS = (0.01, 0.02, 0.05)
AUC_THRESHOLDS = (5, 10, 20)
NSGD_NUM = 1000
# config.eval fields this module reads, with the defaults used when a config lacks them
_EVAL_DEFAULTS = {
    "classical": ("sift_8point", "sift_ransac", "sift_magsac", "poselib"),
    "checkpoints": (),
    "split": "test",
    "num_pairs": 0,
    "num_pictures": 4,
    "ransac_threshold": 1.0,
    "max_iters": 10000,
    "resolutions": RESOLUTIONS,
    "net_magsac": True,
    "net_min_weight": 1e-3,
    "throughput_batch": 32,
    "throughput_memory_mb": 4096,
    "throughput_seconds": 60.0,
    "resume": True,
    "paired_reference": "sift_ransac",
    "paired_resamples": 2000,
}

#: per-pair rows of an evaluation in progress, in its out_dir (see the module docstring)
PARTIAL = "partial.jsonl"
# settings that change no per-pair row: a resumed evaluation may differ in them
_ROW_FREE_SETTINGS = ("num_pictures", "throughput_batch", "throughput_memory_mb", "throughput_seconds", "resume",
                      "paired_reference", "paired_resamples")


def classical_config(config: ml_collections.ConfigDict) -> baselines.ClassicalConfig:
    """The classical rows' settings of ``config.eval`` (RANSAC threshold, iterations), as the eval runs them."""
    e = _eval_settings(config)
    return baselines.ClassicalConfig(ransac_threshold=float(e["ransac_threshold"]), max_iters=int(e["max_iters"]))


def _eval_settings(config: ml_collections.ConfigDict) -> dict[str, Any]:
    e = config.get("eval", None) or {}
    out = {k: (e.get(k, d) if hasattr(e, "get") else d) for k, d in _EVAL_DEFAULTS.items()}
    out["resolutions"] = tuple(out["resolutions"])
    bad = [r for r in out["resolutions"] if r not in RESOLUTIONS]
    if bad or not out["resolutions"]:
        raise ValueError(f"eval.resolutions: expected a non-empty subset of {RESOLUTIONS}, found {out['resolutions']!r}")
    if out["split"] not in SPLITS:
        raise ValueError(f"eval.split: expected one of {SPLITS}, found {out['split']!r}")
    return out


# ----------------------------------------------------------------------------- pairs


@dataclasses.dataclass
class EvalPair:
    """One pair at one resolution, everything in the pixels of ``image1`` / ``image2``.

    Attributes:
      index: position of the pair in the evaluated list (also the NSGD key).
      label: ``"<image1> | <image2>"`` (file names with their folder), for the per-pair dump.
      image1, image2: ``(H_i, W_i)`` gray, uint8 (native) or float32 in [0, 1] (input).
      F: ``(3, 3)`` float64 F_gt, max-abs normalized.
      points1, points2: ``(n, 2)`` float64 GT correspondences (``n <= data.num_points``).
      K1, K2, R, t: pose (``(3, 3)``, ``(3, 3)``, ``(3, 3)``, ``(3,)``) or None.
      size1, size2: ``(W, H)`` of each image.
    """

    index: int
    label: str
    image1: np.ndarray
    image2: np.ndarray
    F: np.ndarray
    points1: np.ndarray
    points2: np.ndarray
    K1: np.ndarray | None
    K2: np.ndarray | None
    R: np.ndarray | None
    t: np.ndarray | None
    size1: tuple[int, int]
    size2: tuple[int, int]

    @property
    def has_pose(self) -> bool:
        return all(v is not None for v in (self.K1, self.K2, self.R, self.t))


def native_pair(record: PairRecord, index: int, num_points: int) -> EvalPair:
    """The pair as stored (:func:`fmat_jax.data.examples.load_native`), first ``num_points`` GT points."""
    d = load_native(record)
    n = int(num_points)
    return EvalPair(
        index=int(index), label=pair_label(record.image1, record.image2), image1=d["image1"], image2=d["image2"],
        F=normalize_maxabs_np(d["F"]), points1=d["points1"][:n], points2=d["points2"][:n],
        K1=d["K1"], K2=d["K2"], R=d["R"], t=d["t"],
        size1=tuple(d["size1"]), size2=tuple(d["size2"]),
    )


def input_pair(pair: EvalPair, image_size: Sequence[int]) -> EvalPair:
    """``pair`` resized to the model input ``image_size = (H, W)``; F, points, K mapped by ``S``."""
    H, W = (int(v) for v in image_size)
    S1 = resize_matrix_np(pair.size1, (W, H))
    S2 = resize_matrix_np(pair.size2, (W, H))
    return EvalPair(
        index=pair.index, label=pair.label,
        image1=resize_gray(pair.image1, W, H), image2=resize_gray(pair.image2, W, H),
        F=normalize_maxabs_np(rescale_fundamental_np(pair.F, S1, S2)),
        points1=transform_points_np(S1, pair.points1), points2=transform_points_np(S2, pair.points2),
        K1=S1 @ pair.K1 if pair.K1 is not None else None, K2=S2 @ pair.K2 if pair.K2 is not None else None,
        R=pair.R, t=pair.t, size1=(W, H), size2=(W, H),
    )


def load_eval_records(config: ml_collections.ConfigDict, manifest: str | os.PathLike | None = None,
                      splits: Mapping[str, list[PairRecord]] | None = None,
                      num_pairs: int | None = None) -> list[PairRecord]:
    """The pairs to evaluate: ``manifest`` if given, else split ``config.eval.split`` of ``config.data``.

    Records of a manifest that have no ``matches`` get GT correspondences built by
    :func:`fmat_jax.data.gt_matches.ensure_gt_matches` into ``<data.cache_dir>/gt_matches``
    (threshold ``data.gt_threshold``, ``data.gt_num`` points, seed ``data.seed``). Only the first
    ``num_pairs`` (default ``config.eval.num_pairs``) are kept when it is positive. Every image
    and GT-match file of the kept pairs is read once here (:func:`check_pairs_readable`), so an
    unreadable one stops the evaluation before it starts, not in the middle of it.

    Raises:
      FileNotFoundError / ValueError: from the manifest reader or the data sources, or an image /
        matches file that cannot be read, naming the file.
    """
    e = _eval_settings(config)
    if manifest is not None:
        records = read_manifest(manifest)
        d = config.data
        records = ensure_gt_matches(
            records, Path(d.get("cache_dir", "data_cache")) / "gt_matches",
            threshold=float(d.get("gt_threshold", 0.1)), num=int(d.get("gt_num", 40)),
            seed=int(d.get("seed", 0)), progress=True,
        )
        where = str(manifest)
    else:
        splits = splits if splits is not None else load_splits(config.data)
        records = list(splits[e["split"]])
        where = f"split {e['split']!r} of data source {config.data.source!r}"
    if not records:
        raise ValueError(f"{where}: no pairs to evaluate")
    n = int(e["num_pairs"] if num_pairs is None else num_pairs)
    records = records[:n] if n > 0 else records
    check_pairs_readable(records, where)
    return records


def check_pairs_readable(records: Sequence[PairRecord], where: str = "pairs") -> None:
    """Decode every image (once per file) and load every GT-match file of ``records``.

    Raises:
      ValueError: listing the unreadable files (pair index, label, field, reason), at most 10.
    """
    from fmat_jax.data.features import read_gray

    seen: dict[Path, str | None] = {}
    bad = []
    for i, record in enumerate(records):
        for field in ("image1", "image2", "matches"):
            path = getattr(record, field)
            if path is None:
                continue
            if path not in seen:
                try:
                    if field == "matches":
                        load_matches(path)
                    else:
                        read_gray(path)
                    seen[path] = None
                except (OSError, ValueError) as exc:
                    seen[path] = str(exc)
            if seen[path] is not None:
                bad.append(f"pair {i} ({pair_label(record.image1, record.image2)}) {field}: {seen[path]}")
    if bad:
        raise ValueError(f"{where}: {len(bad)} file(s) of the pairs to evaluate cannot be read; fix or remove "
                         f"those pairs: " + "; ".join(bad[:10]) + ("; ..." if len(bad) > 10 else ""))


# ----------------------------------------------------------------------------- PriorF


_SIZE_CACHE: dict[str, tuple[int, int]] = {}


def _image_size(path: Path) -> tuple[int, int]:
    """``(W, H)`` of an image file from its header (PIL, lazy), falling back to decoding it."""
    key = str(path)
    if key not in _SIZE_CACHE:
        try:
            from PIL import Image

            with Image.open(path) as im:
                _SIZE_CACHE[key] = (int(im.size[0]), int(im.size[1]))
        except Exception:  # not a format PIL knows: decode it
            from fmat_jax.data.features import read_gray

            img = read_gray(path)
            _SIZE_CACHE[key] = (int(img.shape[1]), int(img.shape[0]))
    return _SIZE_CACHE[key]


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
    ref1, ref2 = _image_size(train[0].image1), _image_size(train[0].image2)
    Ks1, Ks2, Rs, ts, Fs = [], [], [], [], []
    for r in train:
        S1 = resize_matrix_np(_image_size(r.image1), ref1)
        S2 = resize_matrix_np(_image_size(r.image2), ref2)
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
        s1, s2 = _image_size(r.image1), _image_size(r.image2)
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


# ----------------------------------------------------------------------------- methods


@dataclasses.dataclass
class Estimate:
    """What one method produced for one pair: ``F`` (3, 3) or None, the failure flag, reason, time."""

    F: np.ndarray | None
    failed: bool
    reason: str
    time_ms: float


def _checked(F: Any, reason: str, t_ms: float) -> Estimate:
    if F is None:
        return Estimate(None, True, reason or "no F", t_ms)
    F = np.asarray(F, np.float64)
    if F.shape != (3, 3) or not np.all(np.isfinite(F)) or not np.any(F):
        return Estimate(None, True, "non-finite or zero F", t_ms)
    return Estimate(normalize_maxabs_np(F), False, reason, t_ms)


class _Method:
    kind = "other"

    def __init__(self, name: str):
        self.name = name

    def run(self, pair: EvalPair) -> Estimate:
        raise NotImplementedError


class _SiftCache:
    """SIFT matches of the pair being evaluated, computed once for all classical rows.

    Every classical row is still charged the full SIFT time (each would need it alone).
    """

    def __init__(self, cfg: baselines.ClassicalConfig):
        self.cfg = cfg
        self._pair: EvalPair | None = None
        self._value: tuple[np.ndarray, np.ndarray, float] | None = None

    def get(self, pair: EvalPair) -> tuple[np.ndarray, np.ndarray, float]:
        if self._pair is not pair:
            t0 = time.perf_counter()
            p1, p2, _ = sift_matches(pair.image1, pair.image2, ratio=self.cfg.ratio,
                                     max_features=self.cfg.max_features, mutual=self.cfg.mutual)
            self._pair, self._value = pair, (p1, p2, 1e3 * (time.perf_counter() - t0))
        return self._value


class _Classical(_Method):
    kind = "classical"

    def __init__(self, name: str, method: str, cfg: baselines.ClassicalConfig, cache: _SiftCache):
        super().__init__(name)
        self.method, self.cfg, self.cache = method, cfg, cache

    def run(self, pair: EvalPair) -> Estimate:
        pts1, pts2, t_feat = self.cache.get(pair)
        res = baselines.estimate_from_matches(self.method, pts1, pts2, self.cfg)
        return _checked(res.F if res.ok else None, res.reason, t_feat + res.time_ms)


class _Learned(_Method):
    kind = "learned"

    def __init__(self, name: str, predictor: Predictor):
        super().__init__(name)
        self.predictor = predictor

    def run(self, pair: EvalPair) -> Estimate:
        t0 = time.perf_counter()
        try:
            F = self.predictor.predict(pair.image1, pair.image2)
        except (ValueError, RuntimeError) as e:
            return Estimate(None, True, f"predict failed: {e}", 1e3 * (time.perf_counter() - t0))
        return _checked(F, "", 1e3 * (time.perf_counter() - t0))


class _LearnedMagsac(_Method):
    kind = "learned+magsac"

    def __init__(self, name: str, predictor: Predictor, cfg: baselines.ClassicalConfig, min_weight: float):
        super().__init__(name)
        self.predictor, self.cfg, self.min_weight = predictor, cfg, float(min_weight)

    def run(self, pair: EvalPair) -> Estimate:
        t0 = time.perf_counter()
        try:
            out = self.predictor.predict_with_matches(pair.image1, pair.image2)
        except (ValueError, RuntimeError) as e:
            return Estimate(None, True, f"predict failed: {e}", 1e3 * (time.perf_counter() - t0))
        keep = (out["weights"] > self.min_weight) & np.all(np.isfinite(out["pts1"]), 1) & np.all(np.isfinite(out["pts2"]), 1)
        t_net = 1e3 * (time.perf_counter() - t0)
        res = baselines.estimate_from_matches("sift_magsac", out["pts1"][keep], out["pts2"][keep], self.cfg)
        return _checked(res.F if res.ok else None, res.reason, t_net + res.time_ms)


class _GroundTruth(_Method):
    kind = "groundtruth"

    def run(self, pair: EvalPair) -> Estimate:
        return Estimate(pair.F.copy(), False, "", 0.0)


class _Prior(_Method):
    kind = "prior"

    def __init__(self, name: str, prior: PriorF):
        super().__init__(name)
        self.prior = prior

    def run(self, pair: EvalPair) -> Estimate:
        t0 = time.perf_counter()
        F = self.prior.at(pair.size1, pair.size2)
        return _checked(F, "", 1e3 * (time.perf_counter() - t0))


def _has_matches(predictor: Predictor) -> bool:
    return predictor.name in ("e2e", "sift_pointcn")


def load_runs(config: ml_collections.ConfigDict, workdir: str | os.PathLike | None,
              run_name: str | None = None) -> tuple[list[tuple[str, str, Predictor]], list[str]]:
    """The trained runs to evaluate: ``(name, path, predictor)`` each, and notes for the report.

    ``workdir`` without a checkpoint is not an error: a note says that only the non-learned rows
    are evaluated. Entries of ``config.eval.checkpoints`` (``"name=path"``) must load.

    Raises:
      ValueError: a malformed or duplicate ``eval.checkpoints`` entry, or a checkpoint that does
        not fit its config; FileNotFoundError: an ``eval.checkpoints`` path without a checkpoint.
    """
    runs: list[tuple[str, str, Predictor]] = []
    notes: list[str] = []
    if workdir is not None:
        wd = Path(workdir)
        try:
            if not ((wd / "checkpoints").is_dir() or (wd / "last").is_dir() or (wd / "best").is_dir()
                    or (wd / "_CHECKPOINT_METADATA").is_file()):
                raise FileNotFoundError(f"{wd} has no checkpoints/ folder")
            predictor = load_predictor(wd)
        except FileNotFoundError as e:
            notes.append(f"No checkpoint in {wd} ({e}): evaluating the non-learned rows only.")
        else:
            runs.append((run_name or predictor.name, str(wd), predictor))
    for entry in _eval_settings(config)["checkpoints"]:
        name, sep, path = str(entry).partition("=")
        if not sep or not name.strip() or not path.strip():
            raise ValueError(f"eval.checkpoints: expected entries 'name=path', 'name=path@HxW' or "
                             f"'name=path[@HxW]?field=value&...', found {entry!r}")
        path, _, query = path.strip().partition("?")
        overrides = parse_overrides(query, f"eval.checkpoints entry {entry!r}")
        size = None
        m = re.fullmatch(r"(.+)@(\d+x\d+)", path)
        if m:
            path, size = m.group(1), m.group(2)
        runs.append((name.strip(), path, load_predictor(path, image_size=size, overrides=overrides)))
    names = [r[0] for r in runs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"eval.checkpoints: run names must be unique, found {dup} more than once (names: {names})")
    return runs, notes


# ----------------------------------------------------------------------------- metrics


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


# ----------------------------------------------------------------------------- tables


def _fmt(v: Any, kind: str = "num") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    v = float(v)
    if kind == "frac":
        return f"{v:.2f}"
    if kind == "pct":
        return f"{100 * v:.0f}%"
    if kind == "ms":
        return f"{v:.1f}"
    a = abs(v)
    if a == 0:
        return "0"
    if a >= 100:
        return f"{v:.0f}"
    if a >= 1:
        return f"{v:.2f}"
    if a >= 1e-3:
        return f"{v:.4f}"
    return f"{v:.2e}"


def _signed(v: Any) -> str:
    return "–" if v is None or not math.isfinite(float(v)) else f"{float(v):+.2f}"


_TABLE1 = (
    ("M_EC", "M_EC", "num"), ("M_ED", "M_ED", "num"), ("M_ED med", "M_ED_median", "num"),
    ("M_EA", "M_EA", "num"), ("M_EA med", "M_EA_median", "num"),
    ("EA cov. (points / pairs)", None, "cov"), ("NSGD med", "NSGD_median", "num"),
    ("Recall@.01", "recall@0.01", "frac"), ("Recall@.02", "recall@0.02", "frac"),
    ("Recall@.05", "recall@0.05", "frac"),
)
_AUC_COLS = (("AUC@5", "auc@5", "frac"), ("AUC@10", "auc@10", "frac"), ("AUC@20", "auc@20", "frac"))
_ABLATION_COLS = (
    ("M_EC", "M_EC", "num"), ("M_ED", "M_ED", "num"), ("M_ED med", "M_ED_median", "num"),
    ("M_EA", "M_EA", "num"), ("EA cov. (points / pairs)", None, "cov"), ("Recall@.05", "recall@0.05", "frac"),
)


def _cell(agg: Mapping[str, Any], key: str | None, kind: str) -> str:
    if kind == "cov":
        return f"{_fmt(agg.get('EA_coverage_points'), 'pct')} / {_fmt(agg.get('EA_coverage_pairs'), 'pct')}"
    return _fmt(agg.get(key), kind)


def _ms_cell(entry: Mapping[str, Any]) -> str:
    if entry.get("kind") in ("groundtruth", "prior"):
        return "–"
    return _fmt(entry["aggregate"].get("ms_per_pair"), "ms")


def _markdown_table(methods: Mapping[str, Mapping[str, Any]], cols, with_fail_ms: bool = True) -> list[str]:
    head = ["method"] + [c[0] for c in cols] + (["fail", "ms/pair"] if with_fail_ms else [])
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|"]
    for name, entry in methods.items():
        agg = entry["aggregate"]
        cells = [name] + [_cell(agg, key, kind) for _, key, kind in cols]
        if with_fail_ms:
            cells += [f"{int(agg.get('failures', 0))}/{int(agg.get('pairs', 0))}", _ms_cell(entry)]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _ablations(methods: Mapping[str, Mapping[str, Any]]) -> list[tuple[str, list[str]]]:
    """The paper's two ablation tables, when their rows exist (identified by config names)."""
    names = [n for n, e in methods.items() if e.get("kind") == "learned"]
    out = []
    if "e2e_no_le" in names:
        full = [n for n in names if re.fullmatch(r"e2e(_.+)?", n) and n != "e2e_no_le"]
        if full:
            out.append(("E2E vs E2E without l_e", full + ["e2e_no_le"]))
    if "deepf_le" in names:
        base = [n for n in names if re.fullmatch(r"deepf(_.+)?", n) and n != "deepf_le"]
        if base:
            out.append(("DeepF vs DeepF + l_e", base + ["deepf_le"]))
    return out


def _caption(res: Mapping[str, Any], prior: Mapping[str, Any] | None, has_pose: bool) -> str:
    parts = [
        "M_EC: mean |x2ᵀ F x1| with F max-abs normalized. M_ED: squared symmetric epipolar distance "
        "(px²), mean and median over pairs. M_EA: inlier epipolar angle (degrees) over the EA-inliers "
        "(points with squared symmetric epipolar distance < 0.1 px² under the estimate); a pair without "
        "EA-inliers is left out of M_EA, so EA cov. gives the fraction of GT points / of pairs that are "
        "EA-inliers. NSGD: FM-Bench's normalized symmetric geometric distance (median over pairs); "
        "Recall@t: fraction of pairs with NSGD < t.",
    ]
    if has_pose:
        parts.append("AUC@5/10/20: area under the recall curve of the pose error max(rotation, translation "
                     "direction) in degrees, pose from E = K2ᵀ F K1 (pairs with known K1/K2/R/t).")
    parts.append(
        f"GT points: the first {res.get('num_points', 40)} stored GT correspondences of each pair, the same "
        "for every method. A failure (no F) is counted, never dropped: NSGD = 1, pose error = ∞ and 0 "
        "EA-inliers (so it lowers recall, AUC and EA coverage), while M_EC / M_ED / M_EA are undefined and "
        "left out of those means; `fail` counts such pairs. GroundTruth = F_gt itself (the floor set by "
        "the point noise).")
    if prior is not None:
        vm = prior.get("val_median_M_ED", {})
        parts.append(
            f"PriorF = one constant F of the mean training geometry: candidate `{prior['choice']}` "
            f"({'mean intrinsics and mean relative pose' if prior['choice'] == 'mean_pose' else 'sign-aligned mean of the train F, rank 2'}), "
            f"chosen on the val split ({prior['reason']}; val median M_ED: "
            + ", ".join(f"{k} {_fmt(v)} px²" for k, v in vm.items()) + "); train split only, never test.")
    parts.append("ms/pair: median wall time per pair after a warm-up (features + estimation for the classical "
                 "rows; preprocessing + network + mapping back for the learned rows, batch 1).")
    return " ".join(parts)


def format_tables(results: Mapping[str, Any]) -> str:
    """``results.md``: per resolution, Table 1, the margin over PriorF, running times and the ablations.

    Args:
      results: the dict :func:`evaluate` returns (``resolutions`` -> ``header``, ``methods`` ->
        name -> ``{"kind", "aggregate"}``, optional ``margins``, ``throughput``; ``prior``).
    """
    lines = [f"# Evaluation: {results.get('title', '')}".rstrip(), ""]
    for note in results.get("notes", []):
        lines += [f"> {note}", ""]
    prior = results.get("prior")
    for resolution, res in results["resolutions"].items():
        methods = res["methods"]
        has_pose = any(e["aggregate"].get("pose_pairs", 0) > 0 for e in methods.values())
        cols = _TABLE1 + (_AUC_COLS if has_pose else ())
        lines += [f"## Resolution: {resolution} — {res.get('header', '')}".rstrip(" —"), ""]
        lines += [f"Table 1 ({resolution}, {res.get('num_pairs', '?')} pairs).", ""]
        lines += _markdown_table(methods, cols)
        lines += ["", _caption(res, prior, has_pose), ""]
        margins = res.get("margins", {})
        if margins:
            sent = []
            for name, m in margins.items():
                sent.append(f"{name}: M_ED med {_fmt(m['M_ED_median'])} px² vs {_fmt(m['prior_M_ED_median'])} "
                            f"(Δ {_fmt(m['delta_M_ED_median'])}), recall@0.01 {_fmt(m['recall@0.01'], 'frac')} vs "
                            f"{_fmt(m['prior_recall@0.01'], 'frac')} (Δ {_signed(m['delta_recall@0.01'])})")
            lines += ["Margin over PriorF (negative Δ M_ED and positive Δ recall mean the model beats the "
                      "constant prior): " + "; ".join(sent) + ".", ""]
        tp = res.get("throughput", {})
        if tp:
            lines += [f"Running time of the learned rows ({resolution}):", "",
                      "| method | batch-1 latency (ms/pair, median) | batched (ms/pair) | batch |",
                      "|---|---:|---:|---:|"]
            for name, t in tp.items():
                lines.append(f"| {name} | {_fmt(t.get('batch1_ms'), 'ms')} | {_fmt(t.get('batched_ms_per_pair'), 'ms')} "
                             f"| {t.get('batch', '–')} |")
            lines.append("")
        paired = res.get("paired")
        if paired and paired.get("rows"):
            lines += compare.format_paired(paired["rows"], paired["reference"]) + [""]
        for title, rows in _ablations(methods):
            lines += [f"Ablation ({resolution}): {title}.", ""]
            lines += _markdown_table({n: methods[n] for n in rows}, _ABLATION_COLS, with_fail_ms=True)
            lines.append("")
    return "\n".join(lines).rstrip() + "\n"


# ----------------------------------------------------------------------------- outputs


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.+-]", "_", name)


def throughput_batch_size(predictor: Predictor, available: int, max_batch: int, batch1_ms: float,
                          memory_mb: float, seconds: float, repeats: int = 3) -> int:
    """Pairs per stack for one learned row's batched timing: at most ``max_batch`` (and the
    ``available`` same-size pairs), at most ``memory_mb`` of its largest per-pair tensor
    (:meth:`Predictor.match_bytes_per_pair`: 32 pairs on a dense keypoint grid would need GiB of
    match logits), and a stack that its ``repeats + 1`` timed calls run through in about
    ``seconds`` at the row's batch-1 latency (rows with per-pair work after the network, such as the
    sub-pixel refinement, gain nothing from a large stack). ``memory_mb`` or ``seconds`` ≤ 0: no
    such cap. Never fewer than 1."""
    b = max(1, min(int(available), int(max_batch)))
    per_pair = predictor.match_bytes_per_pair()
    if memory_mb > 0 and per_pair > 0:
        b = min(b, max(1, int(memory_mb * 2 ** 20 // per_pair)))
    if seconds > 0 and np.isfinite(batch1_ms) and batch1_ms > 0:
        b = min(b, max(1, int(1e3 * seconds / ((repeats + 1) * batch1_ms))))
    return b


def _plain(v: Any) -> Any:
    """JSON types for ``partial.jsonl``, keeping NaN and ±inf (``json`` writes and reads them back)."""
    return to_jsonable(v, nonfinite="keep")


def evaluation_fingerprint(records: Sequence[PairRecord], method_names: Sequence[str],
                           runs: Sequence[tuple[str, str, Predictor]], settings: Mapping[str, Any],
                           num_points: int, image_size: Sequence[int]) -> str:
    """SHA-256 of what decides an evaluation's per-pair rows: the pairs (image paths and F), the
    rows in order, each run (path, step, input size, overrides), the ``eval`` settings that reach
    the rows, the GT point count and the model input size. Equal fingerprints: a partial
    evaluation can be resumed."""
    import hashlib

    spec = {
        "pairs": [[str(r.image1), str(r.image2), np.round(np.asarray(r.F, np.float64), 12).tolist()] for r in records],
        "methods": list(method_names),
        "runs": [[n, str(p), pr.step, list(pr.image_size), {k: pr.overrides[k] for k in sorted(pr.overrides)}]
                 for n, p, pr in runs],
        "settings": {k: v for k, v in sorted(settings.items()) if k not in _ROW_FREE_SETTINGS},
        "num_points": int(num_points), "image_size": [int(v) for v in image_size],
    }
    return hashlib.sha256(json.dumps(_plain(spec), sort_keys=True, default=str).encode()).hexdigest()


def read_partial(path: Path, fingerprint: str) -> dict[int, dict[str, Any]] | None:
    """The finished pairs of ``partial.jsonl`` (pair index → ``{"sizes", "rows"}``) when its first
    line carries ``fingerprint``; ``None`` when the file is missing, empty or of another evaluation.
    A line cut short by the interruption (and anything after it) is ignored."""
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        return None
    try:
        head = json.loads(lines[0]) if lines else None
    except ValueError:
        head = None
    if not isinstance(head, dict) or head.get("fingerprint") != fingerprint:
        return None
    done: dict[int, dict[str, Any]] = {}
    for line in lines[1:]:
        try:
            item = json.loads(line)
            done[int(item["index"])] = {"sizes": item["sizes"], "rows": item["rows"]}
        except (ValueError, KeyError, TypeError):
            break
    return done


def _time_batched(predictor: Predictor, imgs1: list, imgs2: list, repeats: int = 3) -> float:
    """Median ms per pair of ``predict_batch`` on one stack, after a warm-up (compilation) call."""
    predictor.predict_batch(imgs1, imgs2)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        predictor.predict_batch(imgs1, imgs2)
        times.append(1e3 * (time.perf_counter() - t0) / len(imgs1))
    return float(statistics.median(times))


def _sizes_header(pairs_sizes: Sequence[tuple[tuple[int, int], tuple[int, int]]]) -> str:
    counts: dict[str, int] = {}
    for s1, s2 in pairs_sizes:
        key = f"{s1[0]}x{s1[1]}" if s1 == s2 else f"{s1[0]}x{s1[1]} / {s2[0]}x{s2[1]}"
        counts[key] = counts.get(key, 0) + 1
    return ", ".join(f"{k} ({n} pairs)" for k, n in counts.items())


# ----------------------------------------------------------------------------- the run


def _cpu_model() -> str:
    """The host CPU's model name (Linux ``/proc/cpuinfo``; else ``platform.processor()``, which may be
    empty): float32 training and timings differ between CPUs, so results record it."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor()


def evaluate(
    config: ml_collections.ConfigDict,
    workdir: str | os.PathLike | None = None,
    *,
    run_name: str | None = None,
    manifest: str | os.PathLike | None = None,
    out_dir: str | os.PathLike | None = None,
    num_pairs: int | None = None,
    progress: bool = True,
    verbose: bool = True,
) -> dict[str, Any]:
    """Evaluate every method on the pairs and write ``results.md``, ``results.json`` and pictures.

    Args:
      config: the evaluation config (its ``data`` and ``eval`` sections; each learned row builds its
        model from its own run's saved config).
      workdir: the run to evaluate (no checkpoint there: the non-learned rows only, with a note).
      run_name: the name of the ``workdir`` row (default: its model name).
      manifest: a ``pairs.jsonl`` to evaluate instead of the config's split.
      out_dir: where to write (default ``<workdir>/eval_<split or manifest name>``, or
        ``eval_<...>`` in the current folder without a workdir).
      num_pairs: overrides ``config.eval.num_pairs`` (0 = all).
      progress: show a tqdm bar over pairs.
      verbose: print the tables and notes to stdout.
    Returns:
      the dict written to ``results.json`` (see :func:`format_tables` for the parts it reads).
    """
    from tqdm import tqdm

    from fmat_jax import viz

    e = _eval_settings(config)
    if num_pairs is not None:
        e["num_pairs"] = int(num_pairs)
    num_points = int(config.data.num_points)
    H, W = (int(v) for v in config.data.image_size)
    notes: list[str] = []

    def note(text: str) -> None:
        notes.append(text)
        log.warning(text)

    runs, run_notes = load_runs(config, workdir, run_name)  # first: a bad checkpoint fails fast
    for n in run_notes:
        note(n)

    # data: the pairs to evaluate; train / val only for the prior
    splits = None
    if manifest is None:
        splits = load_splits(config.data)
        records = load_eval_records(config, splits=splits, num_pairs=e["num_pairs"])
        data_name = e["split"]
    else:
        records = load_eval_records(config, manifest, num_pairs=e["num_pairs"])
        m = Path(manifest)
        data_name = m.stem if m.stem != "pairs" else m.parent.resolve().name
    prior: PriorF | None = None
    try:
        splits = splits if splits is not None else load_splits(config.data)
        if splits.get("train"):
            prior = build_prior(config, splits)
        else:
            note("PriorF: not computed, the config's train split is empty.")
    except (FileNotFoundError, ValueError) as exc:
        if manifest is None:
            raise
        note(f"PriorF: not computed, the config's train/val splits could not be loaded ({exc}).")
    cfg = classical_config(config)
    methods: list[_Method] = []
    sift_cache = _SiftCache(cfg)
    available = baselines.available_methods()
    for name in e["classical"]:
        if name not in baselines.METHODS:
            raise ValueError(f"eval.classical: unknown method {name!r}; expected among {list(baselines.METHODS)}")
        if name not in available:
            note(f"{name}: skipped, its optional dependency is not installed.")
            continue
        methods.append(_Classical(name, name, cfg, sift_cache))
    for name, _, predictor in runs:
        methods.append(_Learned(name, predictor))
    if e["net_magsac"]:
        for name, _, predictor in runs:
            if _has_matches(predictor) and not predictor.overrides:  # same matches as the plain entry
                methods.append(_LearnedMagsac(f"{name}+MAGSAC", predictor, cfg, e["net_min_weight"]))
    if prior is not None:
        methods.append(_Prior(PRIOR, prior))
    methods.append(_GroundTruth(GROUND_TRUTH))

    if out_dir is None:
        base = Path(workdir) if workdir is not None else Path(".")
        out_dir = base / f"eval_{_safe(data_name)}"
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)

    resolutions = e["resolutions"]
    rows: dict[str, dict[str, list[dict[str, Any]]]] = {r: {m.name: [] for m in methods} for r in resolutions}
    sizes: dict[str, list] = {r: [] for r in resolutions}
    stacks: dict[str, tuple[list, list]] = {r: ([], []) for r in resolutions}
    n_pictures = int(e["num_pictures"])
    B = max(1, int(e["throughput_batch"]))

    # pairs finished by an interrupted run of this same evaluation (module docstring)
    partial = out_dir / PARTIAL
    fingerprint = evaluation_fingerprint(records, [m.name for m in methods], runs, e, num_points, (H, W))
    done = read_partial(partial, fingerprint) if e["resume"] else None
    if done:
        note(f"Resumed: {len(done)} of {len(records)} pairs from {partial} (an interrupted run of this evaluation).")
    keep = [json.dumps({"fingerprint": fingerprint, "num_pairs": len(records)})]
    keep += [json.dumps({"index": i, **_plain(d)}) for i, d in sorted((done or {}).items())]
    atomic_write_text(partial, "".join(line + "\n" for line in keep))  # without a cut-short last line
    with partial.open("a", encoding="utf-8") as log_file:  # closed (every line flushed) on an interruption too
        warm = set()
        for i, record in enumerate(tqdm(records, desc=f"eval {data_name}", unit="pair", disable=not progress,
                                        file=sys.stderr, dynamic_ncols=True)):
            if done and i in done:
                for resolution in resolutions:
                    sizes[resolution].append(tuple(tuple(v) for v in done[i]["sizes"][resolution]))
                    for m in methods:
                        rows[resolution][m.name].append(done[i]["rows"][resolution][m.name])
                if all(len(stacks[r][0]) >= B for r in resolutions):
                    continue  # the timing stacks still want this pair's images otherwise
            native = native_pair(record, i, num_points)
            line: dict[str, Any] = {"index": i, "sizes": {}, "rows": {}}
            for resolution in resolutions:
                pair = native if resolution == "native" else input_pair(native, (H, W))
                s1, s2 = stacks[resolution]
                if len(s1) < B and (not s1 or (s1[0].shape, s2[0].shape) == (pair.image1.shape, pair.image2.shape)):
                    s1.append(pair.image1)
                    s2.append(pair.image2)
                if done and i in done:
                    continue
                sizes[resolution].append((pair.size1, pair.size2))
                if resolution not in warm:  # warm-up: compile the networks, load OpenCV's code paths; not timed
                    for m in methods:
                        m.run(pair)
                    warm.add(resolution)
                estimates: dict[str, np.ndarray | None] = {}
                line["sizes"][resolution] = [pair.size1, pair.size2]
                line["rows"][resolution] = {}
                for m in methods:
                    est = m.run(pair)
                    row = pair_metrics(est, pair, num_points)
                    rows[resolution][m.name].append(row)
                    line["rows"][resolution][m.name] = row
                    estimates[m.name] = est.F
                if i < n_pictures:
                    pic = out_dir / "pictures" / resolution
                    for name, F in estimates.items():
                        viz.draw_epipolar_pair(pair.image1, pair.image2, pair.points1, pair.points2, F, pair.F,
                                               path=pic / f"pair{i:03d}_{_safe(name)}.png",
                                               title=f"{name}, pair {i} ({resolution}): {pair.label}")
                    viz.draw_method_grid(pair.image1, pair.image2, pair.points1, pair.points2, estimates, pair.F,
                                         path=pic / f"pair{i:03d}_all.png",
                                         title=f"pair {i} ({resolution}): {pair.label}")
            if not (done and i in done):
                log_file.write(json.dumps(_plain(line)) + "\n")
                log_file.flush()

    compiled = {name: p.compiled_sizes() for name, _, p in runs}
    for name, n in compiled.items():
        if n != 1:
            note(f"{name}: the network was compiled for {n} input shapes during the per-pair loop (expected 1).")

    results: dict[str, Any] = {
        # when and on what this ran (the ms/pair columns depend on it; paper.py report prints it)
        "written_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {"jax": jax.__version__, "backend": jax.default_backend(), "devices": jax.device_count(),
                    "cpu_count": os.cpu_count(), "cpu": _cpu_model()},
        "title": f"{data_name} ({len(records)} pairs)" + (f", runs: {', '.join(r[0] for r in runs)}" if runs else
                                                          ", no trained run"),
        "data": {"manifest": str(manifest) if manifest is not None else None,
                 "split": None if manifest is not None else e["split"], "num_pairs": len(records),
                 "num_points": num_points, "source": "manifest" if manifest is not None else config.data.source},
        "model_input_size": [W, H],
        "runs": [{"name": n, "path": p, "model": pr.name, "step": pr.step, "image_size": list(pr.image_size),
                  "compiled_sizes_batch1": compiled[n]} for n, p, pr in runs],
        "prior": prior.to_json() if prior is not None else None,
        "notes": notes,
        "eval_config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in e.items()},
        "resolutions": {},
    }
    kinds = {m.name: m.kind for m in methods}
    for resolution in resolutions:
        header = (f"images as stored: {_sizes_header(sizes[resolution])}; metrics in those pixels (learned "
                  "models resize to their input inside predict and map F back)") if resolution == "native" else (
                  f"every method on the images resized to the model input {W}x{H} (cv2.INTER_AREA); GT F and "
                  "points rescaled; metrics in those pixels")
        res: dict[str, Any] = {"header": header, "num_pairs": len(records), "num_points": num_points,
                               "methods": {}, "margins": {}, "throughput": {}}
        for m in methods:
            res["methods"][m.name] = {"kind": m.kind, "aggregate": aggregate_rows(rows[resolution][m.name]),
                                      "pairs": rows[resolution][m.name]}
        s1, s2 = stacks[resolution]
        for name, _, predictor in runs:
            batch1 = float(res["methods"][name]["aggregate"]["ms_per_pair"])
            b = throughput_batch_size(predictor, len(s1), B, batch1, float(e["throughput_memory_mb"]),
                                      float(e["throughput_seconds"]))
            res["throughput"][name] = {"batch1_ms": batch1, "batched_ms_per_pair": _time_batched(predictor, s1[:b], s2[:b]),
                                       "batch": b}
        if prior is not None:
            pa = res["methods"][PRIOR]["aggregate"]
            for name, entry in res["methods"].items():
                if kinds[name] in ("learned", "learned+magsac"):
                    a = entry["aggregate"]
                    res["margins"][name] = {
                        "M_ED_median": a["M_ED_median"], "prior_M_ED_median": pa["M_ED_median"],
                        "delta_M_ED_median": a["M_ED_median"] - pa["M_ED_median"],
                        "recall@0.01": a["recall@0.01"], "prior_recall@0.01": pa["recall@0.01"],
                        "delta_recall@0.01": a["recall@0.01"] - pa["recall@0.01"]}
        ref = str(e["paired_reference"] or "")
        if ref and int(e["paired_resamples"]) > 0:
            if ref in res["methods"]:
                res["paired"] = {"reference": ref, "rows": compare.compare_results(
                    res, ref, num_resamples=int(e["paired_resamples"]))}
            else:
                log.warning("eval.paired_reference %r is not a row of this evaluation (rows: %s): no paired "
                            "comparison in the tables", ref, ", ".join(res["methods"]))
        viz.plot_recall_curves({n: [r["NSGD"] for r in rows[resolution][n]] for n in rows[resolution]},
                               path=out_dir / f"recall_{resolution}.png")
        results["resolutions"][resolution] = res

    results = to_jsonable(results)  # NaN, ±inf -> null (a failed pair's pose error is flagged by ``failed``)
    text = format_tables(results)
    atomic_write_text(out_dir / "results.md", text)
    atomic_write_json(out_dir / "results.json", results, indent=1, allow_nan=False)
    partial.unlink(missing_ok=True)  # every pair is in results.json now
    results["out_dir"] = str(out_dir)
    if verbose:
        print(text)
        print(f"wrote {out_dir / 'results.md'}, {out_dir / 'results.json'} and {out_dir / 'pictures'}/")
    return results
