"""Inference: restore a trained run and estimate F for image pairs of any size.

    from fmat_jax.predict import load_predictor
    predictor = load_predictor("runs/quickstart")      # run dir, checkpoints dir or a step dir
    F = predictor.predict(img1, img2)                   # (3, 3) float64, pixels of img1/img2

Images may be any size, grayscale ``(H, W)`` or colour ``(H, W, 3)`` (BGR, as OpenCV reads
them), uint8 or float in ``[0, 1]``. They are converted and resized on the host exactly as in
training (``cv2.INTER_AREA`` to the model input); the network runs in one jitted function of
the fixed model input, so it compiles once whatever the image sizes are; the estimate is mapped
back to the pixels of the images given (``F = S2ᵀ F' S1``) and max-abs normalized. How the network
runs (its F head's parameter-free fields, the matcher's read-out and checks, an epipolar-guided second
pass, the keypoint grid, the sub-pixel refinement of :func:`fmat_jax.subpixel.reestimate`, a search over
rotations of image 2, :meth:`Predictor.run_images`) is an :class:`fmat_jax.inference.InferenceOptions`.
"""

from __future__ import annotations

import copy
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import ml_collections
import numpy as np

from fmat_jax import subpixel
from fmat_jax.checkpoint import restore_for_inference
from fmat_jax.data.examples import roll_image
from fmat_jax.data.npgeom import normalize_maxabs_np, resize_matrix_np, sampson_sq_np, transform_points_np
from fmat_jax.inference import (
    INFERENCE_FIELDS,
    KEYPOINT_DEFAULTS,
    SUBPIX_DEFAULTS,
    InferenceOptions,
    head_fields,
    parse_overrides,
)
from fmat_jax.models import build_model, coords
from fmat_jax.models.e2e import CELL

# INFERENCE_FIELDS, SUBPIX_DEFAULTS, KEYPOINT_DEFAULTS and parse_overrides: fmat_jax.inference's, named here too
__all__ = ["Predictor", "load_predictor", "preprocess_image", "gray_image", "InferenceOptions", "INFERENCE_FIELDS",
           "SUBPIX_DEFAULTS", "KEYPOINT_DEFAULTS", "keypoint_grid", "parse_overrides",
           "effective_matches", "MIN_EFFECTIVE_MATCHES"]

log = logging.getLogger(__name__)

#: an estimate resting on fewer effective weighted matches than this (the eight-point minimum) is
#: flagged as not meaningful (logged; ``predict_with_matches`` returns ``degenerate``)
MIN_EFFECTIVE_MATCHES = 8.0


def effective_matches(weights: Any) -> float:
    """The effective number of matches of non-negative ``weights`` ``(N,)``: ``(Σw)² / Σw²`` (0 for none).

    It equals the count when the weights are equal and shrinks when a few matches carry the weight.
    """
    w = np.clip(np.asarray(weights, np.float64).reshape(-1), 0.0, None)
    s2 = float(np.sum(w * w))
    return float(np.sum(w) ** 2 / s2) if s2 > 0 else 0.0


def _as_image(img: Any, name: str) -> np.ndarray:
    a = np.asarray(img)
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (1, 3, 4)):
        raise ValueError(f"{name}: expected an image (H, W) or (H, W, C) with C in 1, 3, 4; got shape {a.shape}")
    if a.size == 0 or a.shape[0] < 2 or a.shape[1] < 2:
        raise ValueError(f"{name}: empty image of shape {a.shape}")
    if a.dtype not in (np.uint8, np.uint16) and not np.issubdtype(a.dtype, np.floating):
        raise ValueError(f"{name}: expected uint8, uint16 or float pixels in [0, 1], got dtype {a.dtype}")
    if np.issubdtype(a.dtype, np.floating):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name}: expected finite float pixels in [0, 1], found NaN or Inf")
        lo, hi = float(a.min()), float(a.max())
        if lo < -1e-6 or hi > 1.0 + 1e-6:
            raise ValueError(f"{name}: expected float pixels in [0, 1], found range [{lo:g}, {hi:g}]")
    return a


def gray_image(img: Any, name: str = "image") -> np.ndarray:
    """Gray float32 ``(H, W)`` in [0, 1] at the image's own size (an image as :class:`Predictor` takes it).

    Raises:
      ValueError: not an image of 1, 3 or 4 channels, empty, or pixels outside uint8, uint16 or float
        in ``[0, 1]``, naming ``name``.
    """
    import cv2

    from fmat_jax.data.features import to_float_gray

    a = _as_image(img, name)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    elif a.ndim == 3:  # BGR / BGRA -> gray in the stored dtype, as read_gray does for training images
        if np.issubdtype(a.dtype, np.floating):
            a = a.astype(np.float32)
        a = cv2.cvtColor(a, cv2.COLOR_BGR2GRAY if a.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    return to_float_gray(a)


def preprocess_image(img: Any, image_size: Sequence[int], name: str = "image") -> tuple[np.ndarray, np.ndarray]:
    """Gray float32 ``(H, W)`` at the model input and the ``(3, 3)`` pixel map ``S`` (original → input)."""
    from fmat_jax.data.features import resize_gray

    H, W = (int(v) for v in image_size)
    f = gray_image(img, name)
    size = (f.shape[1], f.shape[0])
    return resize_gray(f, W, H), resize_matrix_np(size, (W, H))


class Predictor:
    """A restored model with a jitted network function; see the module docstring.

    Attributes:
      config: the run's config (``ConfigDict``).
      image_size: model input ``(H, W)``.
      step: the checkpoint step.
      options: the :class:`~fmat_jax.inference.InferenceOptions` it runs with.
      overrides: the options set at load time as given (``load_predictor(overrides=...)``; for an
        ``InferenceOptions``, its :meth:`~fmat_jax.inference.InferenceOptions.as_overrides`), else ``{}``.
    """

    def __init__(self, params: Any, config: ml_collections.ConfigDict, step: int | None = None,
                 overrides: Mapping[str, Any] | InferenceOptions | None = None, *, where: str = "Predictor"):
        """``config``'s model runs with the model fields of ``overrides`` (a copy of ``config`` is changed).

        Raises:
          ValueError: bad ``overrides`` (:meth:`InferenceOptions.from_overrides`) or options the
            model cannot run (:meth:`InferenceOptions.check_model`), naming ``where``.
        """
        if isinstance(overrides, InferenceOptions):
            self.options, self.overrides = overrides, overrides.as_overrides()
        else:
            self.overrides = dict(overrides or {})
            self.options = InferenceOptions.from_overrides(self.overrides, where)
        self.options.check_model(config.model, config.data.image_size, where)
        if self.options.model_overrides():
            config = copy.deepcopy(config)
            for key, value in self.options.model_overrides().items():
                config.model[key] = value
        self.config = config
        self.params = params
        self.step = step
        self.model = build_model(config.model)
        self.name = config.model.name
        self.image_size = tuple(int(v) for v in config.data.image_size)
        self.num_sift = int(config.data.num_sift)
        self._forward = jax.jit(lambda p, inputs: self.model.apply({"params": p}, inputs))
        self._input_shapes: set[tuple] = set()  # what _forward was called with: one compile each
        stride = self.options.keypoint_stride
        self._query1 = keypoint_grid(*self.image_size, stride) if stride else None
        self._refiner = None
        if self.options.subpix_refiner:  # the learned refiner of the matches (fmat_jax.refiner_lib)
            from fmat_jax import refiner_lib

            self._refiner = refiner_lib.load_refiner(self.options.subpix_refiner)[2]

    # -- the network on model-input tensors ---------------------------------------------------

    def forward(self, inputs: dict[str, Any]) -> dict[str, np.ndarray]:
        """Raw model outputs (model-input pixels) for a batch dict of model inputs."""
        self._input_shapes.add(tuple((k, np.shape(v), str(v.dtype if hasattr(v, "dtype") else np.asarray(v).dtype))
                                     for k, v in sorted(inputs.items())))
        return jax.device_get(self._forward(self.params, inputs))

    def match_bytes_per_pair(self) -> int:
        """Bytes of the largest per-pair tensor of the forward pass: an E2E model's coarse match
        logits ``(N, C)`` float32 (``N`` keypoints, or the ``keypoint_stride`` grid, against the
        ``C = H W / 64`` cells of image 2); 0 for models without them. Callers that batch many
        pairs (the evaluation's throughput timing) size their batches by it."""
        if self.name != "e2e":
            return 0
        h, w = self.image_size
        cells = (h // CELL) * (w // CELL)
        n = cells if self._query1 is None else int(self._query1.shape[0])
        return 4 * n * cells

    def compiled_sizes(self) -> int:
        """How many distinct input shapes (and dtypes) the jitted network has been compiled for: those
        :meth:`forward` was called with (tests and the evaluation: no recompiles)."""
        return len(self._input_shapes)

    # -- images of any size -------------------------------------------------------------------

    def prepare(self, imgs1: Sequence[Any], imgs2: Sequence[Any]):
        """The network's inputs for a list of pairs: ``(inputs, S1, S2)`` with ``inputs`` the batch
        :meth:`forward` takes (images resized to the model input, plus ``query1`` / the SIFT matches
        where the model uses them) and ``S1``/``S2`` each image's ``(3, 3)`` resize map."""
        x1, x2, S1, S2 = [], [], [], []
        for i, (a, b) in enumerate(zip(imgs1, imgs2)):
            f1, s1 = preprocess_image(a, self.image_size, f"img1[{i}]")
            f2, s2 = preprocess_image(b, self.image_size, f"img2[{i}]")
            for name, f in ((f"img1[{i}]", f1), (f"img2[{i}]", f2)):
                if float(np.ptp(f)) == 0.0:
                    log.warning("%s is constant (no texture): F cannot be estimated from it", name)
            if np.shape(a) == np.shape(b) and np.array_equal(np.asarray(a), np.asarray(b)):
                log.warning("pair %d: the two images are identical (no baseline): F is undefined", i)
            x1.append(f1), x2.append(f2), S1.append(s1), S2.append(s2)
        inputs = {"image1": np.stack(x1), "image2": np.stack(x2)}
        if self._query1 is not None:
            inputs["query1"] = np.broadcast_to(self._query1, (len(x1), *self._query1.shape))
        if self.name == "sift_pointcn":
            inputs.update(self.sift_inputs(imgs1, imgs2, S1, S2))
        return inputs, S1, S2

    def sift_inputs(self, imgs1, imgs2, S1, S2):
        """SIFT + PointCN's match inputs (``sift1``, ``sift2`` ``(B, M, 2)`` in model pixels, ``sift_mask``)."""
        from fmat_jax.data.features import sift_matches, to_uint8_gray

        M = self.num_sift
        out = {k: np.zeros((len(S1), M, 2), np.float32) for k in ("sift1", "sift2")}
        out["sift_mask"] = np.zeros((len(S1), M), np.float32)
        for i, (a, b) in enumerate(zip(imgs1, imgs2)):
            p1, p2, _ = sift_matches(to_uint8_gray(np.asarray(a)), to_uint8_gray(np.asarray(b)))
            n = min(len(p1), M)
            out["sift1"][i, :n] = transform_points_np(S1[i], p1[:n])
            out["sift2"][i, :n] = transform_points_np(S2[i], p2[:n])
            out["sift_mask"][i, :n] = 1.0
        return out

    @staticmethod
    def to_original(F: np.ndarray, S1: np.ndarray, S2: np.ndarray) -> np.ndarray:
        """An F of the model input mapped to the images' pixels (``S2ᵀ F S1``), max-abs normalized."""
        return normalize_maxabs_np(S2.T @ np.asarray(F, np.float64) @ S1)

    def predict(self, img1: Any, img2: Any) -> np.ndarray:
        """F ``(3, 3)`` float64 in the pixels of ``img1`` / ``img2``, max-abs normalized."""
        return self.predict_batch([img1], [img2])[0]

    def predict_batch(self, imgs1: Sequence[Any], imgs2: Sequence[Any]) -> np.ndarray:
        """F ``(B, 3, 3)`` for a list (or stacked array) of pairs; sizes may differ between pairs."""
        if len(imgs1) != len(imgs2):
            raise ValueError(f"predict_batch: {len(imgs1)} first images but {len(imgs2)} second images")
        if len(imgs1) == 0:
            raise ValueError("predict_batch: no image pairs given")
        return np.stack([r["F"] for r in self.run_images(imgs1, imgs2)])

    def run_images(self, imgs1: Sequence[Any], imgs2: Sequence[Any]) -> list[dict[str, np.ndarray]]:
        """:meth:`run` on a list of pairs (:meth:`prepare` first), or with the options' roll search
        (``roll_search_deg > 0``) once per rotation of image 2 in ``options.roll_angles``, each pair keeping
        the rotation whose estimate has the most inlier matches (:meth:`roll_support`), mapped back to the
        images given (``F = Hᵀ F'``, ``pts2 = H⁻¹ pts2'``, ``H`` the rotation about image 2's centre,
        :func:`fmat_jax.data.examples.roll_image`); its
        result then carries ``roll_deg`` and ``roll_support`` (the inlier count) too."""
        angles = self.options.roll_angles
        if len(angles) == 1:
            inputs, S1, S2 = self.prepare(imgs1, imgs2)
            return self.run(inputs, S1, S2, imgs1, imgs2)
        best: list[tuple[int, float, dict] | None] = [None] * len(imgs1)
        for angle in angles:
            rolled = [roll_image(gray_image(b, f"img2[{i}]"), angle) for i, b in enumerate(imgs2)]
            r2 = [img for img, _ in rolled]
            inputs, S1, S2 = self.prepare(imgs1, r2)
            out = self.forward_passes(inputs, S1, S2, imgs1, r2)
            for i, (_, H) in enumerate(rolled):
                res = self.estimate(out, i, S1[i], S2[i], imgs1[i], r2[i])
                support = self.roll_support(res, S2[i])
                if best[i] is None or support > best[i][0]:  # ties keep the smaller rotation (tried first)
                    res["F"] = normalize_maxabs_np(H.T @ np.asarray(res["F"], np.float64))
                    res["pts2"] = transform_points_np(np.linalg.inv(H), res["pts2"])
                    best[i] = (support, angle, res)
        for i, (_, _, res) in enumerate(best):
            _warn_if_degenerate(i, res["weights"])
        return [{**res, "roll_deg": float(angle), "roll_support": int(support)} for support, angle, res in best]

    def roll_support(self, res: Mapping[str, np.ndarray], S2: np.ndarray) -> int:
        """How many of an estimate's weighted matches (``res``: :meth:`estimate`'s, weight > 0) are inliers of
        its F: Sampson distance (H&Z eq. 11.9) under the F head's threshold in image pixels (the refinement's
        ``subpix_threshold_px`` when it sets one, else the model's ``consensus_threshold_px`` times the resize
        of image 2, ``S2``)."""
        if self.options.refines and self.options.subpix_threshold_px > 0:
            tau = self.options.subpix_threshold_px
        else:
            tau = float(self.config.model.get("consensus_threshold_px", 2.0)) * _resize_scale(S2)
        keep = (np.asarray(res["weights"]) > 0) & np.all(np.isfinite(res["pts1"]), 1) & np.all(
            np.isfinite(res["pts2"]), 1)
        d2 = sampson_sq_np(np.asarray(res["F"], np.float64), res["pts1"][keep], res["pts2"][keep])
        return int(np.sum(d2 < tau * tau))

    @property
    def guided(self) -> bool:
        """Whether the network runs a second, epipolar-guided pass (the model's ``guide_band_px > 0``)."""
        return self.name == "e2e" and float(self.config.model.get("guide_band_px", 0.0)) > 0

    @property
    def passes(self) -> int:
        """Network passes per batch of pairs, each its own input signature (2 with the guided pass, else 1)."""
        return 2 if self.guided else 1

    def run(self, inputs: dict[str, Any], S1: Sequence[np.ndarray], S2: Sequence[np.ndarray], imgs1: Sequence[Any],
            imgs2: Sequence[Any]) -> list[dict[str, np.ndarray]]:
        """:meth:`estimate` of every pair of :meth:`prepare`'s ``inputs``: the network (and the refinement of
        the options), and when :attr:`guided` the network and the refinement again with the first estimates,
        mapped to the model input, as its ``guide_F`` (:meth:`forward_passes`)."""
        out = self.forward_passes(inputs, S1, S2, imgs1, imgs2)
        self._warn_degenerate(out)
        return [self.estimate(out, i, S1[i], S2[i], imgs1[i], imgs2[i]) for i in range(len(S1))]

    def forward_passes(self, inputs: dict[str, Any], S1: Sequence[np.ndarray], S2: Sequence[np.ndarray],
                       imgs1: Sequence[Any], imgs2: Sequence[Any]) -> dict[str, np.ndarray]:
        """The network's outputs for :meth:`prepare`'s ``inputs``: :meth:`forward`, or when :attr:`guided` the
        second pass's, guided by the first pass's estimates (with the options' refinement) mapped to the
        model input (``S2⁻ᵀ F S1⁻¹``, max-abs normalized)."""
        out = self.forward(inputs)
        if not self.guided:
            return out
        guide = []
        for i in range(len(S1)):
            F = self.estimate(out, i, S1[i], S2[i], imgs1[i], imgs2[i])["F"]
            guide.append(normalize_maxabs_np(np.linalg.inv(S2[i]).T @ F @ np.linalg.inv(S1[i])))
        return self.forward({**inputs, "guide_F": np.stack(guide).astype(np.float32)})

    def predict_with_matches(self, img1: Any, img2: Any) -> dict[str, np.ndarray]:
        """F plus the network's putative correspondences and weights, in original pixels.

        Returns ``F`` ``(3, 3)`` and, for correspondence models, ``pts1``, ``pts2`` ``(N, 2)``,
        ``weights`` ``(N,)`` (e.g. to feed a robust estimator): the weights of the F head's last
        estimate, or with sub-pixel refinement the refined ``pts2`` (of the matches with a non-zero
        network weight; the others as the network gave them) and the network's weights times the
        refinement's gate (the input of the second F head); ``effective_matches`` (float,
        :func:`effective_matches` of those weights) and ``degenerate`` (bool: fewer than
        :data:`MIN_EFFECTIVE_MATCHES`, the estimate is not meaningful; also logged).
        """
        res = self.run_images([img1], [img2])[0]
        if "weights" in res:
            res["effective_matches"] = effective_matches(res["weights"])
            res["degenerate"] = res["effective_matches"] < MIN_EFFECTIVE_MATCHES
        return res

    def estimate(self, out: Mapping[str, np.ndarray], i: int, S1: np.ndarray, S2: np.ndarray, img1: Any,
                 img2: Any) -> dict[str, np.ndarray]:
        """Pair ``i`` of a forward pass (``out``; resize maps ``S1``, ``S2`` of ``img1``, ``img2``) in
        the pixels of ``img1`` / ``img2``: ``F`` and, for correspondence models, ``pts1``, ``pts2``
        ``(N, 2)`` and ``weights`` ``(N,)`` (of the F head's last estimate); re-estimated on the
        matches refined on the images (:func:`fmat_jax.subpixel.reestimate`) when the options refine.
        """
        res = {"F": self.to_original(out["F"][i], S1, S2)}
        if "pts1" in out:
            res["pts1"] = transform_points_np(np.linalg.inv(S1), np.asarray(out["pts1"][i], np.float64))
            res["pts2"] = transform_points_np(np.linalg.inv(S2), np.asarray(out["pts2"][i], np.float64))
            res["weights"] = np.asarray(out.get("weights_final", out["weights"])[i], np.float64)
        if not self.options.refines:
            return res
        return subpixel.reestimate(gray_image(img1, f"img1[{i}]"), gray_image(img2, f"img2[{i}]"), res,
                                   np.asarray(out["weights"][i], np.float32), scale1=_resize_scale(S1),
                                   scale2=_resize_scale(S2), options=self.options, head=head_fields(self.config.model),
                                   refiner=self._refiner)

    def _warn_degenerate(self, out: dict) -> None:
        """Log the pairs of a forward pass whose estimate rests on too few effective matches."""
        if "weights" not in out:
            return
        w = np.asarray(out.get("weights_final", out["weights"]))
        for i in range(w.shape[0]):
            _warn_if_degenerate(i, w[i])


def _warn_if_degenerate(i: int, weights: Any) -> None:
    """Log pair ``i`` when its estimate rests on fewer than :data:`MIN_EFFECTIVE_MATCHES` effective weighted matches."""
    n = effective_matches(weights)
    if n < MIN_EFFECTIVE_MATCHES:
        log.warning("pair %d: the F estimate rests on %.1f effective weighted matches (fewer than %g, "
                    "the eight-point minimum): it is not meaningful", i, n, MIN_EFFECTIVE_MATCHES)


def parse_image_size(value: Any, name: str = "image_size") -> tuple[int, int]:
    """``(H, W)`` from ``(H, W)`` or ``"HxW"``, both positive multiples of 8 (the models' cell size).

    Raises:
      ValueError: anything else, naming ``name``.
    """
    try:
        if isinstance(value, str):
            h, w = (int(v) for v in value.lower().split("x"))
        else:
            h, w = (int(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected (H, W) or 'HxW', got {value!r}") from None
    if h <= 0 or w <= 0 or h % 8 or w % 8:
        raise ValueError(f"{name}: H and W must be positive multiples of 8, got {h}x{w}")
    return h, w


def load_predictor(path: str | Path, which: str = "auto", image_size: Any = None,
                   overrides: Mapping[str, Any] | InferenceOptions | None = None, profile: str | None = None
                   ) -> Predictor:
    """Restore a run, or a model shipped with the package, for inference (no optimizer state needed).

    Args:
      path: a shipped model's name (``fmat_jax.pretrained.names()``, e.g. ``"kitti"``: its card's
        ``inference`` options are the defaults, under ``overrides``), a run directory
        (``runs/<name>``), its ``checkpoints`` dir, or one step dir.
      which: ``"auto"`` (best if kept, else latest), ``"best"`` or ``"latest"``.
      image_size: run the network at this input ``(H, W)`` (or ``"HxW"``) instead of its training
        size. Only for models whose parameters do not depend on the size (E2E with the ``w8pt``
        head, SIFT+PointCN). It can help or hurt (docs/RESULTS.md measures 2×): fine-tuning at the
        new size (``train.init_from``) is the reliable way.
      overrides: fields of :data:`INFERENCE_FIELDS` to run with instead of the trained values
        (e.g. ``{"consensus_hypotheses": 512}``: the consensus F head of
        ``geometry.consensus_eight_point`` on the network's own matches and weights), the keypoint
        grid of :data:`KEYPOINT_DEFAULTS` (e.g. ``{"keypoint_stride": 4}``: four times the matches), and
        the test-time sub-pixel refinement of :data:`SUBPIX_DEFAULTS` (e.g. ``{"subpix_radius": 5}``);
        or an :class:`~fmat_jax.inference.InferenceOptions`: the whole set of options (a shipped
        model's card options are not put under it).
      profile: a named option set of a shipped model's card (``fmat_jax.pretrained.profile``, e.g.
        ``"refined"``), between the card's defaults and ``overrides`` (a dict).
    Raises:
      FileNotFoundError: the path does not exist or holds no checkpoint.
      ValueError: not a checkpoint nor a shipped model's name (the message lists the shipped ones), a
        ``profile`` its card lacks, given for a run directory or with an ``InferenceOptions``,
        its parameters do not fit the model of its config, a bad ``image_size``, or an
        ``image_size`` that the model's parameters cannot run at, bad ``overrides`` or ones the
        model cannot run (:class:`~fmat_jax.inference.InferenceOptions`).
    """
    from fmat_jax import pretrained

    if profile is not None and isinstance(overrides, InferenceOptions):
        raise ValueError(f"{path}: profile {profile!r} with a complete InferenceOptions: give the overrides as a dict")
    if isinstance(path, str) and pretrained.is_name(path):
        name = path
        path = pretrained.path(name)  # ValueError listing the shipped models
        if not isinstance(overrides, InferenceOptions):
            chosen = pretrained.profile(name, profile) if profile is not None else {}
            overrides = {**pretrained.card(name).get("inference", {}), **chosen, **dict(overrides or {})}
    elif profile is not None:
        raise ValueError(f"{path}: profile {profile!r}: profiles belong to shipped models' cards, not to run folders")
    params, meta = restore_for_inference(path, which=which)
    if "config" not in meta:
        raise ValueError(f"{path}: checkpoint metadata has no 'config'; was it written by fmat_jax.train_lib?")
    config = ml_collections.ConfigDict(meta["config"])
    if config.model.get("name") == "refiner":
        raise ValueError(f"{path}: a learned refiner of matches, not an F estimator; run it with an E2E model as "
                         f"its subpix_refiner option, e.g. load_predictor('kitti_fine', overrides="
                         f"{{'subpix_refiner': {str(path)!r}}})")
    trained = tuple(int(v) for v in config.data.image_size)
    if image_size is not None:
        size = parse_image_size(image_size)
        config.data.image_size = list(size)
    predictor = Predictor(params, config, meta.get("step"), overrides, where=f"{path}: override")
    try:
        _check_params(predictor, path)
    except ValueError as e:
        if image_size is None or tuple(predictor.image_size) == trained:
            raise
        raise ValueError(
            f"{path}: this {config.model.name} model cannot run at image_size {predictor.image_size}: its "
            f"parameters fix the input size it was trained at, {trained} (only E2E with head='w8pt' and "
            f"sift_pointcn are size-free)") from e
    return predictor


def _resize_scale(S: np.ndarray) -> float:
    """Image pixels per model-input pixel of the resize ``S`` (image → input), its area's square root."""
    return float(np.sqrt(abs(np.linalg.det(np.linalg.inv(S)[:2, :2]))))


def keypoint_grid(height: int, width: int, stride: int) -> np.ndarray:
    """The centres ``(s j + (s - 1)/2, s i + (s - 1)/2)`` of the whole ``s × s`` blocks of a
    ``height × width`` input, ``s = stride`` (a partial block at the right or bottom edge has none).

    Returns:
      ``(⌊H/s⌋ ⌊W/s⌋, 2)`` float32 ``(x, y)``, row-major; for ``s = 8`` the E2E model's own
      keypoints (its stride-8 cell centres, ``models.coords.feature_positions``).
    """
    return np.asarray(coords.feature_positions(height // stride, width // stride, stride), np.float32)


def _check_params(predictor: Predictor, path: Any) -> None:
    """Compare the restored parameter tree with the one the config's model expects."""
    from fmat_jax.models import init_params, param_shape_differences

    expected = jax.eval_shape(
        lambda: init_params(predictor.model, jax.random.PRNGKey(0), predictor.image_size,
                            num_sift=predictor.num_sift)
    )
    diff = param_shape_differences(expected, predictor.params)
    if diff:
        raise ValueError(
            f"{path}: the checkpoint's parameters do not fit the model of its config "
            f"({predictor.config.model.name}); first differences (path, shape): {diff}"
        )
