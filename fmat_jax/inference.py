"""Inference options: the settings a trained checkpoint can run with (no parameter depends on them).

    from fmat_jax.inference import InferenceOptions
    opts = InferenceOptions.parse("consensus_hypotheses=512&subpix_radius=5")
    predictor = load_predictor("runs/quickstart", overrides=opts)

Five groups, all validated here (type and range, naming the field):

* the w8pt / consensus F head's model fields (``models.w8pt_head.W8PT_HEAD_FIELDS``: reweighting,
  rank-2, the consensus head of ``geometry.consensus_eight_point``); ``None`` runs the value the
  checkpoint was trained with.
* the matcher's read-out (:data:`MATCHER_FIELDS`, E2E only): ``coarse_readout`` "expectation" (the
  soft-argmax over all cells, as trained) or "peak" (the soft-argmax over the 3×3 cells around the
  most probable one, ``models.e2e.peak_soft_argmax``), and ``cycle_check_px``: the forward-backward
  check (a match that, matched back to image 1, lands farther than this from its keypoint gets weight 0;
  0 = off), and ``guide_band_px``: epipolar-guided matching in a second pass (``predict.Predictor`` runs the
  network and the refinement once, then the network again with its coarse matches sought only within this
  many model-input pixels of the epipolar lines of the first estimate, then the refinement again; 0 = one
  pass); ``None`` runs the model's own.
* ``keypoint_stride``: where the E2E network looks for matches. 0 = its own keypoints (the centres
  of the stride-8 cells, ``H W / 64`` of them); s > 0 = a grid of every s-th pixel at
  ``(s j + (s - 1)/2, s i + (s - 1)/2)`` of the model input (``predict.keypoint_grid``), given as
  ``query1`` (s = 8 is the own grid again, s = 4 four times as many matches). Only for e2e with the
  w8pt head (the fc head's flatten fixes the count to the grid's).
* ``subpix_*``: test-time sub-pixel refinement of the matches on the images as given
  (:func:`fmat_jax.subpixel.reestimate`), off by default. ``subpix_radius > 0`` refines every
  weighted match in a (2r+1)² ZNCC patch within ±``subpix_search`` px, gates the weights by
  ZNCC > ``subpix_min_score``, and runs the F head again on the refined matches in the images'
  pixels (E2E with the w8pt head and SIFT + PointCN only). Where fewer than ``subpix_min_matches``
  weighted matches pass the gate (e.g. a blurred pair whose patches all correlate poorly) the
  network's own estimate is kept: an F from fewer than 8 matches is arbitrary, and 16 (two minimal
  sets) leaves the consensus head a choice. Images much larger than the network's input are
  refined coarse to fine: ``subpix_levels`` 2× pyramid levels first (-1: ``subpixel.pyramid_levels``
  of the resize, the coarsest level no coarser than the input; 0 for 640×480 at 384×512, 1 for
  1536×1024 at 384×512). The F head on the refined matches scores them at ``subpix_threshold_px``
  image pixels (0: the model's ``consensus_threshold_px`` times the resize, as for the unrefined
  matches). A refined F whose ``geometry.singular_value_ratio`` is under ``subpix_min_sv_ratio``
  (near rank 1: fitted to matches near one line) also falls back to the network's estimate (0: no
  such test). ``subpix_refiner`` (a refiner run folder or a shipped refiner's name, trained by
  ``train.py`` with ``model.name = "refiner"``, :mod:`fmat_jax.models.refiner`) refines with that
  learned network instead of the ZNCC search: ``subpix_radius``, ``subpix_search`` and
  ``subpix_levels`` are then unused (its window is its own ``model.search``, at the images' size),
  ``subpix_min_score`` gates its cosine score; the gate, the fallbacks and the F head are as above.

* ``roll_search_*``: a search over in-plane rotations of image 2, off by default (the matcher's
  descriptors are not rotation invariant). ``roll_search_deg > 0`` runs the whole estimate (network,
  refinement, F head) on image 2 rotated about its centre by each of :attr:`InferenceOptions.roll_angles`
  (``roll_search_deg · k / roll_search_steps`` for ``k = -steps … steps``), maps each back (``F = Hᵀ F'``,
  ``pts2 = H⁻¹ pts2'``) and keeps the one whose final weighted matches have the most inliers of its F
  (Sampson distance under the F head's threshold in image pixels; ties keep the smaller rotation):
  ``predict.Predictor.run_images``. (2 steps + 1) times the work of one estimate.

The defaults are the dataclass's; :data:`SUBPIX_DEFAULTS`, :data:`KEYPOINT_DEFAULTS`,
:data:`ROLL_SEARCH_DEFAULTS` and :data:`INFERENCE_FIELDS` are derived from it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

from fmat_jax.models import default_model_config, w8pt_head
from fmat_jax.models.e2e import COARSE_READOUTS

__all__ = ["InferenceOptions", "INFERENCE_FIELDS", "SUBPIX_DEFAULTS", "KEYPOINT_DEFAULTS", "ROLL_SEARCH_DEFAULTS",
           "MATCHER_FIELDS",
           "MODEL_FIELDS", "parse_overrides", "head_fields"]

#: the E2E matcher's fields that can change after training (no parameter depends on them)
MATCHER_FIELDS = ("coarse_readout", "cycle_check_px", "guide_band_px")
#: the model fields an option overrides: the F head's, then the matcher's
MODEL_FIELDS = w8pt_head.W8PT_HEAD_FIELDS + MATCHER_FIELDS


@dataclasses.dataclass(frozen=True)
class InferenceOptions:
    """How to run a trained network: F head and matcher fields, keypoint grid, sub-pixel refinement (module docstring).

    Construction validates every field (``ValueError`` naming the field, what it expected and what
    it found); ints given for float fields are stored as floats.
    """

    # the F head's model fields (w8pt_head.W8PT_HEAD_FIELDS); None: as trained
    reweight_iters: int | None = None
    reweight_sigma: float | None = None
    rank2: bool | None = None
    consensus_hypotheses: int | None = None
    consensus_threshold_px: float | None = None
    consensus_top: int | None = None
    consensus_refine_iters: int | None = None
    consensus_seed: int | None = None
    # the E2E matcher's coarse read-out (MATCHER_FIELDS); None: as trained
    coarse_readout: str | None = None
    cycle_check_px: float | None = None
    guide_band_px: float | None = None
    # the keypoint grid (0: the model's own keypoints)
    keypoint_stride: int = 0
    # the sub-pixel refinement (subpix_radius 0: off)
    subpix_radius: int = 0
    subpix_search: int = 3
    subpix_min_score: float = 0.7
    subpix_min_matches: int = 16
    subpix_levels: int = -1
    subpix_threshold_px: float = 0.0
    subpix_min_sv_ratio: float = 0.0
    # the learned refiner instead of the ZNCC search ("": ZNCC when subpix_radius > 0)
    subpix_refiner: str = ""
    # the search over in-plane rotations of image 2 (roll_search_deg 0: off)
    roll_search_deg: float = 0.0
    roll_search_steps: int = 1

    def __post_init__(self):
        for name, value in _validated({f.name: getattr(self, f.name) for f in dataclasses.fields(self)},
                                      "InferenceOptions").items():
            object.__setattr__(self, name, value)

    @classmethod
    def from_overrides(cls, overrides: Mapping[str, Any] | None, where: str = "overrides") -> InferenceOptions:
        """The options with ``overrides`` (field → value) set over the defaults.

        Raises:
          ValueError: a field outside :data:`INFERENCE_FIELDS` or a bad value, naming ``where``.
        """
        values = dict(overrides or {})
        for key in values:
            if key not in INFERENCE_FIELDS:
                raise ValueError(f"{where}: {key!r} cannot be changed after training; expected one of "
                                 f"{list(INFERENCE_FIELDS)}")
        return cls(**_validated(values, where))

    @classmethod
    def parse(cls, text: str, where: str = "overrides") -> InferenceOptions:
        """The options of ``"field=value&field=value"`` (values int, float or ``true`` / ``false``;
        ``subpix_refiner`` a path or name).

        Raises:
          ValueError: a malformed item, an unknown field or a bad value, naming ``where``.
        """
        return cls.from_overrides(_parse_items(text, where), where)

    def as_overrides(self) -> dict[str, Any]:
        """The fields that differ from ``InferenceOptions()`` (the model fields that are set):
        ``from_overrides(o.as_overrides()) == o``."""
        default = InferenceOptions()
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if getattr(self, f.name) != getattr(default, f.name)}

    def model_overrides(self) -> dict[str, Any]:
        """The model fields (:data:`MODEL_FIELDS`: the F head's, the matcher's read-out) that are set (not
        ``None``), to run instead of the trained values."""
        return {name: getattr(self, name) for name in MODEL_FIELDS if getattr(self, name) is not None}

    @property
    def roll_angles(self) -> tuple[float, ...]:
        """The rotations of image 2 the estimate is run with (degrees), the smallest first: ``(0.0,)`` when the
        roll search is off, else ``roll_search_deg · k / roll_search_steps`` for ``k = 0, -1, 1, …, -steps, steps``."""
        if self.roll_search_deg == 0:
            return (0.0,)
        n = self.roll_search_steps
        return (0.0,) + tuple(self.roll_search_deg * s * k / n for k in range(1, n + 1) for s in (-1, 1))

    @property
    def refines(self) -> bool:
        """Whether the matches are refined on the images (``subpix_radius > 0`` or a ``subpix_refiner``)."""
        return self.subpix_radius > 0 or bool(self.subpix_refiner)

    def check_model(self, model_cfg: Any, image_size: Sequence[int], where: str = "InferenceOptions") -> None:
        """Raise ``ValueError`` for options that the model of ``model_cfg`` at input ``image_size``
        ``(H, W)`` cannot run: a model field (F head, matcher) it does not have, refinement or a keypoint
        grid on a model without matches or the w8pt head, a keypoint stride beyond the input."""
        name, head = model_cfg.name, model_cfg.get("head", "w8pt")
        fields = default_model_config(name)
        for key in self.model_overrides():
            if key not in fields:
                raise ValueError(f"{where}: the {name} model has no field {key!r} to override")
        if self.refines and (name not in ("e2e", "sift_pointcn") or head != "w8pt"):
            raise ValueError(f"{where}: subpix_radius / subpix_refiner: refinement needs a model with matches and "
                             f"the w8pt head (e2e with head='w8pt', sift_pointcn), got {name!r} with "
                             f"head={model_cfg.get('head', None)!r}")
        if self.roll_search_deg > 0 and name not in ("e2e", "sift_pointcn"):
            raise ValueError(f"{where}: roll_search_deg: the roll search scores each rotation by the inliers of its "
                             f"matches; a {name!r} model has none (e2e and sift_pointcn have)")
        stride = self.keypoint_stride
        if stride == 0:
            return
        if name != "e2e" or head != "w8pt":
            raise ValueError(f"{where}: keypoint_stride: a keypoint grid needs the e2e model with the w8pt head (the "
                             f"fc head fixes the number of matches), got {name!r} with "
                             f"head={model_cfg.get('head', None)!r}")
        h, w = (int(v) for v in image_size)
        if stride > min(h, w):
            raise ValueError(f"{where}: keypoint_stride: {stride} leaves fewer than one keypoint per row or column "
                             f"of the {h}x{w} input; expected at most {min(h, w)}")


def head_fields(model_cfg: Any) -> dict[str, Any]:
    """The F head's fields as the model of ``model_cfg`` runs them (``w8pt_head.W8PT_HEAD_DEFAULTS`` for
    a field its saved config lacks)."""
    return {name: model_cfg.get(name, w8pt_head.W8PT_HEAD_DEFAULTS[name]) for name in w8pt_head.W8PT_HEAD_FIELDS}


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


# field -> (kind, range test, what is expected); kind "int", "float" (int or float, finite), "bool" or "str"
_SPEC: dict[str, tuple[str, Any, str]] = {
    "reweight_iters": ("int", lambda v: v >= 0, "an integer >= 0 (rounds of Sampson reweighting)"),
    "reweight_sigma": ("float", lambda v: v > 0, "a number > 0 (the reweighting kernel's scale)"),
    "rank2": ("bool", None, "true or false (the rank-2 projection inside the 8-point)"),
    "consensus_hypotheses": ("int", lambda v: v >= 0, "an integer >= 0 (0: the weighted 8-point head)"),
    "consensus_threshold_px": ("float", lambda v: v > 0, "a threshold > 0 in model-input pixels"),
    "consensus_top": ("int", lambda v: v >= 1, "an integer >= 1 (hypotheses refined)"),
    "consensus_refine_iters": ("int", lambda v: v >= 0, "an integer >= 0 (refinement rounds)"),
    "consensus_seed": ("int", lambda v: v >= 0, "an integer >= 0 (the consensus head's sampling seed)"),
    "keypoint_stride": ("int", lambda v: v >= 0, "an integer >= 0 (0: the model's own stride-8 keypoints)"),
    "subpix_radius": ("int", lambda v: v >= 0, "an integer >= 0 (0: off)"),
    "subpix_search": ("int", lambda v: v >= 1, "an integer >= 1 (pixels)"),
    "subpix_min_score": ("float", lambda v: -1.0 <= v < 1.0, "a ZNCC threshold in [-1, 1)"),
    "subpix_min_matches": ("int", lambda v: v >= 8, "an integer >= 8 (an 8-point needs 8 matches)"),
    "subpix_levels": ("int", lambda v: v >= -1, "an integer >= 0 (coarse pyramid levels) or -1 (from the resize)"),
    "subpix_threshold_px": ("float", lambda v: v >= 0, "a threshold >= 0 in image pixels (0: the model's "
                            "consensus_threshold_px times the resize)"),
    "subpix_min_sv_ratio": ("float", lambda v: 0.0 <= v < 1.0, "a singular-value ratio in [0, 1) (0: no "
                            "degeneracy test)"),
    "subpix_refiner": ("str", None, "a refiner run folder or shipped refiner name ('': the ZNCC search)"),
    "coarse_readout": ("str", lambda v: v in COARSE_READOUTS, f"one of {COARSE_READOUTS} (the E2E matcher's "
                       "coarse read-out)"),
    "cycle_check_px": ("float", lambda v: v >= 0, "a distance >= 0 in model-input pixels (0: no forward-backward "
                       "check)"),
    "guide_band_px": ("float", lambda v: v >= 0, "a distance >= 0 in model-input pixels (0: no guided second "
                      "pass)"),
    "roll_search_deg": ("float", lambda v: 0 <= v < 180, "degrees in [0, 180) (the largest rotation of image 2 "
                        "tried; 0: no roll search)"),
    "roll_search_steps": ("int", lambda v: 1 <= v <= 8, "an integer in [1, 8] (rotations tried on each side of 0)"),
}


def _validated(values: Mapping[str, Any], where: str) -> dict[str, Any]:
    """``values`` checked against ``_SPEC`` (``None`` allowed for the model fields), ints of float
    fields as floats."""
    out = {}
    for name, value in values.items():
        kind, in_range, expected = _SPEC[name]
        if value is None and name in MODEL_FIELDS:
            out[name] = None
            continue
        ok = {"int": _is_int, "float": _is_number, "bool": lambda v: isinstance(v, bool),
              "str": lambda v: isinstance(v, str)}[kind](value)
        if not ok or (in_range is not None and not in_range(value)):
            raise ValueError(f"{where}: {name}: expected {expected}, found {value!r}")
        out[name] = float(value) if kind == "float" else value
    return out


def _parse_items(text: str, where: str) -> dict[str, Any]:
    """``"field=value&..."`` → dict of int, float or bool values (the text itself for a "str" field), in the
    order given (no range checks)."""
    out: dict[str, Any] = {}
    for item in filter(None, str(text).split("&")):
        key, sep, value = item.partition("=")
        key, value = key.strip(), value.strip()
        if not sep or not key or not value:
            raise ValueError(f"{where}: expected 'field=value' items joined by '&', found {item!r}")
        if key not in INFERENCE_FIELDS:
            raise ValueError(f"{where}: {key!r} cannot be changed after training; expected one of "
                             f"{list(INFERENCE_FIELDS)}")
        if _SPEC[key][0] == "str":
            out[key] = value
            continue
        if value.lower() in ("true", "false"):
            out[key] = value.lower() == "true"
            continue
        try:
            out[key] = int(value) if value.lstrip("+-").isdigit() else float(value)
        except ValueError:
            raise ValueError(f"{where}: {key}={value!r} is not a number or true/false") from None
    return out


def parse_overrides(text: str, name: str = "overrides") -> dict[str, Any]:
    """``"field=value&field=value"`` → dict of :data:`INFERENCE_FIELDS` values (int, float, bool; str for
    ``subpix_refiner``) as written, validated as :meth:`InferenceOptions.parse` does (the dict form of the
    options, e.g. to merge over a model card's defaults).

    Raises:
      ValueError: a malformed item, a field outside :data:`INFERENCE_FIELDS`, or a bad value, naming ``name``.
    """
    out = _parse_items(text, name)
    InferenceOptions.from_overrides(out, name)
    return out


_DEFAULTS = {f.name: f.default for f in dataclasses.fields(InferenceOptions)}
#: the sub-pixel refinement's fields and defaults
SUBPIX_DEFAULTS = {k: v for k, v in _DEFAULTS.items() if k.startswith("subpix_")}
#: the keypoint grid's field and default
KEYPOINT_DEFAULTS = {"keypoint_stride": _DEFAULTS["keypoint_stride"]}
#: the roll search's fields and defaults
ROLL_SEARCH_DEFAULTS = {k: v for k, v in _DEFAULTS.items() if k.startswith("roll_search_")}
#: every field of :class:`InferenceOptions`: the model fields, the keypoint grid, the refinement, the roll search
INFERENCE_FIELDS = tuple(_DEFAULTS)
