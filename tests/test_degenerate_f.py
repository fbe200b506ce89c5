"""tools/degenerate_f.py: the singular-value ratio in [-1, 1]² coordinates against a float64
hand computation, rank-1 matrices at 0, and the per-method lines."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import load_script


@pytest.fixture(scope="module")
def deg():
    return load_script("tools/degenerate_f.py", "degenerate_f")


def _T(W, H):  # x_n = (2x + 1)/W - 1
    return np.array([[2 / W, 0, 1 / W - 1], [0, 2 / H, 1 / H - 1], [0, 0, 1.0]])


def test_singular_ratio_matches_a_hand_computation(deg):
    rng = np.random.default_rng(1)
    U, _, Vt = np.linalg.svd(rng.normal(size=(3, 3)))
    Fn = U @ np.diag([1.0, 0.4, 0.0]) @ Vt  # rank 2, σ₂/σ₁ = 0.4 in normalized coordinates
    F = _T(320, 240).T @ Fn @ _T(640, 480)  # image 1: 640x480, image 2: 320x240
    assert deg.singular_ratio(F, (640, 480), (320, 240)) == pytest.approx(0.4, rel=1e-4)
    assert deg.singular_ratio(-5.0 * F, (640, 480), (320, 240)) == pytest.approx(0.4, rel=1e-4)
    rank1 = np.outer([0.0, 0.0, 1.0], [0.0, 0.0061, -1.0])  # the near-flat pairs' kind of estimate
    assert deg.singular_ratio(rank1, (640, 480), (640, 480)) < 1e-6
    assert np.isnan(deg.singular_ratio(np.zeros((3, 3)), (640, 480), (640, 480)))


def test_ratio_lines_lists_the_lowest_pairs(deg):
    good = (_T(64, 48).T @ np.diag([1.0, 0.9, 0.0]) @ _T(64, 48)).tolist()
    bad = np.outer([0.0, 0.0, 1.0], [0.0, 0.1, -1.0]).tolist()

    def pair(i, F, med):
        return {"index": i, "F": F, "size1": [64, 48], "size2": [64, 48], "M_ED": med}

    methods = {"net": {"pairs": [pair(0, good, 1.0), pair(1, bad, 1e9), pair(2, None, None)]},
               "empty": {"pairs": []}}
    lines = deg.ratio_lines(methods, lowest=2)
    assert len(lines) == 3 and lines[2].startswith("| net | 0.45 | 1: 0 (1e+09), 0: 0.9 (1) |")


def test_fallback_lines_take_the_network_on_degenerate_pairs(deg):
    """``--fallback``: pairs under the threshold take NET's metrics (seed by seed for ``#`` rows)."""
    good = (_T(64, 48).T @ np.diag([1.0, 0.9, 0.0]) @ _T(64, 48)).tolist()
    bad = np.outer([0.0, 0.0, 1.0], [0.0, 0.1, -1.0]).tolist()

    def pair(i, F, med):
        return {"index": i, "F": F, "size1": [64, 48], "size2": [64, 48], "M_ED": med, "M_EC": 0.0, "M_EA": 1.0,
                "n_inliers": 1, "n_points": 2, "NSGD": 0.001, "failed": False, "reason": "", "time_ms": 1.0,
                "label": str(i), "pose_err": None, "pose_err_R": None, "pose_err_t": None}

    methods = {"sub#0": {"pairs": [pair(0, good, 1.0), pair(1, bad, 1e9)]},
               "net#0": {"pairs": [pair(0, good, 5.0), pair(1, good, 7.0)]}}
    rows, n = deg.with_fallback(methods["sub#0"], methods["net#0"], 0.5)
    assert n == 1 and [r["M_ED"] for r in rows] == [1.0, 7.0]
    lines = deg.fallback_lines(methods, "sub=net", [0.5])
    cells = [[c.strip() for c in line.strip("|").split("|")] for line in lines[2:]]
    assert [c[:4] for c in cells] == [["sub#0", "0", "0", "5e+08"], ["sub#0", "0.5", "1", "4"]]  # M_ED median
    with pytest.raises(ValueError, match="expected ROW=NET"):
        deg.fallback_lines(methods, "sub", [0.5])
    with pytest.raises(ValueError, match="not in the results"):
        deg.fallback_lines(methods, "sub=nope", [0.5])
