"""The models shipped in the package and the ``fmat`` command line."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from conftest import ROOT
from fmat_jax import cli, pretrained
from fmat_jax.predict import load_predictor

# the models the README and the cards promise
EXPECTED = {"quickstart", "kitti", "kitti_fine", "kitti_cross", "tum", "tum_fine", "photo", "kitti_sift_pointcn"}


def _pair(tmp_path, h=120, w=160):
    """A small textured pair: image 2 is image 1 shifted right by 6 px (a pure x-translation)."""
    rng = np.random.default_rng(0)
    img = cv2.resize(rng.uniform(0, 255, (h // 4, w // 4 + 4)).astype(np.float32), (w + 16, h),
                     interpolation=cv2.INTER_CUBIC)
    img = np.clip(img, 0, 255).astype(np.uint8)
    a, b = img[:, 8:8 + w], img[:, 2:2 + w]
    pa, pb = tmp_path / "a.png", tmp_path / "b.png"
    cv2.imwrite(str(pa), a)
    cv2.imwrite(str(pb), b)
    return pa, pb


def test_names_cards_and_sizes():
    names = pretrained.names()
    assert EXPECTED <= set(names), f"shipped models {names}, expected at least {sorted(EXPECTED)}"
    total = 0
    for n in names:
        c = pretrained.card(n)
        for key in ("summary", "training_data", "license", "recipe", "commands", "input_size", "size_bytes"):
            assert key in c, f"{n}: card has no {key!r}"
        assert c["size_bytes"] == pretrained.size_bytes(n)
        assert (pretrained.ROOT / n / "README.md").is_file()
        total += c["size_bytes"]
    assert total < 40e6
    assert "non-commercial" in pretrained.card("kitti")["license"].lower()


def test_unknown_name_lists_the_known_ones():
    with pytest.raises(ValueError, match="unknown pretrained model 'nope'.*quickstart"):
        load_predictor("nope")
    with pytest.raises(ValueError, match="shipped models"):
        pretrained.path("../kitti")


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_every_shipped_model_runs(name, tmp_path):
    p = load_predictor(name)
    c = pretrained.card(name)
    assert list(p.image_size) == list(c["input_size"]) and p.config.model.name in c["model"]
    a, b = _pair(tmp_path)
    F = p.predict(cv2.imread(str(a), 0), cv2.imread(str(b), 0))
    assert F.shape == (3, 3) and np.all(np.isfinite(F)) and np.isclose(np.max(np.abs(F)), 1.0)
    s = np.linalg.svd(F, compute_uv=False)
    assert s[2] < 1e-6 * s[0]  # rank 2


def test_cli_text_json_and_draw(tmp_path):
    a, b = _pair(tmp_path)
    out = tmp_path / "lines.png"
    r = subprocess.run([sys.executable, "-m", "fmat_jax.cli", "estimate", str(a), str(b), "--model", "quickstart",
                        "--draw", str(out)], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "F (x2^T F x1 = 0" in r.stdout and "weighted matches:" in r.stdout and "time:" in r.stdout
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] > 50
    j = subprocess.run([sys.executable, "-m", "fmat_jax.cli", "estimate", str(a), str(b), "--json"],
                       capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert j.returncode == 0, j.stderr
    rec = json.loads(j.stdout)
    F = np.asarray(rec["F"])
    assert F.shape == (3, 3) and rec["weighted_matches"] >= 0 and rec["time_ms"] > 0


def test_cli_reports_the_roll_search_choice(tmp_path, capsys):
    a, b = _pair(tmp_path)
    assert cli.main(["estimate", str(a), str(b), "--json", "--overrides", "roll_search_deg=20"]) == 0
    rec = json.loads(capsys.readouterr().out)
    assert rec["roll_deg"] in (0.0, -20.0, 20.0) and np.asarray(rec["F"]).shape == (3, 3)
    assert cli.main(["estimate", str(a), str(b)]) == 0
    assert "roll search" not in capsys.readouterr().out  # off unless asked for


def test_cli_errors_exit_2(tmp_path, capsys):
    a, _ = _pair(tmp_path)
    assert cli.main(["estimate", str(a), str(tmp_path / "missing.png")]) == 2
    assert "missing.png: no such image file" in capsys.readouterr().err
    (tmp_path / "bad.png").write_bytes(b"not an image")
    assert cli.main(["estimate", str(a), str(tmp_path / "bad.png")]) == 2
    assert "bad.png: cannot read as an image" in capsys.readouterr().err
    assert cli.main(["estimate", str(a), str(a), "--model", "nope"]) == 2
    assert "unknown pretrained model 'nope'" in capsys.readouterr().err
    assert cli.main(["estimate", str(a)]) == 2
    assert cli.main(["estimate", str(a), str(a), "--model", "tum_fine", "--profile", "nope"]) == 2
    assert "tum_fine: no profile 'nope' in its card" in capsys.readouterr().err
    assert cli.main(["estimate", "--pairs", str(tmp_path / "none.txt"), "--out", str(tmp_path / "o.jsonl")]) == 2
    assert "none.txt: no such pair list" in capsys.readouterr().err


def test_cli_pairs_resumable_and_bad_pairs_skipped(tmp_path, capsys):
    a, b = _pair(tmp_path)
    lst = tmp_path / "pairs.txt"
    lst.write_text(f"# a list\n{a.name} {b.name}\n{b.name} missing.png\n{a.name} {a.name}\n")
    out = tmp_path / "res.jsonl"
    assert cli.main(["estimate", "--pairs", str(lst), "--out", str(out), "--quiet"]) == 1  # one bad pair
    err = capsys.readouterr().err
    assert f"skipped {lst}:3:" in err and "missing.png" in err
    recs = [json.loads(x) for x in out.read_text().splitlines()]
    assert len(recs) == 3 and sum("error" in r for r in recs) == 1
    ok = [r for r in recs if "error" not in r]
    assert all(np.asarray(r["F"]).shape == (3, 3) for r in ok)
    # identical images: an estimate is returned, with a warning when too few matches are weighted
    same = [r for r in ok if r["image1"] == r["image2"]][0]
    assert ("warning" in same) == (same["weighted_matches"] < cli.MIN_WEIGHTED_MATCHES
                                   or same["effective_matches"] < cli.MIN_WEIGHTED_MATCHES)
    # a rerun does only what is missing (the failed pair is retried, the others kept)
    before = [r for r in recs if "error" not in r]
    assert cli.main(["estimate", "--pairs", str(lst), "--out", str(out), "--quiet"]) == 1
    assert "2 of 3 pairs already done; 1 to go" in capsys.readouterr().err
    again = [json.loads(x) for x in out.read_text().splitlines()]
    assert again[:2] == before and len(again) == 3 and "error" in again[2]
    lst.write_text(f"{a.name}\n")
    assert cli.main(["estimate", "--pairs", str(lst), "--out", str(out)]) == 2
    assert f"{lst}:1: expected two image paths" in capsys.readouterr().err


def test_card_profiles_are_valid_options_of_shipped_refiners():
    from fmat_jax.inference import InferenceOptions

    seen = 0
    for n in pretrained.names():
        c = pretrained.card(n)
        for which, opts in c.get("profiles", {}).items():
            o = InferenceOptions.from_overrides({**c.get("inference", {}), **opts}, f"{n}: {which}")
            assert o.subpix_refiner == "" or o.subpix_refiner in pretrained.names()
            assert pretrained.profile(n, which) == opts
            seen += 1
    assert seen >= 4  # kitti_fine, kitti_cross: refined; tum_fine: refined, refined_roll


def test_the_tables_refiner_rows_run_the_cards_profiles():
    """The evaluation tables' refiner rows (configs/table_*_real.py) and the cards' profiles are one setting."""
    from configs import table_kitti_real, table_tum_real

    assert pretrained.profile("kitti_fine", "refined") == pretrained.profile("kitti_cross", "refined") == \
        table_kitti_real.REFINER
    assert pretrained.profile("tum_fine", "refined") == table_tum_real.REFINER
    rows = {e["name"]: e for e in table_tum_real.get_config().eval.checkpoints}
    roll = rows["e2e_tum_real_fine_kp4+cons+refiner+roll"]
    assert pretrained.profile("tum_fine", "refined_roll") == dict(roll["options"])


def test_profile_runs_between_the_card_defaults_and_the_overrides(tmp_path):
    p = load_predictor("tum_fine", profile="refined_roll")
    card = pretrained.card("tum_fine")
    assert p.options.keypoint_stride == card["inference"]["keypoint_stride"]  # the card's default, kept
    assert p.options.subpix_refiner == "tum_refiner" and p.options.roll_search_deg == 20.0
    q = load_predictor("tum_fine", profile="refined_roll", overrides={"roll_search_deg": 10})
    assert q.options.roll_search_deg == 10.0 and q.options.subpix_refiner == "tum_refiner"
    with pytest.raises(ValueError,
                       match=r"tum_fine: no profile 'nope' in its card \(its profiles: refined, refined_roll\)"):
        load_predictor("tum_fine", profile="nope")
    with pytest.raises(ValueError, match="quickstart: no profile 'refined' in its card \\(its profiles: none\\)"):
        load_predictor("quickstart", profile="refined")
    with pytest.raises(ValueError, match="profiles belong to shipped models' cards, not to run folders"):
        load_predictor(str(pretrained.path("tum_fine")), profile="refined")
    from fmat_jax.inference import InferenceOptions

    with pytest.raises(ValueError, match="give the overrides as a dict"):
        load_predictor("tum_fine", profile="refined", overrides=InferenceOptions())


def test_cli_models_lists_cards(capsys):
    assert cli.main(["models"]) == 0
    text = capsys.readouterr().out
    for n in EXPECTED:
        assert n in text
    assert "profiles (--profile): refined, refined_roll" in text
    assert cli.main(["models", "--json"]) == 0
    cards = json.loads(capsys.readouterr().out)
    assert EXPECTED <= set(cards) and all("summary" in c for c in cards.values())


# ----------------------------------------------------------------------------- export and by-kind scripts


def test_export_model_writes_a_loadable_model_with_its_card(tmp_path, tiny_cache, monkeypatch, capsys):
    import jax

    from conftest import load_script, make_tiny_config
    from fmat_jax.checkpoint import CheckpointStore
    from fmat_jax.models import build_model, init_params

    c = make_tiny_config(tiny_cache)
    run = tmp_path / "run"
    params = init_params(build_model(c.model), jax.random.PRNGKey(0), tuple(c.data.image_size))
    store = CheckpointStore(run / "checkpoints", max_to_keep=1)
    store.save(3, {"params": params}, metrics={"val/M_ED_median": 1.5}, metadata={"config": c.to_dict()})
    store.close()
    card = tmp_path / "card.json"
    card.write_text(json.dumps({"summary": "a tiny model", "training_data": "tiny", "license": "Apache-2.0",
                                "recipe": "configs/tiny.py", "commands": ["python train.py --config configs/tiny.py"],
                                "inference": {"consensus_hypotheses": 16}}))
    results = tmp_path / "results.json"
    agg = {"M_ED_median": 2.0, "M_ED": 3.0, "recall@0.01": 0.25, "ms_per_pair": 12.0}
    results.write_text(json.dumps({"written_utc": "2026-01-01T00:00:00Z", "machine": {"cpu": "cpu"},
                                   "data": {"num_pairs": 4},
                                   "resolutions": {"native": {"methods": {"tiny": {"aggregate": agg}}}}}))
    root = tmp_path / "pretrained"
    root.mkdir()
    monkeypatch.setattr(pretrained, "ROOT", root)
    export = load_script("scripts/export_model.py", "export_model")
    monkeypatch.setattr(export, "pretrained", pretrained)
    assert export.main([str(run), "tinymodel", "--card", str(card), "--results", f"tiny_test={results}:tiny",
                        "--results_command", "tiny_test=python eval.py ..."]) == 0
    assert pretrained.names() == ["tinymodel"]
    got = pretrained.card("tinymodel")
    assert got["step"] == 3 and got["input_size"] == list(c.data.image_size) and got["size_bytes"] > 0
    assert got["results"]["tiny_test"]["rows"]["tiny"]["native"]["M_ED_median"] == 2.0
    assert got["results"]["tiny_test"]["command"] == "python eval.py ..."
    assert "a tiny model" in (root / "tinymodel" / "README.md").read_text()
    p = load_predictor("tinymodel")  # the card's inference options are the defaults
    assert p.config.model.consensus_hypotheses == 16
    for a, b in zip(jax.tree.leaves(p.params), jax.tree.leaves(params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert load_predictor("tinymodel", overrides={"consensus_hypotheses": 0}).config.model.consensus_hypotheses == 0
    # errors: no card for a new export, a bad name, a row that is not in the results
    assert export.main([str(run), "other"]) == 2
    assert export.main([str(run), "bad/name", "--card", str(card)]) == 2
    assert export.main(["tinymodel", "--results", f"t={results}:nope"]) == 2
    assert "no row 'nope'" in capsys.readouterr().err
    # a card's profiles must be valid options over its defaults
    card.write_text(json.dumps({**json.loads(card.read_text()), "profiles": {"fast": {"consensus_top": 0}}}))
    assert export.main([str(run), "tinymodel", "--card", str(card)]) == 2
    assert "profile 'fast': consensus_top: expected an integer >= 1" in capsys.readouterr().err
    card.write_text(json.dumps({**json.loads(card.read_text()), "profiles": {"fast": {"consensus_top": 2}}}))
    assert export.main([str(run), "tinymodel", "--card", str(card)]) == 0
    assert load_predictor("tinymodel", profile="fast").config.model.consensus_top == 2
    assert "`fast`: `{\"consensus_top\": 2}`" in (root / "tinymodel" / "README.md").read_text()


def test_by_kind_splits_the_table(tmp_path, capsys):
    from conftest import load_script

    by_kind = load_script("scripts/by_kind.py", "by_kind")
    kinds = ["temporal", "cross", "temporal", "stereo"]
    lines = [{"image1": f"a{i}.png", "image2": f"b{i}.png", "kind": k} for i, k in enumerate(kinds)]
    manifest = tmp_path / "m.jsonl"
    manifest.write_text("".join(json.dumps(x) + "\n" for x in lines))

    def row(i, ed):
        return {"index": i, "M_ED": ed, "M_EA": 1.0, "n_inliers": 10, "n_points": 40, "NSGD": ed / 100,
                "failed": False}

    methods = {"net": {"pairs": [row(i, e) for i, e in enumerate([0.5, 4.0, 1.5, 9.0])]},
               "sift_ransac": {"pairs": [row(i, e) for i, e in enumerate([1.0, 1.0, 1.0, 1.0])]}}
    res = tmp_path / "results.json"
    res.write_text(json.dumps({"resolutions": {"native": {"methods": methods}}}))
    assert by_kind.main([str(res), str(manifest), "--exclude", "stereo", "--resamples", "50"]) == 0
    out = capsys.readouterr().out
    temporal = out.split("kind = temporal")[1].split("###")[0]
    assert "| net | 2 | 1 |" in temporal  # median of 0.5 and 1.5
    assert "kind = all but stereo" in out and "| net | 3 | 1.5 |" in out
    bad = tmp_path / "short.jsonl"
    bad.write_text(json.dumps(lines[0]) + "\n")
    assert by_kind.main([str(res), str(bad)]) == 2
    assert "not in" in capsys.readouterr().err


def test_degenerate_input_is_flagged(tmp_path, caplog):
    import logging

    from fmat_jax.predict import MIN_EFFECTIVE_MATCHES, effective_matches

    assert effective_matches(np.ones(20)) == pytest.approx(20.0)
    assert effective_matches(np.r_[np.ones(3), np.zeros(50)]) == pytest.approx(3.0)
    assert effective_matches(np.r_[1.0, np.full(99, 1e-3)]) < 2.0  # one match carries the weight
    assert effective_matches(np.zeros(5)) == 0.0
    p = load_predictor("quickstart")
    a, b = _pair(tmp_path)
    img = cv2.imread(str(a), 0)
    with caplog.at_level(logging.WARNING, logger="fmat_jax.predict"):
        black = p.predict_with_matches(np.zeros_like(img), np.zeros_like(img))
    assert "img1[0] is constant" in caplog.text and "identical" in caplog.text
    assert black["degenerate"] == (black["effective_matches"] < MIN_EFFECTIVE_MATCHES)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="fmat_jax.predict"):
        good = p.predict_with_matches(img, cv2.imread(str(b), 0))
    assert "constant" not in caplog.text and "identical" not in caplog.text
    assert good["effective_matches"] > MIN_EFFECTIVE_MATCHES and not good["degenerate"]


def test_draw_pair_draws_any_pair_of_a_results_file(tmp_path, capsys):
    from conftest import load_script
    from fmat_jax.data import render
    from fmat_jax.data.manifest import pair_label, read_manifest

    draw = load_script("scripts/draw_pair.py", "draw_pair")
    manifest = render.render_set("kitti_odometry_cross", 3, 0, tmp_path / "set", texture_split="val",
                                 image_scale=0.2, progress=False, max_points=60, num_queries=20)
    recs = read_manifest(manifest)
    rng = np.random.default_rng(0)

    def row(i, F, ed):
        return {"index": i, "label": pair_label(recs[i].image1, recs[i].image2), "F": np.asarray(F).tolist(),
                "M_ED": ed, "failed": False}

    noisy = [r.F + 0.05 * rng.standard_normal((3, 3)) for r in recs]
    methods = {"good": {"pairs": [row(i, r.F, 0.01) for i, r in enumerate(recs)]},
               "bad": {"pairs": [row(i, noisy[i], ed) for i, ed in enumerate([3.0, 40.0, 1.0])]},
               "GroundTruth": {"pairs": [row(i, r.F, 0.0) for i, r in enumerate(recs)]}}
    res = tmp_path / "results.json"
    res.write_text(json.dumps({"resolutions": {"native": {"methods": methods}}}))
    out = tmp_path / "fig" / "worst.png"
    assert draw.main([str(res), str(manifest), "--worst", "bad", "--out", str(out)]) == 0
    assert "pair 1: good, bad" in capsys.readouterr().out  # the largest M_ED; GroundTruth left out
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] > 200 and img.std() > 10
    assert draw.main([str(res), str(manifest), "--pair", "2", "--rows", "bad", "--out", str(out)]) == 0
    # errors name what is wrong: an unknown row, a pair the manifest lacks, the wrong manifest
    assert draw.main([str(res), str(manifest), "--pair", "0", "--rows", "nope", "--out", str(out)]) == 2
    assert "no row 'nope'" in capsys.readouterr().err
    assert draw.main([str(res), str(manifest), "--out", str(out)]) == 2
    assert "--pair" in capsys.readouterr().err
    other = tmp_path / "other.jsonl"
    lines = manifest.read_text().splitlines()
    other.write_text("\n".join([lines[1], lines[0], lines[2]]) + "\n")
    for x in ("images", "matches"):
        (tmp_path / x).symlink_to(tmp_path / "set" / x)
    assert draw.main([str(res), str(other), "--pair", "0", "--out", str(out)]) == 2
    assert "not the manifest" in capsys.readouterr().err
