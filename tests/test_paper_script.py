"""scripts/paper.py: the commands it would run are valid, and its target checks are right."""

from __future__ import annotations

import importlib.util
import json
import shlex
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from configs import paper as paper_configs
from configs.paper import common

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def paper():
    spec = importlib.util.spec_from_file_location("paper_script", ROOT / "scripts" / "paper.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["paper_script"] = mod
    spec.loader.exec_module(mod)
    return mod


def _command_config(argv: list[str]):
    """The config ``train.py``'s ``--config`` flag builds from a command line's flags (ml_collections)."""
    from absl import flags
    from ml_collections import config_flags

    values, argv = flags.FlagValues(), ["train.py", *argv]
    config_flags.DEFINE_config_file("config", None, "config file", flag_values=values, lock_config=True,
                                    sys_argv=argv)
    values(argv)
    return values.config


def _printed_train_commands(paper, capsys, tmp_path, monkeypatch) -> list[list[str]]:
    """Every table's ``train.py`` command as ``scripts/paper.py all --train_only --dry_run`` prints it."""
    monkeypatch.setattr(paper, "ROOT", tmp_path)  # nothing trained there: every row's command
    assert paper.main(["all", "--train_only", "--dry_run"]) == 0
    return [shlex.split(line[2:]) for line in capsys.readouterr().out.splitlines() if " train.py " in line]


def test_every_row_config_is_the_printed_command_and_trains(paper, capsys, tmp_path, monkeypatch):
    """``configs/paper/<table>.py``'s ``get_config(row)`` is the config the printed ``train.py``
    command trains (a misspelt or mistyped override fails here, not after hours of other runs),
    loads as ``--config=configs/paper/<table>.py:<row>``, and passes ``train_lib.check_config``."""
    from fmat_jax import train_lib

    commands = _printed_train_commands(paper, capsys, tmp_path, monkeypatch)
    assert len(commands) == sum(len(t.steps) for t in paper.TABLES.values())
    monkeypatch.chdir(ROOT)  # the commands name config files relative to the repository
    for cmd in commands:
        _, table, row = cmd[3].removeprefix("--workdir=").rsplit("/", 2)
        flags = [a for a in cmd[2:] if not a.startswith("--workdir=")]
        cfg = paper_configs.tables()[table].get_config(row)
        assert _command_config(flags).to_dict() == cfg.to_dict(), (table, row)
        assert _command_config([f"--config=configs/paper/{table}.py:{row}"]).to_dict() == cfg.to_dict()
        train_lib.check_config(cfg, num_devices=1)


def test_a_bad_row_or_override_is_refused_with_the_table_file():
    table = paper_configs.tables()["stereo"]
    with pytest.raises(ValueError, match=r"configs/paper/stereo.py: 'e2e_w8pt\+cons' is not a trained row"):
        table.get_config("e2e_w8pt+cons")
    with pytest.raises(KeyError, match="optim.lerning_rate: 'lerning_rate' is not a field of config.optim"):
        common.set_field(table.get_config("e2e"), "optim.lerning_rate", 1e-3)
    with pytest.raises(ValueError, match=r"configs/paper/x.py: row 'e2e_w8pt_ft9x' is neither a base row"):
        common.Table("x", {}, {"e2e_w8pt": 800, "e2e_w8pt_ft9x": 10})


def test_dry_run_prints_train_and_eval_commands(paper, capsys):
    assert paper.main(["stereo", "--dry_run"]) == 0
    out = capsys.readouterr().out
    for row, steps in paper.TABLES["stereo"].steps.items():
        if not paper._done(ROOT / paper.run_dir("stereo", row), steps):
            assert f"--workdir=runs/paper/stereo/{row}" in out
    assert "eval.py --config=configs/quickstart.py --only_checkpoints" in out or "evaluated already" in out


def test_rows_trains_only_what_the_rows_need(paper, capsys, monkeypatch, tmp_path):
    # a test-time row needs its source; a fine-tune row needs its whole chain, in training order
    tum = paper.TABLES["tum"]
    assert tum.rows_needed(["e2e_w8pt_long_ft2x+cons"]) == ["e2e_w8pt", "e2e_w8pt_long", "e2e_w8pt_long_ft2x"]
    assert tum.rows_needed(["e2e_w8pt_native_cons_low", "deepf"]) == [
        "e2e_w8pt", "e2e_w8pt_long", "e2e_w8pt_long_ft2x", "e2e_w8pt_long_ft2x_cons", "e2e_w8pt_native_cons_low",
        "deepf"]
    with pytest.raises(ValueError, match=r"\['e2e_w8pt_ft3x'\] not rows of table 'tum'"):
        tum.rows_needed(["e2e_w8pt_ft3x"])
    monkeypatch.setattr(paper, "ROOT", tmp_path)  # no run is trained or evaluated there
    assert paper.main(["tum", "--rows", "e2e_w8pt+cons,deepf", "--dry_run"]) == 0
    out = capsys.readouterr().out
    trained = [line.split("--workdir=")[1].split()[0] for line in out.splitlines() if " train.py " in line]
    assert trained == ["runs/paper/tum/e2e_w8pt", "runs/paper/tum/deepf"]
    (evaluation,) = [line for line in out.splitlines() if " eval.py " in line]
    assert "--out=runs/paper/tum/eval_rows" in evaluation and "eval.classical" not in evaluation
    assert ('{"name": "e2e_w8pt+cons", "path": "runs/paper/tum/e2e_w8pt", "options": {"consensus_hypotheses": 512'
            in evaluation)
    assert '{"name": "deepf", "path": "runs/paper/tum/deepf"}' in evaluation and '"name": "e2e_w8pt",' not in evaluation
    for bad in (["tum", "--rows", "e2e_w8pt_ft3x"], ["tum", "report", "--rows", "e2e"], ["tum", "--rows", ","]):
        with pytest.raises(SystemExit):
            paper.main([*bad, "--dry_run"])
        assert "--rows" in capsys.readouterr().err
    # a second test set: the same training commands, the evaluation on data.seed=1 into its own folder
    assert paper.main(["tum", "--rows", "e2e_w8pt+cons,deepf", "--test_seed", "1", "--dry_run"]) == 0
    out = capsys.readouterr().out
    trained = [line.split("--workdir=")[1].split()[0] for line in out.splitlines() if " train.py " in line]
    assert trained == ["runs/paper/tum/e2e_w8pt", "runs/paper/tum/deepf"] and "data.seed" not in " ".join(
        line for line in out.splitlines() if " train.py " in line)
    (evaluation,) = [line for line in out.splitlines() if " eval.py " in line]
    assert "--out=runs/paper/tum/eval_rows_seed1" in evaluation and "--config.data.seed=1" in evaluation
    for bad in (["tum", "--test_seed", "0"], ["tum", "report", "--test_seed", "1"], ["realdata", "--test_seed", "2"]):
        with pytest.raises(SystemExit):
            paper.main([*bad, "--dry_run"])
        assert "--test_seed" in capsys.readouterr().err


def test_train_only_trains_every_row_and_evaluates_nothing(paper, capsys, monkeypatch, tmp_path):
    monkeypatch.setattr(paper, "ROOT", tmp_path)  # nothing trained there: every row's command
    assert paper.main(["stereo", "generalization", "tum", "--train_only", "--dry_run"]) == 0
    out = capsys.readouterr().out
    trained = [line.split("--workdir=")[1].split()[0] for line in out.splitlines() if " train.py " in line]
    assert trained == [f"runs/paper/{t}/{r}" for t in ("stereo", "tum") for r in paper.TABLES[t].steps]
    assert " eval.py " not in out and "stereo: --train_only, not evaluated" in out
    with pytest.raises(SystemExit):
        paper.main(["tum", "report", "--train_only", "--dry_run"])
    assert "--train_only" in capsys.readouterr().err


def _results(values: dict[str, dict[str, float]]) -> dict:
    methods = {n: {"kind": "classical" if n.startswith("sift") else "learned", "aggregate": a}
               for n, a in values.items()}
    return {"resolutions": {"native": {"num_pairs": 3, "methods": methods}}}


def test_target_lines_mark_wins_and_losses(paper):
    base = {"M_ED": 2.0, "M_ED_median": 1.0, "M_EA": 1.0, "EA_coverage_points": 0.5,
            "recall@0.01": 0.5, "recall@0.05": 0.9}
    better = {k: (v / 2 if k.startswith("M_") else min(1.0, v + 0.1)) for k, v in base.items()}
    worse = {k: (v * 2 if k.startswith("M_") else v - 0.1) for k, v in base.items()}
    res = _results({"sift_ransac": base, "e2e_w8pt": better, "e2e": worse, "deepf": worse, "deepf_le": base})
    lines = paper.target_lines(res)
    text = "\n".join(lines)
    assert "best E2E by M_ED median: `e2e_w8pt`" in text
    ransac = next(line for line in lines if line.startswith("| best E2E vs SIFT+RANSAC"))
    assert ransac.count("✓") == len(paper.TARGET_COLS) and "✗" not in ransac
    # equal EA coverage meets "at least as high"; equal recall does not meet "higher"
    res = _results({"sift_ransac": base, "e2e_w8pt": dict(base)})
    row = next(line for line in paper.target_lines(res) if line.startswith("| best E2E vs SIFT+RANSAC"))
    cells = row.split("|")[3:-1]
    marks = ["✓" in c for c in cells]
    assert marks == [False, False, False, True, False, False]
    # a row that is not the best by median but wins every column is listed too; one that loses one is not
    mixed = {**better, "M_ED_median": 0.9}
    res = _results({"sift_ransac": base, "e2e_w8pt": {**better, "recall@0.05": 0.5}, "e2e_w8pt_x": mixed,
                    "e2e_w8pt_y": {**mixed, "EA_coverage_points": 0.4}, "e2e_no_le": better})
    lines = paper.target_lines(res)
    every = [line for line in lines if line.startswith("| E2E row winning every column vs SIFT+RANSAC")]
    assert len(every) == 1 and "`e2e_w8pt_x` vs `sift_ransac`" in every[0] and "✗" not in every[0]
    assert "best E2E by M_ED median: `e2e_w8pt`" in "\n".join(lines)
    # NaN never counts as a win
    assert not paper.wins(float("nan"), 1.0, "lower")


def test_report_from_a_finished_eval(paper, tmp_path):
    """report() turns a results.json + pictures into a README.md with small figures, in runs/paper/report
    by default or in the folder given, where it removes only the figures of its own earlier report."""
    import cv2

    d = tmp_path / "runs" / "paper" / "stereo" / "eval_test"
    (d / "pictures" / "native").mkdir(parents=True)
    base = {"M_ED": 2.0, "M_ED_median": 1.0, "M_EA": 1.0, "EA_coverage_points": 0.5,
            "recall@0.01": 0.5, "recall@0.05": 0.9}
    stamped = {**_results({"sift_ransac": base, "e2e_w8pt": base}), "written_utc": "2026-12-18T04:00:00Z",
               "machine": {"jax": "0.10.2", "backend": "cpu", "devices": 1, "cpu_count": 2,
                                                       "cpu": "AMD EPYC"}}
    (d / "results.json").write_text(json.dumps(stamped))
    # an evaluation from before the dates were recorded: the report says so, with the file's time
    old = tmp_path / "runs" / "paper" / "odometry" / "eval_test"
    old.mkdir(parents=True)
    (old / "results.json").write_text(json.dumps(_results({"sift_ransac": base})))
    (old / "results.md").write_text("# Evaluation: y\n")
    (d / "results.md").write_text("# Evaluation: x\n\n## Resolution: native\n\n| a |\n")
    cv2.imwrite(str(d / "pictures" / "native" / "pair000_e2e_w8pt_ft2x.png"), np.zeros((100, 3000, 3), np.uint8))
    run = tmp_path / "runs" / "paper" / "stereo" / "e2e_w8pt"
    run.mkdir(parents=True)
    (run / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in [
        {"step": 10, "loss": 1.0}, {"step": 10, "val/M_ED_median": 3.0, "val/recall@0.05": 0.5},
        {"step": 20, "val/M_ED_median": 2.0, "val/recall@0.05": 0.7}]))
    (run / "train_summary.json").write_text(json.dumps({"step": 20}))
    ft = tmp_path / "runs" / "paper" / "stereo" / "e2e_w8pt_ft2x"
    ft.mkdir(parents=True)
    (ft / "train_summary.json").write_text(json.dumps({"step": 300}))
    path = paper.report(root=tmp_path)
    text = path.read_text()
    # steps as trained (a stopped run says so), fine-tune rows with their source, missing runs marked
    steps = paper.TABLES["stereo"].steps
    assert f"`e2e_w8pt` 20 (of {steps['e2e_w8pt']} planned)" in text
    assert "`e2e_w8pt_ft2x` 300 after `e2e_w8pt`, at 2x" in text
    assert f"`deepf` {steps['deepf']} (not trained yet)" in text
    assert "best E2E vs SIFT+RANSAC" in text and "Not evaluated yet" in text  # tum missing
    assert "Evaluated 2026-12-18T04:00:00Z on cpu (1 device(s), 2 CPU cores of AMD EPYC, jax 0.10.2)." in text
    assert "Evaluated before dates were recorded (results.json modified 20" in text
    pic = cv2.imread(str(path.parent / "stereo_pair000_e2e_w8pt_ft2x.jpg"))
    assert pic is not None and pic.shape[1] == 800
    assert (path.parent / "stereo_val_curves.png").is_file()
    assert "### Evaluation: x" in text and "#### Resolution: native" in text
    assert path == tmp_path / "runs" / "paper" / "report" / "README.md"
    # another folder: a figure that is not the report's survives; a rerun replaces the report's own
    other = tmp_path / "elsewhere"
    other.mkdir()
    cv2.imwrite(str(other / "mine.png"), np.zeros((4, 4, 3), np.uint8))
    assert paper.report(root=tmp_path, out=other) == other / "README.md"
    assert (other / "mine.png").is_file() and (other / "stereo_pair000_e2e_w8pt_ft2x.jpg").is_file()
    cv2.imwrite(str(other / "stale.png"), np.zeros((4, 4, 3), np.uint8))
    paper.report(root=tmp_path, out=other)
    assert not (other / "stale.png").is_file() and (other / "stereo_pair000_e2e_w8pt_ft2x.jpg").is_file()
    shutil.rmtree(tmp_path / "runs")


def test_eval_rows_follow_their_run_and_parse_as_eval_entries(paper):
    """Every eval-only row of every table follows its trained row, names that row's run (at the
    scaled input size for a size factor) and carries its head fields as eval.py reads them."""
    from fmat_jax.evaluation import RunEntry

    rows = dict(paper.TABLES["stereo"].eval_rows())
    assert rows["e2e_w8pt@2x"] == {"path": "runs/paper/stereo/e2e_w8pt", "image_size": (256, 832)}
    assert list(rows)[:4] == ["e2e_w8pt", "e2e_w8pt@2x", "e2e_w8pt+cons", "e2e_w8pt_ft2x"]
    for name, table in paper.TABLES.items():
        names = [n for n, _ in table.eval_rows()]
        assert [n for n in names if n in table.steps] == list(table.steps)
        for row, entry in table.eval_rows():
            src = table.source_row(row)
            assert names.index(src) <= names.index(row) and table.rows_needed([row])[-1] == src
            parsed = RunEntry.from_config({"name": row, **entry})
            if row in table.steps:
                assert entry == {"path": f"runs/paper/{name}/{row}"}
                continue
            spec = table.test_time_rows[row]
            size = None if spec.factor == 1 else tuple(table.input_size(spec.factor))
            assert parsed.path == f"runs/paper/{name}/{src}" and parsed.image_size == size, (name, row)
            assert dict(parsed.options) == spec.head, (name, row)
    assert paper.TABLES["tum"].source_row("e2e_w8pt_long_ft2x_cons_kp4+sub_tau1_sv") == "e2e_w8pt_long_ft2x_cons"
    assert paper.TABLES["tum"].source_row("deepf") == "deepf"


def test_fine_tune_overrides_start_from_the_source_run_at_the_scaled_size(paper):
    tum, odometry = paper.TABLES["tum"], paper.TABLES["odometry"]
    cons = tum.train_overrides("e2e_w8pt_long_ft2x_cons")
    assert cons["train.init_from"] == "runs/paper/tum/e2e_w8pt_long_ft2x" and cons["data.image_size"] == (384, 512)
    # the native-size row: 2.5x tum's 192x256 is its native 480x640, trained with the eval-time head
    native = tum.train_overrides("e2e_w8pt_native_cons")
    assert native["data.image_size"] == (480, 640)
    assert native["train.init_from"] == "runs/paper/tum/e2e_w8pt_long_ft2x_cons"
    assert {k: native[f"model.{k}"] for k in common.CONSENSUS} == common.CONSENSUS
    ft = odometry.train_overrides("e2e_w8pt_ft2x")
    assert ft["train.init_from"] == "runs/paper/odometry/e2e_w8pt"
    assert ft["data.image_size"] == tuple(2 * v for v in odometry.input_size())
    assert ft["optim.learning_rate"] == common.FINETUNE["e2e_w8pt_ft2x"].lr
    assert all(ft[k] == v for k, v in common.FINETUNE_FIXED.items())
    # a chain: ft2x_long continues ft2x at the same (2x) size; long continues at the table's size
    assert odometry.train_overrides("e2e_w8pt_ft3x")["data.image_size"] == (384, 1248)
    ft_long = paper.TABLES["stereo"].train_overrides("e2e_w8pt_ft2x_long")
    assert ft_long["train.init_from"] == "runs/paper/stereo/e2e_w8pt_ft2x"
    assert ft_long["data.image_size"] == (256, 832)
    assert tum.train_overrides("e2e_w8pt_long")["data.image_size"] == (192, 256)
    assert tum.train_overrides("e2e_w8pt_long_ft2x")["data.image_size"] == (384, 512)
    assert tum.config_of("e2e_w8pt_long_ft2x") == common.CONFIGS["e2e_w8pt"]
    assert "train.init_from" not in paper.TABLES["stereo"].train_overrides("e2e_w8pt")
    # the paper's fc-head rows: its literal recipe, from scratch
    assert all(tum.train_overrides("e2e")[k] == v for k, v in common.PAPER_LITERAL.items())
    assert tum.train_overrides("e2e")["loss.f_frame"] == "pixels"  # as the paper's rows were trained
    assert tum.train_overrides("e2e")["loss.epipolar"] == 0.001  # the paper's weight, not e2e_kitti's
    assert "loss.epipolar" not in paper.TABLES["stereo"].train_overrides("e2e_no_le")  # its config's 0 stands


def test_tum_rich_is_the_tum_recipe_on_the_rich_world(paper):
    """The texture comparison of docs/NOTES.md: every tum_rich run has the same overrides as the
    tum run of the same name, except the preset and the run it starts from."""
    tum, rich = paper.TABLES["tum"], paper.TABLES["tum_rich"]
    assert list(rich.steps) == list(tum.steps)[:len(rich.steps)]
    for row in rich.steps:
        a, b = tum.train_overrides(row), rich.train_overrides(row)
        assert b.pop("data.preset") == "tum_indoor_rich" and a.pop("data.preset") == "tum_indoor"
        if "train.init_from" in a:
            assert b.pop("train.init_from") == a.pop("train.init_from").replace("/tum/", "/tum_rich/")
        assert a == b, row


def test_start_step_of_fine_tune_chains(paper):
    odometry, tum = paper.TABLES["odometry"], paper.TABLES["tum"]
    assert odometry.start_step("e2e_w8pt") == 0
    assert odometry.start_step("e2e_w8pt_ft2x") == odometry.steps["e2e_w8pt"]
    assert odometry.start_step("e2e_w8pt_ft3x_long2") == sum(
        odometry.steps[r] for r in ("e2e_w8pt", "e2e_w8pt_ft2x", "e2e_w8pt_ft3x", "e2e_w8pt_ft3x_long"))
    assert tum.start_step("e2e_w8pt_native_cons_low") == tum.start_step("e2e_w8pt_native_cons") == sum(
        tum.steps[r] for r in ("e2e_w8pt", "e2e_w8pt_long", "e2e_w8pt_long_ft2x", "e2e_w8pt_long_ft2x_cons"))


def test_input_size_factors(paper):
    tum, stereo = paper.TABLES["tum"], paper.TABLES["stereo"]
    assert tum.input_size() == (192, 256) and tum.input_size(2.5) == (480, 640)
    assert stereo.input_size(3) == (384, 1248)
    with pytest.raises(ValueError, match=r"192x256 times 1.1 is not a whole multiple of 8"):
        tum.input_size(1.1)
    with pytest.raises(ValueError, match="not a whole multiple of 8"):
        stereo.input_size(1.0625)  # 136 x 442: whole, but 442 is not a multiple of 8


def test_fine_tune_row_before_its_source_is_an_error():
    with pytest.raises(ValueError, match="configs/paper/stereo.py: fine-tune row 'e2e_w8pt_ft2x' needs its "
                                         "source 'e2e_w8pt' listed before it"):
        common.Table("stereo", {}, {"e2e_w8pt_ft2x": 300, "e2e_w8pt": 800})


def test_best_deepf_and_compact_table(paper):
    base = {"M_ED": 2.0, "M_ED_median": 1.0, "M_EA": 1.0, "EA_coverage_points": 0.5, "EA_coverage_pairs": 1.0,
            "recall@0.01": 0.5, "recall@0.05": 0.9, "failures": 0.0, "ms_per_pair": 10.0}
    res = _results({"sift_ransac": base, "e2e_w8pt": base, "e2e": base,
                    "deepf": dict(base, M_ED_median=5.0), "deepf_le": dict(base, M_ED_median=3.0)})
    text = "\n".join(paper.target_lines(res))
    assert "`e2e_w8pt` vs `deepf_le`" in text and "`e2e` vs `deepf`" in text
    table = paper.compact_table(res, "native")
    assert table[0].startswith("| method | M_EC") and len(table) == 2 + 5
    assert "| 50% | 100% |" in table[2]


def test_target_lines_say_how_sure_from_the_pairs(paper):
    rng = np.random.default_rng(0)

    def rows(scale):
        return [{"index": i, "failed": False, "M_ED": float(scale * rng.lognormal()), "M_EA": float(rng.uniform(0, 30)),
                 "n_inliers": 3, "n_points": 40, "NSGD": float(rng.uniform(0, 0.1))} for i in range(30)]

    base = {"M_ED": 2.0, "M_ED_median": 1.0, "M_EA": 1.0, "EA_coverage_points": 0.5,
            "recall@0.01": 0.5, "recall@0.05": 0.9}
    res = _results({"sift_ransac": base, "e2e_w8pt": base, "e2e": base, "e2e_no_le": base})
    # aggregates only (an older results.json, or none of eval.py's per-pair rows): no paired table
    assert not any("Paired against" in line for line in paper.target_lines(res))
    for name, scale in (("sift_ransac", 1.0), ("e2e_w8pt", 0.1), ("e2e", 1.0), ("e2e_no_le", 1.0)):
        res["resolutions"]["native"]["methods"][name]["pairs"] = rows(scale)
    lines = paper.target_lines(res)
    head = next(i for i, line in enumerate(lines) if line.startswith("Paired against `sift_ransac` (30 pairs"))
    end = lines.index("", head + 2)
    body = lines[head + 4:end]
    # only the rows compared with SIFT+RANSAC above (the best E2E row), each once
    assert [line.split(" | ")[0] for line in body] == ["| e2e_w8pt"]
    assert "100%" in body[0].split(" | ")[1]  # ten times lower M_ED on every pair: every resample wins
    # each comparison of the target table gets its paired table, one per reference row
    ablation = next(i for i, line in enumerate(lines) if line.startswith("Paired against `e2e_no_le` (30 pairs"))
    assert lines[ablation + 4].startswith("| e2e |")


def test_per_set_table(paper):
    def pair(st, med, nsgd, failed=False):
        return {"label": f"{st}/a.png | {st}/b.png", "failed": failed, "M_ED": med, "M_EA": 1.0, "NSGD": nsgd}

    res = _results({"sift_ransac": {}, "e2e_w8pt": {}})
    res["resolutions"]["native"]["methods"]["sift_ransac"]["pairs"] = [
        pair("fountain", 1.0, 0.01), pair("fountain", 3.0, 0.01), pair("temple", 5.0, 0.2),
        pair("temple", None, 1.0, failed=True)]
    res["resolutions"]["native"]["methods"]["e2e_w8pt"]["pairs"] = [
        pair("fountain", 7.0, 0.01), pair("fountain", 9.0, 0.01), pair("temple", 0.5, 0.01), pair("temple", 0.7, 0.01)]
    lines = paper.per_set_table(res)
    assert lines[0].startswith("| method | fountain: M_ED med") and "temple: M_ED med" in lines[0]
    # fountain: median 2, recall 1, no failure; temple: median of the pair that did not fail, recall 0, 1 failure
    assert lines[2] == "| sift_ransac | 2 | 1 | 1 | 0 | 5 | 1 | 0 | 1 |"
    assert lines[3] == "| e2e_w8pt | 8 | 1 | 1 | 0 | 0.6 | 1 | 1 | 0 |"
    # one set only: no table
    for m in res["resolutions"]["native"]["methods"].values():
        m["pairs"] = [p for p in m["pairs"] if p["label"].startswith("fountain")]
    assert paper.per_set_table(res) == []


@pytest.mark.parametrize("value", [("native",), (192, 256), ("native", "input"), ()])
def test_tuple_flags_round_trip(paper, value):
    """What the script writes on the command line is read back as the same tuple (ml_collections literal_eval)."""
    import ast

    assert ast.literal_eval(paper._fmt(value)) == value


def test_best_e2e_ignores_baselines_and_the_le_ablation(paper):
    def m(kind, med):
        return {"kind": kind, "aggregate": {"M_ED_median": med}}

    methods = {"sift_ransac": m("classical", 0.1), "e2e_no_le": m("learned", 0.2), "deepf": m("learned", 0.3),
               "e2e_w8pt": m("learned", 5.0), "e2e_w8pt+cons": m("learned", 2.0),
               "e2e_w8pt+MAGSAC": m("learned+magsac", 1.0)}
    assert paper.best_e2e(methods) == "e2e_w8pt+cons"
    assert paper.best_e2e({"tum/e2e_w8pt": m("learned", 3.0),
                           "walkaround/e2e_w8pt": m("learned", 1.0)}) == "walkaround/e2e_w8pt"
    assert paper.best_e2e({"sift_ransac": m("classical", 0.1)}) is None
    # the +sub rows (network + classical sub-pixel refinement) are kept apart from the network's own
    methods["e2e_w8pt+sub"] = m("learned", 0.5)
    assert paper.best_e2e(methods) == "e2e_w8pt+cons" and paper.best_e2e(methods, subpix=True) == "e2e_w8pt+sub"
    assert paper.best_e2e({"e2e_w8pt": m("learned", 1.0)}, subpix=True) is None
    methods["e2e_w8pt+sub_tau1"] = m("learned", 0.1)  # a +sub variant is a +sub row too
    assert paper.best_e2e(methods) == "e2e_w8pt+cons" and paper.best_e2e(methods, subpix=True) == "e2e_w8pt+sub_tau1"


def test_target_lines_check_the_subpix_row_on_its_own_line(paper):
    base = {"M_ED": 2.0, "M_ED_median": 1.0, "M_EA": 1.0, "EA_coverage_points": 0.5, "EA_coverage_pairs": 1.0,
            "recall@0.01": 0.5, "recall@0.05": 0.9, "failures": 0.0, "ms_per_pair": 10.0}
    res = _results({"sift_ransac": base, "e2e_w8pt": dict(base, M_ED_median=3.0),
                    "e2e_w8pt+sub": dict(base, M_ED_median=0.5)})
    text = "\n".join(paper.target_lines(res))
    assert "best E2E vs SIFT+RANSAC" in text and "`e2e_w8pt` vs `sift_ransac`" in text
    assert "best E2E + sub-pixel refinement vs SIFT+RANSAC" in text and "`e2e_w8pt+sub` vs `sift_ransac`" in text


def test_subpix_and_keypoint_rows_are_told_apart(paper):
    """``+sub`` rows (the network + the classical refinement) are kept apart from the network's own
    rows; a ``_kp4`` row alone (another keypoint grid, the trained head) is a network row."""
    methods = {n: {"kind": "learned"} for n in ("e2e_w8pt_long_ft2x_cons_kp4",
                                                "e2e_w8pt_long_ft2x_cons_kp4+sub_tau1_sv",
                                                "e2e_w8pt_long_ft2x_cons+sub_tau1_sv")}
    assert paper.e2e_rows(methods) == ["e2e_w8pt_long_ft2x_cons_kp4"]
    assert paper.e2e_rows(methods, subpix=True) == ["e2e_w8pt_long_ft2x_cons_kp4+sub_tau1_sv",
                                                    "e2e_w8pt_long_ft2x_cons+sub_tau1_sv"]
