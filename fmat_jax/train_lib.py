"""Training: the loop, validation, data parallelism, checkpoints and resume.

``train.py`` is a thin wrapper around :func:`train_and_evaluate`. The train state and its steps
are :mod:`fmat_jax.train_state`, the config checks :mod:`fmat_jax.train_config`, the workdir lock
:mod:`fmat_jax.workdir`; their public names are importable from here too. The train state is a
plain pytree ``{"params", "opt_state", "step"}`` (big_vision style) updated with ``tx.update``
and ``optax.apply_updates``; parameters are replicated and every batch is split over the
``"data"`` axis of a mesh of all devices (``jax.sharding``), so the same code runs on one CPU,
one GPU, or many hosts (``config.train.distributed`` calls ``jax.distributed.initialize()``
and each process reads its own slice of every global batch).

Everything a step does is a pure function of ``(config, step)``: parameters come from
``config.seed``, batch ``s`` from ``(data seed, s)``. A run killed at any point and restarted
with the same command restores its last checkpoint and replays the same batches, so it ends
with the same parameters as an uninterrupted run.

Before anything is written to the workdir, the whole config is checked (:func:`check_config`:
every count and cadence, and the model traced abstractly at the configured input size), and the
workdir is locked (``train.lock``, :class:`WorkdirLock`): a second process training in the same
workdir is refused, a lock left by a killed process is taken over. A resumed run restores the
newest checkpoint that reads back intact (damaged steps are moved to ``checkpoints/damaged/``).
See ``docs/RELIABILITY.md``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import sys
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax
import ml_collections
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from fmat_jax import metrics as M
from fmat_jax.checkpoint import CheckpointStore
from fmat_jax.data.batching import BatchIterator, shard_batch
from fmat_jax.data.examples import ExampleCache
from fmat_jax.data.sources import load_splits
from fmat_jax.io import atomic_write_json, atomic_write_text, to_jsonable
from fmat_jax.models import build_model
from fmat_jax.train_config import (
    RESUMABLE_FIELDS,
    best_metric_mode,
    check_config,
    check_resume_config,
    validation_metric_names,
)
from fmat_jax.train_state import (
    create_train_state,
    init_params_from,
    make_eval_step,
    make_mesh,
    make_optimizer,
    make_train_step,
    model_inputs,
    num_query,
    trainable_modules,
)
from fmat_jax.workdir import WorkdirLock, WorkdirLockedError

log = logging.getLogger("fmat_jax.train")


__all__ = [
    "make_mesh",
    "make_optimizer",
    "model_inputs",
    "create_train_state",
    "make_train_step",
    "trainable_modules",
    "make_eval_step",
    "batch_iterator",
    "train_and_evaluate",
    "check_config",
    "WorkdirLock",
    "WorkdirLockedError",
    "NonFiniteLossError",
    "RESUMABLE_FIELDS",
    "init_params_from",
    "validation_metric_names",
]

class NonFiniteLossError(FloatingPointError):
    """The training loss became NaN or Inf."""


def batch_iterator(records, config: ml_collections.ConfigDict, *, train: bool, start_step: int = 0,
                   batch_size: int | None = None, name: str = "train",
                   cache: ExampleCache | None = None) -> BatchIterator:
    """The :class:`BatchIterator` of a split as the config asks (this process's slice when multi-host)."""
    d = config.data
    return BatchIterator(
        records,
        batch_size=int(batch_size or config.train.batch_size),
        image_size=tuple(d.image_size),
        num_points=int(d.num_points),
        num_query=num_query(config) if train else 0,
        sift_matches=bool(d.sift_matches) or config.model.name == "sift_pointcn",
        num_sift=int(d.num_sift),
        seed=int(config.seed),
        shuffle=train,
        drop_remainder=train,
        start_step=start_step,
        num_steps=int(config.train.num_steps) if train else None,
        process_index=jax.process_index(),
        process_count=jax.process_count(),
        cache_mb=float(d.memory_cache_mb),
        cache=cache,
        roll_deg=float(d.get("augment_roll_deg", 0.0)) if train else 0.0,
        photometric=float(d.get("augment_photometric", 0.0)) if train else 0.0,
        sparse_query_fraction=float(d.get("sparse_query_fraction", 0.5)),
        name=name,
    )


def _truncate_jsonl(path: Path, max_step: int) -> None:
    """Drop log lines written after the checkpoint a run resumes from."""
    if not path.exists():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line).get("step", 0) <= max_step:
                keep.append(line)
        except json.JSONDecodeError:
            continue  # a line cut by the kill
    atomic_write_text(path, "".join(line + "\n" for line in keep))


def _append_jsonl(path: Path, record: Mapping[str, Any]) -> None:
    with path.open("a") as fh:
        fh.write(json.dumps(record) + "\n")


def _json_floats(values: Mapping[str, Any]) -> dict[str, float | None]:
    """Scalar terms or metrics as JSON floats (NaN / inf as null)."""
    return to_jsonable({k: float(np.asarray(v)) for k, v in values.items()})


def evaluate_split(eval_step: Callable, params: Any, records, config, mesh: Mesh, num_pairs: int,
                   cache: ExampleCache | None = None) -> dict[str, float]:
    """Validation metrics over the first ``num_pairs`` pairs of a split (model resolution)."""
    records = list(records)[: max(1, num_pairs)]
    bs = min(int(config.train.batch_size), len(records))
    bs = max(mesh.size, (bs // mesh.size) * mesh.size)
    data_sharding = NamedSharding(mesh, P("data"))
    per_pair: dict[str, list[np.ndarray]] = {}
    with batch_iterator(records, config, train=False, batch_size=bs, name="val", cache=cache) as it:
        for batch in it:
            valid = np.asarray(batch.pop("valid")) > 0
            out = jax.device_get(eval_step(params, shard_batch(batch, data_sharding)))
            for k, v in out.items():
                per_pair.setdefault(k, []).append(np.asarray(v)[valid])
    agg = M.aggregate({k: np.concatenate(v) for k, v in per_pair.items()})
    return {f"val/{k}": v for k, v in agg.items() if k not in ("pairs", "failures")}


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str | os.PathLike[str]) -> dict[str, Any]:
    """Train the model of ``config`` in ``workdir`` (resuming from its last checkpoint).

    Writes ``config.json``, ``metrics.jsonl`` (training terms every ``log_every`` steps and
    validation metrics every ``eval_every`` steps), ``curves.png``, ``checkpoints/`` (last
    ``keep_checkpoints`` plus the best by ``best_metric``) and ``train_summary.json``.

    Before anything is written, the config is checked (:func:`check_config`), the workdir is
    locked (:class:`WorkdirLock`), a saved ``config.json`` is compared with ``config`` and the
    data splits are loaded: a start that fails at any of these leaves the workdir as it was. A
    rerun of a finished run trains nothing and rewrites ``train_summary.json`` with the
    validation metrics of its last checkpoint.

    Returns:
      the summary dict (final step, last validation metrics, throughput).
    Raises:
      ValueError: a bad config (every bad field named), or one that differs from the saved
        ``config.json`` in a field that cannot change on resume.
      WorkdirLockedError: another live process trains in ``workdir``.
      NonFiniteLossError: the loss became NaN/Inf (the last good checkpoint is kept).
    """
    if config.train.distributed:
        kw = {}
        if int(config.train.num_processes) > 0:
            kw["num_processes"] = int(config.train.num_processes)
        if int(config.train.process_id) >= 0:
            kw["process_id"] = int(config.train.process_id)
        jax.distributed.initialize(**kw)
    check_config(config)
    workdir = Path(workdir)
    is_main = jax.process_index() == 0
    created = not workdir.exists()
    lock = WorkdirLock(workdir) if is_main else None
    if lock is not None:
        lock.acquire()
    workdir.mkdir(parents=True, exist_ok=True)
    store: CheckpointStore | None = None
    started = False
    try:
        cfg_path = workdir / "config.json"
        cfg_dict = config.to_dict()
        if cfg_path.exists():
            try:
                saved_cfg = json.loads(cfg_path.read_text())
            except ValueError as err:
                raise ValueError(f"{cfg_path}: the saved config is not valid JSON ({err})") from None
            check_resume_config(saved_cfg, cfg_dict, cfg_path)
        splits = load_splits(config.data, require=("train", "val"))
        if is_main:
            atomic_write_text(cfg_path, config.to_json(indent=2))
        started = True
        store = CheckpointStore(workdir / "checkpoints", max_to_keep=int(config.train.keep_checkpoints),
                                best_metric=config.train.best_metric,
                                best_mode=best_metric_mode(config.train.best_metric))
        return _train(config, workdir, splits, store, is_main)
    finally:
        if store is not None:
            store.close()
        if lock is not None:
            lock.release()
        if created and not started:
            with contextlib.suppress(OSError):
                workdir.rmdir()  # only if empty: a failed first start leaves no folder behind


def _train(config: ml_collections.ConfigDict, workdir: Path, splits: Mapping[str, Any], store: CheckpointStore,
           is_main: bool) -> dict[str, Any]:
    """The training loop of :func:`train_and_evaluate` (config checked, workdir locked, store open)."""
    model = build_model(config.model)
    num_steps = int(config.train.num_steps)
    tx = make_optimizer(config.optim, num_steps, trainable_modules(config))
    mesh = make_mesh()
    repl = NamedSharding(mesh, P())
    data_sharding = NamedSharding(mesh, P("data"))

    state = jax.jit(lambda: create_train_state(config, model, tx), out_shardings=repl)()
    start, state, last_val = _start_state(config, workdir, store, state, repl)
    metrics_path = workdir / "metrics.jsonl"
    if is_main:
        _truncate_jsonl(metrics_path, start)

    train_step = jax.jit(make_train_step(model, tx, config), in_shardings=(repl, data_sharding),
                         out_shardings=(repl, repl), donate_argnums=0)
    eval_step = jax.jit(make_eval_step(model, config), in_shardings=(repl, data_sharding), out_shardings=repl)
    meta = {"config": config.to_dict(), "model_name": config.model.name, "image_size": list(config.data.image_size)}

    val_cache = ExampleCache(float(config.data.memory_cache_mb) / 4)  # decoded once, reused every validation

    def validate(step):
        vals = evaluate_split(eval_step, state["params"], splits["val"], config, mesh,
                              int(config.train.num_val_pairs), cache=val_cache)
        if is_main:
            _append_jsonl(metrics_path, {"step": step, **_json_floats(vals)})
            _plot(metrics_path, workdir / "curves.png")
        return vals

    bs = int(config.train.batch_size)
    pbar = _progress(config, start, num_steps) if is_main else None
    t_log, n_log = time.perf_counter(), 0
    t_start, step = time.perf_counter(), start
    try:
        with batch_iterator(splits["train"], config, train=True, start_step=start) as it:
            for batch in it:
                batch.pop("valid", None)
                state, terms = train_step(state, shard_batch(batch, data_sharding))
                step += 1
                n_log += 1
                loss = _finite_loss(terms, step, store, workdir)
                if pbar is not None:
                    pbar.update(1)
                    pbar.set_postfix(loss=f"{loss:.4g}", refresh=False)
                if _due(step, config.train.log_every, num_steps):
                    dt = time.perf_counter() - t_log
                    rec = {"step": step, **_json_floats(jax.device_get(terms)),
                           "steps_per_s": n_log / max(dt, 1e-9), "pairs_per_s": n_log * bs / max(dt, 1e-9)}
                    if is_main:
                        _append_jsonl(metrics_path, rec)
                    t_log, n_log = time.perf_counter(), 0
                if _due(step, config.train.eval_every, num_steps):
                    last_val = validate(step)
                    if pbar is not None:
                        pbar.write(f"step {step}: " + ", ".join(
                            f"{k}={v:.4g}" for k, v in last_val.items() if k in
                            ("val/M_ED_median", "val/M_EA", "val/NSGD_median", "val/recall@0.05")))
                if _due(step, config.train.checkpoint_every, num_steps):
                    store.save(step, state, metrics=last_val or None, metadata=meta)
    finally:
        if pbar is not None:
            pbar.close()
        store.wait()
    elapsed = time.perf_counter() - t_start
    summary = {
        "step": step,
        "steps_trained_this_run": step - start,
        "seconds_this_run": elapsed,
        "pairs_per_s": (step - start) * bs / max(elapsed, 1e-9),
        "devices": mesh.size,
        "processes": jax.process_count(),
        "best_step": store.best_step(),
        **{k: v for k, v in last_val.items()},
    }
    if is_main:
        atomic_write_json(workdir / "train_summary.json", summary, indent=2)
    return summary


def _start_state(config: ml_collections.ConfigDict, workdir: Path, store: CheckpointStore, state: dict[str, Any],
                 repl: NamedSharding) -> tuple[int, dict[str, Any], dict[str, float]]:
    """``(start step, state, validation metrics)`` a run starts from: the newest step of ``store``
    that reads back intact (damaged ones are moved to ``checkpoints/damaged/``) with the metrics it
    was saved with, else the parameters of ``train.init_from``, else ``state`` as initialized."""
    last_val: dict[str, float] = {}
    start = store.latest_step()
    if start is not None:
        start, state = store.restore_latest_intact(state)
        # the validation metrics it was saved with: carried into later saves and the summary,
        # exactly as in an uninterrupted run
        last_val = {k: float(v) for k, v in (store.metadata(start).get("metrics") or {}).items()
                    if k.startswith("val/") and isinstance(v, (int, float)) and not isinstance(v, bool)}
        log.info("resumed from step %d in %s", start, workdir)
    elif str(config.train.get("init_from", "") or ""):
        fresh = trainable_modules(config) + tuple(str(v) for v in (config.train.get("init_new") or ()))
        params = init_params_from(config.train.init_from, state["params"], fresh)
        state = {**state, "params": jax.device_put(params, repl)}
        log.info("initialized the parameters from %s", config.train.init_from)
    return int(start or 0), state, last_val


def _due(step: int, every: Any, num_steps: int) -> bool:
    """Whether a cadence (``log_every``, ``eval_every``, ``checkpoint_every``) falls on ``step``;
    the last step always counts."""
    return step % int(every) == 0 or step == num_steps


def _finite_loss(terms: Mapping[str, Any], step: int, store: CheckpointStore, workdir: Path) -> float:
    """The step's loss; ``NonFiniteLossError`` when it or the parameters are not finite (checked
    before any save: a non-finite state never reaches a checkpoint)."""
    loss = float(terms["loss"])
    if not math.isfinite(loss) or float(terms["params_finite"]) < 1.0:
        kept = store.latest_step()
        raise NonFiniteLossError(
            f"non-finite loss or parameters at step {step} (loss {loss}); stopping. The "
            f"last good checkpoint (step {kept}) is kept in {workdir / 'checkpoints'}. "
            f"Check the data of this step, or lower optim.learning_rate / optim.clip_norm."
        )
    return loss


def _plot(metrics_path: Path, out: Path) -> None:
    try:
        from fmat_jax.viz import plot_training_curves

        plot_training_curves(metrics_path, out)
    except Exception as exc:  # a picture must never stop training
        log.warning("could not plot training curves: %s", exc)


def _progress(config, start: int, total: int):
    from tqdm import tqdm

    return tqdm(total=total, initial=start, unit="step", dynamic_ncols=True,
                disable=not config.train.progress, file=sys.stderr, desc="train")
