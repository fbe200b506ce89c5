"""fmat_jax.compare: the paired bootstrap reproduces the table's statistics on the full set, is
antisymmetric and deterministic, separates coverage from angle, and refuses mismatched input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import load_script
from fmat_jax import compare, evaluation


def _rows(seed: int, n: int = 60, fail_every: int = 7, scale: float = 1.0):
    """Pair rows as eval.py writes them: some failures (NaN metrics, NSGD 1), some pairs without an
    EA-inlier (M_EA None), heavy-tailed M_ED."""
    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n):
        failed = fail_every > 0 and i % fail_every == 3
        n_in = int(rng.integers(0, 6))
        rows.append({
            "index": i, "failed": failed, "time_ms": 1.0, "n_points": 40,
            "M_EC": math.nan if failed else float(rng.random()),
            "M_ED": math.nan if failed else float(scale * rng.lognormal(1.0, 2.0)),
            "M_EA": None if failed or n_in == 0 else float(rng.uniform(0, 60)),
            "n_inliers": 0 if failed else n_in,
            "NSGD": 1.0 if failed else float(rng.uniform(0, 0.12)),
        })
    return rows


def test_full_set_statistics_are_the_tables():
    for seed in range(3):
        rows = _rows(seed)
        t = compare.table_stats(compare.per_pair(rows), np.arange(len(rows))[None])
        agg = evaluation.aggregate_rows(rows)
        for key, _ in compare.COLUMNS:
            np.testing.assert_allclose(t[key][0], agg[key], rtol=1e-6, err_msg=key)


def test_paired_values_are_the_tables_and_intervals_bracket_them():
    a, b = _rows(0), _rows(1)
    p = compare.paired_bootstrap(a, b, num_resamples=500)
    agg_a, agg_b = evaluation.aggregate_rows(a), evaluation.aggregate_rows(b)
    assert p["pairs"] == 60 and p["resamples"] == 500
    for key, how in compare.COLUMNS:
        c = p["columns"][key]
        assert c["rule"] == how
        np.testing.assert_allclose([c["a"], c["b"]], [agg_a[key], agg_b[key]], rtol=1e-6)
        assert c["delta"] == pytest.approx(c["a"] - c["b"])
        assert c["low"] <= c["high"] and 0.0 <= c["p_win"] <= 1.0


def test_same_method_ties_everywhere():
    a = _rows(0)
    p = compare.paired_bootstrap(a, a, num_resamples=200)
    for key, how in compare.COLUMNS:
        c = p["columns"][key]
        assert c["delta"] == 0 and c["low"] == 0 and c["high"] == 0
        # a tie is a win only under "at least as high"
        assert c["p_win"] == (1.0 if how == "higher_eq" else 0.0)
    assert p["common_M_EA"]["delta"] == 0 and p["common_M_EA"]["a_lower_pairs"] == 0


def test_swapping_the_rows_negates_and_complements():
    a, b = _rows(0, fail_every=0), _rows(1, fail_every=0)
    ab = compare.paired_bootstrap(a, b, num_resamples=300, seed=5)
    ba = compare.paired_bootstrap(b, a, num_resamples=300, seed=5)
    for key in ("M_ED_median", "M_ED", "M_EA"):  # continuous: no ties, P(a wins) + P(b wins) = 1
        x, y = ab["columns"][key], ba["columns"][key]
        assert x["delta"] == pytest.approx(-y["delta"])
        assert x["low"] == pytest.approx(-y["high"]) and x["high"] == pytest.approx(-y["low"])
        assert x["p_win"] + y["p_win"] == pytest.approx(1.0)
    assert ab["common_M_EA"]["p_lower"] + ba["common_M_EA"]["p_lower"] == pytest.approx(1.0)


def test_a_uniformly_better_row_wins_every_resample():
    b = _rows(2)
    a = [dict(r, M_ED=r["M_ED"] / 10, NSGD=r["NSGD"] / 10 if not r["failed"] else 1.0) for r in b]
    p = compare.paired_bootstrap(a, b, num_resamples=300)
    for key in ("M_ED_median", "M_ED"):
        assert p["columns"][key]["p_win"] == 1.0 and p["columns"][key]["high"] < 0


def test_deterministic_in_its_seed():
    a, b = _rows(0), _rows(1)
    p1 = compare.paired_bootstrap(a, b, num_resamples=200, seed=3)
    assert compare.paired_bootstrap(a, b, num_resamples=200, seed=3) == p1
    p2 = compare.paired_bootstrap(a, b, num_resamples=200, seed=4)
    assert p2["columns"]["M_ED"]["low"] != p1["columns"]["M_ED"]["low"]
    assert p2["columns"]["M_ED"]["delta"] == p1["columns"]["M_ED"]["delta"]  # the table's own values


def test_chunked_resampling_is_the_same_resampling(monkeypatch):
    # a bound on the memory, not a change of result: chunks draw the same stream of pair indexes
    a, b = _rows(0), _rows(1)
    whole = compare.paired_bootstrap(a, b, num_resamples=300, seed=2)
    monkeypatch.setattr(compare, "_CHUNK_ELEMENTS", 60 * 7)  # 7 resamples of 60 pairs per chunk
    assert compare.paired_bootstrap(a, b, num_resamples=300, seed=2) == whole


def test_common_pair_angle_separates_coverage_from_angle():
    # b covers pairs 0-1 only; a covers 0-3, with a lower angle on 0-1 but very large ones on 2-3:
    # a's table M_EA is worse, on the pairs both cover it is better
    base = {"failed": False, "n_points": 40, "M_ED": 1.0, "NSGD": 0.01}
    a = [dict(base, index=i, M_EA=v, n_inliers=5) for i, v in enumerate([1.0, 2.0, 50.0, 70.0])]
    b = [dict(base, index=i, M_EA=v, n_inliers=5 if v is not None else 0)
         for i, v in enumerate([3.0, 4.0, None, None])]
    p = compare.paired_bootstrap(a, b, num_resamples=100)
    assert p["columns"]["M_EA"]["a"] == pytest.approx(30.75) and p["columns"]["M_EA"]["b"] == pytest.approx(3.5)
    cm = p["common_M_EA"]
    assert cm["pairs"] == 2 and cm["a"] == pytest.approx(1.5) and cm["b"] == pytest.approx(3.5)
    assert cm["delta"] == pytest.approx(-2.0) and cm["a_lower_pairs"] == 2 and cm["p_lower"] == 1.0
    assert cm["low"] == pytest.approx(-2.0) and cm["high"] == pytest.approx(-2.0)


def test_no_common_pair():
    base = {"failed": False, "n_points": 40, "M_ED": 1.0, "NSGD": 0.01}
    a = [dict(base, index=0, M_EA=1.0, n_inliers=3), dict(base, index=1, M_EA=None, n_inliers=0)]
    b = [dict(base, index=0, M_EA=None, n_inliers=0), dict(base, index=1, M_EA=2.0, n_inliers=3)]
    cm = compare.paired_bootstrap(a, b, num_resamples=50)["common_M_EA"]
    assert cm["pairs"] == 0 and math.isnan(cm["delta"])


def test_bad_input_is_refused_with_a_clear_message():
    a, b = _rows(0), _rows(1, n=59)
    with pytest.raises(ValueError, match="not on the same pairs"):
        compare.paired_bootstrap(a, b, names=("net", "sift"))
    shifted = [dict(r, index=r["index"] + 1) for r in _rows(1)]
    with pytest.raises(ValueError, match="not on the same pairs"):
        compare.paired_bootstrap(a, shifted)
    broken = [dict(r) for r in a]
    del broken[5]["NSGD"]
    with pytest.raises(ValueError, match=r"net: pair row 5 has no NSGD"):
        compare.paired_bootstrap(broken, a, names=("net", "sift"))
    with pytest.raises(ValueError, match="no pair rows"):
        compare.paired_bootstrap([], a)
    with pytest.raises(ValueError, match="num_resamples"):
        compare.paired_bootstrap(a, a, num_resamples=0)
    with pytest.raises(ValueError, match="level"):
        compare.paired_bootstrap(a, a, level=1.5)
    with pytest.raises(ValueError, match="columns: unknown"):
        compare.paired_bootstrap(a, a, columns=(("M_EC", "lower"),))
    with pytest.raises(ValueError, match=r"idx: expected shape \(B, P\)"):
        compare.table_stats(compare.per_pair(a), np.arange(3))


def test_pair_order_does_not_matter():
    a, b = _rows(0), _rows(1)
    p = compare.paired_bootstrap(a[::-1], b, num_resamples=100)
    q = compare.paired_bootstrap(a, b[::-1], num_resamples=100)
    assert p == q


def _table(rows_by_name):
    kinds = {"sift_ransac": "classical", "net": "learned", "net+MAGSAC": "learned+magsac",
             "PriorF": "prior", "GroundTruth": "groundtruth"}
    return {"methods": {n: {"kind": kinds[n], "pairs": r} for n, r in rows_by_name.items()}}


def test_compare_results_rows_and_format():
    res = _table({"sift_ransac": _rows(0), "net": _rows(1), "net+MAGSAC": _rows(2), "PriorF": _rows(3),
                  "GroundTruth": _rows(4)})
    paired = compare.compare_results(res, "sift_ransac", num_resamples=100)
    assert list(paired) == ["net", "net+MAGSAC"]  # not the reference, the prior or the GT row
    assert compare.compare_results(res, "poselib") == {}
    with pytest.raises(ValueError, match=r"rows \['nope'\] are not in the table"):
        compare.compare_results(res, "sift_ransac", rows=["nope"])
    lines = compare.format_paired(paired, "sift_ransac")
    assert lines[0].startswith("Paired against `sift_ransac` (60 pairs, 100 bootstrap resamples")
    assert lines[2].count("|") == len(compare.COLUMNS) + 3 and lines[4].startswith("| net |")
    assert lines[5].startswith("| net+MAGSAC |") and len(lines) == 6
    assert compare.format_paired({}, "sift_ransac") == []


def test_format_survives_json_nulls():
    # results.json stores NaN as null: the formatter must read it back
    paired = compare.compare_results(_table({"sift_ransac": _rows(0), "net": _rows(1)}), "sift_ransac",
                                     num_resamples=20)
    paired["net"]["columns"]["M_EA"].update(a=None, delta=None, low=None, high=None, p_win=None)
    line = compare.format_paired(paired, "sift_ransac")[-1]
    assert "– [–, –] –" in line


@pytest.mark.parametrize("p, text", [(0.0, "0%"), (0.001, "<1%"), (0.5, "50%"), (0.996, ">99%"), (1.0, "100%")])
def test_near_certainty_is_not_rounded_to_certainty(p, text):
    assert compare._pct(p) == text


def test_script_pairs_every_file_and_names_bad_input(tmp_path, capsys):
    import json

    def write(path, res):
        for m in res["methods"].values():  # as results.json stores them: NaN as null
            m["pairs"] = [{k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in r.items()}
                          for r in m["pairs"]]
        path.write_text(json.dumps({"resolutions": {"native": res}}, allow_nan=False))

    good = tmp_path / "results.json"
    write(good, _table({"sift_ransac": _rows(0), "net": _rows(1), "net+MAGSAC": _rows(2)}))
    main = load_script("scripts/compare.py", "compare_script").main
    assert main([str(good), "--rows", "net", "--resamples", "50", "--json", str(tmp_path / "p.json")]) == 0
    out = capsys.readouterr().out
    assert f"## {good} (native)" in out and "| net |" in out and "| net+MAGSAC |" not in out
    saved = json.loads((tmp_path / "p.json").read_text())
    assert list(saved[f"{good}:native"]) == ["net"] and saved[f"{good}:native"]["net"]["resamples"] == 50
    assert main([str(good), "--rows", "net*", "--resamples", "20"]) == 0  # a pattern: both net rows
    out = capsys.readouterr().out
    assert "| net |" in out and "| net+MAGSAC |" in out
    other = tmp_path / "other.json"
    write(other, _table({"sift_ransac": _rows(5), "net": _rows(6)}))
    assert main([str(good), str(other), "--pool", "--rows", "net", "--resamples", "20",
                 "--json", str(tmp_path / "p.json")]) == 0
    out = capsys.readouterr().out
    assert "## pooled over 2 files (native)" in out and "Paired against `sift_ransac` (120 pairs" in out
    pool = json.loads((tmp_path / "p.json").read_text())["pooled over 2 files:native"]["net"]
    both = evaluation.aggregate_rows(_rows(1) + [dict(r, index=r["index"] + 10**7) for r in _rows(6)])
    assert pool["columns"]["M_ED_median"]["a"] == pytest.approx(both["M_ED_median"])
    for argv, message in (([str(tmp_path / "none.json")], "not a results.json"),
                          ([str(good), "--resolution", "input"], "no resolution 'input'"),
                          ([str(good), "--reference", "poselib"], "no row 'poselib' to compare against"),
                          ([str(good), "--rows", "nope"], "rows ['nope'] are not in the table")):
        with pytest.raises(SystemExit):
            main(argv)
        assert message in capsys.readouterr().err
