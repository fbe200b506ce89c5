"""The rows of the tables ("methods"): each turns one :class:`~fmat_jax.evaluation.pairs.EvalPair`
into an :class:`Estimate` (F or a failure, and the wall time); :func:`build_methods` lists them in
table order (classical, learned, learned + MAGSAC, PriorF, GroundTruth)."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from typing import Any

import ml_collections
import numpy as np

from fmat_jax import baselines
from fmat_jax.data.features import sift_matches
from fmat_jax.data.npgeom import normalize_maxabs_np
from fmat_jax.evaluation.pairs import EvalPair
from fmat_jax.evaluation.prior import PriorF
from fmat_jax.evaluation.runs import LoadedRun
from fmat_jax.evaluation.settings import classical_config
from fmat_jax.predict import Predictor

__all__ = ["GROUND_TRUTH", "PRIOR", "Estimate", "checked_estimate", "Method", "SiftCache", "ClassicalMethod",
           "LearnedMethod", "LearnedMagsacMethod", "GroundTruthMethod", "PriorMethod", "has_matches",
           "build_methods"]

GROUND_TRUTH = "GroundTruth"
PRIOR = "PriorF"


@dataclasses.dataclass
class Estimate:
    """What one method produced for one pair: ``F`` (3, 3) or None, the failure flag, reason, time."""

    F: np.ndarray | None
    failed: bool
    reason: str
    time_ms: float


def checked_estimate(F: Any, reason: str, t_ms: float) -> Estimate:
    """``F`` as an :class:`Estimate`: a failure when None (``reason``, else "no F"), not ``(3, 3)``,
    non-finite or zero; else max-abs normalized."""
    if F is None:
        return Estimate(None, True, reason or "no F", t_ms)
    F = np.asarray(F, np.float64)
    if F.shape != (3, 3) or not np.all(np.isfinite(F)) or not np.any(F):
        return Estimate(None, True, "non-finite or zero F", t_ms)
    return Estimate(normalize_maxabs_np(F), False, reason, t_ms)


class Method:
    """A row of the tables: ``name``, ``kind`` (``results.json``) and ``run(pair) -> Estimate``."""

    kind = "other"

    def __init__(self, name: str):
        self.name = name

    def run(self, pair: EvalPair) -> Estimate:
        raise NotImplementedError


class SiftCache:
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


class ClassicalMethod(Method):
    kind = "classical"

    def __init__(self, name: str, method: str, cfg: baselines.ClassicalConfig, cache: SiftCache):
        super().__init__(name)
        self.method, self.cfg, self.cache = method, cfg, cache

    def run(self, pair: EvalPair) -> Estimate:
        pts1, pts2, t_feat = self.cache.get(pair)
        res = baselines.estimate_from_matches(self.method, pts1, pts2, self.cfg)
        return checked_estimate(res.F if res.ok else None, res.reason, t_feat + res.time_ms)


class LearnedMethod(Method):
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
        return checked_estimate(F, "", 1e3 * (time.perf_counter() - t0))


class LearnedMagsacMethod(Method):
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
        keep = ((out["weights"] > self.min_weight) & np.all(np.isfinite(out["pts1"]), 1)
                & np.all(np.isfinite(out["pts2"]), 1))
        t_net = 1e3 * (time.perf_counter() - t0)
        res = baselines.estimate_from_matches("sift_magsac", out["pts1"][keep], out["pts2"][keep], self.cfg)
        return checked_estimate(res.F if res.ok else None, res.reason, t_net + res.time_ms)


class GroundTruthMethod(Method):
    kind = "groundtruth"

    def run(self, pair: EvalPair) -> Estimate:
        return Estimate(pair.F.copy(), False, "", 0.0)


class PriorMethod(Method):
    kind = "prior"

    def __init__(self, name: str, prior: PriorF):
        super().__init__(name)
        self.prior = prior

    def run(self, pair: EvalPair) -> Estimate:
        t0 = time.perf_counter()
        F = self.prior.at(pair.size1, pair.size2)
        return checked_estimate(F, "", 1e3 * (time.perf_counter() - t0))


def has_matches(predictor: Predictor) -> bool:
    """Whether the model gives putative matches with weights (``predict_with_matches``): a ``+MAGSAC`` row."""
    return predictor.name in ("e2e", "sift_pointcn")


def build_methods(config: ml_collections.ConfigDict, settings: dict[str, Any], runs: Sequence[LoadedRun],
                  prior: PriorF | None, note: Callable[[str], None]) -> list[Method]:
    """The rows of an evaluation in table order: the classical rows of ``settings["classical"]``
    (one not installed is skipped with a ``note``), one per run, ``<run>+MAGSAC`` per run with matches
    and no inference options (``settings["net_magsac"]``; with options its matches are those of the
    same run without them), PriorF (when ``prior``) and GroundTruth.

    Raises:
      ValueError: an ``eval.classical`` name that is not a method of :mod:`fmat_jax.baselines`.
    """
    cfg = classical_config(config)
    methods: list[Method] = []
    sift_cache = SiftCache(cfg)
    available = baselines.available_methods()
    for name in settings["classical"]:
        if name not in baselines.METHODS:
            raise ValueError(f"eval.classical: unknown method {name!r}; expected among {list(baselines.METHODS)}")
        if name not in available:
            note(f"{name}: skipped, its optional dependency is not installed.")
            continue
        methods.append(ClassicalMethod(name, name, cfg, sift_cache))
    for run in runs:
        methods.append(LearnedMethod(run.name, run.predictor))
    if settings["net_magsac"]:
        for run in runs:
            if has_matches(run.predictor) and not run.predictor.overrides:  # same matches as the plain entry
                methods.append(LearnedMagsacMethod(f"{run.name}+MAGSAC", run.predictor, cfg,
                                                   settings["net_min_weight"]))
    if prior is not None:
        methods.append(PriorMethod(PRIOR, prior))
    methods.append(GroundTruthMethod(GROUND_TRUTH))
    return methods
