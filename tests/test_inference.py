"""InferenceOptions (fmat_jax.inference): defaults, validation naming the field, parsing, frozen values,
the model checks."""

from __future__ import annotations

import dataclasses
import math
import re

import ml_collections
import pytest

from fmat_jax import inference, predict
from fmat_jax.inference import (
    INFERENCE_FIELDS,
    KEYPOINT_DEFAULTS,
    MATCHER_FIELDS,
    MODEL_FIELDS,
    ROLL_SEARCH_DEFAULTS,
    SUBPIX_DEFAULTS,
    InferenceOptions,
    parse_overrides,
)
from fmat_jax.models import default_model_config, w8pt_head


def test_defaults_are_the_documented_ones():
    assert SUBPIX_DEFAULTS == {"subpix_radius": 0, "subpix_search": 3, "subpix_min_score": 0.7,
                               "subpix_min_matches": 16, "subpix_levels": -1, "subpix_threshold_px": 0.0,
                               "subpix_min_sv_ratio": 0.0, "subpix_refiner": ""}
    assert KEYPOINT_DEFAULTS == {"keypoint_stride": 0}
    assert MATCHER_FIELDS == ("coarse_readout", "cycle_check_px", "guide_band_px")
    assert MODEL_FIELDS == w8pt_head.W8PT_HEAD_FIELDS + MATCHER_FIELDS
    assert ROLL_SEARCH_DEFAULTS == {"roll_search_deg": 0.0, "roll_search_steps": 1}
    assert INFERENCE_FIELDS == MODEL_FIELDS + ("keypoint_stride",) + tuple(SUBPIX_DEFAULTS) + tuple(
        ROLL_SEARCH_DEFAULTS)
    opts = InferenceOptions()
    assert {k: getattr(opts, k) for k in SUBPIX_DEFAULTS} == SUBPIX_DEFAULTS
    assert opts.keypoint_stride == 0 and not opts.refines
    assert all(getattr(opts, k) is None for k in MODEL_FIELDS)  # as trained
    assert opts.as_overrides() == {} and opts.model_overrides() == {}
    # the names predict has always exported are these
    assert (predict.SUBPIX_DEFAULTS, predict.KEYPOINT_DEFAULTS, predict.INFERENCE_FIELDS) == (
        SUBPIX_DEFAULTS, KEYPOINT_DEFAULTS, INFERENCE_FIELDS)
    assert predict.parse_overrides is parse_overrides and predict.InferenceOptions is InferenceOptions


def test_the_models_own_head_values_are_valid_options():
    """Every head field's model default passes the options' type and range test, so the two agree."""
    opts = InferenceOptions(**w8pt_head.W8PT_HEAD_DEFAULTS)
    assert opts.model_overrides() == w8pt_head.W8PT_HEAD_DEFAULTS
    for name, value in w8pt_head.W8PT_HEAD_DEFAULTS.items():
        assert type(getattr(opts, name)) is type(value), name


@pytest.mark.parametrize("field, value, expected", [
    ("subpix_radius", 2.5, "an integer >= 0"), ("subpix_radius", -1, "an integer >= 0"),
    ("subpix_radius", True, "an integer >= 0"), ("subpix_search", 0, "an integer >= 1"),
    ("subpix_min_score", 1.0, r"in \[-1, 1\)"), ("subpix_min_score", "0.5", r"in \[-1, 1\)"),
    ("subpix_min_matches", 7, "an integer >= 8"), ("subpix_levels", -2, "or -1"),
    ("subpix_threshold_px", math.nan, "a threshold >= 0"), ("subpix_threshold_px", -0.5, "a threshold >= 0"),
    ("subpix_min_sv_ratio", 1.0, r"in \[0, 1\)"), ("subpix_min_sv_ratio", False, r"in \[0, 1\)"),
    ("keypoint_stride", -4, "an integer >= 0"), ("keypoint_stride", 4.0, "an integer >= 0"),
    ("rank2", 1, "true or false"), ("consensus_hypotheses", True, "an integer >= 0"),
    ("consensus_top", 0, "an integer >= 1"), ("consensus_threshold_px", 0.0, "a threshold > 0"),
    ("consensus_threshold_px", math.inf, "a threshold > 0"), ("reweight_sigma", -0.01, "a number > 0"),
    ("reweight_iters", 1.5, "an integer >= 0"), ("consensus_seed", -1, "an integer >= 0"),
    ("coarse_readout", "argmax", r"one of \('expectation', 'peak'\)"), ("coarse_readout", 1, "one of"),
    ("cycle_check_px", -1.0, "a distance >= 0"), ("cycle_check_px", "4", "a distance >= 0"),
    ("guide_band_px", -2.0, "a distance >= 0"), ("guide_band_px", math.inf, "a distance >= 0")])
def test_bad_values_raise_naming_the_field_expected_and_found(field, value, expected):
    for make, where in ((lambda: InferenceOptions.from_overrides({field: value}, where="entry X"), "entry X"),
                        (lambda: InferenceOptions(**{field: value}), "InferenceOptions")):
        with pytest.raises(ValueError) as e:
            make()
        msg = str(e.value)
        assert msg.startswith(f"{where}: {field}: expected ") and msg.endswith(f", found {value!r}"), msg
        assert re.search(expected, msg), msg


def test_unknown_fields_raise():
    with pytest.raises(ValueError, match=r"^entry X: 'encoder_channels' cannot be changed after training; expected "
                                         r"one of \['reweight_iters'"):
        InferenceOptions.from_overrides({"encoder_channels": 3}, where="entry X")
    with pytest.raises(TypeError):
        InferenceOptions(head="fc")


def test_ints_of_float_fields_are_floats_and_values_are_kept():
    opts = InferenceOptions.from_overrides({"subpix_threshold_px": 1, "consensus_threshold_px": 2, "subpix_radius": 5,
                                            "rank2": False})
    assert type(opts.subpix_threshold_px) is float and opts.subpix_threshold_px == 1.0
    assert type(opts.consensus_threshold_px) is float and type(opts.subpix_radius) is int
    assert opts.rank2 is False and opts.refines
    assert opts.model_overrides() == {"rank2": False, "consensus_threshold_px": 2.0}


def test_the_matcher_readout_is_a_model_override():
    opts = InferenceOptions.parse("coarse_readout=peak&keypoint_stride=4", "q")
    assert opts.coarse_readout == "peak" and opts.model_overrides() == {"coarse_readout": "peak"}
    assert parse_overrides("coarse_readout=expectation") == {"coarse_readout": "expectation"}
    both = InferenceOptions.parse("cycle_check_px=4&coarse_readout=peak&guide_band_px=16", "q")
    assert both.model_overrides() == {"coarse_readout": "peak", "cycle_check_px": 4.0, "guide_band_px": 16.0}
    assert not opts.refines


def test_parse_round_trip_and_the_dict_form():
    text = ("consensus_hypotheses=512&consensus_threshold_px=2&rank2=false&keypoint_stride=4&subpix_radius=7"
            "&subpix_min_sv_ratio=0.4")
    raw = parse_overrides(text, "q")
    # the dict as written (an int stays an int: evaluation fingerprints hash it)
    assert raw == {"consensus_hypotheses": 512, "consensus_threshold_px": 2, "rank2": False, "keypoint_stride": 4,
                   "subpix_radius": 7, "subpix_min_sv_ratio": 0.4}
    assert type(raw["consensus_threshold_px"]) is int
    opts = InferenceOptions.parse(text, "q")
    assert opts == InferenceOptions.from_overrides(raw)
    assert InferenceOptions.from_overrides(opts.as_overrides()) == opts
    assert opts.as_overrides() == {**raw, "consensus_threshold_px": 2.0}
    assert InferenceOptions.parse("") == InferenceOptions() and parse_overrides("") == {}
    back = "&".join(f"{k}={str(v).lower() if isinstance(v, bool) else v}" for k, v in opts.as_overrides().items())
    assert InferenceOptions.parse(back) == opts
    with pytest.raises(ValueError, match="entry X: expected 'field=value'"):
        InferenceOptions.parse("consensus_hypotheses", "entry X")
    with pytest.raises(ValueError, match="is not a number or true/false"):
        parse_overrides("reweight_sigma=small")
    with pytest.raises(ValueError, match="q: subpix_radius: expected an integer >= 0"):
        parse_overrides("subpix_radius=-1", "q")  # values are checked too


def test_frozen_and_hashable():
    opts = InferenceOptions(subpix_radius=5)
    with pytest.raises(dataclasses.FrozenInstanceError):
        opts.subpix_radius = 3
    assert hash(opts) == hash(InferenceOptions.from_overrides({"subpix_radius": 5}))
    assert dataclasses.replace(opts, subpix_radius=0) == InferenceOptions()
    with pytest.raises(ValueError, match="subpix_search"):
        dataclasses.replace(opts, subpix_search=0)


def _model_cfg(name, **fields):
    c = default_model_config(name)
    for k, v in fields.items():
        c[k] = v
    return c


def test_check_model():
    e2e, fc = _model_cfg("e2e"), _model_cfg("e2e", head="fc")
    InferenceOptions(keypoint_stride=4, subpix_radius=3, consensus_hypotheses=64).check_model(e2e, (64, 96))
    InferenceOptions(subpix_radius=3).check_model(_model_cfg("sift_pointcn"), (64, 96))
    InferenceOptions(consensus_hypotheses=64).check_model(fc, (64, 96))  # a field it has (unused by fc)
    with pytest.raises(ValueError, match="^w: the deepf model has no field 'consensus_hypotheses' to override$"):
        InferenceOptions(consensus_hypotheses=64).check_model(_model_cfg("deepf"), (64, 96), "w")
    InferenceOptions(coarse_readout="peak").check_model(e2e, (64, 96))
    with pytest.raises(ValueError, match="^w: the sift_pointcn model has no field 'coarse_readout' to override$"):
        InferenceOptions(coarse_readout="peak").check_model(_model_cfg("sift_pointcn"), (64, 96), "w")
    with pytest.raises(ValueError, match="^w: the sift_pointcn model has no field 'guide_band_px' to override$"):
        InferenceOptions(guide_band_px=8.0).check_model(_model_cfg("sift_pointcn"), (64, 96), "w")
    with pytest.raises(ValueError, match="subpix_radius / subpix_refiner: refinement needs a model with matches"):
        InferenceOptions(subpix_radius=3).check_model(fc, (64, 96))
    with pytest.raises(ValueError, match="keypoint_stride: a keypoint grid needs the e2e model with the w8pt head"):
        InferenceOptions(keypoint_stride=4).check_model(_model_cfg("sift_pointcn"), (64, 96))
    with pytest.raises(ValueError, match="keypoint_stride: 65 leaves fewer than one keypoint.*expected at most 64"):
        InferenceOptions(keypoint_stride=65).check_model(e2e, (64, 96))


def test_roll_angles_smallest_first():
    assert InferenceOptions().roll_angles == (0.0,)
    assert InferenceOptions(roll_search_deg=0.0, roll_search_steps=3).roll_angles == (0.0,)
    assert InferenceOptions(roll_search_deg=20).roll_angles == (0.0, -20.0, 20.0)
    assert InferenceOptions(roll_search_deg=30, roll_search_steps=2).roll_angles == (0.0, -15.0, 15.0, -30.0, 30.0)
    assert InferenceOptions.parse("roll_search_deg=20&roll_search_steps=2").as_overrides() == {
        "roll_search_deg": 20.0, "roll_search_steps": 2}


@pytest.mark.parametrize("values, match", [
    ({"roll_search_deg": -1.0}, r"roll_search_deg: expected degrees in \[0, 180\)"),
    ({"roll_search_deg": 180.0}, r"roll_search_deg: expected degrees in \[0, 180\)"),
    ({"roll_search_deg": float("nan")}, "roll_search_deg"),
    ({"roll_search_steps": 0}, r"roll_search_steps: expected an integer in \[1, 8\]"),
    ({"roll_search_steps": 9}, "roll_search_steps"),
    ({"roll_search_steps": 1.5}, "roll_search_steps"),
])
def test_bad_roll_search_values_raise(values, match):
    with pytest.raises(ValueError, match=match):
        InferenceOptions.from_overrides(values, "o")


def test_roll_search_needs_a_model_with_matches():
    InferenceOptions(roll_search_deg=20).check_model(_model_cfg("e2e"), (64, 96))
    InferenceOptions(roll_search_deg=20).check_model(_model_cfg("sift_pointcn"), (64, 96))
    with pytest.raises(ValueError, match="^w: roll_search_deg: the roll search scores each rotation by the inliers"):
        InferenceOptions(roll_search_deg=20).check_model(_model_cfg("deepf"), (64, 96), "w")


def test_head_fields_fill_what_an_old_config_lacks():
    c = ml_collections.ConfigDict(_model_cfg("e2e", consensus_hypotheses=32).to_dict())
    del c["consensus_seed"]
    got = inference.head_fields(c)
    assert got == {**w8pt_head.W8PT_HEAD_DEFAULTS, "consensus_hypotheses": 32}
