"""Training: loss decreases, resume after SIGKILL is exact, 2 devices == 1, NaN stops the run;
a bad config or a second writer is refused before anything is written, a damaged checkpoint is
skipped on resume."""

from __future__ import annotations

import copy
import json
import logging
import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from conftest import make_tiny_config
from fmat_jax import train_lib
from fmat_jax.checkpoint import CheckpointError, restore_for_inference
from fmat_jax.data.sources import load_splits
from fmat_jax.models import build_model, init_params, tiny_model_config

ROOT = Path(__file__).resolve().parents[1]


def _fixed_batch(config, n=4):
    splits = load_splits(config.data, require=("train",))
    with train_lib.batch_iterator(splits["train"][:n], config, train=True, batch_size=n) as it:
        batch = next(iter(it))
    batch.pop("valid", None)
    return batch


@pytest.mark.parametrize(
    "name,overrides",
    [("e2e", {"head": "w8pt"}), ("e2e", {"head": "fc"}), ("deepf", {}), ("sift_pointcn", {})],
)
def test_train_step_decreases_loss_on_fixed_batch(tiny_config, name, overrides):
    c = tiny_config
    c.model = tiny_model_config(name, **overrides)
    if name != "e2e" or overrides.get("head") == "fc":
        c.data.num_query = 0  # the fc head flattens the grid keypoints; dense queries are E2E-w8pt's
        c.loss.match_ce = c.loss.match_l1 = 0.0
    c.train.num_steps = 30
    c.optim.learning_rate = 1e-3
    c.optim.warmup_steps = 0
    batch = _fixed_batch(c)
    model = build_model(c.model)
    tx = train_lib.make_optimizer(c.optim, c.train.num_steps)
    state = train_lib.create_train_state(c, model, tx)
    step = jax.jit(train_lib.make_train_step(model, tx, c))
    losses = []
    for _ in range(12):
        state, terms = step(state, batch)
        losses.append(float(terms["loss"]))
        assert np.isfinite(float(terms["grad_norm"]))
    assert all(np.isfinite(losses))
    assert np.mean(losses[-3:]) < losses[0], losses
    assert int(state["step"]) == 12


def _params_of(workdir: Path):
    params, meta = restore_for_inference(workdir, which="latest")
    return jax.tree.leaves(jax.device_get(params)), meta


def _train_cmd(workdir: Path, cache: Path, *extra: str) -> list[str]:
    return [sys.executable, str(ROOT / "train.py"), "--config", str(ROOT / "configs" / "tiny.py"),
            "--workdir", str(workdir), f"--config.data.cache_dir={cache}", *extra]


def test_resume_after_sigkill_matches_uninterrupted_run(tmp_path, tiny_cache):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    steps = ["--config.train.num_steps=8", "--config.train.checkpoint_every=2"]
    full = tmp_path / "full"
    subprocess.run(_train_cmd(full, tiny_cache, *steps), check=True, env=env, cwd=ROOT,
                   capture_output=True, timeout=600)
    killed = tmp_path / "killed"
    proc = subprocess.Popen(_train_cmd(killed, tiny_cache, *steps), env=env, cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    last = killed / "checkpoints" / "last"
    deadline = time.time() + 600
    while time.time() < deadline and proc.poll() is None:
        done = [p for p in last.glob("*") if p.name.isdigit()] if last.exists() else []
        if any(int(p.name) >= 2 for p in done):
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the run finished before it could be killed; make it longer"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    kept = sorted(int(p.name) for p in last.glob("*") if p.name.isdigit())
    assert kept and max(kept) < 8
    subprocess.run(_train_cmd(killed, tiny_cache, *steps), check=True, env=env, cwd=ROOT,
                   capture_output=True, timeout=600)
    a, meta_a = _params_of(full)
    b, meta_b = _params_of(killed)
    assert meta_a["step"] == meta_b["step"] == 8
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # the metrics log has one line per logged step, no duplicates from the killed part
    steps_logged = [json.loads(line)["step"] for line in (killed / "metrics.jsonl").read_text().splitlines()
                    if "loss" in json.loads(line)]
    assert steps_logged == sorted(set(steps_logged))
    assert (killed / "config.json").exists() and (killed / "curves.png").exists()


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory, tiny_cache):
    """A tiny run trained to step 4 (a checkpoint every step, validation at 2 and 4); copy it
    before changing it."""
    c = make_tiny_config(tiny_cache)
    c.train.num_steps = 4
    c.train.checkpoint_every = 1
    c.train.eval_every = 2
    workdir = tmp_path_factory.mktemp("finished") / "run"
    summary = train_lib.train_and_evaluate(c, workdir)
    return c, workdir, summary


def _copy_run(finished_run, tmp_path):
    c, workdir, summary = finished_run
    dst = tmp_path / "run"
    shutil.copytree(workdir, dst)
    return copy.deepcopy(c), dst, summary


BAD_CONFIGS = [
    ("train.batch_size", 0, r"train\.batch_size: expected an integer >= 1, found 0"),
    ("train.keep_checkpoints", 0, r"train\.keep_checkpoints: expected an integer >= 1, found 0"),
    ("train.num_steps", -1, r"train\.num_steps: expected an integer >= 1, found -1"),
    ("train.log_every", 0, r"train\.log_every: expected an integer >= 1, found 0"),
    ("train.best_metric", "val/nope", r"train\.best_metric: expected one of \[.*'val/M_ED_median'"),
    ("data.image_size", (30, 90), r"data\.image_size=\(30, 90\).*multiples of 8"),
    ("model.head", "fc", r"num_query=64.*fc head flattens"),
]


@pytest.mark.parametrize("field,value,pattern", BAD_CONFIGS, ids=[b[0] + "=" + str(b[1]) for b in BAD_CONFIGS])
def test_bad_config_is_refused_before_anything_is_written(tmp_path, tiny_config, field, value, pattern):
    section, name = field.split(".")
    tiny_config[section][name] = value
    workdir = tmp_path / "run"
    with pytest.raises(ValueError, match=pattern):
        train_lib.train_and_evaluate(tiny_config, workdir)
    assert not workdir.exists()  # so the corrected command starts afresh, nothing to refuse


def test_failed_start_leaves_an_existing_run_as_it_was(tmp_path, finished_run):
    c, workdir, _ = _copy_run(finished_run, tmp_path)
    before = {p: p.read_bytes() for p in workdir.rglob("*") if p.is_file()}
    c.train.batch_size = 0
    with pytest.raises(ValueError, match="train.batch_size"):
        train_lib.train_and_evaluate(c, workdir)
    assert {p: p.read_bytes() for p in workdir.rglob("*") if p.is_file()} == before


def test_resume_with_a_different_config_is_refused_with_a_command_that_works(tmp_path, finished_run):
    c, workdir, summary = _copy_run(finished_run, tmp_path)
    c.optim.learning_rate = 0.5
    with pytest.raises(ValueError, match="optim.learning_rate") as info:
        train_lib.train_and_evaluate(c, workdir)
    command = re.search(r"python train\.py --config (\S+) --workdir (\S+)", str(info.value))
    assert command, str(info.value)
    assert Path(command.group(1)) == workdir / "config.json" and Path(command.group(2)) == workdir
    # the suggested command runs: the saved config.json is a valid --config (no extra steps to train)
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    res = subprocess.run([sys.executable, str(ROOT / "train.py"), "--config", command.group(1)], env=env,
                         cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    assert f"trained to step 4 in {workdir}" in res.stdout
    # a rerun of a finished run keeps the validation metrics in its summary
    rerun = json.loads((workdir / "train_summary.json").read_text())
    assert rerun["step"] == 4 and rerun["steps_trained_this_run"] == 0
    val = {k: v for k, v in summary.items() if k.startswith("val/")}
    assert val and {k: rerun[k] for k in val} == pytest.approx(val, nan_ok=True)
    assert rerun["best_step"] == summary["best_step"]


def test_damaged_last_checkpoint_resumes_from_the_previous_step(tmp_path, finished_run):
    c, workdir, _ = _copy_run(finished_run, tmp_path)
    want, _ = _params_of(workdir)
    last4 = workdir / "checkpoints" / "last" / "4"
    data = max((p for p in (last4 / "params").rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    os.truncate(data, 50)
    summary = train_lib.train_and_evaluate(c, workdir)  # step 4 is replayed from step 3
    assert summary["step"] == 4 and summary["steps_trained_this_run"] == 1
    got, meta = _params_of(workdir)
    assert meta["step"] == 4
    for x, y in zip(want, got, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert [p.name for p in (workdir / "checkpoints" / "damaged").iterdir() if p.is_dir()][0].startswith("last-4-")
    lines = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    logged = [r["step"] for r in lines if "loss" in r]
    assert logged == sorted(set(logged))
    # a damaged best step: inference says so instead of returning NaN
    best = workdir / "checkpoints" / "best" / str(summary["best_step"])
    data = max((p for p in (best / "params").rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    raw = bytearray(data.read_bytes())
    raw[len(raw) // 2:len(raw) // 2 + 64] = bytes(b ^ 0xFF for b in raw[len(raw) // 2:len(raw) // 2 + 64])
    data.write_bytes(bytes(raw))
    from fmat_jax.predict import load_predictor

    with pytest.raises(CheckpointError, match=str(best)):
        load_predictor(workdir)


def test_a_second_writer_is_refused_and_a_stale_lock_taken_over(tmp_path, tiny_config, caplog):
    workdir = tmp_path / "run"
    with train_lib.WorkdirLock(workdir):  # held: by this process, through another open file
        with pytest.raises(train_lib.WorkdirLockedError, match=rf"pid {os.getpid()} on .*train\.lock"):
            train_lib.train_and_evaluate(tiny_config, workdir)
        assert sorted(p.name for p in workdir.iterdir()) == ["train.lock"]  # nothing else written
    assert not (workdir / "train.lock").exists()
    # a holder killed with SIGKILL leaves its lock file behind: stale, taken over
    code = ("import sys, time; from fmat_jax.workdir import WorkdirLock\n"
            "WorkdirLock(sys.argv[1]).acquire(); print('HELD', flush=True); time.sleep(120)")
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-c", code, str(workdir)], stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert proc.stdout.readline().strip() == "HELD"
        holder = json.loads((workdir / "train.lock").read_text())
        assert holder["pid"] == proc.pid
        with pytest.raises(train_lib.WorkdirLockedError, match=rf"pid {proc.pid}"):
            train_lib.WorkdirLock(workdir).acquire()
    finally:
        proc.kill()
        proc.wait(timeout=30)
    assert (workdir / "train.lock").exists()
    with caplog.at_level(logging.WARNING, logger="fmat_jax.train"):
        with train_lib.WorkdirLock(workdir):
            assert json.loads((workdir / "train.lock").read_text())["pid"] == os.getpid()
    assert f"stale lock of pid {proc.pid}" in caplog.text


def test_non_finite_loss_stops_the_run(tmp_path, tiny_config, monkeypatch):
    c = tiny_config
    c.train.num_steps = 6
    c.train.checkpoint_every = 1
    real_shard = train_lib.shard_batch
    calls = {"n": 0}

    def corrupt_third_batch(batch, sharding):
        calls["n"] += 1
        if calls["n"] == 3:  # a NaN image reaches the network at step 3
            batch = dict(batch, image1=np.full_like(batch["image1"], np.nan))
        return real_shard(batch, sharding)

    monkeypatch.setattr(train_lib, "shard_batch", corrupt_third_batch)
    with pytest.raises(train_lib.NonFiniteLossError, match="non-finite loss or parameters at step 3"):
        train_lib.train_and_evaluate(c, tmp_path)
    params, meta = restore_for_inference(tmp_path, which="latest")
    assert meta["step"] == 2
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(params))


TWO_DEVICE_SCRIPT = textwrap.dedent(
    """
    import os, sys, json
    os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    sys.path.insert(0, {root!r})
    import jax, numpy as np
    from jax.sharding import NamedSharding, PartitionSpec as P
    from configs import tiny
    from fmat_jax import train_lib
    from fmat_jax.data.sources import load_splits
    from fmat_jax.models import build_model
    assert len(jax.devices()) == 2, jax.devices()
    c = tiny.get_config(); c.data.cache_dir = {cache!r}
    splits = load_splits(c.data, require=("train",))
    with train_lib.batch_iterator(splits["train"][:4], c, train=True, batch_size=4) as it:
        batch = next(iter(it))
    batch.pop("valid")
    model = build_model(c.model); tx = train_lib.make_optimizer(c.optim, c.train.num_steps)
    out = {{}}
    for n in (1, 2):
        mesh = train_lib.make_mesh(jax.devices()[:n])
        repl, data = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))
        state = jax.jit(lambda: train_lib.create_train_state(c, model, tx), out_shardings=repl)()
        step = jax.jit(train_lib.make_train_step(model, tx, c), in_shardings=(repl, data), out_shardings=(repl, repl))
        b = jax.device_put(batch, data)
        assert len(b["image1"].sharding.device_set) == n
        losses = []
        for _ in range(3):
            state, terms = step(state, b)
            losses.append(float(terms["loss"]))
        out[n] = losses
    print(json.dumps(out))
    """
)


def test_two_devices_give_the_same_loss_as_one(tiny_config, tiny_cache):
    load_splits(tiny_config.data)  # render the tiny set in this process first
    script = TWO_DEVICE_SCRIPT.format(root=str(ROOT), cache=str(tiny_cache))
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    np.testing.assert_allclose(out["1"], out["2"], rtol=2e-4)


def test_init_from_fine_tunes_at_another_input_size(tmp_path, tiny_trained_run):
    """train.init_from: a w8pt run continued at 2x its input size starts from its parameters."""
    first, c = tiny_trained_run
    trained, _ = restore_for_inference(first)
    ft = copy.deepcopy(c)
    H, W = (int(v) for v in c.data.image_size)
    ft.data.image_size = (2 * H, 2 * W)
    ft.data.num_query = 32
    ft.train.init_from = str(first)
    ft.train.num_steps = 1
    ft.optim.learning_rate = 0.0  # no update: the parameters must be exactly the first run's
    ft.optim.weight_decay = 0.0
    train_lib.train_and_evaluate(ft, tmp_path / "ft")
    tuned, _ = restore_for_inference(tmp_path / "ft")
    for a, b in zip(jax.tree.leaves(trained), jax.tree.leaves(tuned)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # a different model is refused with the differences named
    bad = copy.deepcopy(ft)
    bad.model.pointcn_channels = 16
    with pytest.raises(ValueError, match="init_from.*do not fit"):
        train_lib.train_and_evaluate(bad, tmp_path / "bad")


def test_resume_of_a_run_saved_before_a_field_existed(tmp_path, tiny_trained_run):
    src, c = tiny_trained_run
    c = copy.deepcopy(c)
    shutil.copytree(src, tmp_path, dirs_exist_ok=True)
    saved = json.loads((tmp_path / "config.json").read_text())
    del saved["train"]["init_from"]
    (tmp_path / "config.json").write_text(json.dumps(saved))
    c.train.num_steps = 3
    assert train_lib.train_and_evaluate(c, tmp_path)["step"] == 3


def test_roll_augmentation_reaches_training_batches_only(tiny_config):
    c = tiny_config
    splits = load_splits(c.data, require=("train",))
    assert c.data.augment_roll_deg == 0.0  # off unless asked for
    c.data.augment_roll_deg = 15.0
    with train_lib.batch_iterator(splits["train"][:4], c, train=True, batch_size=4) as it:
        assert it.roll_deg == 15.0
    with train_lib.batch_iterator(splits["train"][:4], c, train=False, batch_size=4) as it:
        assert it.roll_deg == 0.0  # validation and evaluation see the pairs as they are
    del c.data["augment_roll_deg"]  # a run saved before the field existed
    with train_lib.batch_iterator(splits["train"][:4], c, train=True, batch_size=4) as it:
        assert it.roll_deg == 0.0


def test_trainable_modules_freeze_the_others(tiny_config):
    """train.trainable: only the listed modules move; the frozen ones get no update and no decay."""
    c = tiny_config
    c.model = tiny_model_config("e2e", head="fc")
    c.data.num_query = 0
    c.loss.match_ce = c.loss.match_l1 = 0.0
    c.train.trainable = ("fc_head",)
    c.optim.warmup_steps = 0
    c.optim.weight_decay = 0.1
    batch = _fixed_batch(c)
    model = build_model(c.model)
    tx = train_lib.make_optimizer(c.optim, c.train.num_steps, train_lib.trainable_modules(c))
    state0 = train_lib.create_train_state(c, model, tx)
    before = jax.device_get(state0["params"])
    step = jax.jit(train_lib.make_train_step(model, tx, c))
    state, terms = step(state0, batch)
    state, terms = step(state, batch)
    after = jax.device_get(state["params"])
    assert set(before) > {"fc_head"}
    for k in before:
        same = [np.array_equal(a, b) for a, b in zip(jax.tree.leaves(before[k]), jax.tree.leaves(after[k]))]
        if k == "fc_head":
            assert not all(same), "the trainable head did not move"
        else:
            assert all(same), f"frozen module {k} moved"
    assert np.isfinite(float(terms["loss"]))


def test_init_new_starts_a_new_part_from_its_initialization(tmp_path, tiny_trained_run):
    """train.init_new: the fine stage added to a w8pt run, everything training (the fine stage's
    parameters are not in that run; without init_new it does not fit)."""
    base, c = tiny_trained_run
    fine = copy.deepcopy(c)
    fine.train.num_steps = 1
    fine.train.eval_every = fine.train.checkpoint_every = 1
    fine.model.fine_window = 3
    fine.train.init_from = str(base)
    bad = copy.deepcopy(fine)
    bad.train.init_new = ("fnie",)
    with pytest.raises(ValueError, match=r"train.init_new: \['fnie'\].*fine"):
        train_lib.check_config(bad)
    like = jax.device_get(init_params(build_model(fine.model), jax.random.PRNGKey(1), tuple(fine.data.image_size)))
    with pytest.raises(ValueError, match="init_from.*do not fit"):
        train_lib.init_params_from(str(base), like)
    fine.train.init_new = ("fine", "fine_log_inv_temp")
    summary = train_lib.train_and_evaluate(fine, tmp_path / "fine")
    assert summary["step"] == 1
    src, _ = restore_for_inference(base)
    got, _ = restore_for_inference(tmp_path / "fine")
    assert set(got) - set(src) == {"fine", "fine_log_inv_temp"}


def test_trainable_names_checked_and_init_from_fills_the_trainable_head(tiny_trained_run):
    """An fc head started on the matcher and PointCN of a w8pt run (staged training)."""
    w8pt, c = tiny_trained_run
    src, _ = restore_for_inference(w8pt)
    fc = copy.deepcopy(c)
    fc.model.head = "fc"
    fc.data.num_query = 0
    fc.train.init_from = str(w8pt)
    bad = copy.deepcopy(fc)
    bad.train.trainable = ("fc_haed",)
    with pytest.raises(ValueError, match=r"train.trainable: \['fc_haed'\].*fc_head"):
        train_lib.check_config(bad)
    model = build_model(fc.model)
    like = jax.device_get(init_params(model, jax.random.PRNGKey(1), tuple(fc.data.image_size)))
    # without the head among the trainable modules, the w8pt run does not fit an fc model
    with pytest.raises(ValueError, match="init_from.*do not fit"):
        train_lib.init_params_from(str(w8pt), like)
    fc.train.trainable = ("fc_head",)
    train_lib.check_config(fc)
    got = train_lib.init_params_from(str(w8pt), like, train_lib.trainable_modules(fc))
    assert "fc_head" in got and "fc_head" not in src
    for k in src:  # the matcher and PointCN are the w8pt run's
        for a, b in zip(jax.tree.leaves(src[k]), jax.tree.leaves(got[k])):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for a, b in zip(jax.tree.leaves(like["fc_head"]), jax.tree.leaves(got["fc_head"])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # the head keeps its initialization
    # a shipped model's name is accepted as init_from, an unknown one is refused naming the shipped ones
    with pytest.raises(ValueError, match="unknown pretrained model 'no_such_model'"):
        train_lib.init_params_from("no_such_model", like)
    with pytest.raises(ValueError, match=r"init_from=.*pretrained/quickstart.*do not fit"):
        train_lib.init_params_from("quickstart", like)  # found and read: a full-size model, not this tiny one
