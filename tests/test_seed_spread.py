"""tools/seed_spread.py: seeded entries are grouped, ranges and win counts follow the paper
script's target rule, and bad input fails naming what is missing."""

from __future__ import annotations

import json

import pytest

from conftest import load_script


@pytest.fixture(scope="module")
def spread():
    return load_script("tools/seed_spread.py", "seed_spread")


def _agg(med, mean, ea, cov, r1, r5):
    return {"aggregate": {"M_ED_median": med, "M_ED": mean, "M_EA": ea, "EA_coverage_points": cov,
                          "recall@0.01": r1, "recall@0.05": r5}}


METHODS = {
    "sift_ransac": _agg(10.0, 1000.0, 20.0, 0.25, 0.10, 0.40),
    "net#0": _agg(1.0, 900.0, 15.0, 0.25, 0.30, 0.60),    # wins all six (coverage: a tie counts)
    "net#2": _agg(2.0, 1100.0, 14.0, 0.30, 0.35, 0.65),   # loses the mean
    "net#1": _agg(1.5, 950.0, 21.0, 0.20, 0.05, 0.65),    # loses M_EA, coverage, recall@.01
    "other#10": _agg(1.0, 1.0, 1.0, 1.0, 1.0, 1.0),
    "plain": _agg(1.0, 1.0, 1.0, 1.0, 1.0, 1.0),          # no seed: not a seeded row
}


def test_seeded_rows_grouped_by_name_seeds_ascending(spread):
    assert spread.seeded_rows(METHODS) == {"net": [(0, "net#0"), (1, "net#1"), (2, "net#2")],
                                           "other": [(10, "other#10")]}


def test_spread_lines_ranges_and_win_counts(spread):
    lines = spread.spread_lines(METHODS, ["sift_ransac"])
    net = next(line for line in lines if line.startswith("| net |"))
    cells = [c.strip() for c in net.strip("|").split("|")]
    n = spread._num
    assert cells == ["net", "3", f"{n(1.0)} – {n(2.0)}", f"{n(900.0)} – {n(1100.0)}", f"{n(14.0)} – {n(21.0)}",
                     f"{n(0.20)} – {n(0.30)}", f"{n(0.05)} – {n(0.35)}", f"{n(0.60)} – {n(0.65)}", ""]
    wins = lines[lines.index(net) + 1]
    cells = [c.strip() for c in wins.strip("|").split("|")]
    # median 3/3, mean 2/3, M_EA 2/3, coverage 2/3 (>=), recall@.01 2/3, recall@.05 3/3, all six 1/3
    assert cells[2:] == ["3/3", "2/3", "2/3", "2/3", "2/3", "3/3", "1/3"]
    assert not any(line.startswith("| plain |") for line in lines)


def test_spread_lines_bad_input(spread):
    with pytest.raises(ValueError, match="no entries named '<row>#<seed>'"):
        spread.spread_lines({"sift_ransac": METHODS["sift_ransac"]}, ["sift_ransac"])
    with pytest.raises(ValueError, match=r"baseline rows \['poselib'\] are not in the results"):
        spread.spread_lines(METHODS, ["poselib"])


def test_main_reads_results_json(spread, tmp_path, capsys):
    path = tmp_path / "results.json"
    path.write_text(json.dumps({"resolutions": {"native": {"num_pairs": 200, "methods": METHODS}}}))
    assert spread.main([str(path)]) == 0
    out = capsys.readouterr().out
    assert "[native, 200 pairs]" in out and "| … beats sift_ransac on |" in out
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    with pytest.raises(SystemExit, match="not an eval results.json"):
        spread.main([str(bad)])
    with pytest.raises(SystemExit, match="not in the results"):
        spread.main([str(path), "--baseline", "nope"])
