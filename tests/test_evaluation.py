"""Evaluation: all rows written, GroundTruth ≈ 0, PriorF from train only, thresholds, resolutions,
failures counted, table format."""

from __future__ import annotations

import dataclasses
import json

import cv2
import jax
import numpy as np
import pytest

from conftest import make_tiny_config
from fmat_jax import baselines, evaluation
from fmat_jax.checkpoint import CheckpointStore
from fmat_jax.data.manifest import PairRecord, write_manifest
from fmat_jax.data.sources import load_splits
from fmat_jax.evaluation import prior as eval_prior
from fmat_jax.evaluation import report
from fmat_jax.evaluation.runs import RunEntry
from fmat_jax.models import build_model, init_params


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory, tiny_cache):
    """A tiny run directory as training writes it (checkpoints/ with the config in the metadata).

    The weights are the initial ones: nothing tested here depends on them, and a training run
    would double the time of this file (tests/test_predict.py covers a trained run).
    """
    c = make_tiny_config(tiny_cache)
    workdir = tmp_path_factory.mktemp("tiny_run")
    params = init_params(build_model(c.model), jax.random.PRNGKey(c.seed), tuple(c.data.image_size))
    store = CheckpointStore(workdir / "checkpoints", max_to_keep=1)
    meta = {"config": c.to_dict(), "model_name": c.model.name, "image_size": list(c.data.image_size)}
    store.save(0, {"params": params}, metadata=meta)
    store.close()
    return workdir


@pytest.fixture(scope="module")
def evaluated(tiny_run, tiny_cache):
    """One evaluation of the tiny test split (4 pairs, both resolutions, 1 pair of pictures)."""
    c = make_tiny_config(tiny_cache)
    c.eval.num_pictures = 1
    out = tiny_run / "eval_test"
    results = evaluation.evaluate(c, tiny_run, run_name="tiny", progress=False, verbose=False)
    return c, out, results


def _strict_json(path):
    def no_constant(name):
        raise ValueError(f"{path}: non-standard JSON constant {name}")

    return json.loads(path.read_text(), parse_constant=no_constant)


def test_writes_tables_json_and_pictures_with_every_row(evaluated):
    c, out, results = evaluated
    assert results["out_dir"] == str(out)
    classical = [m for m in c.eval.classical if m in baselines.available_methods()]
    expected = classical + ["tiny", "tiny+MAGSAC", "PriorF", "GroundTruth"]
    saved = _strict_json(out / "results.json")
    md = (out / "results.md").read_text()
    for resolution in ("native", "input"):
        methods = saved["resolutions"][resolution]["methods"]
        assert list(methods) == expected
        for name in expected:
            assert len(methods[name]["pairs"]) == 4  # every pair of every method is dumped
            assert (out / "pictures" / resolution / f"pair000_{name}.png").is_file()
            assert f"| {name} |" in md
        assert (out / "pictures" / resolution / "pair000_all.png").is_file()
        assert not (out / "pictures" / resolution / "pair001_all.png").exists()  # num_pictures = 1
        assert (out / f"recall_{resolution}.png").is_file()
        assert f"## Resolution: {resolution}" in md
        # synthetic GT points are exact: F_gt itself scores ~0 (the floor set by point noise)
        gt = methods["GroundTruth"]["aggregate"]
        assert gt["M_ED"] < 1e-6 and gt["failures"] == 0 and gt["EA_coverage_points"] == 1.0
        assert gt["auc@5"] == pytest.approx(1.0)
        margins = saved["resolutions"][resolution]["margins"]
        assert set(margins) == {"tiny", "tiny+MAGSAC"}
        assert margins["tiny"]["delta_M_ED_median"] == pytest.approx(
            methods["tiny"]["aggregate"]["M_ED_median"] - methods["PriorF"]["aggregate"]["M_ED_median"])
        tp = saved["resolutions"][resolution]["throughput"]["tiny"]
        assert tp["batch"] == 4 and tp["batched_ms_per_pair"] > 0
    assert "96x32" in md and "248x75 (4 pairs)" in md  # each header names its image size
    assert "Margin over PriorF" in md and saved["prior"]["choice"] in md
    # the network was compiled for one input shape during the per-pair loop, whatever the sizes
    assert saved["runs"][0]["compiled_sizes_batch1"] == 1
    assert saved["runs"][0]["name"] == "tiny" and saved["runs"][0]["step"] == 0
    # when and on what it ran, for the ms/pair columns
    import datetime

    written = datetime.datetime.strptime(saved["written_utc"], "%Y-%m-%dT%H:%M:%SZ")
    assert abs((datetime.datetime.now(datetime.UTC).replace(tzinfo=None) - written).total_seconds()) < 3600
    assert saved["machine"]["backend"] == "cpu" and saved["machine"]["devices"] == jax.device_count()
    assert isinstance(saved["machine"]["cpu"], str)


def test_every_method_is_paired_against_sift_ransac(evaluated):
    _, out, _ = evaluated
    saved = _strict_json(out / "results.json")
    md = (out / "results.md").read_text()
    for resolution in ("native", "input"):
        res = saved["resolutions"][resolution]
        paired = res["paired"]
        assert paired["reference"] == "sift_ransac"
        expected = [n for n, e in res["methods"].items()
                    if n != "sift_ransac" and e["kind"] in ("classical", "learned", "learned+magsac")]
        assert list(paired["rows"]) == expected and {"tiny", "tiny+MAGSAC"} <= set(expected)
        ref = res["methods"]["sift_ransac"]["aggregate"]
        for name, p in paired["rows"].items():
            assert p["pairs"] == 4 and p["resamples"] == 2000
            agg = res["methods"][name]["aggregate"]
            for key, col in p["columns"].items():  # the table's own values, NaN stored as null
                for mine, table in ((col["a"], agg[key]), (col["b"], ref[key])):
                    assert (mine is None) == (table is None)
                    if table is not None:
                        assert mine == pytest.approx(table, rel=1e-6, abs=1e-12)
    assert md.count("Paired against `sift_ransac` (4 pairs, 2000 bootstrap resamples") == 2


def test_prior_row_is_the_prior_of_the_train_split(evaluated):
    c, _, results = evaluated
    prior = evaluation.build_prior(c)
    np.testing.assert_allclose(results["prior"]["F"], prior.F)
    for resolution in ("native", "input"):
        for row in results["resolutions"][resolution]["methods"]["PriorF"]["pairs"]:
            np.testing.assert_allclose(row["F"], prior.at(row["size1"], row["size2"]), atol=1e-12)


def test_prior_uses_the_train_split_only(monkeypatch, tiny_cache):
    c = make_tiny_config(tiny_cache)
    splits = load_splits(c.data)
    base = evaluation.build_prior(c).F
    other_test = {**splits, "test": splits["train"][:2]}
    monkeypatch.setattr(eval_prior, "load_splits", lambda data_cfg: other_test)
    np.testing.assert_array_equal(evaluation.build_prior(c).F, base)  # test split: no influence
    other_train = {**splits, "train": splits["test"]}  # other drives, other calibration
    monkeypatch.setattr(eval_prior, "load_splits", lambda data_cfg: other_train)
    changed = evaluation.build_prior(c).F
    assert not np.allclose(changed, base, atol=1e-6)


def test_prior_candidates(tiny_cache):
    c = make_tiny_config(tiny_cache)
    splits = load_splits(c.data)
    F0 = splits["train"][0].F / np.abs(splits["train"][0].F).max()
    # candidate B only (no pose): F and -F are one geometry, so their sign-aligned mean is F
    no_pose = [dataclasses.replace(r, F=(-1) ** i * F0, K1=None, K2=None, R=None, t=None)
               for i, r in enumerate(splits["train"])]
    prior = evaluation.compute_prior(no_pose, splits["val"], 16)
    assert prior.choice == "mean_F" and prior.candidates["mean_pose"] is None
    np.testing.assert_allclose(prior.F * np.sign(np.sum(prior.F * F0)), F0, atol=1e-12)
    # candidate A: identical poses give F = K2^-T [t]x R K1^-1 of that pose
    r0 = splits["train"][0]
    same_pose = [dataclasses.replace(r, K1=r0.K1, K2=r0.K2, R=r0.R, t=r0.t * (i + 1))
                 for i, r in enumerate(splits["train"])]
    pa = evaluation.compute_prior(same_pose, splits["val"], 16).candidates["mean_pose"]
    np.testing.assert_allclose(pa * np.sign(np.sum(pa * F0)), F0, atol=1e-9)
    # the chordal mean of rotations by +a and -a about one axis is the identity
    Rp, _ = cv2.Rodrigues(np.array([0.0, 0.3, 0.0]))
    Rm, _ = cv2.Rodrigues(np.array([0.0, -0.3, 0.0]))
    np.testing.assert_allclose(evaluation.chordal_mean_rotation([Rp, Rm]), np.eye(3), atol=1e-12)


def test_recall_thresholds_are_ordered_and_match_the_pairs(evaluated):
    _, _, results = evaluated
    for res in results["resolutions"].values():
        for name, entry in res["methods"].items():
            a = entry["aggregate"]
            assert a["recall@0.01"] <= a["recall@0.02"] <= a["recall@0.05"], name
            nsgd = np.array([p["NSGD"] for p in entry["pairs"]])
            for t in (0.01, 0.02, 0.05):
                assert a[f"recall@{t:g}"] == pytest.approx(np.mean(nsgd < t)), (name, t)


def test_input_resolution_shrinks_a_fixed_F_row_in_px2(evaluated):
    _, _, results = evaluated
    native = results["resolutions"]["native"]["methods"]["PriorF"]["pairs"]
    small = results["resolutions"]["input"]["methods"]["PriorF"]["pairs"]
    # PriorF is one fixed geometry mapped into each frame, and the input-resolution points are the
    # native ones under the same affine resize S = diag(sx, sy): the input problem is the native
    # one seen through S. A point-to-line distance scales by a factor between min(sx, sy) and
    # max(sx, sy), so M_ED (px²) must scale between min² and max², here < 1 (248x75 -> 96x32).
    for a, b in zip(native, small):
        sx, sy = 96 / a["size1"][0], 32 / a["size1"][1]
        lo, hi = min(sx, sy) ** 2, max(sx, sy) ** 2
        assert lo * a["M_ED"] * (1 - 1e-6) <= b["M_ED"] <= hi * a["M_ED"] * (1 + 1e-6)
    agg_n = results["resolutions"]["native"]["methods"]["PriorF"]["aggregate"]
    agg_i = results["resolutions"]["input"]["methods"]["PriorF"]["aggregate"]
    assert agg_i["M_ED"] < agg_n["M_ED"]


def test_failures_are_counted_not_dropped(tmp_path, tiny_cache):
    c = make_tiny_config(tiny_cache)
    c.eval.classical = ("sift_8point", "sift_ransac")
    c.eval.resolutions = ("native",)
    c.eval.num_pictures = 0
    test = load_splits(c.data)["test"]
    blank1, blank2 = tmp_path / "blank1.png", tmp_path / "blank2.png"
    for p in (blank1, blank2):
        cv2.imwrite(str(p), np.zeros((75, 248), np.uint8))
    blank = PairRecord(image1=blank1, image2=blank2, F=test[0].F, K1=test[0].K1, K2=test[0].K2, R=test[0].R,
                       t=test[0].t, matches=test[0].matches)
    manifest = write_manifest(tmp_path / "pairs.jsonl", list(test) + [blank])
    results = evaluation.evaluate(c, tmp_path / "no_run", manifest=manifest, out_dir=tmp_path / "out",
                                  progress=False, verbose=False)
    assert any("No checkpoint" in n for n in results["notes"])  # no learned row, no crash
    methods = results["resolutions"]["native"]["methods"]
    assert list(methods) == ["sift_8point", "sift_ransac", "PriorF", "GroundTruth"]
    for name in ("sift_8point", "sift_ransac"):
        a, pairs = methods[name]["aggregate"], methods[name]["pairs"]
        assert a["pairs"] == 5 and a["failures"] == 1
        last = pairs[-1]
        assert last["failed"] and "matches" in last["reason"]
        assert last["NSGD"] == 1.0 and last["n_inliers"] == 0 and last["n_points"] == 16
        assert last["M_ED"] is None and last["pose_err"] is None  # NaN / inf are null in JSON
        # the failure is left out of the M_ED mean but counts as a miss in recall and coverage
        assert a["M_ED"] == pytest.approx(np.mean([p["M_ED"] for p in pairs[:4]]))
        assert a["recall@0.05"] == pytest.approx(np.mean([p["NSGD"] < 0.05 for p in pairs]))
        assert a["EA_coverage_points"] == pytest.approx(sum(p["n_inliers"] for p in pairs) / (5 * 16))
        assert a["auc@20"] <= 0.8  # 1 of 5 pose errors is infinite
    assert methods["GroundTruth"]["aggregate"]["failures"] == 0
    md = (tmp_path / "out" / "results.md").read_text()
    assert "| sift_ransac |" in md and "1/5" in md and "No checkpoint" in md


def _fake_methods(names):
    rows = [{"M_EC": 0.1, "M_ED": 2.0, "M_EA": 1.0, "n_inliers": 3, "n_points": 10, "NSGD": 0.03,
             "failed": False, "time_ms": 5.0, "pose_err": 3.0},
            {"M_EC": None, "M_ED": None, "M_EA": None, "n_inliers": 0, "n_points": 10, "NSGD": 1.0,
             "failed": True, "time_ms": 4.0, "pose_err": float("inf")}]
    kinds = {"sift_ransac": "classical", "PriorF": "prior", "GroundTruth": "groundtruth"}
    return {n: {"kind": kinds.get(n, "learned"), "aggregate": evaluation.aggregate_rows(rows)} for n in names}


def _fake_results(names):
    return {"title": "fake", "notes": [],
            "prior": {"choice": "mean_pose", "reason": "lower median M_ED on 2 val pairs",
                      "val_median_M_ED": {"mean_pose": 1.0, "mean_F": 2.0}},
            "resolutions": {"native": {"header": "images as stored: 10x10 (2 pairs)", "num_pairs": 2,
                                       "num_points": 10, "methods": _fake_methods(names)}}}


def test_unreadable_files_are_refused_before_the_run_starts(tmp_path, tiny_cache):
    c = make_tiny_config(tiny_cache)
    c.eval.classical = ("sift_8point",)
    c.eval.resolutions = ("native",)
    test = load_splits(c.data)["test"]
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 40)  # a PNG signature, then nothing
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a zip")
    bad = [dataclasses.replace(test[1], image2=broken), dataclasses.replace(test[2], matches=garbage)]
    manifest = write_manifest(tmp_path / "pairs.jsonl", [test[0], *bad, test[3]])
    out = tmp_path / "out"
    with pytest.raises(ValueError, match=r"2 file\(s\) of the pairs to evaluate cannot be read") as info:
        evaluation.evaluate(c, tmp_path / "no_run", manifest=manifest, out_dir=out, progress=False, verbose=False)
    msg = str(info.value)
    assert "pair 1 (" in msg and "image2: cannot decode image: " + str(broken) in msg
    assert "pair 2 (" in msg and "matches: " + str(garbage) + ": not an .npz file" in msg
    assert not out.exists()  # refused before anything was computed or written
    # the first pair alone is fine
    evaluation.check_pairs_readable([test[0]])


def test_table_format_and_ablation_tables():
    md = evaluation.format_tables(_fake_results(["sift_ransac", "e2e_kitti", "e2e_no_le", "PriorF", "GroundTruth"]))
    header = next(line for line in md.splitlines() if line.startswith("| method | M_EC"))
    for col in ("M_EC", "M_ED", "M_ED med", "M_EA", "M_EA med", "EA cov. (points / pairs)", "NSGD med",
                "Recall@.01", "Recall@.02", "Recall@.05", "AUC@5", "AUC@10", "AUC@20", "fail", "ms/pair"):
        assert f"| {col} |" in header, col
    assert "## Resolution: native — images as stored: 10x10" in md
    assert "| sift_ransac | 0.1000 | 2.00 | 2.00 |" in md
    assert "| 15% / 50% |" in md and "| 1/2 | 4.5 |" in md
    assert "| GroundTruth |" in md and md.split("| GroundTruth |")[1].splitlines()[0].endswith("| 1/2 | – |")
    assert "E2E vs E2E without l_e" in md and "DeepF vs DeepF + l_e" not in md
    ablation = md.split("E2E vs E2E without l_e")[1]
    assert "| e2e_kitti |" in ablation and "| e2e_no_le |" in ablation and "| sift_ransac |" not in ablation
    assert "PriorF = one constant F" in md and "`mean_pose`" in md and "never dropped" in md
    md = evaluation.format_tables(_fake_results(["sift_ransac", "e2e_kitti", "deepf", "deepf_le"]))
    assert "E2E vs E2E without l_e" not in md and "DeepF vs DeepF + l_e" in md


def test_only_checkpoint_rows_without_a_workdir(tiny_run, tiny_cache, tmp_path):
    """eval.py --only_checkpoints: the rows come from eval.checkpoints alone (how scripts/paper.py builds a table)."""
    c = make_tiny_config(tiny_cache)
    c.eval.checkpoints = ({"name": "first", "path": str(tiny_run)}, {"name": "second", "path": str(tiny_run)})
    c.eval.classical = ()
    c.eval.net_magsac = False
    c.eval.num_pictures = 0
    c.eval.resolutions = ("input",)
    results = evaluation.evaluate(c, None, out_dir=tmp_path / "out", num_pairs=2, progress=False, verbose=False)
    names = list(results["resolutions"]["input"]["methods"])
    assert names == ["first", "second", "PriorF", "GroundTruth"]
    assert not any("No checkpoint" in n for n in results["notes"])
    assert (tmp_path / "out" / "results.json").is_file()


def test_eval_cli_only_checkpoints_needs_out():
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, str(root / "eval.py"), "--config", str(root / "configs" / "tiny.py"),
                           "--only_checkpoints"], capture_output=True, text=True, cwd=root, timeout=120)
    assert proc.returncode != 0
    assert "--only_checkpoints needs --out" in proc.stderr + proc.stdout


def test_checkpoint_entries_may_name_an_input_size(tiny_run, tiny_cache):
    c = make_tiny_config(tiny_cache)
    c.eval.checkpoints = ({"name": "own", "path": str(tiny_run)},
                          {"name": "big", "path": str(tiny_run), "image_size": (64, 192)})
    runs, _ = evaluation.load_runs(c, None)
    assert [(n, p) for n, p, _ in runs] == [("own", str(tiny_run)), ("big", str(tiny_run))]
    assert runs[0].predictor.image_size == tuple(c.data.image_size) and runs[1].predictor.image_size == (64, 192)
    c.eval.checkpoints = ({"name": "odd", "path": str(tiny_run), "image_size": (60, 190)},)
    with pytest.raises(ValueError, match=r"eval.checkpoints\[0\] \('odd'\) field 'image_size': .*multiples of 8"):
        evaluation.load_runs(c, None)
    c.eval.checkpoints = (f"odd={tiny_run}@60x190",)  # the text form: the same check
    with pytest.raises(ValueError, match="multiples of 8"):
        evaluation.load_runs(c, None)


def test_checkpoint_entries_may_set_head_fields(tiny_run, tiny_cache):
    c = make_tiny_config(tiny_cache)
    c.eval.checkpoints = ({"name": "cons", "path": str(tiny_run), "image_size": (64, 192),
                           "options": {"consensus_hypotheses": 32, "consensus_threshold_px": 1.5}},)
    (name, path, pred), = evaluation.load_runs(c, None)[0]
    assert (name, path, pred.image_size) == ("cons", str(tiny_run), (64, 192))
    assert pred.model.consensus_hypotheses == 32 and pred.model.consensus_threshold_px == 1.5
    assert pred.overrides == {"consensus_hypotheses": 32, "consensus_threshold_px": 1.5}
    # the text form of the same entry loads the same run
    c.eval.checkpoints = (f"cons={tiny_run}@64x192?consensus_hypotheses=32&consensus_threshold_px=1.5",)
    (name2, path2, pred2), = evaluation.load_runs(c, None)[0]
    assert (name2, path2, pred2.image_size, pred2.overrides) == (name, path, pred.image_size, pred.overrides)
    c.eval.checkpoints = ({"name": "bad", "path": str(tiny_run), "options": {"descriptor_dim": 8}},)
    with pytest.raises(ValueError,
                       match=r"\('bad'\) field 'options': 'descriptor_dim' cannot be changed after training"):
        evaluation.load_runs(c, None)
    c.eval.checkpoints = (f"bad={tiny_run}?descriptor_dim=8",)
    with pytest.raises(ValueError,
                       match="eval.checkpoints\\[0\\] 'bad=.*'descriptor_dim' cannot be changed after training"):
        evaluation.load_runs(c, None)


def test_a_bad_entry_fails_before_any_checkpoint_loads(tiny_cache, tmp_path):
    """Every entry is checked before the first one loads: a bad last entry names itself, not a
    missing checkpoint of the first."""
    c = make_tiny_config(tiny_cache)
    c.eval.checkpoints = ({"name": "a", "path": str(tmp_path / "missing")}, {"name": "b", "paht": "x"})
    with pytest.raises(ValueError, match=r"eval.checkpoints\[1\] \('b'\): unknown field\(s\) \['paht'\]"):
        evaluation.load_runs(c, None)
    c.eval.checkpoints = ({"name": "a", "path": str(tmp_path / "missing")}, {"name": "a", "path": "quickstart"})
    with pytest.raises(ValueError, match=r"run names must be unique, found \['a'\] more than once"):
        evaluation.load_runs(c, None)
    c.eval.checkpoints = ({"name": "a", "path": str(tmp_path / "missing")},)
    with pytest.raises(FileNotFoundError):
        evaluation.load_runs(c, None)


class _SizedPredictor:
    def __init__(self, nbytes):
        self.nbytes = nbytes

    def match_bytes_per_pair(self):
        return self.nbytes


@pytest.mark.parametrize("nbytes, available, batch1_ms, memory_mb, seconds, expected", [
    (0, 32, 10.0, 4096, 60.0, 32),                 # no cap applies: the configured batch
    (0, 5, 10.0, 4096, 60.0, 5),                   # only the same-size pairs at hand
    (151 * 2 ** 20, 32, 10.0, 4096, 60.0, 27),     # 4096 MiB / 151 MiB of match logits per pair
    (151 * 2 ** 20, 32, 10.0, 100, 60.0, 1),       # one pair already exceeds the budget: still 1
    (0, 32, 1000.0, 4096, 60.0, 15),               # 60 s / (4 calls x 1 s per pair)
    (0, 32, 1000.0, 0, 0.0, 32),                   # <= 0: no cap
    (0, 32, float("nan"), 4096, 60.0, 32),         # unknown latency: no time cap
    (151 * 2 ** 20, 32, 1100.0, 4096, 60.0, 13),   # both: the smaller
])
def test_throughput_batch_size(nbytes, available, batch1_ms, memory_mb, seconds, expected):
    b = evaluation.throughput_batch_size(_SizedPredictor(nbytes), available, 32, batch1_ms, memory_mb, seconds)
    assert b == expected


def test_throughput_batch_is_capped_by_time(tiny_run, tiny_cache, tmp_path):
    """A row whose batch-1 latency would make the batched timing long is timed on a smaller stack,
    and the results say which (the default stack is all 4 same-size pairs: see the first test)."""
    c = make_tiny_config(tiny_cache)
    c.eval.checkpoints = ({"name": "tiny", "path": str(tiny_run)},)
    c.eval.classical = ()
    c.eval.net_magsac = False
    c.eval.num_pictures = 0
    c.eval.resolutions = ("input",)
    c.eval.throughput_seconds = 1e-6  # any real latency exceeds it: a stack of one pair
    results = evaluation.evaluate(c, None, out_dir=tmp_path / "out", progress=False, verbose=False)
    tp = results["resolutions"]["input"]["throughput"]["tiny"]
    assert tp["batch"] == 1 and tp["batched_ms_per_pair"] > 0


def _resume_config(tiny_run, tiny_cache):
    c = make_tiny_config(tiny_cache)
    c.eval.checkpoints = ({"name": "tiny", "path": str(tiny_run)},)
    c.eval.classical = ("sift_ransac",)
    c.eval.num_pictures = 0
    return c


def _without_times(results):
    return {res: {name: [{k: v for k, v in row.items() if k != "time_ms"} for row in m["pairs"]]
                  for name, m in r["methods"].items()} for res, r in results["resolutions"].items()}


_LEARNED_RUN = evaluation.LearnedMethod.run  # before any test patches it


def _patch_learned_run(monkeypatch, stop_at=None):
    """Patch the learned rows' ``run``: it raises ``KeyboardInterrupt`` at pair ``stop_at`` (an
    interruption) and records the index of every pair it computes, in the list returned."""
    computed = []

    def patched(self, pair):
        if pair.index == stop_at:
            raise KeyboardInterrupt
        computed.append(pair.index)
        return _LEARNED_RUN(self, pair)

    monkeypatch.setattr(evaluation.LearnedMethod, "run", patched)
    return computed


def test_interrupted_evaluation_resumes_where_it_stopped(tiny_run, tiny_cache, tmp_path, monkeypatch):
    """Nothing lost on interruption: the pairs finished before it are read back from
    partial.jsonl and only the others are computed; the result equals an uninterrupted run."""
    c = _resume_config(tiny_run, tiny_cache)
    full = evaluation.evaluate(c, None, out_dir=tmp_path / "full", progress=False, verbose=False)
    assert not (tmp_path / "full" / evaluation.PARTIAL).exists()  # removed once results.json is written
    _patch_learned_run(monkeypatch, stop_at=2)
    out = tmp_path / "resumed"
    with pytest.raises(KeyboardInterrupt):
        evaluation.evaluate(c, None, out_dir=out, progress=False, verbose=False)
    partial = out / evaluation.PARTIAL
    assert len(partial.read_text().splitlines()) == 3 and not (out / "results.json").exists()  # header, pairs 0, 1
    with partial.open("a") as f:
        f.write('{"index": 2, "sizes": {"nat')  # a line cut short by the interruption
    computed = _patch_learned_run(monkeypatch)
    resumed = evaluation.evaluate(c, None, out_dir=out, progress=False, verbose=False)
    assert sorted(set(computed)) == [2, 3]  # (pair 2 twice per resolution: the warm-up)
    assert any("Resumed: 2 of 4 pairs" in n for n in resumed["notes"])
    assert _without_times(resumed) == _without_times(full)
    for res in resumed["resolutions"]:
        assert resumed["resolutions"][res]["throughput"]["tiny"]["batch"] == 4  # the stack still has every pair
    assert not partial.exists()


def test_a_changed_evaluation_does_not_resume(tiny_run, tiny_cache, tmp_path, monkeypatch):
    c = _resume_config(tiny_run, tiny_cache)
    _patch_learned_run(monkeypatch, stop_at=2)
    with pytest.raises(KeyboardInterrupt):
        evaluation.evaluate(c, None, out_dir=tmp_path, progress=False, verbose=False)
    computed = _patch_learned_run(monkeypatch)
    c.eval.classical = ()  # other rows: another evaluation, computed from the first pair
    results = evaluation.evaluate(c, None, out_dir=tmp_path, progress=False, verbose=False)
    assert sorted(set(computed)) == [0, 1, 2, 3] and not any("Resumed" in n for n in results["notes"])
    c.eval.resume = False  # and resume = False never reads the file
    _patch_learned_run(monkeypatch, stop_at=2)
    with pytest.raises(KeyboardInterrupt):
        evaluation.evaluate(c, None, out_dir=tmp_path, progress=False, verbose=False)
    computed = _patch_learned_run(monkeypatch)
    evaluation.evaluate(c, None, out_dir=tmp_path, progress=False, verbose=False)
    assert sorted(set(computed)) == [0, 1, 2, 3]


# ----------------------------------------------------------------------------- run entries


def test_run_entry_from_a_dict_and_from_its_text_form_agree():
    text = RunEntry.parse("e2e@2x=runs/x@256x832?consensus_hypotheses=512&consensus_threshold_px=2&subpix_levels=-1")
    entry = RunEntry.from_config({"name": "e2e@2x", "path": "runs/x", "image_size": (256, 832),
                                  "options": {"consensus_hypotheses": 512, "consensus_threshold_px": 2,
                                              "subpix_levels": -1}})
    assert text == entry and entry.image_size == (256, 832) and entry.path == "runs/x"
    assert RunEntry.from_config({"name": "a", "path": "p", "image_size": "64x96"}).image_size == (64, 96)
    plain = RunEntry.from_config({"name": "a", "path": "p"})
    assert (plain.image_size, plain.options) == (None, {}) and RunEntry.parse(" a = p ") == plain
    assert RunEntry.from_config(plain) is plain
    # a path with '@' but no size keeps it; the options are a copy, not the caller's dict
    assert RunEntry.parse("a=runs/x@y").path == "runs/x@y"
    options = {"keypoint_stride": 4}
    entry = RunEntry("a", "p", options=options)
    options["keypoint_stride"] = 2
    assert entry.options == {"keypoint_stride": 4}
    with pytest.raises(dataclasses.FrozenInstanceError):
        entry.name = "b"


@pytest.mark.parametrize("value, message", [
    ({"name": "a", "path": "p", "size": (64, 96)}, r"eval.checkpoints\[3\] \('a'\): unknown field\(s\) \['size'\]"),
    ({"path": "p"}, r"eval.checkpoints\[3\]: missing field\(s\) \['name'\]"),
    ({"name": "a"}, r"\('a'\): missing field\(s\) \['path'\]"),
    ({"name": "", "path": "p"}, r"eval.checkpoints\[3\] field 'name': expected a non-empty string, found ''"),
    ({"name": "a", "path": ""}, r"\('a'\) field 'path'"),
    ({"name": "a", "path": "p", "image_size": (64, 90)}, r"\('a'\) field 'image_size': H and W must be .*64x90"),
    ({"name": "a", "path": "p", "image_size": "big"}, r"\('a'\) field 'image_size': expected \(H, W\) or 'HxW'"),
    ({"name": "a", "path": "p", "options": {"head": "fc"}}, r"\('a'\) field 'options': 'head' cannot be changed"),
    ({"name": "a", "path": "p", "options": {"keypoint_stride": "4"}},
     r"\('a'\) field 'options': keypoint_stride: expected an integer >= 0 .*found '4'"),
    ({"name": "a", "path": "p", "options": {"subpix_refiner": 3}},
     r"\('a'\) field 'options': subpix_refiner: expected a refiner run folder"),
    ({"name": "a", "path": "p", "options": "keypoint_stride=4"}, r"\('a'\) field 'options': expected a dict"),
    ({"name": "a", "path": "p", "options": {"subpix_min_score": 2.0}}, r"\('a'\) field 'options': subpix_min_score"),
    (("a", "p"), r"eval.checkpoints\[3\]: expected a dict with fields \['name', 'path', 'image_size', 'options'\]"),
    ("a", r"eval.checkpoints\[3\]: expected a dict or the text 'name=path'.*found 'a'"),
    ("name", r"found 'name' \(on the command line, one dict entry needs a trailing comma"),
    ("a=p?keypoint_stride", r"eval.checkpoints\[3\] 'a=p\?keypoint_stride': expected 'field=value' items"),
])
def test_bad_run_entries_are_refused_naming_the_entry_and_the_field(value, message):
    with pytest.raises(ValueError, match=message):
        RunEntry.from_config(value, "eval.checkpoints[3]")


def test_run_entries_of_a_config(tiny_cache):
    c = make_tiny_config(tiny_cache)
    c.eval.checkpoints = ({"name": "a", "path": "p"}, "b=q@64x96")
    assert evaluation.run_entries(c) == (RunEntry("a", "p"), RunEntry("b", "q", (64, 96)))
    c.eval.checkpoints = ({"name": "a", "path": "p"}, "a=q")
    with pytest.raises(ValueError, match=r"run names must be unique, found \['a'\] more than once"):
        evaluation.run_entries(c)


def test_the_command_line_carries_entries_as_dicts_or_text(tmp_path):
    """``--config.eval.checkpoints=`` takes a tuple of dicts (ml_collections parses it with
    ``ast.literal_eval``) and the text form; both give the same entries."""
    from absl import flags
    from ml_collections import config_flags

    from conftest import ROOT

    def parse(value):
        fv = flags.FlagValues()
        argv = ["eval.py", f"--config={ROOT / 'configs' / 'tiny.py'}", f"--config.eval.checkpoints={value}"]
        # the override flags are defined from the command line being parsed (sys.argv unless given)
        config_flags.DEFINE_config_file("config", None, flag_values=fv, lock_config=True, sys_argv=argv)
        fv(argv)
        return evaluation.run_entries(fv.config)

    as_dicts = parse("({'name': 'a', 'path': 'runs/x', 'image_size': (64, 96), 'options': {'keypoint_stride': 4}},"
                     "{'name': 'b', 'path': 'kitti'})")
    assert as_dicts == (RunEntry("a", "runs/x", (64, 96), {"keypoint_stride": 4}), RunEntry("b", "kitti"))
    assert parse("('a=runs/x@64x96?keypoint_stride=4','b=kitti')") == as_dicts
    assert parse("()") == ()


def test_every_config_declares_valid_entries_and_only_known_eval_fields():
    """``configs/base.py`` builds ``eval`` from :data:`EVAL_DEFAULTS`; a field a config adds there
    would be read by nothing, and a table config's entries must be valid before any run loads."""
    import importlib

    from conftest import ROOT

    for path in sorted((ROOT / "configs").glob("*.py")):
        if path.stem == "__init__":
            continue
        c = importlib.import_module(f"configs.{path.stem}").get_config()
        assert set(c.eval) == set(evaluation.EVAL_DEFAULTS), path.name
        entries = evaluation.run_entries(c)
        if path.stem.startswith("table_"):
            assert entries and all(isinstance(v, dict) for v in c.eval.checkpoints), path.name


# ----------------------------------------------------------------------------- report


def test_report_functions_are_pure(monkeypatch):
    """``report`` reads nothing but its arguments: no file, no clock; it leaves its input as it
    was and gives the same text for the same results."""
    import builtins
    import copy
    import time

    results = _fake_results(["sift_ransac", "e2e_kitti", "e2e_no_le", "PriorF", "GroundTruth"])
    results["resolutions"]["native"]["margins"] = report.prior_margins(results["resolutions"]["native"]["methods"],
                                                                        "PriorF")
    before = copy.deepcopy(results)
    first = report.format_tables(results)

    def refuse(*args, **kwargs):
        raise AssertionError("report did I/O or read the clock")

    for obj, name in ((builtins, "open"), (time, "time"), (time, "gmtime"), (time, "strftime"),
                      (time, "perf_counter")):
        monkeypatch.setattr(obj, name, refuse)
    assert report.format_tables(results) == first
    assert report.resolution_header("native", [((10, 10), (10, 10))] * 2, (96, 32)).startswith(
        "images as stored: 10x10 (2 pairs)")
    assert report.sizes_header([((4, 3), (4, 3)), ((4, 3), (8, 6))]) == "4x3 (1 pairs), 4x3 / 8x6 (1 pairs)"
    margins = report.prior_margins(results["resolutions"]["native"]["methods"], "PriorF")
    monkeypatch.undo()
    assert results == before
    assert set(margins) == {"e2e_kitti", "e2e_no_le"}  # the learned rows only
    assert margins["e2e_kitti"]["delta_M_ED_median"] == 0.0
