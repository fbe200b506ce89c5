"""tools/match_quality.py: the epipolar error of a match set against a hand computation, the
counts it reports, and a bad run failing with its message."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import load_script


@pytest.fixture(scope="module")
def mq():
    return load_script("tools/match_quality.py", "match_quality")


RECTIFIED = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # x2ᵀ F x1 = y1 - y2


def test_epipolar_error_is_the_point_to_line_distance(mq):
    # rectified: the epipolar lines are horizontal, both distances are |y1 - y2|
    p1 = np.array([[10.0, 5.0], [3.0, 2.0], [0.0, 0.0]])
    p2 = np.array([[40.0, 5.0], [3.0, 4.5], [7.0, -0.25]])
    np.testing.assert_allclose(mq.epipolar_error(RECTIFIED, p1, p2), [0.0, 2.5, 0.25], atol=1e-12)
    assert np.all(mq.epipolar_error(-3.0 * RECTIFIED, p1, p2) == mq.epipolar_error(RECTIFIED, p1, p2))


def test_match_stats_counts(mq):
    rng = np.random.default_rng(0)
    p1 = rng.uniform(0, 100, (50, 2))
    dy = np.r_[np.full(20, 0.2), np.full(10, 2.0), np.full(20, 10.0)]  # 20 within 1 px, 30 within 3 px
    p2 = p1 + np.c_[rng.uniform(-5, 5, 50), dy]
    s = mq.match_stats(RECTIFIED, p1, p2)
    assert s == {"matches": 50, "within_1px": 20, "within_3px": 30, "median_error_within_1px": pytest.approx(0.2)}
    empty = mq.match_stats(RECTIFIED, np.zeros((0, 2)), np.zeros((0, 2)))
    assert empty["matches"] == 0 and np.isnan(empty["median_error_within_1px"])


def test_weight_stats_by_hand(mq):
    # rectified: the error is |y1 - y2|; weights 3 on the two correct matches, 1 on the three wrong ones
    p1 = np.array([[0.0, 0.0], [10.0, 10.0], [20.0, 20.0], [30.0, 30.0], [40.0, 40.0]])
    p2 = p1 + np.array([[3.0, 0.5], [4.0, 0.0], [0.0, 5.0], [0.0, 5.0], [0.0, 9.0]])
    w = np.array([3.0, 3.0, 1.0, 1.0, 1.0])
    # a wrong F for which y2 = y1 + 5 lies on the lines: x2ᵀ F x1 = y1 + 5 - y2
    F_wrong = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 5.0]])
    s = mq.weight_stats(RECTIFIED, F_wrong, p1, p2, w)
    assert s["weight_within_1px"] == pytest.approx(6.0 / 9.0)
    assert s["wrong_fitting_estimate"] == pytest.approx(2.0 / 3.0)  # two of the three wrong ones fit it
    assert s["median_displacement_px"] == pytest.approx(5.0)  # |(0, 5)|, the middle of 3.04, 4, 5, 5, 9
    assert np.isnan(mq.weight_stats(RECTIFIED, None, p1, p2, w)["wrong_fitting_estimate"])
    assert all(np.isnan(v) for v in mq.weight_stats(RECTIFIED, F_wrong, p1, p2, 0 * w).values())


def test_spearman_against_a_hand_ranking(mq):
    assert mq.spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert mq.spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    # ranks (0, 1, 2, 3) against (1, 0, 3, 2): 1 - 6·Σd²/(n(n²-1)) = 1 - 6·4/60 = 0.6
    assert mq.spearman([1, 2, 3, 4], [2, 1, 4, 3]) == pytest.approx(0.6)
    assert mq.spearman([1, 2, np.nan, 3, 4], [2, 1, 0, 4, 3]) == pytest.approx(0.6)  # NaN pairs dropped
    assert np.isnan(mq.spearman([1, 2], [1, 2]))


def test_bad_run_fails_with_its_message(mq, tmp_path):
    with pytest.raises(SystemExit, match="does not exist|no checkpoint"):
        mq.main(["--run", str(tmp_path / "nope")])
    with pytest.raises(SystemExit, match="--overrides"):
        mq.main(["--run", str(tmp_path), "--overrides", "pointcn_blocks=3"])
