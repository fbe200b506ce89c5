"""Training: loss decreases, resume after SIGKILL is exact, 2 devices == 1, NaN stops the run."""

from __future__ import annotations

import copy
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from fmat_jax import train_lib
from fmat_jax.checkpoint import restore_for_inference
from fmat_jax.data.sources import load_splits
from fmat_jax.models import build_model, tiny_model_config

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


def test_resume_with_a_different_config_is_refused(tmp_path, tiny_config):
    c = tiny_config
    c.train.num_steps = 2
    train_lib.train_and_evaluate(c, tmp_path)
    c.optim.learning_rate = 0.5
    with pytest.raises(ValueError, match="optim.learning_rate"):
        train_lib.train_and_evaluate(c, tmp_path)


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
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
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


def test_init_from_fine_tunes_at_another_input_size(tmp_path, tiny_config):
    """train.init_from: a w8pt run continued at 2x its input size starts from its parameters."""
    c = tiny_config
    c.train.num_steps = 2
    c.train.eval_every = 2
    c.train.checkpoint_every = 2
    first = tmp_path / "first"
    train_lib.train_and_evaluate(c, first)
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


def test_resume_of_a_run_saved_before_a_field_existed(tmp_path, tiny_config):
    c = tiny_config
    c.train.num_steps = 2
    train_lib.train_and_evaluate(c, tmp_path)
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
