"""Classical baselines: SIFT + ratio test feeding 8-point / RANSAC / MAGSAC++ / LMedS / PoseLib.

These are the paper's "SIFT+8-point" and "SIFT+RANSAC" rows plus two modern robust anchors
(OpenCV's USAC MAGSAC++, Barath et al. 2020, and PoseLib's LO-RANSAC with a robust bundle
refinement of F). Every estimator is fed the same SIFT ratio-test matches
(``fmat_jax.data.features.sift_matches``), so the rows differ only in the estimator.

Convention: ``x2ᵀ F x1 = 0`` in pixel coordinates of the images as given (origin at the centre of
the top-left pixel, OpenCV's); the returned ``F`` is float64, max-abs normalized
(``F / max|F_ij|``, the paper's normalization; the overall sign is whatever the estimator gave).

A per-pair failure (fewer than 8 matches, no model, a degenerate or non-finite F) never raises: it
comes back as ``BaselineResult(ok=False, reason=...)`` so that an evaluation counts it instead of
silently dropping the pair. Bad *arguments* (an unknown method, a config typo, points of the wrong
shape) raise ``ValueError``.

Usage::

    cfg = ClassicalConfig(ransac_threshold=1.0)
    res = estimate("sift_magsac", img1, img2, cfg)
    if res.ok:
        F = res.F  # (3, 3)
"""

from __future__ import annotations

import dataclasses
import re
import time
from collections.abc import Mapping
from typing import Any

import cv2
import numpy as np

from fmat_jax.data.features import sift_matches

# The names an evaluation table uses; each is "SIFT ratio-test matches" + one estimator.
METHODS: tuple[str, ...] = ("sift_8point", "sift_ransac", "sift_magsac", "sift_lmeds", "poselib")

# Method name -> estimator name. ``estimate_from_matches`` accepts either spelling.
_ESTIMATOR_OF_METHOD: dict[str, str] = {
    "sift_8point": "8point",
    "sift_ransac": "ransac",
    "sift_magsac": "magsac",
    "sift_lmeds": "lmeds",
    "poselib": "poselib",
}
ESTIMATORS: tuple[str, ...] = tuple(_ESTIMATOR_OF_METHOD.values())

# The minimal number of correspondences every estimator here is run with (linear 8-point).
MIN_MATCHES = 8


@dataclasses.dataclass(frozen=True)
class ClassicalConfig:
    """Settings shared by all classical baselines.

    Attributes:
      ratio: Lowe ratio-test threshold for the SIFT matches (paper protocol: 0.8).
      max_features: at most this many SIFT keypoints per image.
      mutual: keep only mutual nearest neighbours (in addition to the ratio test).
      ransac_threshold: inlier threshold in pixels (OpenCV: distance to the epipolar line;
        MAGSAC++: the maximum noise sigma; PoseLib: Sampson error ``max_epipolar_error``).
      confidence: RANSAC success probability (OpenCV ``confidence``, PoseLib ``success_prob``).
      max_iters: maximum number of robust iterations.
      seed: RNG seed (``cv2.setRNGSeed`` before each OpenCV call; PoseLib ``seed``).
    """

    ratio: float = 0.8
    max_features: int = 4000
    mutual: bool = False
    ransac_threshold: float = 1.0
    confidence: float = 0.999
    max_iters: int = 10000
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0.0 < float(self.ratio) <= 1.0:
            raise ValueError(f"ClassicalConfig.ratio: expected a value in (0, 1], found {self.ratio!r}")
        if int(self.max_features) < MIN_MATCHES:
            raise ValueError(
                f"ClassicalConfig.max_features: expected an integer >= {MIN_MATCHES}, "
                f"found {self.max_features!r}"
            )
        if not float(self.ransac_threshold) > 0.0:
            raise ValueError(
                f"ClassicalConfig.ransac_threshold: expected a positive number of pixels, "
                f"found {self.ransac_threshold!r}"
            )
        if not 0.0 < float(self.confidence) < 1.0:
            raise ValueError(
                f"ClassicalConfig.confidence: expected a value in (0, 1), found {self.confidence!r}"
            )
        if int(self.max_iters) < 1:
            raise ValueError(f"ClassicalConfig.max_iters: expected an integer >= 1, found {self.max_iters!r}")
        if int(self.seed) < 0:
            raise ValueError(f"ClassicalConfig.seed: expected an integer >= 0, found {self.seed!r}")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | Any) -> ClassicalConfig:
        """Builds a config from a dict or an ``ml_collections.ConfigDict``.

        Missing keys take the defaults; an unknown key (a typo) raises ``ValueError`` naming it and
        the valid keys.
        """
        if hasattr(d, "to_dict"):  # ml_collections.ConfigDict / FrozenConfigDict
            d = d.to_dict()
        if not isinstance(d, Mapping):
            raise ValueError(f"ClassicalConfig.from_dict: expected a mapping, found {type(d).__name__}")
        valid = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(d) - set(valid))
        if unknown:
            raise ValueError(f"ClassicalConfig: unknown key(s) {unknown}; valid keys are {valid}")
        kwargs: dict[str, Any] = {}
        for f in dataclasses.fields(cls):
            if f.name in d:
                kwargs[f.name] = _coerce(f.name, str(f.type), d[f.name])
        return cls(**kwargs)


def _coerce(name: str, type_name: str, value: Any) -> Any:
    """Coerces a config value to its field's type; wrong types fail with the field's name."""
    if type_name == "bool":
        if isinstance(value, (bool, np.bool_)) or value in (0, 1):
            return bool(value)
        if isinstance(value, str) and value.lower() in ("true", "false"):
            return value.lower() == "true"
    elif type_name == "int":
        if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
            return int(value)
        if isinstance(value, (float, np.floating)) and float(value).is_integer():
            return int(value)
        if isinstance(value, str) and re.fullmatch(r"[+-]?\d+", value.strip()):
            return int(value)
    elif type_name == "float":
        if isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                pass
    raise ValueError(f"ClassicalConfig.{name}: expected {type_name}, found {value!r}")


@dataclasses.dataclass(frozen=True)
class BaselineResult:
    """What one classical estimation produced for one pair.

    Attributes:
      method: the method (or estimator) name that was run.
      F: (3, 3) float64 max-abs normalized, or None when ``ok`` is False.
      ok: whether a usable F came out.
      reason: empty when ok; otherwise why not (also notes like "took the first of 3 solutions").
      num_matches: number of putative matches fed to the estimator (M).
      num_inliers: the estimator's inlier count (M for the 8-point, which uses all matches).
      time_ms: total wall time (features + estimation) in milliseconds.
      time_ms_features: SIFT detection + matching (0 for ``estimate_from_matches``).
      time_ms_estimate: the estimator alone.
      pts1, pts2: (M, 2) float64 the matches (x, y) in image 1 / image 2.
      inlier_mask: (M,) bool, the estimator's inliers (all False when not ok).
    """

    method: str
    F: np.ndarray | None
    ok: bool
    reason: str
    num_matches: int
    num_inliers: int
    time_ms: float
    time_ms_features: float
    time_ms_estimate: float
    pts1: np.ndarray
    pts2: np.ndarray
    inlier_mask: np.ndarray


def available_methods() -> tuple[str, ...]:
    """METHODS minus those whose optional dependency (PoseLib) is not installed."""
    try:
        import poselib  # noqa: F401
    except ImportError:
        return tuple(m for m in METHODS if m != "poselib")
    return METHODS


def _estimator_name(method: str, allow_bare: bool) -> str:
    if method in _ESTIMATOR_OF_METHOD:
        return _ESTIMATOR_OF_METHOD[method]
    if allow_bare and method in ESTIMATORS:
        return method
    valid = list(METHODS) + ([e for e in ESTIMATORS if e not in METHODS] if allow_bare else [])
    raise ValueError(f"unknown classical method {method!r}; valid methods are {valid}")


def _as_points(pts: Any, name: str) -> np.ndarray:
    arr = np.asarray(pts, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{name}: expected an (N, 2) array of (x, y) pixels, found shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected finite coordinates, found {int(np.sum(~np.isfinite(arr)))} non-finite")
    return np.ascontiguousarray(arr)


def _check_model(F: Any) -> tuple[np.ndarray | None, str]:
    """Validates an estimator's output. Returns (F (3,3) normalized | None, reason)."""
    if F is None:
        return None, "no model found"
    F = np.asarray(F, dtype=np.float64)
    note = ""
    if F.size == 0:
        return None, "no model found"
    if F.ndim != 2 or F.shape[1] != 3 or F.shape[0] % 3 != 0:
        return None, f"unexpected model shape {F.shape} (expected (3, 3) or (3k, 3))"
    if F.shape[0] > 3:
        # The 7-point solver (or a USAC variant) stacks up to 3 solutions; take the first.
        note = f"took the first of {F.shape[0] // 3} stacked solutions"
        F = F[:3]
    if not np.all(np.isfinite(F)):
        return None, "degenerate model: non-finite entries"
    scale = np.max(np.abs(F))
    if not scale > 0.0:
        return None, "degenerate model: all-zero F"
    F = F / scale
    s = np.linalg.svd(F, compute_uv=False)
    if s[1] <= 1e-10 * s[0]:
        return None, f"degenerate model: rank < 2 (singular values {s.tolist()})"
    return F, note


def _collinear(pts: np.ndarray) -> bool:
    """Whether (N, 2) points lie on one line (or one point) up to 1e-6 of their spread."""
    if pts.shape[0] < 3:
        return True
    s = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)
    return bool(s[1] <= 1e-6 * max(s[0], 1e-300))


def _run_opencv(estimator: str, p1: np.ndarray, p2: np.ndarray, cfg: ClassicalConfig):
    flag = {"8point": cv2.FM_8POINT, "ransac": cv2.FM_RANSAC, "magsac": cv2.USAC_MAGSAC,
            "lmeds": cv2.FM_LMEDS}[estimator]
    cv2.setRNGSeed(int(cfg.seed))
    F, mask = cv2.findFundamentalMat(
        p1, p2, flag, float(cfg.ransac_threshold), float(cfg.confidence), int(cfg.max_iters)
    )
    n = p1.shape[0]
    if estimator == "8point" or mask is None:
        inliers = np.ones(n, dtype=bool)
    else:
        inliers = np.asarray(mask).reshape(-1).astype(bool)
        if inliers.shape[0] != n:
            inliers = np.ones(n, dtype=bool)
    return F, inliers


def _run_poselib(p1: np.ndarray, p2: np.ndarray, cfg: ClassicalConfig):
    try:
        import poselib
    except ImportError as e:
        raise ImportError(
            "method 'poselib' needs the optional dependency PoseLib: pip install 'fmat-jax[poselib]'"
        ) from e
    ransac_opt = {
        "max_epipolar_error": float(cfg.ransac_threshold),
        "max_iterations": int(cfg.max_iters),
        "min_iterations": min(1000, int(cfg.max_iters)),
        "success_prob": float(cfg.confidence),
        "seed": int(cfg.seed),
    }
    # PoseLib's own defaults for F refinement, stated explicitly: Cauchy loss, scale half the
    # inlier threshold, 100 Levenberg-Marquardt iterations.
    bundle_opt = {"loss_type": "CAUCHY", "loss_scale": 0.5 * float(cfg.ransac_threshold),
                  "max_iterations": 100}
    F, info = poselib.estimate_fundamental(p1, p2, ransac_opt, bundle_opt)
    inliers = np.asarray(info.get("inliers", []), dtype=bool).reshape(-1)
    if inliers.shape[0] != p1.shape[0] or int(info.get("num_inliers", 0)) == 0:
        return None, np.zeros(p1.shape[0], dtype=bool)
    return F, inliers


def _estimate_core(method: str, estimator: str, p1: np.ndarray, p2: np.ndarray,
                   cfg: ClassicalConfig, time_ms_features: float) -> BaselineResult:
    n = p1.shape[0]
    no_inliers = np.zeros(n, dtype=bool)

    def fail(reason: str, t_est: float = 0.0) -> BaselineResult:
        return BaselineResult(method=method, F=None, ok=False, reason=reason, num_matches=n,
                              num_inliers=0, time_ms=time_ms_features + t_est,
                              time_ms_features=time_ms_features, time_ms_estimate=t_est,
                              pts1=p1, pts2=p2, inlier_mask=no_inliers)

    if n < MIN_MATCHES:
        return fail(f"fewer than {MIN_MATCHES} matches (found {n})")
    t0 = time.perf_counter()
    try:
        if estimator == "poselib":
            F_raw, inliers = _run_poselib(p1, p2, cfg)
        else:
            F_raw, inliers = _run_opencv(estimator, p1, p2, cfg)
    except cv2.error as e:
        msg = str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__
        return fail(f"OpenCV error: {msg}", 1e3 * (time.perf_counter() - t0))
    except RuntimeError as e:  # PoseLib raises RuntimeError on internal failures
        return fail(f"{estimator} error: {e}", 1e3 * (time.perf_counter() - t0))
    t_est = 1e3 * (time.perf_counter() - t0)
    F, reason = _check_model(F_raw)
    if F is None:
        return fail(reason, t_est)
    if int(np.sum(inliers)) < 7:  # fewer than a minimal (7-point) sample supports the model
        return fail(f"too few inliers ({int(np.sum(inliers))}) to support a fundamental matrix", t_est)
    if _collinear(p1[inliers]) or _collinear(p2[inliers]):
        # Any F through the common line fits collinear points: the model is not determined.
        return fail("degenerate input: the inliers are collinear in one image", t_est)
    return BaselineResult(method=method, F=F, ok=True, reason=reason, num_matches=n,
                          num_inliers=int(np.sum(inliers)), time_ms=time_ms_features + t_est,
                          time_ms_features=time_ms_features, time_ms_estimate=t_est,
                          pts1=p1, pts2=p2, inlier_mask=inliers)


def _resolve_cfg(cfg: ClassicalConfig | Mapping[str, Any] | Any | None) -> ClassicalConfig:
    if cfg is None:
        return ClassicalConfig()
    if isinstance(cfg, ClassicalConfig):
        return cfg
    return ClassicalConfig.from_dict(cfg)


def estimate(method: str, img1: np.ndarray, img2: np.ndarray,
             cfg: ClassicalConfig | Mapping[str, Any] | None = None) -> BaselineResult:
    """Runs one classical baseline on an image pair: SIFT ratio-test matches, then the estimator.

    Args:
      method: one of ``METHODS``.
      img1, img2: the two images as ``sift_matches`` accepts them ((H, W) grayscale, uint8 or
        float in [0, 1]), at the resolution F is wanted in.
      cfg: a ``ClassicalConfig``, a dict / ConfigDict of its fields, or None for the defaults.

    Returns:
      A ``BaselineResult``; ``time_ms`` covers SIFT detection + matching + estimation
      (``time.perf_counter``), split into ``time_ms_features`` and ``time_ms_estimate``.
      A failure is ``ok=False`` with a reason, never an exception.

    Raises:
      ValueError: unknown method or config key.
    """
    estimator = _estimator_name(method, allow_bare=False)
    cfg = _resolve_cfg(cfg)
    t0 = time.perf_counter()
    try:
        pts1, pts2, _ = sift_matches(img1, img2, ratio=cfg.ratio, max_features=cfg.max_features,
                                     mutual=cfg.mutual)
    except cv2.error as e:
        t_feat = 1e3 * (time.perf_counter() - t0)
        empty = np.zeros((0, 2), dtype=np.float64)
        msg = str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__
        return BaselineResult(method=method, F=None, ok=False, reason=f"SIFT failed: {msg}",
                              num_matches=0, num_inliers=0, time_ms=t_feat,
                              time_ms_features=t_feat, time_ms_estimate=0.0, pts1=empty,
                              pts2=empty, inlier_mask=np.zeros(0, dtype=bool))
    t_feat = 1e3 * (time.perf_counter() - t0)
    p1 = np.ascontiguousarray(np.asarray(pts1, dtype=np.float64).reshape(-1, 2))
    p2 = np.ascontiguousarray(np.asarray(pts2, dtype=np.float64).reshape(-1, 2))
    return _estimate_core(method, estimator, p1, p2, cfg, t_feat)


def estimate_from_matches(method: str, pts1: np.ndarray, pts2: np.ndarray,
                          cfg: ClassicalConfig | Mapping[str, Any] | None = None) -> BaselineResult:
    """Runs a classical estimator on given putative matches (e.g. a network's correspondences).

    Args:
      method: one of ``METHODS`` (the SIFT part is skipped) or a bare estimator name of
        ``ESTIMATORS`` ("8point", "ransac", "magsac", "lmeds", "poselib").
      pts1, pts2: (M, 2) matched (x, y) pixels in image 1 / image 2, finite.
      cfg: a ``ClassicalConfig``, a dict / ConfigDict of its fields, or None for the defaults
        (the SIFT fields are unused).

    Returns:
      A ``BaselineResult`` with ``time_ms_features == 0``; failures are ``ok=False``.

    Raises:
      ValueError: unknown method or config key, points not (M, 2), different M, non-finite values.
    """
    estimator = _estimator_name(method, allow_bare=True)
    cfg = _resolve_cfg(cfg)
    p1 = _as_points(pts1, "pts1")
    p2 = _as_points(pts2, "pts2")
    if p1.shape[0] != p2.shape[0]:
        raise ValueError(f"pts1 and pts2: expected the same number of points, found {p1.shape[0]} and {p2.shape[0]}")
    return _estimate_core(method, estimator, p1, p2, cfg, 0.0)
