"""Tests of fmat_jax.checkpoint: round trips, retention, best tracking, inference restore,
atomicity under SIGKILL (subprocess) and restore onto a 2-device NamedSharding (subprocess)."""

from __future__ import annotations

import inspect
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # the package is used from the checkout, not installed
    sys.path.insert(0, str(ROOT))

from fmat_jax.checkpoint import (  # noqa: E402
    CheckpointError,
    CheckpointStore,
    export_inference_checkpoint,
    params_checksum,
    restore_for_inference,
)


def _params(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "conv": {
            "kernel": jnp.asarray(rng.normal(size=(3, 3, 1, 4)), jnp.float32),
            "bias": jnp.asarray(rng.normal(size=(4,)), jnp.float32),
        },
        "head": {"kernel": jnp.asarray(rng.normal(size=(4, 8)), jnp.bfloat16)},
    }


def _train_state(seed: int) -> dict:
    """A state as training builds it: params, adamw state after `seed + 1` updates, step, raw key."""
    params = _params(seed)
    tx = optax.adamw(1e-3)
    opt_state = tx.init(params)
    for i in range(seed + 1):
        grads = jax.tree.map(lambda p, i=i: jnp.full_like(p, 0.1 * (i + 1)), params)
        updates, opt_state = tx.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
    rng = jax.random.fold_in(jax.random.PRNGKey(0), seed)
    return {"params": params, "opt_state": opt_state, "step": jnp.int32(seed), "rng": rng}


def _zeros_like_state() -> dict:
    """A restore target with the right structure, shapes and dtypes but different values."""
    params = jax.tree.map(jnp.zeros_like, _params(0))
    opt_state = optax.adamw(1e-3).init(params)
    return {"params": params, "opt_state": opt_state, "step": jnp.int32(-1), "rng": jax.random.PRNGKey(99)}


def _assert_trees_equal(actual, expected) -> None:
    assert jax.tree.structure(actual) == jax.tree.structure(expected)
    for a, e in zip(jax.tree.leaves(actual), jax.tree.leaves(expected), strict=True):
        assert np.asarray(a).dtype == np.asarray(e).dtype
        np.testing.assert_array_equal(np.asarray(a), np.asarray(e))


def _child_env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    env["JAX_PLATFORMS"] = "cpu"
    env.update(extra)
    return env


class TestRoundTrip:
    def test_state_is_bit_identical(self, tmp_path):
        state = _train_state(2)
        assert int(state["opt_state"][0].count) == 3
        with CheckpointStore(tmp_path) as store:
            assert store.latest_step() is None
            assert store.save(10, state)
            restored = store.restore_latest(_zeros_like_state())
        _assert_trees_equal(restored, state)
        assert isinstance(restored["opt_state"][0], optax.ScaleByAdamState)
        assert restored["rng"].dtype == jnp.uint32 and restored["rng"].shape == (2,)
        # The restored state drives optax and PRNG exactly like the original.
        tx = optax.adamw(1e-3)
        grads = jax.tree.map(jnp.ones_like, state["params"])
        _assert_trees_equal(
            tx.update(grads, restored["opt_state"], restored["params"]),
            tx.update(grads, state["opt_state"], state["params"]),
        )
        np.testing.assert_array_equal(
            jax.random.normal(restored["rng"], (3,)), jax.random.normal(state["rng"], (3,))
        )

    def test_numpy_leaves_typed_keys_and_abstract_target(self, tmp_path):
        params = {"w": np.arange(6, dtype=np.float64).reshape(2, 3), "v": jnp.arange(3, dtype=jnp.float32)}
        state = {"params": params, "key": jax.random.key(7), "step": 3}
        with CheckpointStore(tmp_path) as store:
            store.save(1, state)
            target = {"params": {"w": np.zeros((2, 3)), "v": jnp.zeros(3)}, "key": jax.random.key(0), "step": 0}
            restored = store.restore_latest(target)
            abstract_params = jax.tree.map(
                lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=getattr(x, "sharding", None)),
                target["params"],
            )
            abstract_target = {**target, "params": abstract_params}
            abstract = store.restore_latest(abstract_target)
        assert isinstance(restored["params"]["w"], np.ndarray)
        assert isinstance(restored["params"]["v"], jax.Array)
        np.testing.assert_array_equal(restored["params"]["w"], state["params"]["w"])
        np.testing.assert_array_equal(restored["params"]["v"], state["params"]["v"])
        np.testing.assert_array_equal(jax.random.key_data(restored["key"]), jax.random.key_data(state["key"]))
        assert restored["step"] == 3
        for name in ("w", "v"):
            got, want = np.asarray(abstract["params"][name]), np.asarray(state["params"][name])
            np.testing.assert_array_equal(got, want)
            assert got.dtype == want.dtype
        np.testing.assert_array_equal(jax.random.key_data(abstract["key"]), jax.random.key_data(state["key"]))

    def test_metadata_json(self, tmp_path):
        config = {"model": {"name": "e2e", "channels": [16, 32]}, "lr": 1e-3}
        with CheckpointStore(tmp_path) as store:
            metrics = {"val/nsgd": np.float32(0.25), "train/loss": jnp.float32(1.5)}
            store.save(5, _train_state(0), metrics=metrics, metadata={"config": config})
            meta = store.metadata(5)
            with pytest.raises(ValueError, match="reserved"):
                store.save(6, _train_state(0), metadata={"step": 1})
            with pytest.raises(ValueError, match="metadata.bad"):
                store.save(6, _train_state(0), metadata={"bad": object()})
        state = _train_state(0)
        rest = {k: v for k, v in state.items() if k != "params"}
        assert meta == {
            "step": 5, "metrics": {"val/nsgd": 0.25, "train/loss": 1.5}, "config": config,
            "checksums": {"params": params_checksum(state["params"]), "rest": params_checksum(rest)},
            "best_by": {"metric": "val/nsgd", "mode": "min"},
        }
        files = list((tmp_path / "last" / "5" / "metadata").glob("metadata*"))
        assert files and json.loads(files[0].read_text())["config"] == config  # plain JSON on disk

    def test_target_mismatch_is_a_clear_error(self, tmp_path):
        with CheckpointStore(tmp_path) as store:
            store.save(1, _train_state(0))
            wrong_dtype = _zeros_like_state()
            wrong_dtype["params"]["conv"]["bias"] = jnp.zeros((4,), jnp.float16)
            with pytest.raises(ValueError, match=r"conv/bias: target float16\[4\], saved float32\[4\]"):
                store.restore_latest(wrong_dtype)
            wrong_shape = _zeros_like_state()
            wrong_shape["params"]["head"]["kernel"] = jnp.zeros((4, 9), jnp.bfloat16)
            with pytest.raises(ValueError, match=r"head/kernel"):
                store.restore_latest(wrong_shape)
            missing = _zeros_like_state()
            del missing["params"]["head"]
            with pytest.raises(ValueError, match="does not match"):
                store.restore_latest(missing)
            with pytest.raises(ValueError, match="'params'"):
                store.save(2, {"weights": jnp.ones(3)})
            with pytest.raises(FileNotFoundError, match="step 7 not found"):
                store.restore(_zeros_like_state(), step=7)

    def test_existing_step_is_not_overwritten(self, tmp_path):
        with CheckpointStore(tmp_path) as store:
            assert store.save(3, _train_state(0))
            assert not store.save(3, _train_state(1))
            assert not store.save(2, _train_state(1))  # older than the latest: skipped
            _assert_trees_equal(store.restore_latest(_zeros_like_state()), _train_state(0))


class TestRetentionAndBest:
    def test_last_k_and_best_older_than_last_k(self, tmp_path):
        values = {1: 0.5, 2: 0.1, 3: 0.3, 4: 0.4, 5: float("nan")}
        with CheckpointStore(tmp_path, max_to_keep=2) as store:
            for step, value in values.items():
                store.save(step, _train_state(step), metrics={"val/nsgd": value})
            assert store.all_steps() == [4, 5]
            assert store.latest_step() == 5
            assert store.best_step() == 2 and store.best_value() == pytest.approx(0.1)
            assert store.all_steps("best") == [2]
            _assert_trees_equal(store.restore_best(_zeros_like_state()), _train_state(2))
            _assert_trees_equal(store.restore_latest(_zeros_like_state()), _train_state(5))
        assert sorted(p.name for p in (tmp_path / "last").iterdir() if p.name.isdigit()) == ["4", "5"]

    def test_nan_inf_and_missing_metric_never_best(self, tmp_path):
        with CheckpointStore(tmp_path) as store:
            store.save(1, _train_state(1), metrics={"val/nsgd": float("nan")})
            store.save(2, _train_state(2), metrics={"train/loss": 0.0})
            store.save(3, _train_state(3))
            assert store.best_step() is None
            store.save(4, _train_state(4), metrics={"val/nsgd": np.float32(0.7)})
            store.save(5, _train_state(5), metrics={"val/nsgd": jnp.float32(jnp.nan)})
            store.save(6, _train_state(6), metrics={"val/nsgd": -float("inf")})
            assert store.best_step() == 4
            with pytest.raises(ValueError, match="val/nsgd"):
                store.save(7, _train_state(7), metrics={"val/nsgd": np.zeros(2)})
            assert store.latest_step() == 6  # nothing written for the refused save

    def test_best_mode_max_and_resume_keeps_best_value(self, tmp_path):
        with CheckpointStore(tmp_path, best_metric="val/recall", best_mode="max") as store:
            store.save(1, _train_state(1), metrics={"val/recall": 0.6})
            store.save(2, _train_state(2), metrics={"val/recall": 0.4})
            assert store.best_step() == 1
        with CheckpointStore(tmp_path, best_metric="val/recall", best_mode="max") as store:
            assert store.best_value() == pytest.approx(0.6)
            store.save(3, _train_state(3), metrics={"val/recall": 0.5})
            assert store.best_step() == 1
            store.save(4, _train_state(4), metrics={"val/recall": 0.9})
            assert store.best_step() == 4 and store.all_steps("best") == [4]

    def test_keep_best_false_and_bad_options(self, tmp_path):
        with CheckpointStore(tmp_path, keep_best=False) as store:
            store.save(1, _train_state(1), metrics={"val/nsgd": 0.1})
            assert not (tmp_path / "best").exists()
            with pytest.raises(ValueError, match="no best"):
                store.restore_best(_zeros_like_state())
        with pytest.raises(ValueError, match="best_mode"):
            CheckpointStore(tmp_path / "x", best_mode="lowest")

    def test_async_save(self, tmp_path):
        with CheckpointStore(tmp_path, async_save=True) as store:
            store.save(1, _train_state(1), metrics={"val/nsgd": 0.2})
            store.save(2, _train_state(2), metrics={"val/nsgd": 0.1})
            store.wait()
            assert store.all_steps() == [1, 2] and store.best_step() == 2
            _assert_trees_equal(store.restore_latest(_zeros_like_state()), _train_state(2))


class TestInference:
    def test_restore_params_without_opt_state(self, tmp_path):
        with CheckpointStore(tmp_path / "checkpoints") as store:
            store.save(1, _train_state(1), metrics={"val/nsgd": 0.1})
            store.save(2, _train_state(2), metrics={"val/nsgd": 0.3})
            _assert_trees_equal(store.restore_params(), _train_state(2)["params"])
            _assert_trees_equal(store.restore_params(which="best"), _train_state(1)["params"])
            _assert_trees_equal(store.restore_params(step=1), _train_state(1)["params"])
            target = jax.tree.map(jnp.zeros_like, _params(0))
            _assert_trees_equal(store.restore_params(target=target), _train_state(2)["params"])
            # A target with only params restores only params (no optax objects needed).
            only_params = store.restore_latest({"params": target})
            _assert_trees_equal(only_params, {"params": _train_state(2)["params"]})

    def test_restore_for_inference_paths(self, tmp_path):
        run = tmp_path / "run"
        with CheckpointStore(run / "checkpoints", max_to_keep=1) as store:
            store.save(1, _train_state(1), metrics={"val/nsgd": 0.1}, metadata={"config": {"seed": 3}})
            store.save(2, _train_state(2), metrics={"val/nsgd": 0.3}, metadata={"config": {"seed": 3}})
        before = sorted(str(p) for p in run.rglob("*"))
        for path in (run, run / "checkpoints", str(run / "checkpoints" / "best" / "1")):
            params, meta = restore_for_inference(path)  # auto: the best step
            _assert_trees_equal(params, _train_state(1)["params"])
            assert {k: meta[k] for k in ("step", "metrics", "config")} == {
                "step": 1, "metrics": {"val/nsgd": 0.1}, "config": {"seed": 3}}
            assert meta["checksums"]["params"] == params_checksum(_train_state(1)["params"])
        params, meta = restore_for_inference(run, which="latest")
        _assert_trees_equal(params, _train_state(2)["params"])
        assert meta["step"] == 2
        params, meta = restore_for_inference(run / "checkpoints" / "last" / "2")
        assert meta["step"] == 2
        assert sorted(str(p) for p in run.rglob("*")) == before  # inference writes nothing

    def test_restore_for_inference_errors(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="does not exist"):
            restore_for_inference(tmp_path / "nowhere")
        (tmp_path / "notackpt").mkdir()
        (tmp_path / "notackpt" / "notes.txt").write_text("x")
        expected = r"not a checkpoint; looked for .*checkpoints/.*last/.*best/.*notes\.txt"
        with pytest.raises(ValueError, match=expected):
            restore_for_inference(tmp_path / "notackpt")
        with pytest.raises(ValueError, match="expected a directory"):
            restore_for_inference(tmp_path / "notackpt" / "notes.txt")
        empty_run = tmp_path / "empty_run"
        CheckpointStore(empty_run / "checkpoints").close()  # creates last/ and best/, saves nothing
        with pytest.raises(FileNotFoundError, match="no checkpoint steps saved"):
            restore_for_inference(empty_run)
        with pytest.raises(FileNotFoundError, match="no checkpoint steps saved"):
            restore_for_inference(empty_run, which="latest")
        with pytest.raises(ValueError, match="which"):
            restore_for_inference(empty_run, which="newest")


def _tree_snapshot(root: Path) -> list[tuple[str, int, int]]:
    return sorted((str(p.relative_to(root)), p.stat().st_size, p.stat().st_mtime_ns) for p in root.rglob("*"))


def _set_read_only(root: Path, read_only: bool) -> None:
    for path in [root, *root.rglob("*")]:
        if path.is_dir():
            path.chmod(0o555 if read_only else 0o755)
        else:
            path.chmod(0o444 if read_only else 0o644)


class TestExport:
    def _run(self, tmp_path: Path) -> tuple[Path, dict]:
        rng = np.random.default_rng(0)
        state = {
            "params": {"conv": {"kernel": jnp.asarray(rng.normal(size=(3, 3, 16, 64)), jnp.float32)},
                       "dense": {"kernel": jnp.asarray(rng.normal(size=(512, 256)), jnp.float32),
                                 "bias": jnp.asarray(rng.normal(size=(256,)), jnp.float32)}},
            "opt_state": {"mu": jnp.ones((512, 256)), "nu": jnp.ones((512, 256))},
            "step": jnp.int32(0),
        }
        run = tmp_path / "run"
        config = {"model": {"name": "e2e"}, "data": {"image_size": [32, 96]}}
        with CheckpointStore(run / "checkpoints") as store:
            store.save(1, state, metrics={"val/nsgd": 0.2}, metadata={"config": config, "model_name": "e2e"})
            later = {**state, "params": jax.tree.map(lambda x: x + 1, state["params"])}
            store.save(2, later, metrics={"val/nsgd": 0.5}, metadata={"config": config, "model_name": "e2e"})
        return run, state

    def test_round_trip_size_and_read_only_copy(self, tmp_path):
        run, state = self._run(tmp_path)
        out = export_inference_checkpoint(run, tmp_path / "pkg" / "model", extra_metadata={"note": "shipped"})
        assert out == (tmp_path / "pkg" / "model").absolute()
        params, meta = restore_for_inference(out)
        _assert_trees_equal(params, state["params"])  # auto: the best step (1), not the latest
        assert meta["step"] == 1 and meta["metrics"] == {"val/nsgd": 0.2} and meta["note"] == "shipped"
        assert meta["config"] == {"model": {"name": "e2e"}, "data": {"image_size": [32, 96]}}
        assert meta["model_name"] == "e2e"
        assert meta["checksums"] == {"params": params_checksum(state["params"])}
        # parameters and metadata only: no optimizer state, nothing left beside it
        assert sorted(p.name for p in out.iterdir() if p.is_dir()) == ["metadata", "params"]
        assert sorted(p.name for p in out.parent.iterdir()) == ["model"]
        # about the float32 bytes of the parameters (the optimizer state is 4x more)
        nbytes = sum(np.asarray(x).nbytes for x in jax.tree.leaves(state["params"]))
        size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
        assert 0.8 * nbytes < size < 1.05 * nbytes + 32 * 1024, (size, nbytes)
        # self-contained: no file names the folder it was written in
        for path in out.rglob("*"):
            if path.is_file():
                assert str(tmp_path).encode() not in path.read_bytes(), path
        # shipped inside an installed package: a read-only copy elsewhere restores, writing nothing
        shipped = tmp_path / "site-packages" / "fmat_models" / "model"
        shutil.copytree(out, shipped)
        _set_read_only(shipped.parent, True)
        try:
            before = _tree_snapshot(shipped.parent)
            params, meta = restore_for_inference(shipped)
            _assert_trees_equal(params, state["params"])
            assert meta["step"] == 1
            assert _tree_snapshot(shipped.parent) == before
        finally:
            _set_read_only(shipped.parent, False)

    def test_which_overwrite_and_errors(self, tmp_path):
        run, state = self._run(tmp_path)
        out = tmp_path / "model"
        export_inference_checkpoint(run / "checkpoints" / "last" / "2", out)
        assert restore_for_inference(out)[1]["step"] == 2
        with pytest.raises(FileExistsError, match="overwrite=True"):
            export_inference_checkpoint(run, out)
        export_inference_checkpoint(run, out, which="best", overwrite=True)
        params, meta = restore_for_inference(out)
        assert meta["step"] == 1
        _assert_trees_equal(params, state["params"])
        assert sorted(p.name for p in tmp_path.iterdir()) == ["model", "run"]  # no temporary left
        (tmp_path / "notes").mkdir()
        (tmp_path / "notes" / "a.txt").write_text("x")
        with pytest.raises(FileExistsError, match="not a checkpoint step directory"):
            export_inference_checkpoint(run, tmp_path / "notes", overwrite=True)
        assert (tmp_path / "notes" / "a.txt").read_text() == "x"
        with pytest.raises(ValueError, match="reserved"):
            export_inference_checkpoint(run, tmp_path / "m2", extra_metadata={"checksums": {}})
        with pytest.raises(FileNotFoundError, match="does not exist"):
            export_inference_checkpoint(tmp_path / "nowhere", tmp_path / "m3")
        assert not (tmp_path / "m2").exists() and not (tmp_path / "m3").exists()


def _kill_state(step):
    """The state the kill-test child saves at `step` (its source is copied into the child)."""
    return {
        "params": {"w": np.full((64, 64), step, np.float32)},
        "opt_state": {"m": np.arange(10) * step},
        "step": np.int32(step),
    }


_KILL_CHILD = """
import sys, time
import numpy as np
from orbax.checkpoint.path import atomicity
from fmat_jax.checkpoint import CheckpointStore

KILL_STEP, KILL_FOLDER = 3, sys.argv[2]  # the save of KILL_FOLDER/3 ("last" or "best") is cut
original_finalize = atomicity.AtomicRenameTemporaryPath.finalize

async def finalize_then_hang(self):
    final = self.get_final()
    if final.name == str(KILL_STEP) and final.parent.name == KILL_FOLDER:
        # Every item of step 3 is written into the temporary directory; the rename is next.
        print("FINALIZING", self.get(), flush=True)
        time.sleep(300)
    return await original_finalize(self)

atomicity.AtomicRenameTemporaryPath.finalize = finalize_then_hang

store = CheckpointStore(sys.argv[1], max_to_keep=2)
for step in range(1, 10):
    store.save(step, _kill_state(step), metrics={"val/nsgd": 1.0 / step})
    print("SAVED", step, flush=True)
"""


def _kill_child_during_save(tmp_path: Path, folder: str) -> tuple[Path, list[str]]:
    """Run the kill child, SIGKILL it while the save of ``<folder>/3`` is being finalized."""
    script = tmp_path / "child.py"
    child_source = textwrap.dedent(_KILL_CHILD)
    marker = "store = CheckpointStore("
    child_source = child_source.replace(marker, inspect.getsource(_kill_state) + "\n\n" + marker)
    script.write_text(child_source)
    ckpt = tmp_path / "ckpt"
    stderr_path = tmp_path / "child.stderr"
    lines = []
    with open(stderr_path, "w") as stderr:
        proc = subprocess.Popen(
            [sys.executable, str(script), str(ckpt), folder],
            stdout=subprocess.PIPE, stderr=stderr, text=True, env=_child_env(),
        )
        try:
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:
                line = proc.stdout.readline()
                if not line:
                    break
                lines.append(line.strip())
                if line.startswith("FINALIZING"):
                    os.kill(proc.pid, signal.SIGKILL)
                    break
        finally:
            proc.kill()
            proc.wait(timeout=30)
    assert lines and lines[-1].startswith("FINALIZING"), (
        f"child did not reach the save of step 3: {lines}\n{stderr_path.read_text()[-3000:]}"
    )
    assert lines[:2] == ["SAVED 1", "SAVED 2"]
    return ckpt, lines


def test_sigkill_during_save_keeps_previous_checkpoint(tmp_path):
    """SIGKILL after all of step 3 is written but before its rename: steps 1-2 stay restorable."""
    ckpt, _ = _kill_child_during_save(tmp_path, "last")
    listing = sorted(os.listdir(ckpt / "last"))
    tmp_dirs = [name for name in listing if ".orbax-checkpoint-tmp" in name]
    assert tmp_dirs and tmp_dirs[0].startswith("3."), f"expected the half-written step 3, found {listing}"

    with CheckpointStore(ckpt, max_to_keep=2) as store:
        assert store.latest_step() == 2 and store.all_steps() == [1, 2]
        _assert_trees_equal(store.restore_latest(_kill_state(0)), _kill_state(2))
        assert store.best_step() == 2  # the best save of step 3 was never reached
        leftovers = [p for p in (ckpt / "last").iterdir() if ".orbax-checkpoint-tmp" in p.name]
        assert not leftovers  # removed when the store was opened again
        assert store.save(3, _kill_state(3), metrics={"val/nsgd": 1 / 3})  # the interrupted step again
        _assert_trees_equal(store.restore_latest(_kill_state(0)), _kill_state(3))
    params, meta = restore_for_inference(ckpt)
    _assert_trees_equal(params, _kill_state(3)["params"])
    assert meta["step"] == 3


def test_sigkill_during_best_save_repairs_best(tmp_path):
    """SIGKILL after last/3 is saved, while best/3 (a better step) is being finalized: best/ is
    behind. Inference serves step 3 anyway; the next writable open copies it into best/."""
    ckpt, _ = _kill_child_during_save(tmp_path, "best")
    assert (ckpt / "last" / "3").is_dir()
    assert any(".orbax-checkpoint-tmp" in p.name for p in (ckpt / "best").iterdir())
    assert sorted(p.name for p in (ckpt / "best").iterdir() if p.name.isdigit()) == ["2"]
    before = sorted(str(p) for p in ckpt.rglob("*"))
    params, meta = restore_for_inference(ckpt)  # read-only: the better step 3 of last/
    _assert_trees_equal(params, _kill_state(3)["params"])
    assert meta["step"] == 3
    assert sorted(str(p) for p in ckpt.rglob("*")) == before  # and nothing changed on disk
    with CheckpointStore(ckpt, max_to_keep=2) as store:
        assert store.best_step() == 3 and store.best_value() == pytest.approx(1 / 3)
        assert store.all_steps("best") == [3]
        _assert_trees_equal(store.restore_best(_kill_state(0)), _kill_state(3))
        assert not [p for p in (ckpt / "best").iterdir() if ".orbax-checkpoint-tmp" in p.name]
        store.save(4, _kill_state(4), metrics={"val/nsgd": 0.5})  # worse: best stays
        store.save(5, _kill_state(5), metrics={"val/nsgd": 0.2})
        assert store.all_steps("best") == [5]


def test_unfinished_save_is_removed_before_the_store_is_returned(tmp_path, monkeypatch):
    """Opening a store removes a leftover ``<step>.orbax-checkpoint-tmp-*`` before returning,
    not in a background thread (orbax's own cleanup, slowed down here, would race a caller)."""
    from orbax.checkpoint._src.path import temporary_paths

    original = temporary_paths.cleanup_temporary_paths

    async def slow_cleanup(*args, **kwargs):
        time.sleep(3)
        return await original(*args, **kwargs)

    monkeypatch.setattr(temporary_paths, "cleanup_temporary_paths", slow_cleanup)
    with CheckpointStore(tmp_path) as store:
        store.save(1, _kill_state(1))
    leftover = tmp_path / "last" / "2.orbax-checkpoint-tmp-1234567"
    (leftover / "params").mkdir(parents=True)
    (leftover / "params" / "data").write_bytes(b"x" * 100)
    with CheckpointStore(tmp_path) as store:
        assert not leftover.exists()
        assert store.all_steps() == [1]


def _largest_file(folder: Path) -> Path:
    return max((p for p in folder.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)


def _flip_middle(path: Path, n: int = 64) -> None:
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid:mid + n] = bytes(b ^ 0xFF for b in data[mid:mid + n])
    path.write_bytes(bytes(data))  # same size


def _damage(step_dir: Path, how: str) -> Path:
    """Damage one file of a step directory; returns the file."""
    if how == "flip_params_data":
        path = _largest_file(step_dir / "params")
        _flip_middle(path)
    elif how == "truncate_params_data":
        path = _largest_file(step_dir / "params")
        os.truncate(path, 50)
    elif how == "truncate_manifest":
        path = step_dir / "params" / "manifest.ocdbt"
        os.truncate(path, 50)
    elif how == "truncate_metadata_json":
        path = next((step_dir / "metadata").glob("metadata*"))
        os.truncate(path, 50)
    elif how == "truncate_params_metadata_json":
        path = step_dir / "params" / "_METADATA"
        os.truncate(path, 50)
    else:
        raise ValueError(how)
    return path


DAMAGE = ["flip_params_data", "truncate_params_data", "truncate_manifest", "truncate_metadata_json",
          "truncate_params_metadata_json"]


def _big_state(step: int) -> dict:
    rng = np.random.default_rng(step)
    return {"params": {"w": rng.normal(size=(96, 96)).astype(np.float32), "b": np.full(5, step, np.float32)},
            "opt_state": {"m": rng.normal(size=(96, 96)).astype(np.float32)}, "step": np.int32(step)}


class TestDamage:
    @pytest.mark.parametrize("how", DAMAGE)
    def test_damaged_step_raises_checkpoint_error_naming_it(self, tmp_path, how):
        with CheckpointStore(tmp_path / "checkpoints") as store:
            store.save(1, _big_state(1), metrics={"val/nsgd": 0.1})
            store.save(2, _big_state(2), metrics={"val/nsgd": 0.3})
        best = tmp_path / "checkpoints" / "best" / "1"
        _damage(best, how)
        for path in (tmp_path, best):  # run dir (auto: best) and the step dir itself
            with pytest.raises(CheckpointError, match=str(best)):
                restore_for_inference(path)
        # the latest step is intact and still restores
        _assert_trees_equal(restore_for_inference(tmp_path, which="latest")[0], _big_state(2)["params"])
        with CheckpointStore(tmp_path / "checkpoints", read_only=True) as store:
            with pytest.raises(CheckpointError, match=str(best)):
                store.restore_best(_big_state(0))
            with pytest.raises(CheckpointError, match=str(best)):
                store.restore_params(which="best")

    def test_damage_in_a_subprocess_is_one_clear_error(self, tmp_path):
        """No bare tensorstore Exception, no pages of 'Event loop is closed' on stderr."""
        with CheckpointStore(tmp_path / "checkpoints") as store:  # jax arrays: orbax writes array_metadatas/
            store.save(1, jax.tree.map(jnp.asarray, _big_state(1)), metrics={"val/nsgd": 0.1})
        step = tmp_path / "checkpoints" / "best" / "1"
        os.truncate(_largest_file(step / "params"), 50)
        os.truncate(step / "params" / "array_metadatas" / "process_0", 20)
        code = ("import sys; from fmat_jax.checkpoint import restore_for_inference, CheckpointError\n"
                "try:\n    restore_for_inference(sys.argv[1])\n"
                "except CheckpointError as e:\n    print('CLEAR', e)\n")
        res = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True,
                             env=_child_env(), timeout=120)
        assert res.returncode == 0 and "CLEAR" in res.stdout and str(step) in res.stdout, res.stderr[-2000:]
        assert "Event loop is closed" not in res.stderr and "Exception ignored" not in res.stderr, res.stderr[-2000:]

    def test_non_finite_parameters_are_refused(self, tmp_path):
        state = _big_state(1)
        state["params"]["b"][2] = np.nan
        with CheckpointStore(tmp_path) as store:
            store.save(1, state)
            with pytest.raises(CheckpointError, match=r"not finite in b \(1 of 5 values\)"):
                store.restore_latest(_big_state(0))
        with pytest.raises(CheckpointError, match="not finite"):
            restore_for_inference(tmp_path)

    def test_checkpoint_without_checksums_still_restores(self, tmp_path):
        """Steps saved before checksums were recorded: restored, finiteness still checked."""
        with CheckpointStore(tmp_path) as store:
            store.save(1, _big_state(1))
        meta_file = next((tmp_path / "last" / "1" / "metadata").glob("metadata*"))
        meta = json.loads(meta_file.read_text())
        del meta["checksums"], meta["best_by"]
        meta_file.write_text(json.dumps(meta))
        with CheckpointStore(tmp_path) as store:
            _assert_trees_equal(store.restore_latest(_big_state(0)), _big_state(1))

    def test_damaged_optimizer_state_is_caught_by_its_checksum(self, tmp_path):
        with CheckpointStore(tmp_path) as store:
            store.save(1, _big_state(1))
        _flip_middle(_largest_file(tmp_path / "last" / "1" / "rest"))
        with CheckpointStore(tmp_path) as store:
            with pytest.raises(CheckpointError, match=str(tmp_path / "last" / "1")):
                store.restore_latest(_big_state(0))
            _assert_trees_equal(store.restore_params(), _big_state(1)["params"])  # params alone are intact

    @pytest.mark.parametrize("how", ["flip_params_data", "truncate_manifest", "truncate_metadata_json"])
    def test_resume_falls_back_to_the_newest_intact_step(self, tmp_path, how):
        with CheckpointStore(tmp_path, max_to_keep=3) as store:
            for step in (1, 2, 3):
                store.save(step, _big_state(step))
        _damage(tmp_path / "last" / "3", how)
        with CheckpointStore(tmp_path, max_to_keep=3) as store:
            step, state = store.restore_latest_intact(_big_state(0))
            assert step == 2
            _assert_trees_equal(state, _big_state(2))
            assert store.all_steps() == [1, 2]
            moved = sorted(p.name for p in (tmp_path / "damaged").iterdir())
            assert len(moved) == 2 and moved[0].startswith("last-3-") and moved[1] == moved[0] + ".txt"
            assert "last/3" in (tmp_path / "damaged" / moved[1]).read_text()
            assert store.save(3, _big_state(3))  # the replayed step is saved again
            _assert_trees_equal(store.restore_latest(_big_state(0)), _big_state(3))
        # every step damaged: a clear error, and nothing is left to resume from
        for step in (1, 2, 3):
            _damage(tmp_path / "last" / str(step), "truncate_params_data")
        with CheckpointStore(tmp_path, max_to_keep=3) as store:
            with pytest.raises(CheckpointError, match="no intact step left"):
                store.restore_latest_intact(_big_state(0))
            assert store.latest_step() is None
        # a target that does not fit is not damage: raised at once, nothing moved
        with CheckpointStore(tmp_path / "other") as store:
            store.save(1, _big_state(1))
            wrong = _big_state(0)
            wrong["params"]["b"] = np.zeros(6, np.float32)
            with pytest.raises(ValueError, match="b: target float32\\[6\\], saved float32\\[5\\]"):
                store.restore_latest_intact(wrong)
            assert store.all_steps() == [1]

    def test_damaged_best_is_replaced_on_a_writable_open(self, tmp_path):
        with CheckpointStore(tmp_path, max_to_keep=3) as store:
            for step, value in ((1, 0.5), (2, 0.1), (3, 0.3)):
                store.save(step, _big_state(step), metrics={"val/nsgd": value})
        _flip_middle(_largest_file(tmp_path / "best" / "2" / "params"))
        with CheckpointStore(tmp_path, max_to_keep=3) as store:  # best/2 damaged; last/2 is intact
            assert store.best_step() == 2 and store.best_value() == pytest.approx(0.1)
            _assert_trees_equal(store.restore_best(_big_state(0)), _big_state(2))
        assert [p.name for p in (tmp_path / "damaged").iterdir() if p.is_dir()][0].startswith("best-2-")
        os.truncate(next((tmp_path / "best" / "2" / "metadata").glob("metadata*")), 10)
        _damage(tmp_path / "last" / "2", "truncate_params_data")
        with CheckpointStore(tmp_path, max_to_keep=3) as store:  # both copies of 2 damaged: 3 is best
            assert store.best_step() == 3 and store.best_value() == pytest.approx(0.3)


_SHARDED_CHILD = """
import sys
import jax, jax.numpy as jnp, numpy as np, optax
from jax.sharding import NamedSharding, PartitionSpec as P
from fmat_jax.checkpoint import CheckpointStore

assert jax.device_count() == 2, jax.devices()
mesh = jax.make_mesh((2,), ("data",))
replicated = NamedSharding(mesh, P())
params = {"w": jnp.arange(24.0).reshape(4, 6), "b": jnp.arange(6.0)}
tx = optax.adamw(1e-3)
opt_state = tx.update(jax.tree.map(jnp.ones_like, params), tx.init(params), params)[1]
state = {"params": params, "opt_state": opt_state, "step": jnp.int32(4), "rng": jax.random.PRNGKey(1)}
state = jax.device_put(state, replicated)
store = CheckpointStore(sys.argv[1])
store.save(4, state, metrics={"val/nsgd": 0.2})

# Target: "w" and its optimizer moments split over the 2 devices, everything else replicated.
def sharding_for(path, leaf):
    name = jax.tree_util.keystr(path)
    return NamedSharding(mesh, P("data")) if name.endswith("['w']") else replicated
target = jax.tree_util.tree_map_with_path(
    lambda path, x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding_for(path, x)), state)
restored = store.restore_latest(target)
leaves = zip(jax.tree_util.tree_flatten_with_path(restored)[0], jax.tree.leaves(state), jax.tree.leaves(target))
for (path, got), want, tgt in leaves:
    assert got.sharding == tgt.sharding, (jax.tree_util.keystr(path), got.sharding, tgt.sharding)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
w = restored["params"]["w"]
assert [s.data.shape for s in w.addressable_shards] == [(2, 6), (2, 6)], w.addressable_shards
params_only = store.restore_params(target=target["params"])
assert params_only["w"].sharding == NamedSharding(mesh, P("data"))
store.close()
print("OK", flush=True)
"""


def test_restore_onto_two_device_named_sharding(tmp_path):
    script = tmp_path / "child.py"
    script.write_text(textwrap.dedent(_SHARDED_CHILD))
    env = _child_env(XLA_FLAGS=os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2")
    result = subprocess.run(
        [sys.executable, str(script), str(tmp_path / "ckpt")],
        capture_output=True, text=True, env=env, timeout=180,
    )
    assert result.returncode == 0 and "OK" in result.stdout, result.stderr[-3000:]
    # Saved on 2 devices, restored for inference in this 1-device process.
    params, meta = restore_for_inference(tmp_path / "ckpt")
    assert meta["step"] == 4
    np.testing.assert_array_equal(params["w"], np.arange(24.0, dtype=np.float32).reshape(4, 6))
    assert len(params["w"].sharding.device_set) == 1
