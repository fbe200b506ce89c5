"""tools/subpix_sweep.py's settings parser: the fields map to predictor overrides that
``load_predictor`` accepts, and bad items fail with the expected form."""

from __future__ import annotations

import pytest

from conftest import load_script
from fmat_jax.inference import SUBPIX_DEFAULTS


@pytest.fixture(scope="module")
def sweep():
    return load_script("tools/subpix_sweep.py", "subpix_sweep")


def test_settings_fields(sweep):
    got = sweep.parse_settings("7:3:0.7,5:2:0.5:8,7:3:0.7:16:-1:1.5")
    assert got == [{"subpix_radius": 7, "subpix_search": 3, "subpix_min_score": 0.7},
                   {"subpix_radius": 5, "subpix_search": 2, "subpix_min_score": 0.5, "subpix_min_matches": 8},
                   {"subpix_radius": 7, "subpix_search": 3, "subpix_min_score": 0.7, "subpix_min_matches": 16,
                    "subpix_levels": -1, "subpix_threshold_px": 1.5}]
    assert all(set(d) <= set(SUBPIX_DEFAULTS) for d in got)
    assert sweep.setting_name(got[2]) == "r=7 search=3 min=0.7 n>=16 levels=-1 tau=1.5px"
    assert len(sweep.parse_settings(sweep.DEFAULT_SETTINGS)) == 9


@pytest.mark.parametrize("item", ["7:3", "7:3:x", "7:3:0.7:16:-1:1.5:9", "a:3:0.7"])
def test_bad_settings_name_the_expected_form(sweep, item):
    with pytest.raises(SystemExit, match="radius:search:min_score"):
        sweep.parse_settings(item)
