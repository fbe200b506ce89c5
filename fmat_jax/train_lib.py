"""Training: train state, jitted train/eval steps, data parallelism, checkpoints and resume.

``train.py`` is a thin wrapper around :func:`train_and_evaluate`. The train state is a plain
pytree ``{"params", "opt_state", "step"}`` (big_vision style) updated with ``tx.update`` and
``optax.apply_updates``; parameters are replicated and every batch is split over the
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
import errno
import fcntl
import json
import logging
import math
import os
import socket
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from fmat_jax import metrics as M
from fmat_jax.checkpoint import CheckpointStore
from fmat_jax.data.batching import BatchIterator, shard_batch
from fmat_jax.data.examples import ExampleCache
from fmat_jax.data.sources import load_splits
from fmat_jax.losses import batch_loss
from fmat_jax.models import build_model, dummy_inputs, init_params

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
]

# fields that may differ between a run and its resumption (everything else must match)
RESUMABLE_FIELDS = (
    "train.num_steps", "train.log_every", "train.eval_every", "train.num_val_pairs",
    "train.checkpoint_every", "train.progress", "train.process_id", "data.cache_dir",
    "data.memory_cache_mb", "data.render_workers", "eval",
)

# fields added after runs were made, with the value that means "as before" (resume still works)
ADDED_FIELDS = {"train.init_from": "", "model.fc_parametrization": "paper", "model.fc_init_F": [],
                "train.trainable": [], "model.fc_input": "paper"}

Batch = Mapping[str, Any]


class NonFiniteLossError(FloatingPointError):
    """The training loss became NaN or Inf."""


class WorkdirLockedError(RuntimeError):
    """Another live process holds the workdir's ``train.lock``."""


LOCK_NAME = "train.lock"


class WorkdirLock:
    """``<workdir>/train.lock``: held by the one process that trains in a workdir.

    The file holds the holder's pid, host and start time (JSON) and is locked with
    ``fcntl.flock``, which the kernel releases when the holder exits in any way (``kill -9``
    included): a lock file whose lock is free is stale and is taken over (with a warning naming
    the dead holder). On a filesystem without ``flock`` the holder's pid is checked instead
    (same host only; a lock of another host must then be removed by hand). Released (the file
    removed) by :meth:`release` or on leaving a ``with`` block.
    """

    def __init__(self, workdir: str | os.PathLike[str]) -> None:
        self.path = Path(workdir) / LOCK_NAME
        self._fd: int | None = None

    def _holder(self, fd: int | None = None) -> dict[str, Any]:
        try:
            if fd is not None:
                os.lseek(fd, 0, os.SEEK_SET)
                text = os.read(fd, 4096).decode("utf-8", "replace")
            else:
                text = self.path.read_text(encoding="utf-8", errors="replace")
            holder = json.loads(text)
            return holder if isinstance(holder, dict) else {}
        except (OSError, ValueError):
            return {}

    def _refuse(self, holder: Mapping[str, Any]) -> WorkdirLockedError:
        who = f"pid {holder.get('pid', '?')} on {holder.get('host', '?')}, since {holder.get('started', '?')}"
        return WorkdirLockedError(
            f"{self.path.parent}: another process is training in this workdir ({who}; lock file {self.path}). "
            "Two writers would interleave checkpoints and metrics.jsonl: wait for it to finish, stop it, or use "
            "another --workdir."
        )

    def _write_self(self, fd: int) -> None:
        me = {"pid": os.getpid(), "host": socket.gethostname(),
              "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "argv": sys.argv[:8]}
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, (json.dumps(me) + "\n").encode())
        os.fsync(fd)

    def _warn_stale(self, holder: Mapping[str, Any]) -> None:
        if holder:
            log.warning("%s: taking over a stale lock of pid %s on %s (started %s; that process is gone)",
                        self.path, holder.get("pid"), holder.get("host"), holder.get("started"))

    def acquire(self) -> WorkdirLock:
        """Take the lock; ``WorkdirLockedError`` naming the holder when a live process has it."""
        if self._fd is not None:
            return self
        self.path.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(100):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = self._holder(fd)
                os.close(fd)
                raise self._refuse(holder) from None
            except OSError as err:
                os.close(fd)
                if err.errno in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL):
                    return self._acquire_by_pid()
                raise
            try:  # the file we locked must still be the one at the path (a holder may have just released it)
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if not same:
                os.close(fd)
                continue
            self._warn_stale(self._holder(fd))
            self._write_self(fd)
            self._fd = fd
            return self
        raise WorkdirLockedError(f"{self.path}: could not take the lock (it kept being replaced)")

    def _acquire_by_pid(self) -> WorkdirLock:
        """Fallback without ``flock``: ``O_EXCL`` creation, a dead holder's file removed first."""
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
            except FileExistsError:
                holder = self._holder()
                pid = holder.get("pid")
                alive = True
                if holder.get("host") == socket.gethostname() and isinstance(pid, int):
                    try:
                        os.kill(pid, 0)
                    except ProcessLookupError:
                        alive = False
                    except PermissionError:
                        alive = True
                if alive:
                    raise self._refuse(holder) from None
                self._warn_stale(holder)
                self.path.unlink(missing_ok=True)
                continue
            self._write_self(fd)
            self._fd = fd
            return self
        raise self._refuse(self._holder())

    def release(self) -> None:
        """Remove the lock file and release the lock (no-op when not held)."""
        if self._fd is None:
            return
        try:
            self.path.unlink(missing_ok=True)  # while still locked: nobody takes over a file being removed
        finally:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> WorkdirLock:
        return self.acquire()

    def __exit__(self, *exc_info: object) -> None:
        self.release()


def make_mesh(devices: list[Any] | None = None) -> Mesh:
    """A 1-D ``("data",)`` mesh over all (global) devices."""
    devices = jax.devices() if devices is None else devices
    return Mesh(np.asarray(devices), ("data",))


def make_optimizer(optim: ml_collections.ConfigDict, num_steps: int,
                   trainable: Sequence[str] = ()) -> optax.GradientTransformation:
    """AdamW with linear warmup + cosine decay and global-norm clipping; non-finite updates skipped.

    ``trainable``: top-level parameter modules that train (``train.trainable``); the others get a
    zero update (no step, no weight decay). Empty: all of them.
    """
    warmup = int(min(optim.warmup_steps, max(num_steps - 1, 0)))
    schedule = optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=optim.learning_rate,
        warmup_steps=warmup,
        decay_steps=max(num_steps, warmup + 1),
        end_value=optim.learning_rate * optim.end_lr_fraction,
    )
    tx = optax.chain(
        optax.clip_by_global_norm(optim.clip_norm),
        optax.adamw(schedule, weight_decay=optim.weight_decay),
    )
    if trainable:
        keep = frozenset(trainable)
        tx = optax.multi_transform(
            {"train": tx, "frozen": optax.set_to_zero()},
            lambda params: {k: jax.tree.map(lambda _: "train" if k in keep else "frozen", v)
                            for k, v in params.items()},
        )
    # a step whose gradient is not finite is skipped (its loss still stops the run if non-finite)
    return optax.apply_if_finite(tx, max_consecutive_errors=1_000_000)


def model_inputs(batch: Batch, model_name: str, train: bool) -> dict[str, Any]:
    """The keys of a batch that the model reads (dense queries only for E2E during training)."""
    out = {"image1": batch["image1"], "image2": batch["image2"]}
    if model_name == "sift_pointcn":
        out.update(sift1=batch["sift1"], sift2=batch["sift2"], sift_mask=batch["sift_mask"])
    if model_name == "e2e" and train and "query1" in batch and batch["query1"].shape[1] > 0:
        out["query1"] = batch["query1"]
    return out


def _num_query(config: ml_collections.ConfigDict) -> int:
    return int(config.data.num_query) if config.model.name == "e2e" else 0


def create_train_state(config: ml_collections.ConfigDict, model: Any, tx: optax.GradientTransformation) -> dict[str, Any]:
    """``{"params", "opt_state", "step"}`` initialized from ``config.seed``."""
    params = init_params(
        model,
        jax.random.PRNGKey(config.seed),
        tuple(config.data.image_size),
        num_sift=int(config.data.num_sift),
        num_queries=_num_query(config) or None,
    )
    return {"params": params, "opt_state": tx.init(params), "step": jnp.zeros((), jnp.int32)}


def init_params_from(path: str | os.PathLike, like: Any, fresh: Sequence[str] = ()) -> Any:
    """The parameters of the run at ``path`` (best if kept, else latest), checked against ``like``.

    ``path`` may also name a shipped model (``fmat_jax.pretrained.names()``, e.g. ``"quickstart"``).

    For fine-tuning (``train.init_from``): e.g. a size-free E2E-w8pt trained at 128x416, continued
    at 256x832. The optimizer state starts fresh.

    ``fresh``: top-level modules that may be missing from the run at ``path`` (the trainable ones,
    ``train.trainable``): those keep their value in ``like`` (staged training: e.g. an fc head on
    the matcher and PointCN of a w8pt run, whose head has no parameters). Every other module
    must be there with the same shapes; a module the run has and this model does not is refused.

    Raises:
      FileNotFoundError / ValueError: no checkpoint at ``path``, or parameters of another model
        (the first differing paths and shapes are named).
    """
    from fmat_jax import pretrained
    from fmat_jax.checkpoint import restore_for_inference
    from fmat_jax.models import param_shape_differences

    if isinstance(path, str) and pretrained.is_name(path):
        path = pretrained.path(path)  # a shipped model (ValueError listing them if unknown)
    params, _ = restore_for_inference(path)
    params = dict(params)
    for k in fresh:
        if k in like and k not in params:
            params[k] = like[k]
    diff = param_shape_differences(like, params)
    if diff:
        raise ValueError(f"train.init_from={path}: its parameters do not fit this config's model; first "
                         f"differences (path, shape): {diff}")
    return jax.tree.map(lambda new, old: np.asarray(new, dtype=old.dtype), params, like)


def trainable_modules(config: ml_collections.ConfigDict) -> tuple[str, ...]:
    """``train.trainable`` as a tuple of top-level parameter module names (``()``: all train)."""
    return tuple(str(v) for v in (config.train.get("trainable") or ()))


def make_train_step(model: Any, tx: optax.GradientTransformation, config: ml_collections.ConfigDict) -> Callable:
    """``train_step(state, batch) -> (state, terms)``: one optimizer step on the batch mean loss.

    With ``train.trainable`` set, the gradient is taken with respect to those modules only (the
    frozen ones enter the loss as constants, so their backward pass is not computed) and is zero
    for the others; ``tx`` (:func:`make_optimizer` with the same list) leaves them unchanged.
    """
    loss_cfg = dict(config.loss)
    num_steps = int(config.train.num_steps)
    name = config.model.name
    keep = frozenset(trainable_modules(config))

    def train_step(state, batch):
        progress = state["step"].astype(jnp.float32) / max(num_steps, 1)
        params_all = state["params"]
        frozen = {k: jax.lax.stop_gradient(v) for k, v in params_all.items() if keep and k not in keep}

        def loss_fn(train_params):
            out = model.apply({"params": {**frozen, **train_params}}, model_inputs(batch, name, train=True))
            return batch_loss(out, batch, loss_cfg, progress)

        train_params = {k: v for k, v in params_all.items() if k not in frozen}
        (loss, terms), grads = jax.value_and_grad(loss_fn, has_aux=True)(train_params)
        grads = {k: (grads[k] if k in grads else jax.tree.map(jnp.zeros_like, v)) for k, v in params_all.items()}
        updates, opt_state = tx.update(grads, state["opt_state"], state["params"])
        params = optax.apply_updates(state["params"], updates)
        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(params)]))
        terms = dict(terms, grad_norm=optax.tree.norm(grads), params_finite=finite.astype(jnp.float32))
        return {"params": params, "opt_state": opt_state, "step": state["step"] + 1}, terms

    return train_step


def make_eval_step(model: Any, config: ml_collections.ConfigDict) -> Callable:
    """``eval_step(params, batch) -> per-pair metrics`` at the model's input resolution."""
    H, W = (int(v) for v in config.data.image_size)
    size = jnp.array([W, H], jnp.float32)
    name = config.model.name

    def per_pair(F, ex, key):
        p1, p2, mask = ex["points1"], ex["points2"], ex["points_mask"]
        angle, n_in = M.inlier_epipolar_angle(F, ex["F"], p1, p2, mask)
        return {
            "M_EC": M.epipolar_constraint(F, p1, p2, mask),
            "M_ED": M.symmetric_epipolar_distance(F, p1, p2, mask),
            "M_EA": angle,
            "n_inliers": n_in,
            "n_points": jnp.sum(mask),
            "NSGD": M.nsgd(ex["F"], F, size, size, key),
        }

    def eval_step(params, batch):
        out = model.apply({"params": params}, model_inputs(batch, name, train=False))
        keys = jax.random.split(jax.random.PRNGKey(0), out["F"].shape[0])
        ex = {k: batch[k] for k in ("F", "points1", "points2", "points_mask")}
        return jax.vmap(per_pair)(out["F"], ex, keys)

    return eval_step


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
        num_query=_num_query(config) if train else 0,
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


# -------------------------------------------------------------------------------------------
# config checks (before anything is written)

# the per-pair metrics of make_eval_step, reduced by metrics.aggregate into the val/ names
_EVAL_TERMS = ("M_EC", "M_ED", "M_EA", "n_inliers", "n_points", "NSGD")


def validation_metric_names() -> list[str]:
    """The ``val/...`` names :func:`evaluate_split` reports (candidates for ``train.best_metric``)."""
    agg = M.aggregate({k: np.ones(1) for k in _EVAL_TERMS})
    return sorted(f"val/{k}" for k in agg if k not in ("pairs", "failures"))


def best_metric_mode(metric: str) -> str:
    """``"max"`` for the validation metrics where higher is better (recall, EA coverage), else ``"min"``."""
    return "max" if metric.startswith(("val/recall@", "val/EA_coverage")) else "min"


def _int_field(config: ml_collections.ConfigDict, name: str, minimum: int, errors: list[str]) -> int | None:
    section, field = name.split(".")
    value = config[section].get(field)
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        errors.append(f"{name}: expected an integer >= {minimum}, found {value!r}")
        return None
    if value < minimum:
        errors.append(f"{name}: expected an integer >= {minimum}, found {value}")
        return None
    return int(value)


def _float_field(config: ml_collections.ConfigDict, name: str, low: float, high: float, errors: list[str],
                 low_open: bool = False) -> None:
    section, field = name.split(".")
    value = config[section].get(field)
    ok = isinstance(value, (int, float, np.number)) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (value > low if low_open else value >= low) and value <= high
    if not ok:
        bound = f"{'(' if low_open else '['}{low:g}, {high:g}]"
        errors.append(f"{name}: expected a finite number in {bound}, found {value!r}")


def check_config(config: ml_collections.ConfigDict, num_devices: int | None = None) -> None:
    """Refuse a config that cannot train, naming every bad field, before anything is written.

    Checks the counts and cadences of ``train`` (``batch_size`` >= 1 and divisible by the
    ``num_devices`` devices, default ``jax.device_count()``; ``num_steps``, ``log_every``,
    ``eval_every``, ``checkpoint_every``, ``keep_checkpoints``, ``num_val_pairs`` >= 1), that
    ``train.best_metric`` is a metric validation reports, the optimizer numbers, and the sizes
    of ``data``; then builds the model and traces its initialization abstractly
    (``jax.eval_shape``, nothing compiled) at ``data.image_size`` with the training inputs
    (E2E: ``data.num_query`` dense queries), which catches an input size the network cannot
    take or a head that does not fit the query count.

    Raises:
      ValueError: listing the bad fields (what was expected, what was found).
    """
    errors: list[str] = []
    batch = _int_field(config, "train.batch_size", 1, errors)
    n_dev = int(jax.device_count() if num_devices is None else num_devices)
    if batch is not None and batch % n_dev:
        errors.append(f"train.batch_size: expected a multiple of the {n_dev} devices, found {batch}")
    for name in ("train.num_steps", "train.log_every", "train.eval_every", "train.checkpoint_every",
                 "train.keep_checkpoints", "train.num_val_pairs", "data.num_points", "data.num_sift"):
        _int_field(config, name, 1, errors)
    _int_field(config, "data.num_query", 0, errors)
    _int_field(config, "optim.warmup_steps", 0, errors)
    _float_field(config, "optim.learning_rate", 0.0, math.inf, errors)
    _float_field(config, "optim.weight_decay", 0.0, math.inf, errors)
    _float_field(config, "optim.end_lr_fraction", 0.0, 1.0, errors)
    _float_field(config, "optim.clip_norm", 0.0, math.inf, errors, low_open=True)
    metric = config.train.get("best_metric")
    names = validation_metric_names()
    if metric not in names:
        errors.append(f"train.best_metric: expected one of {names}, found {metric!r}")
    size = config.data.get("image_size")
    if (not isinstance(size, (list, tuple)) or len(size) != 2
            or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 1 for v in size)):
        errors.append(f"data.image_size: expected (H, W), two integers >= 1, found {size!r}")
        size = None
    if errors:
        raise ValueError("config: " + "; ".join(errors))
    try:
        model = build_model(config.model)
        inputs = dummy_inputs(model, tuple(int(v) for v in size), num_sift=int(config.data.num_sift),
                              num_queries=_num_query(config) or None)
        shapes = jax.eval_shape(model.init, jax.random.PRNGKey(0), inputs)
    except (ValueError, TypeError) as err:
        raise ValueError(
            f"config: model.name={config.model.get('name')!r} cannot train at data.image_size={tuple(size)} "
            f"with data.num_query={_num_query(config)}: {err}"
        ) from None
    modules = sorted(shapes["params"])
    unknown = [m for m in trainable_modules(config) if m not in modules]
    if unknown:
        raise ValueError(f"config: train.trainable: {unknown} are not parameter modules of model.name="
                         f"{config.model.get('name')!r}; expected some of {modules} (or () to train all)")


# -------------------------------------------------------------------------------------------
# run directory helpers


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = list(v) if isinstance(v, tuple) else v
    return out


def _check_resume_config(saved: Mapping[str, Any], current: Mapping[str, Any], path: Path) -> None:
    a, b = _flatten(saved), _flatten(json.loads(json.dumps(current)))
    for k, default in ADDED_FIELDS.items():  # runs started before a field existed had its default
        if k not in a and b.get(k) == default:
            a[k] = default
    diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k)
                  and not any(k == f or k.startswith(f + ".") for f in RESUMABLE_FIELDS))
    if diff:
        details = "; ".join(f"{k}: saved {a.get(k)!r}, now {b.get(k)!r}" for k in diff[:8])
        raise ValueError(
            f"{path}: this run directory was started with a different config ({details}). "
            f"Use a new --workdir, or resume with the saved config: "
            f"python train.py --config {path} --workdir {path.parent}"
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
    tmp = path.with_suffix(".tmp")
    tmp.write_text("".join(line + "\n" for line in keep))
    os.replace(tmp, path)


def _json_value(v: Any) -> Any:
    v = np.asarray(v)
    f = float(v)
    return f if math.isfinite(f) else None


def _append_jsonl(path: Path, record: Mapping[str, Any]) -> None:
    with path.open("a") as fh:
        fh.write(json.dumps(record) + "\n")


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
            _check_resume_config(saved_cfg, cfg_dict, cfg_path)
        splits = load_splits(config.data, require=("train", "val"))
        if is_main:
            tmp = cfg_path.with_suffix(".tmp")
            tmp.write_text(config.to_json(indent=2))
            os.replace(tmp, cfg_path)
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
    cfg_dict = config.to_dict()
    last_val: dict[str, float] = {}
    start = store.latest_step()
    if start is not None:
        # the newest step that reads back intact; damaged ones are moved to checkpoints/damaged/
        start, state = store.restore_latest_intact(state)
        # the validation metrics it was saved with: carried into later saves and the summary,
        # exactly as in an uninterrupted run
        last_val = {k: float(v) for k, v in (store.metadata(start).get("metrics") or {}).items()
                    if k.startswith("val/") and isinstance(v, (int, float)) and not isinstance(v, bool)}
        log.info("resumed from step %d in %s", start, workdir)
    elif str(config.train.get("init_from", "") or ""):
        params = init_params_from(config.train.init_from, state["params"], trainable_modules(config))
        state = {**state, "params": jax.device_put(params, repl)}
        log.info("initialized the parameters from %s", config.train.init_from)
    start = int(start or 0)
    metrics_path = workdir / "metrics.jsonl"
    if is_main:
        _truncate_jsonl(metrics_path, start)

    train_step = jax.jit(make_train_step(model, tx, config), in_shardings=(repl, data_sharding),
                         out_shardings=(repl, repl), donate_argnums=0)
    eval_step = jax.jit(make_eval_step(model, config), in_shardings=(repl, data_sharding), out_shardings=repl)
    meta = {"config": cfg_dict, "model_name": config.model.name, "image_size": list(config.data.image_size)}

    val_cache = ExampleCache(float(config.data.memory_cache_mb) / 4)  # decoded once, reused every validation

    def validate(step):
        vals = evaluate_split(eval_step, state["params"], splits["val"], config, mesh,
                              int(config.train.num_val_pairs), cache=val_cache)
        if is_main:
            _append_jsonl(metrics_path, {"step": step, **{k: _json_value(v) for k, v in vals.items()}})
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
                loss = float(terms["loss"])
                if not math.isfinite(loss) or float(terms["params_finite"]) < 1.0:
                    # checked before any save: a non-finite state never reaches a checkpoint
                    kept = store.latest_step()
                    raise NonFiniteLossError(
                        f"non-finite loss or parameters at step {step} (loss {loss}); stopping. The "
                        f"last good checkpoint (step {kept}) is kept in {workdir / 'checkpoints'}. "
                        f"Check the data of this step, or lower optim.learning_rate / optim.clip_norm."
                    )
                if pbar is not None:
                    pbar.update(1)
                    pbar.set_postfix(loss=f"{loss:.4g}", refresh=False)
                if step % int(config.train.log_every) == 0 or step == num_steps:
                    dt = time.perf_counter() - t_log
                    rec = {"step": step, **{k: _json_value(v) for k, v in jax.device_get(terms).items()},
                           "steps_per_s": n_log / max(dt, 1e-9), "pairs_per_s": n_log * bs / max(dt, 1e-9)}
                    if is_main:
                        _append_jsonl(metrics_path, rec)
                    t_log, n_log = time.perf_counter(), 0
                if step % int(config.train.eval_every) == 0 or step == num_steps:
                    last_val = validate(step)
                    if pbar is not None:
                        pbar.write(f"step {step}: " + ", ".join(
                            f"{k}={v:.4g}" for k, v in last_val.items() if k in
                            ("val/M_ED_median", "val/M_EA", "val/NSGD_median", "val/recall@0.05")))
                if step % int(config.train.checkpoint_every) == 0 or step == num_steps:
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
        tmp = workdir / "train_summary.json.tmp"
        tmp.write_text(json.dumps(summary, indent=2))
        os.replace(tmp, workdir / "train_summary.json")
    return summary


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
