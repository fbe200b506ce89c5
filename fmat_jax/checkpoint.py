"""Checkpoints of the training state: save, restore latest / best, restore for inference.

This is the only module of the project that imports orbax; everything else passes plain pytrees
(dicts of jax / numpy arrays). A training state is a mapping with a ``"params"`` entry, e.g.
``{"params", "opt_state", "step", "rng"}`` (raw ``uint32`` PRNG keys from
``jax.random.PRNGKey``; typed keys from ``jax.random.key`` also round-trip).

Layout on disk (orbax ``CheckpointManager``, tested with orbax-checkpoint 0.12.13)::

    <directory>/last/<step>/params/     the "params" subtree          (StandardSave)
    <directory>/last/<step>/rest/       everything else of the state  (StandardSave)
    <directory>/last/<step>/metadata/   JSON: {"step", "metrics", ...user metadata}  (JsonSave)
    <directory>/best/<step>/...         the same items, one step: the best on the validation metric

``params`` and ``rest`` are separate items so that inference restores the parameters alone,
without building an optimizer (``restore_params``, ``restore_for_inference``).

Saves are atomic: orbax writes ``<step>.orbax-checkpoint-tmp-*`` and renames it to ``<step>``
once every item is written, so a process killed mid-save leaves the previous steps intact; the
unfinished temporary directory is removed the next time a ``CheckpointStore`` opens the folder.

Example::

    store = CheckpointStore(workdir / "checkpoints", max_to_keep=3)
    store.save(step, state, metrics={"val/nsgd": 0.03}, metadata={"config": cfg.to_dict()})
    state = store.restore_latest(state)               # resume, onto the target's shardings
    params, meta = restore_for_inference(workdir)     # best step if any, else the latest
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import jax
import numpy as np
import orbax.checkpoint as ocp

__all__ = ["CheckpointStore", "restore_for_inference"]

PyTree = Any
Which = Literal["latest", "best"]

_PARAMS, _REST, _METADATA = "params", "rest", "metadata"
_LAST_DIR, _BEST_DIR, _RUN_SUBDIR = "last", "best", "checkpoints"
_TMP_MARKER = ".orbax-checkpoint-tmp"
_STEP_MARKER = "_CHECKPOINT_METADATA"  # written by orbax in every finished step directory
_RESERVED_METADATA_KEYS = ("step", "metrics")


def _item_handlers() -> dict[str, ocp.CheckpointHandler]:
    """Handlers of the three items, given explicitly so a fresh manager can restore any item."""
    return {
        _PARAMS: ocp.StandardCheckpointHandler(),
        _REST: ocp.StandardCheckpointHandler(),
        _METADATA: ocp.JsonCheckpointHandler(),
    }


def _make_manager(
    directory: Path, *, max_to_keep: int | None, async_save: bool, read_only: bool
) -> ocp.CheckpointManager:
    if read_only:
        options = ocp.CheckpointManagerOptions(
            read_only=True, create=False, save_interval_steps=0, max_to_keep=None
        )
    else:
        options = ocp.CheckpointManagerOptions(
            max_to_keep=max_to_keep,
            create=True,
            # Remove the `<step>.orbax-checkpoint-tmp-*` left by a process killed mid-save.
            cleanup_tmp_directories=True,
            enable_async_checkpointing=async_save,
        )
    return ocp.CheckpointManager(os.fspath(directory), options=options, item_handlers=_item_handlers())


def _split_state(state: PyTree, where: str) -> tuple[PyTree, dict[str, Any]]:
    """Split a state mapping into its ``"params"`` subtree and a dict of everything else."""
    if not isinstance(state, Mapping):
        raise ValueError(f"{where}: expected a mapping with a 'params' entry, found {type(state).__name__}")
    if _PARAMS not in state:
        raise ValueError(f"{where}: expected a 'params' entry, found keys {sorted(map(str, state))}")
    rest = {k: v for k, v in state.items() if k != _PARAMS}
    return state[_PARAMS], rest


def _abstract(tree: PyTree) -> PyTree:
    """Shape/dtype/sharding skeleton of a target tree (jax arrays keep their sharding; numpy
    scalars such as ``np.int32(3)`` become 0-d numpy targets, see ``_like_target``)."""

    def leaf(x: Any) -> Any:
        if isinstance(x, np.generic):
            return jax.ShapeDtypeStruct((), x.dtype)
        return ocp.utils.to_shape_dtype_struct(x)

    return jax.tree.map(leaf, tree)


def _like_target(target: PyTree, restored: PyTree) -> PyTree:
    """Give numpy-scalar target leaves back as numpy scalars (orbax returns 0-d arrays)."""
    return jax.tree.map(lambda t, r: np.asarray(r)[()] if isinstance(t, np.generic) else r, target, restored)


def _path_name(path: tuple[Any, ...]) -> str:
    parts = []
    for key in path:
        for attr in ("key", "idx", "name"):
            if hasattr(key, attr):
                parts.append(str(getattr(key, attr)))
                break
        else:
            parts.append(str(key))
    return "/".join(parts)


def _check_against_saved(target: PyTree, saved: PyTree, where: str) -> None:
    """Refuse a target whose leaf shapes or dtypes differ from the saved ones.

    orbax would silently cast dtypes; shapes it checks too, but only while reading. Leaves are
    matched by their key path (dict key, sequence index or attribute name); tree-structure
    mismatches (missing / extra leaves) are left to orbax, whose ValueError names the leaves.
    """
    saved_leaves = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(saved)[0]:
        if getattr(leaf, "dtype", None) is not None and getattr(leaf, "shape", None) is not None:
            saved_leaves[_path_name(path)] = (tuple(leaf.shape), np.dtype(leaf.dtype))
    mismatches = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(target)[0]:
        name = _path_name(path)
        dtype, shape = getattr(leaf, "dtype", None), getattr(leaf, "shape", None)
        if dtype is None or shape is None or name not in saved_leaves:
            continue
        if jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key):
            continue  # typed PRNG keys: orbax stores their key data and checks the impl itself
        saved_shape, saved_dtype = saved_leaves[name]
        if tuple(shape) != saved_shape or np.dtype(dtype) != saved_dtype:
            mismatches.append(
                f"{name}: target {np.dtype(dtype)}{list(shape)}, saved {saved_dtype}{list(saved_shape)}"
            )
    if mismatches:
        raise ValueError(f"{where}: the restore target differs from the checkpoint: " + "; ".join(mismatches))


def _to_json(value: Any, where: str) -> Any:
    """Convert metrics / metadata to JSON types (numpy and jax scalars and arrays included).

    Non-finite floats stay floats (written as NaN / Infinity, which Python's json reads back).
    """
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, Mapping):
        return {str(k): _to_json(v, f"{where}.{k}") for k, v in value.items()}
    if hasattr(value, "to_dict") and callable(value.to_dict):  # ml_collections.ConfigDict
        return _to_json(value.to_dict(), where)
    if isinstance(value, (list, tuple)):
        return [_to_json(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, (np.ndarray, np.generic, jax.Array)):
        return np.asarray(value).tolist()
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    raise ValueError(f"{where}: expected a JSON-serializable value, found {type(value).__name__}")


def _metric_value(metrics: Mapping[str, Any] | None, name: str) -> float | None:
    """The finite value of metric ``name``, or None when absent or not finite."""
    if not metrics or name not in metrics or metrics[name] is None:
        return None
    array = np.asarray(metrics[name])
    if array.size != 1 or not np.issubdtype(array.dtype, np.number):
        raise ValueError(f"metrics[{name!r}]: expected a numeric scalar, found {array.dtype}{list(array.shape)}")
    value = float(array.reshape(()))
    return value if math.isfinite(value) else None


class CheckpointStore:
    """The last ``max_to_keep`` steps in ``<directory>/last`` and the best one in ``<directory>/best``.

    Args:
      directory: folder of the store (created unless ``read_only``), e.g. ``<workdir>/checkpoints``.
      max_to_keep: number of most recent steps kept in ``last/``.
      keep_best: also keep the step with the best ``metrics[best_metric]`` in ``best/`` (one step,
        even when it is older than the last ``max_to_keep``). NaN / inf / missing metrics never
        count as best.
      best_metric: key of the validation metric in the ``metrics`` dict given to ``save``.
      best_mode: ``"min"`` (lower is better, e.g. NSGD) or ``"max"``.
      async_save: let orbax write in a background thread; call ``wait()`` before reading the
        files from another process, and do not mutate numpy arrays of a state being saved.
      read_only: open an existing store for restoring only (no folder created, nothing deleted).

    Re-opening an existing folder resumes: the best value is read back from ``best/``'s metadata,
    so a later, worse metric does not replace it.
    """

    def __init__(
        self,
        directory: str | os.PathLike,
        max_to_keep: int = 3,
        keep_best: bool = True,
        best_metric: str = "val/nsgd",
        best_mode: Literal["min", "max"] = "min",
        async_save: bool = False,
        *,
        read_only: bool = False,
    ) -> None:
        if best_mode not in ("min", "max"):
            raise ValueError(f"CheckpointStore best_mode: expected 'min' or 'max', found {best_mode!r}")
        if max_to_keep < 1:
            raise ValueError(f"CheckpointStore max_to_keep: expected >= 1, found {max_to_keep}")
        self.directory = Path(directory).expanduser().absolute()
        if read_only and not self.directory.is_dir():
            raise FileNotFoundError(f"checkpoint directory {self.directory} does not exist")
        self.best_metric = best_metric
        self.best_mode = best_mode
        self.read_only = read_only
        self._last = _make_manager(
            self.directory / _LAST_DIR, max_to_keep=max_to_keep, async_save=async_save, read_only=read_only
        )
        best_dir = self.directory / _BEST_DIR
        self._best: ocp.CheckpointManager | None = None
        if (keep_best and not read_only) or (read_only and best_dir.is_dir()):
            self._best = _make_manager(best_dir, max_to_keep=1, async_save=async_save, read_only=read_only)
        self._best_value: float | None = None
        if self._best is not None and self._best.latest_step() is not None:
            meta = self.metadata(self._best.latest_step(), which="best")
            self._best_value = _metric_value(meta.get("metrics"), best_metric)
        self._keep_best = keep_best and not read_only

    # -- saving ---------------------------------------------------------------------------------

    def _is_better(self, value: float) -> bool:
        if self._best_value is None:
            return True
        return value < self._best_value if self.best_mode == "min" else value > self._best_value

    def save(
        self,
        step: int,
        state: Mapping[str, PyTree],
        metrics: Mapping[str, Any] | None = None,
        force: bool = False,
        *,
        metadata: Mapping[str, Any] | None = None,
    ) -> bool:
        """Save ``state`` at ``step`` in ``last/``, and in ``best/`` when the metric improves.

        Args:
          step: training step (saves at or before the latest saved step are skipped unless
            ``force``; an existing step is never overwritten).
          state: mapping with a ``"params"`` entry; all leaves arrays or Python scalars.
          metrics: scalar metrics stored in the step's JSON metadata; ``metrics[best_metric]``
            decides the best step.
          force: save even when orbax's policy would skip this step.
          metadata: extra JSON-serializable entries for the step's metadata (e.g. ``{"config":
            cfg.to_dict()}``); the keys ``"step"`` and ``"metrics"`` are reserved.

        Returns:
          True when something was written (last and/or best).
        """
        if self.read_only:
            raise ValueError(f"CheckpointStore {self.directory} was opened read_only; cannot save")
        params, rest = _split_state(state, f"CheckpointStore.save(step={step}) state")
        meta: dict[str, Any] = {"step": int(step), "metrics": _to_json(dict(metrics or {}), "metrics")}
        for key, value in (metadata or {}).items():
            if key in _RESERVED_METADATA_KEYS:
                raise ValueError(
                    f"CheckpointStore.save metadata: key {key!r} is reserved ({_RESERVED_METADATA_KEYS})"
                )
            meta[str(key)] = _to_json(value, f"metadata.{key}")
        items = {_PARAMS: ocp.args.StandardSave(params), _METADATA: ocp.args.JsonSave(meta)}
        if rest:
            items[_REST] = ocp.args.StandardSave(rest)
        args = ocp.args.Composite(**items)

        value = _metric_value(metrics, self.best_metric)  # validated before anything is written
        saved = False
        if step not in self._last.all_steps():
            saved = bool(self._last.save(int(step), args=args, force=force))
        if self._keep_best and self._best is not None and value is not None and self._is_better(value):
            if step not in self._best.all_steps():
                # `force`: the decision is ours; max_to_keep=1 drops the previous best after the
                # new one is renamed into place.
                saved = bool(self._best.save(int(step), args=args, force=True)) or saved
                self._best_value = value
        return saved

    def wait(self) -> None:
        """Block until pending asynchronous saves are finished."""
        self._last.wait_until_finished()
        if self._best is not None:
            self._best.wait_until_finished()

    def close(self) -> None:
        """Wait for pending saves and release orbax's resources."""
        self._last.close()
        if self._best is not None:
            self._best.close()

    def __enter__(self) -> CheckpointStore:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # -- queries --------------------------------------------------------------------------------

    def _manager(self, which: str) -> ocp.CheckpointManager:
        if which == "latest":
            return self._last
        if which == "best":
            if self._best is None:
                raise ValueError(
                    f"CheckpointStore {self.directory}: no best checkpoints kept "
                    f"(keep_best=False or no {_BEST_DIR}/ folder)"
                )
            return self._best
        raise ValueError(f"which: expected 'latest' or 'best', found {which!r}")

    def latest_step(self) -> int | None:
        """The most recent step in ``last/``, or None when nothing was saved."""
        return self._last.latest_step()

    def best_step(self) -> int | None:
        """The step kept in ``best/``, or None."""
        return None if self._best is None else self._best.latest_step()

    def best_value(self) -> float | None:
        """The best finite value of ``best_metric`` seen so far (or read back on re-opening)."""
        return self._best_value

    def all_steps(self, which: Which = "latest") -> list[int]:
        """Steps kept in ``last/`` (``which="latest"``) or ``best/`` (``"best"``), ascending."""
        return sorted(self._manager(which).all_steps())

    def _resolve_step(self, step: int | None, which: str) -> int:
        manager = self._manager(which)
        steps = manager.all_steps()
        folder = self.directory / (_LAST_DIR if which == "latest" else _BEST_DIR)
        if step is None:
            if not steps:
                raise FileNotFoundError(f"no checkpoint steps saved in {folder}")
            return max(steps)
        if step not in steps:
            raise FileNotFoundError(f"step {step} not found in {folder}; saved steps: {sorted(steps)}")
        return int(step)

    def metadata(self, step: int | None = None, which: Which = "latest") -> dict[str, Any]:
        """The JSON metadata of a step: ``{"step", "metrics", ...}`` (latest step by default)."""
        step = self._resolve_step(step, which)
        args = ocp.args.Composite(**{_METADATA: ocp.args.JsonRestore()})
        out = self._manager(which).restore(step, args=args)
        return dict(out[_METADATA])

    # -- restoring ------------------------------------------------------------------------------

    def restore(
        self, target: Mapping[str, PyTree], step: int | None = None, which: Which = "latest"
    ) -> dict[str, PyTree]:
        """Restore a full state onto ``target``'s structure, shapes, dtypes and shardings.

        Args:
          target: a state like the saved one (concrete arrays or ``jax.ShapeDtypeStruct`` with
            shardings); jax arrays land with the target leaf's sharding, numpy leaves come back
            as numpy arrays.
          step: step to restore (default: the newest in the chosen folder).
          which: ``"latest"`` (``last/``) or ``"best"`` (``best/``).

        Returns:
          A dict with the target's keys.
        """
        step = self._resolve_step(step, which)
        manager = self._manager(which)
        where = f"{manager.directory}/{step}"
        params_t, rest_t = _split_state(target, f"restore target for {where}")
        saved_meta = manager.item_metadata(step)
        items = {_PARAMS: ocp.args.StandardRestore(_abstract(params_t))}
        if rest_t:
            if saved_meta.get(_REST) is None:
                raise ValueError(
                    f"{where}: target has entries {sorted(rest_t)} besides 'params' "
                    "but the checkpoint holds only 'params'"
                )
            items[_REST] = ocp.args.StandardRestore(_abstract(rest_t))
        for name in items:
            part = params_t if name == _PARAMS else rest_t
            _check_against_saved(part, saved_meta[name].tree, f"{where}/{name}")
        try:
            out = manager.restore(step, args=ocp.args.Composite(**items))
        except ValueError as err:
            raise ValueError(f"{where}: checkpoint does not match the restore target: {err}") from err
        state = dict(_like_target(rest_t, out[_REST])) if rest_t else {}
        state[_PARAMS] = _like_target(params_t, out[_PARAMS])
        return {key: state[key] for key in target}

    def restore_latest(self, target_state: Mapping[str, PyTree]) -> dict[str, PyTree]:
        """Restore the newest step of ``last/`` onto ``target_state`` (see ``restore``)."""
        return self.restore(target_state, which="latest")

    def restore_best(self, target_state: Mapping[str, PyTree]) -> dict[str, PyTree]:
        """Restore the step kept in ``best/`` onto ``target_state`` (see ``restore``)."""
        return self.restore(target_state, which="best")

    def restore_params(
        self, step: int | None = None, which: Which = "latest", target: PyTree | None = None
    ) -> PyTree:
        """Restore only the ``"params"`` subtree (no optimizer state, no optax needed).

        Args:
          step: step to restore (default: the newest in the chosen folder).
          which: ``"latest"`` or ``"best"``.
          target: optional params tree giving shapes/dtypes/shardings; by default the saved
            shapes and dtypes are used and arrays are placed on ``jax.devices()[0]``.
        """
        step = self._resolve_step(step, which)
        manager = self._manager(which)
        saved = manager.item_metadata(step)[_PARAMS].tree
        where = f"{manager.directory}/{step}/{_PARAMS}"
        if target is None:
            abstract = _default_abstract(saved)
        else:
            _check_against_saved(target, saved, where)
            abstract = _abstract(target)
        try:
            args = ocp.args.Composite(**{_PARAMS: ocp.args.StandardRestore(abstract)})
            out = manager.restore(step, args=args)
        except ValueError as err:
            raise ValueError(f"{where}: checkpoint does not match the restore target: {err}") from err
        return out[_PARAMS] if target is None else _like_target(target, out[_PARAMS])


def _default_abstract(saved: PyTree) -> PyTree:
    """Targets from saved array metadata, placed on the first local device (whatever the saved
    sharding was, so a run trained on several devices restores on one)."""
    sharding = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])

    def leaf(meta: Any) -> Any:
        if hasattr(meta, "shape") and hasattr(meta, "dtype") and meta.shape is not None:
            return jax.ShapeDtypeStruct(tuple(meta.shape), meta.dtype, sharding=sharding)
        return meta

    return jax.tree.map(leaf, saved)


def _is_step_dir(path: Path) -> bool:
    return (path / _STEP_MARKER).is_file() and (path / _PARAMS).is_dir()


def restore_for_inference(
    path: str | os.PathLike, which: Literal["auto", "latest", "best"] = "auto"
) -> tuple[PyTree, dict[str, Any]]:
    """Restore the parameters and JSON metadata of a saved run, without optimizer state.

    Args:
      path: a run directory (holding ``checkpoints/``), a checkpoints directory (holding
        ``last/`` and/or ``best/``), or one step directory (e.g. ``checkpoints/best/1200``).
      which: for a run or checkpoints directory: ``"best"``, ``"latest"``, or ``"auto"`` (the
        best step when one was kept, else the latest).

    Returns:
      ``(params, metadata)``: params as jax arrays on the first local device, metadata the
      step's dict ``{"step", "metrics", ...}`` (e.g. ``"config"`` as saved by training).

    Raises:
      FileNotFoundError: ``path`` does not exist, or no step was saved there.
      ValueError: ``path`` is not a checkpoint (the message lists what was looked for).
    """
    path = Path(path).expanduser().absolute()
    if not path.exists():
        raise FileNotFoundError(f"restore_for_inference: {path} does not exist")
    if which not in ("auto", "latest", "best"):
        raise ValueError(f"restore_for_inference which: expected 'auto', 'latest' or 'best', found {which!r}")
    if not path.is_dir():
        raise ValueError(f"restore_for_inference: expected a directory, found the file {path}")
    if _TMP_MARKER in path.name:
        raise ValueError(f"restore_for_inference: {path} is an unfinished save (orbax temporary directory)")

    if _is_step_dir(path):
        checkpointer = ocp.Checkpointer(ocp.CompositeCheckpointHandler(**_item_handlers()))
        saved = checkpointer.metadata(path).item_metadata[_PARAMS].tree
        out = checkpointer.restore(
            path,
            args=ocp.args.Composite(
                **{
                    _PARAMS: ocp.args.StandardRestore(_default_abstract(saved)),
                    _METADATA: ocp.args.JsonRestore(),
                }
            ),
        )
        return out[_PARAMS], dict(out[_METADATA] or {})

    ckpt_dir = path / _RUN_SUBDIR if (path / _RUN_SUBDIR).is_dir() else path
    if not ((ckpt_dir / _LAST_DIR).is_dir() or (ckpt_dir / _BEST_DIR).is_dir()):
        found = sorted(p.name for p in path.iterdir())[:20]
        raise ValueError(
            f"restore_for_inference: {path} is not a checkpoint; looked for {path / _RUN_SUBDIR}/, "
            f"{path / _LAST_DIR}/ or {path / _BEST_DIR}/, or a step directory with {_STEP_MARKER} "
            f"and {_PARAMS}/; found {found}"
        )
    store = CheckpointStore(ckpt_dir, read_only=True)
    try:
        if which == "auto":
            which = "best" if store.best_step() is not None else "latest"
        if which == "latest" and not (ckpt_dir / _LAST_DIR).is_dir():
            raise FileNotFoundError(f"restore_for_inference: no {ckpt_dir / _LAST_DIR}/ folder")
        if which == "best" and store.best_step() is None:
            raise FileNotFoundError(f"no checkpoint steps saved in {ckpt_dir / _BEST_DIR}")
        step = store._resolve_step(None, which)
        return store.restore_params(step, which=which), store.metadata(step, which=which)
    finally:
        store.close()
