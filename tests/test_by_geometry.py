"""tools/by_geometry.py: pose features are right, pairs are matched to their manifest (a wrong
manifest is refused), and each third of a feature compares the two rows on its own pairs."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from conftest import load_script


@pytest.fixture(scope="module")
def geo():
    return load_script("tools/by_geometry.py", "by_geometry")


def _rz(deg):
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]


def test_pose_features(geo):
    f = geo.pose_features(_rz(30.0), [0.0, 0.0, 2.0])
    assert f["rotation"] == pytest.approx(30.0) and f["baseline"] == pytest.approx(2.0) and f["forward"] == 1.0
    f = geo.pose_features(np.eye(3), [3.0, 4.0, 0.0])
    assert f["rotation"] == 0.0 and f["baseline"] == 5.0 and f["forward"] == 0.0
    assert math.isnan(geo.pose_features(np.eye(3), [0, 0, 0])["forward"])
    with pytest.raises(ValueError, match="R: expected a 3x3 matrix"):
        geo.pose_features(np.eye(2), [0, 0, 1])


def _write(tmp_path, n=9):
    """Pairs whose rotation grows with the index; the row beats the reference on the first third
    (angles and M_ED) and loses on the last; pair 4 is a failure of the row."""
    man, row, ref = [], [], []
    for i in range(n):
        man.append({"image1": f"images/{i}_1.png", "image2": f"images/{i}_2.png", "R": _rz(float(i)),
                    "t": [1.0, 0.0, 0.1 * i]})
        label = f"images/{i}_1.png | images/{i}_2.png"
        good = i < n // 3
        failed = i == 4
        row.append({"index": i, "label": label, "failed": failed, "M_EA": None if failed else (1.0 if good else 9.0),
                    "M_ED": None if failed else (0.5 if good else 5.0)})
        ref.append({"index": i, "label": label, "failed": False, "M_EA": 5.0, "M_ED": 2.0})
    (tmp_path / "pairs.jsonl").write_text("\n".join(json.dumps(m) for m in man))
    res = {"resolutions": {"native": {"methods": {"net": {"pairs": row}, "sift_ransac": {"pairs": ref}}}}}
    (tmp_path / "results.json").write_text(json.dumps(res))
    return tmp_path / "results.json", tmp_path / "pairs.jsonl"


def test_thirds_compare_the_rows_on_their_own_pairs(geo, tmp_path):
    res, man = _write(tmp_path)
    pairs = geo.load_set(res, man, "net", "sift_ransac")
    assert len(pairs) == 9 and pairs[4]["ea"] is None and pairs[4]["ed"] == math.inf
    lines = geo.split_lines(pairs, "net", "sift_ransac")
    rot = [line for line in lines if line.startswith("| rotation |")]
    assert len(rot) == 3
    assert rot[0] == "| rotation | 0 – 2 | 3 | 3 | 1.0 vs 5.0 | 100% | 100% |"
    # the failure (pair 4) is left out of the common angles and counts as a loss on M_ED
    assert rot[1] == "| rotation | 3 – 5 | 3 | 2 | 9.0 vs 5.0 | 0% | 0% |"
    assert rot[2] == "| rotation | 6 – 8 | 3 | 3 | 9.0 vs 5.0 | 0% | 0% |"


def test_labels_are_matched_as_eval_names_them(geo, tmp_path):
    # a manifest with deeper (or absolute) image paths: eval.py's labels keep the last two parts
    res, man = _write(tmp_path)
    deep = tmp_path / "deep.jsonl"
    deep.write_text("\n".join(json.dumps({**m, "image1": f"/data/x/{m['image1']}", "image2": f"/data/x/{m['image2']}"})
                              for m in map(json.loads, man.read_text().splitlines())))
    assert len(geo.load_set(res, deep, "net", "sift_ransac")) == 9


def test_a_wrong_manifest_or_row_is_refused(geo, tmp_path):
    res, man = _write(tmp_path)
    lines = man.read_text().splitlines()
    other = tmp_path / "other.jsonl"
    other.write_text("\n".join(lines[1:] + lines[:1]))
    with pytest.raises(ValueError, match="not the manifest of these pairs"):
        geo.load_set(res, other, "net", "sift_ransac")
    short = tmp_path / "short.jsonl"
    short.write_text("\n".join(lines[:5]))
    with pytest.raises(ValueError, match=r"pair 5 is not in .*short.jsonl \(5 lines\)"):
        geo.load_set(res, short, "net", "sift_ransac")
    nopose = tmp_path / "nopose.jsonl"
    nopose.write_text("\n".join(json.dumps({k: v for k, v in json.loads(x).items() if k != "t"}) for x in lines))
    with pytest.raises(ValueError, match=r"line 1 has no t \(poses are needed\)"):
        geo.load_set(res, nopose, "net", "sift_ransac")
    with pytest.raises(ValueError, match="no row 'poselib'"):
        geo.load_set(res, man, "net", "poselib")
    with pytest.raises(ValueError, match="no resolution 'input'"):
        geo.load_set(res, man, "net", "sift_ransac", resolution="input")


def test_cli(geo, tmp_path, capsys):
    res, man = _write(tmp_path)
    assert geo.main([f"{res}={man}", "--row", "net"]) == 0
    assert "| forward |" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        geo.main([str(res), "--row", "net"])
    assert "expected results.json=pairs.jsonl" in capsys.readouterr().err
