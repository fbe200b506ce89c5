"""Inference: restore a trained run and estimate F for image pairs of any size.

    from fmat_jax.predict import load_predictor
    predictor = load_predictor("runs/quickstart")      # run dir, checkpoints dir or a step dir
    F = predictor.predict(img1, img2)                   # (3, 3) float64, pixels of img1/img2

Images may be any size, grayscale ``(H, W)`` or colour ``(H, W, 3)`` (BGR, as OpenCV reads
them), uint8 or float in ``[0, 1]``. They are converted and resized on the host exactly as in
training (``cv2.INTER_AREA`` to the model input); the network runs in one jitted function of
the fixed model input, so it compiles once whatever the image sizes are; the estimate is mapped
back to the pixels of the images given (``F = S2ᵀ F' S1``) and max-abs normalized.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from fmat_jax.checkpoint import restore_for_inference
from fmat_jax import geometry, subpixel
from fmat_jax.data.npgeom import normalize_maxabs_np, resize_matrix_np, transform_points_np
from fmat_jax.models import build_model, coords, w8pt_head
from fmat_jax.models.e2e import CELL

__all__ = ["Predictor", "load_predictor", "preprocess_image", "INFERENCE_FIELDS", "SUBPIX_DEFAULTS",
           "KEYPOINT_DEFAULTS", "keypoint_grid", "parse_overrides", "effective_matches", "MIN_EFFECTIVE_MATCHES"]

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

# test-time sub-pixel refinement of the matches on the images as given (fmat_jax.subpixel), off by
# default: ``subpix_radius > 0`` refines every weighted match in a (2r+1)² ZNCC patch within
# ±``subpix_search`` px, gates the weights by ZNCC > ``subpix_min_score``, and runs the F head again
# on the refined matches in the images' pixels (E2E with the w8pt head and SIFT + PointCN only).
# Where fewer than ``subpix_min_matches`` weighted matches pass the gate (e.g. a blurred pair whose
# patches all correlate poorly) the network's own estimate is kept: an F from fewer than 8
# matches is arbitrary, and 16 (two minimal sets) leaves the consensus head a choice
# Images much larger than the network's input are refined coarse to fine: ``subpix_levels`` 2×
# pyramid levels first (-1: ``subpixel.pyramid_levels`` of the resize, the coarsest level no coarser
# than the input; 0 for 640×480 at 384×512, 1 for 1536×1024 at 384×512). The F head on the refined
# matches scores them at ``subpix_threshold_px`` image pixels (0: the model's
# ``consensus_threshold_px`` times the resize, as for the unrefined matches). A refined F whose
# ``geometry.singular_value_ratio`` is under ``subpix_min_sv_ratio`` (near rank 1: fitted to matches
# near one line) also falls back to the network's estimate (0: no such test)
SUBPIX_DEFAULTS = {"subpix_radius": 0, "subpix_search": 3, "subpix_min_score": 0.7, "subpix_min_matches": 16,
                   "subpix_levels": -1, "subpix_threshold_px": 0.0, "subpix_min_sv_ratio": 0.0}
# where the E2E network looks for matches: ``keypoint_stride`` 0 = its own keypoints (the centres of
# the stride-8 cells, ``H W / 64`` of them); s > 0 = a grid of every s-th pixel at
# ``(s j + (s - 1)/2, s i + (s - 1)/2)`` of the model input (``keypoint_grid``), given as ``query1`` (the descriptors of
# image 1 are sampled there; s = 8 is the own grid again, s = 4 four times as many matches). Only for
# e2e with the w8pt head (the fc head's flatten fixes the count to the grid's).
KEYPOINT_DEFAULTS = {"keypoint_stride": 0}
# fields that change only parameter-free inference steps, so a trained checkpoint can be run with
# other values (``load_predictor(overrides=...)``, eval entries ``name=path?field=value``): the
# w8pt / consensus F head's model fields, the keypoint grid and the sub-pixel refinement above
INFERENCE_FIELDS = w8pt_head.W8PT_HEAD_FIELDS + tuple(KEYPOINT_DEFAULTS) + tuple(SUBPIX_DEFAULTS)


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


def _gray(img: Any, name: str) -> np.ndarray:
    """Gray float32 ``(H, W)`` in [0, 1] at the image's own size."""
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
    f = _gray(img, name)
    size = (f.shape[1], f.shape[0])
    return resize_gray(f, W, H), resize_matrix_np(size, (W, H))


class Predictor:
    """A restored model with a jitted network function; see the module docstring.

    Attributes:
      config: the run's config (``ConfigDict``).
      image_size: model input ``(H, W)``.
      step: the checkpoint step.
      overrides: the head fields set at load time (``load_predictor(overrides=...)``), else ``{}``.
    """

    def __init__(self, params: Any, config: ml_collections.ConfigDict, step: int | None = None,
                 overrides: dict[str, Any] | None = None):
        self.config = config
        self.overrides = dict(overrides or {})
        self.params = params
        self.step = step
        self.model = build_model(config.model)
        self.name = config.model.name
        self.image_size = tuple(int(v) for v in config.data.image_size)
        self.num_sift = int(config.data.num_sift)
        self._forward = jax.jit(lambda p, inputs: self.model.apply({"params": p}, inputs))
        self.subpix = {k: self.overrides.get(k, v) for k, v in SUBPIX_DEFAULTS.items()}
        _check_subpix(self.subpix, config.model)
        self._query1 = _check_keypoint_stride(self.overrides.get("keypoint_stride", KEYPOINT_DEFAULTS["keypoint_stride"]),
                                              config.model, self.image_size)
        self._refined_head = jax.jit(self._refined_head_fn, static_argnames=("width", "height", "threshold", "levels"))

    # -- the network on model-input tensors ---------------------------------------------------

    def forward(self, inputs: dict[str, Any]) -> dict[str, np.ndarray]:
        """Raw model outputs (model-input pixels) for a batch dict of model inputs."""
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
        """How many distinct input shapes the network has been compiled for (tests: no recompiles)."""
        return self._forward._cache_size()

    # -- images of any size -------------------------------------------------------------------

    def _inputs(self, imgs1: Sequence[Any], imgs2: Sequence[Any]):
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
            inputs.update(self._sift_inputs(imgs1, imgs2, S1, S2))
        return inputs, S1, S2

    def _sift_inputs(self, imgs1, imgs2, S1, S2):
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
    def _to_original(F: np.ndarray, S1: np.ndarray, S2: np.ndarray) -> np.ndarray:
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
        inputs, S1, S2 = self._inputs(imgs1, imgs2)
        out = self.forward(inputs)
        self._warn_degenerate(out)
        if self.subpix["subpix_radius"] > 0:
            return np.stack([self._refined(out, i, S1[i], S2[i], imgs1[i], imgs2[i])["F"] for i in range(len(S1))])
        return np.stack([self._to_original(out["F"][i], S1[i], S2[i]) for i in range(len(S1))])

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
        inputs, S1, S2 = self._inputs([img1], [img2])
        out = self.forward(inputs)
        self._warn_degenerate(out)
        if self.subpix["subpix_radius"] > 0:
            res = self._refined(out, 0, S1[0], S2[0], img1, img2)
        else:
            res = {"F": self._to_original(out["F"][0], S1[0], S2[0])}
            if "pts1" in out:
                res["pts1"] = transform_points_np(np.linalg.inv(S1[0]), np.asarray(out["pts1"][0], np.float64))
                res["pts2"] = transform_points_np(np.linalg.inv(S2[0]), np.asarray(out["pts2"][0], np.float64))
                res["weights"] = np.asarray(out.get("weights_final", out["weights"])[0], np.float64)
        if "weights" in res:
            res["effective_matches"] = effective_matches(res["weights"])
            res["degenerate"] = res["effective_matches"] < MIN_EFFECTIVE_MATCHES
        return res

    def _warn_degenerate(self, out: dict) -> None:
        """Log the pairs of a forward pass whose estimate rests on too few effective matches."""
        if "weights" not in out:
            return
        w = np.asarray(out.get("weights_final", out["weights"]))
        for i in range(w.shape[0]):
            n = effective_matches(w[i])
            if n < MIN_EFFECTIVE_MATCHES:
                log.warning("pair %d: the F estimate rests on %.1f effective weighted matches (fewer than %g, "
                            "the eight-point minimum): it is not meaningful", i, n, MIN_EFFECTIVE_MATCHES)

    # -- sub-pixel refinement on the images as given (SUBPIX_DEFAULTS) ------------------------
    def _refined_head_fn(self, image1, image2, pts1, pts2, weights, idx, *, width: int, height: int,
                         threshold: float, levels: int):
        """Refine matches ``idx`` (the weighted ones, padded to a bucket size), gate their weights,
        and run the F head on all ``N`` (the others keep weight 0 and their position)."""
        p2k, score, valid = subpixel.refine_matches_pyramid(
            image1, image2, pts1[idx], pts2[idx], levels=levels, radius=int(self.subpix["subpix_radius"]),
            search=int(self.subpix["subpix_search"]))
        gate = subpixel.match_gate(score, valid, float(self.subpix["subpix_min_score"]))
        pts2r = pts2.at[idx].set(jnp.where(weights[idx, None] > 0, p2k, pts2[idx]))  # padding: unmoved
        w = jnp.zeros_like(weights).at[idx].set(weights[idx] * gate)
        head = {name: self.config.model.get(name, w8pt_head.W8PT_HEAD_DEFAULTS[name]) for name in w8pt_head.W8PT_HEAD_FIELDS}
        head["consensus_threshold_px"] = threshold
        F, _ = w8pt_head.weighted_eight_point_head(pts1[None], pts2r[None], w[None], width=width, height=height, **head)
        return F[0], pts2r, w

    def _refined(self, out: dict, i: int, S1: np.ndarray, S2: np.ndarray, img1: Any, img2: Any) -> dict[str, np.ndarray]:
        """Pair ``i`` of a forward pass: matches mapped to the images' pixels, refined there
        (:func:`fmat_jax.subpixel.refine_matches`), and the F head run again on them with the
        network's (PointCN) weights times the gate; its MSAC threshold scaled by the resize (or
        ``subpix_threshold_px``), the matches refined coarse to fine where ``subpix_levels`` says. Only
        matches with a non-zero weight are refined (the others keep the network's position); with
        fewer than ``subpix_min_matches`` gated matches, or a refined F whose singular-value ratio
        is under ``subpix_min_sv_ratio``: the unrefined result (as without refinement)."""
        g1, g2 = _gray(img1, f"img1[{i}]"), _gray(img2, f"img2[{i}]")
        p1 = transform_points_np(np.linalg.inv(S1), np.asarray(out["pts1"][i], np.float64))
        p2 = transform_points_np(np.linalg.inv(S2), np.asarray(out["pts2"][i], np.float64))
        scale = _resize_scale(S2)  # image-2 px per input px
        thr = float(self.subpix["subpix_threshold_px"]) or float(self.config.model.consensus_threshold_px) * scale
        levels = int(self.subpix["subpix_levels"])
        if levels < 0:  # from the resize of the smaller-scaled image
            levels = subpixel.pyramid_levels(min(scale, _resize_scale(S1)), min_side=min(*g1.shape, *g2.shape),
                                             radius=int(self.subpix["subpix_radius"]))
        w_net = np.asarray(out["weights"][i], np.float32)
        nmin = int(self.subpix["subpix_min_matches"])
        nz = int(np.count_nonzero(w_net > 0))
        fallback = nz < nmin  # the gate cannot leave enough: skip the refinement
        if not fallback:
            # only the weighted matches are refined (a zero weight stays zero after the gate, and the
            # head ignores zero-weight matches), padded to a power of two so few sizes compile
            idx = np.argsort(-w_net, kind="stable")[:subpixel.padded_size(nz, cap=w_net.size)].astype(np.int32)
            F, p2r, w = jax.device_get(self._refined_head(
                g1, g2, np.asarray(p1, np.float32), np.asarray(p2, np.float32), w_net, idx,
                width=int(g1.shape[1]), height=int(g1.shape[0]), threshold=thr, levels=levels))
            svr = float(self.subpix["subpix_min_sv_ratio"])
            fallback = np.count_nonzero(w) < nmin or (svr > 0 and float(geometry.singular_value_ratio(
                np.asarray(F, np.float32), (g1.shape[1], g1.shape[0]), (g2.shape[1], g2.shape[0]))) < svr)
        if fallback:  # too few pass, or the refined F is near rank 1: the network's own estimate
            return {"F": self._to_original(out["F"][i], S1, S2), "pts1": p1, "pts2": p2,
                    "weights": np.asarray(out.get("weights_final", out["weights"])[i], np.float64)}
        return {"F": normalize_maxabs_np(F), "pts1": p1, "pts2": np.asarray(p2r, np.float64),
                "weights": np.asarray(w, np.float64)}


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


def _check_inference_field(key: str, where: str) -> None:
    if key not in INFERENCE_FIELDS:
        raise ValueError(f"{where}: {key!r} cannot be changed after training; expected one of {list(INFERENCE_FIELDS)}")


def parse_overrides(text: str, name: str = "overrides") -> dict[str, Any]:
    """``"field=value&field=value"`` → dict of :data:`INFERENCE_FIELDS` values (int, float or bool).

    Raises:
      ValueError: a malformed item, a field outside :data:`INFERENCE_FIELDS`, or a bad value, naming ``name``.
    """
    out: dict[str, Any] = {}
    for item in filter(None, str(text).split("&")):
        key, sep, value = item.partition("=")
        key, value = key.strip(), value.strip()
        if not sep or not key or not value:
            raise ValueError(f"{name}: expected 'field=value' items joined by '&', found {item!r}")
        _check_inference_field(key, name)
        if value.lower() in ("true", "false"):
            out[key] = value.lower() == "true"
            continue
        try:
            out[key] = int(value) if value.lstrip("+-").isdigit() else float(value)
        except ValueError:
            raise ValueError(f"{name}: {key}={value!r} is not a number or true/false") from None
    return out


def load_predictor(path: str | Path, which: str = "auto", image_size: Any = None,
                   overrides: dict[str, Any] | None = None) -> Predictor:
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
        the test-time sub-pixel refinement of :data:`SUBPIX_DEFAULTS` (e.g. ``{"subpix_radius": 5}``).
    Raises:
      FileNotFoundError: the path does not exist or holds no checkpoint.
      ValueError: not a checkpoint nor a shipped model's name (the message lists the shipped ones),
        its parameters do not fit the model of its config, a bad ``image_size``, or an
        ``image_size`` that the model's parameters cannot run at.
    """
    from fmat_jax import pretrained

    if isinstance(path, str) and pretrained.is_name(path):
        name = path
        path = pretrained.path(name)  # ValueError listing the shipped models
        overrides = {**pretrained.card(name).get("inference", {}), **dict(overrides or {})}
    params, meta = restore_for_inference(path, which=which)
    if "config" not in meta:
        raise ValueError(f"{path}: checkpoint metadata has no 'config'; was it written by fmat_jax.train_lib?")
    config = ml_collections.ConfigDict(meta["config"])
    trained = tuple(int(v) for v in config.data.image_size)
    if image_size is not None:
        size = parse_image_size(image_size)
        config.data.image_size = list(size)
    if overrides:
        from fmat_jax.models import default_model_config

        fields = default_model_config(config.model.name)
        for key, value in overrides.items():
            _check_inference_field(key, f"{path}: override")
            if key in SUBPIX_DEFAULTS or key in KEYPOINT_DEFAULTS:
                continue  # a predictor setting (Predictor.subpix, .keypoint_stride), not a model field
            if key not in fields:
                raise ValueError(f"{path}: the {config.model.name} model has no field {key!r} to override")
            config.model[key] = value
    predictor = Predictor(params, config, meta.get("step"), overrides)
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


def _check_subpix(subpix: dict[str, Any], model_cfg: Any) -> None:
    """Raise ``ValueError`` for bad :data:`SUBPIX_DEFAULTS` values, or refinement on a model without matches."""
    r, search, smin = subpix["subpix_radius"], subpix["subpix_search"], subpix["subpix_min_score"]
    nmin, levels = subpix["subpix_min_matches"], subpix["subpix_levels"]
    thr, svr = subpix["subpix_threshold_px"], subpix["subpix_min_sv_ratio"]
    if isinstance(svr, bool) or not isinstance(svr, (int, float)) or not 0.0 <= float(svr) < 1.0:
        raise ValueError(f"subpix_min_sv_ratio: expected a singular-value ratio in [0, 1) (0: no degeneracy "
                         f"test), got {svr!r}")
    if isinstance(thr, bool) or not isinstance(thr, (int, float)) or not (float(thr) >= 0 and math.isfinite(thr)):
        raise ValueError(f"subpix_threshold_px: expected a threshold >= 0 in image pixels (0: the model's "
                         f"consensus_threshold_px times the resize), got {thr!r}")
    if isinstance(levels, bool) or not isinstance(levels, int) or levels < -1:
        raise ValueError(f"subpix_levels: expected an integer >= 0 (coarse pyramid levels) or -1 (from the resize), "
                         f"got {levels!r}")
    if isinstance(nmin, bool) or not isinstance(nmin, int) or nmin < 8:
        raise ValueError(f"subpix_min_matches: expected an integer >= 8 (an 8-point needs 8 matches), got {nmin!r}")
    if isinstance(r, bool) or not isinstance(r, int) or r < 0:
        raise ValueError(f"subpix_radius: expected an integer >= 0 (0: off), got {r!r}")
    if isinstance(search, bool) or not isinstance(search, int) or search < 1:
        raise ValueError(f"subpix_search: expected an integer >= 1 (pixels), got {search!r}")
    if isinstance(smin, bool) or not isinstance(smin, (int, float)) or not -1.0 <= float(smin) < 1.0:
        raise ValueError(f"subpix_min_score: expected a ZNCC threshold in [-1, 1), got {smin!r}")
    if r > 0 and (model_cfg.name not in ("e2e", "sift_pointcn") or model_cfg.get("head", "w8pt") != "w8pt"):
        raise ValueError(f"subpix_radius: sub-pixel refinement needs a model with matches and the w8pt head "
                         f"(e2e with head='w8pt', sift_pointcn), got {model_cfg.name!r} "
                         f"with head={model_cfg.get('head', None)!r}")


def keypoint_grid(height: int, width: int, stride: int) -> np.ndarray:
    """The centres ``(s j + (s - 1)/2, s i + (s - 1)/2)`` of the whole ``s × s`` blocks of a
    ``height × width`` input, ``s = stride`` (a partial block at the right or bottom edge has none).

    Returns:
      ``(⌊H/s⌋ ⌊W/s⌋, 2)`` float32 ``(x, y)``, row-major; for ``s = 8`` the E2E model's own
      keypoints (its stride-8 cell centres, ``models.coords.feature_positions``).
    """
    return np.asarray(coords.feature_positions(height // stride, width // stride, stride), np.float32)


def _check_keypoint_stride(stride: Any, model_cfg: Any, image_size: Sequence[int]) -> np.ndarray | None:
    """Validate ``keypoint_stride``; the ``query1`` grid it asks for, or None for the model's own."""
    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 0:
        raise ValueError(f"keypoint_stride: expected an integer >= 0 (0: the model's own stride-8 keypoints), "
                         f"got {stride!r}")
    if stride == 0:
        return None
    if model_cfg.name != "e2e" or model_cfg.get("head", "w8pt") != "w8pt":
        raise ValueError(f"keypoint_stride: a keypoint grid needs the e2e model with the w8pt head (the fc head "
                         f"fixes the number of matches), got {model_cfg.name!r} with head="
                         f"{model_cfg.get('head', None)!r}")
    h, w = (int(v) for v in image_size)
    if stride > min(h, w):
        raise ValueError(f"keypoint_stride: {stride} leaves fewer than one keypoint per row or column of the "
                         f"{h}x{w} input; expected at most {min(h, w)}")
    return keypoint_grid(h, w, stride)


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
