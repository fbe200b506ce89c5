"""Checkpoints of the training state: save, restore latest / best, restore for inference.

This is the only module of the project that imports orbax; everything else passes plain pytrees
(dicts of jax / numpy arrays). A training state is a mapping with a ``"params"`` entry, e.g.
``{"params", "opt_state", "step", "rng"}`` (raw ``uint32`` PRNG keys from
``jax.random.PRNGKey``; typed keys from ``jax.random.key`` also round-trip).

Layout on disk (orbax ``CheckpointManager``, tested with orbax-checkpoint 0.12.13)::

    <directory>/last/<step>/params/     the "params" subtree          (StandardSave)
    <directory>/last/<step>/rest/       everything else of the state  (StandardSave)
    <directory>/last/<step>/metadata/   JSON: {"step", "metrics", "checksums", "best_by",
                                        ...user metadata}  (JsonSave)
    <directory>/best/<step>/...         the same items, one step: the best on the validation metric
    <directory>/damaged/<folder>-<step>-<time>/   a step that did not read back intact (+ .txt why)

``params`` and ``rest`` are separate items so that inference restores the parameters alone,
without building an optimizer (``restore_params``, ``restore_for_inference``).

Saves are atomic: orbax writes ``<step>.orbax-checkpoint-tmp-*`` and renames it to ``<step>``
once every item is written, so a process killed mid-save leaves the previous steps intact; the
unfinished temporary directory is removed (synchronously, before the constructor returns) the
next time a writable ``CheckpointStore`` opens the folder.

Integrity: every save records a SHA-256 of the parameters and one of the rest of the state in
the step's metadata (``"checksums"``, see :func:`params_checksum`); every restore recomputes them
and checks that the floating-point parameters are finite. A step whose files were damaged or
truncated after the save, whose metadata is not JSON, or whose checksum differs raises
:class:`CheckpointError` (a ``ValueError``) naming the step directory, never a silent NaN.
``restore_latest_intact`` (what training resumes with) moves such a step to
``<directory>/damaged/`` and falls back to the newest intact one.

Best tracking survives a kill between the save of ``last/<step>`` and that of ``best/<step>``:
opening a store compares the metrics recorded in ``last/`` with the one of ``best/`` and copies
a better step into ``best/`` (a read-only store serves it from ``last/``).

:func:`export_inference_checkpoint` writes one small, self-contained step directory (parameters
and metadata only) that :func:`restore_for_inference` restores, from a read-only location too.

Example::

    store = CheckpointStore(workdir / "checkpoints", max_to_keep=3)
    store.save(step, state, metrics={"val/nsgd": 0.03}, metadata={"config": cfg.to_dict()})
    step, state = store.restore_latest_intact(state)  # resume, onto the target's shardings
    params, meta = restore_for_inference(workdir)     # best step if any, else the latest
"""

from __future__ import annotations

import contextlib
import gc
import hashlib
import json
import logging
import math
import os
import shutil
import sys
import time
import uuid
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, Literal

import jax
import numpy as np
import orbax.checkpoint as ocp

from fmat_jax.io import to_jsonable

__all__ = [
    "CheckpointError",
    "CheckpointStore",
    "export_inference_checkpoint",
    "params_checksum",
    "restore_for_inference",
]

log = logging.getLogger("fmat_jax.checkpoint")

PyTree = Any
Which = Literal["latest", "best"]

_PARAMS, _REST, _METADATA = "params", "rest", "metadata"
_LAST_DIR, _BEST_DIR, _RUN_SUBDIR = "last", "best", "checkpoints"
_DAMAGED_DIR = "damaged"  # steps that could not be read back are moved here, never deleted
_TMP_MARKER = ".orbax-checkpoint-tmp"
_STEP_MARKER = "_CHECKPOINT_METADATA"  # written by orbax in every finished step directory
_CHECKSUMS, _BEST_BY = "checksums", "best_by"
_RESERVED_METADATA_KEYS = ("step", "metrics", _CHECKSUMS, _BEST_BY)


class CheckpointError(ValueError):
    """A checkpoint step that cannot be read back intact.

    Its files were damaged or truncated after the save, its metadata is not valid JSON, its
    parameters or state differ from the checksums recorded at save time, or its parameters are
    not finite. The message names the step directory and what was found.
    """


def _host_array(x: Any) -> np.ndarray | None:
    """``x`` as a host numpy array (typed PRNG keys as their key data); None when this process
    cannot see all of it (an array sharded over several processes)."""
    if isinstance(x, jax.Array):
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            x = jax.random.key_data(x)
        if not x.is_fully_addressable:
            if not x.is_fully_replicated:
                return None
            x = x.addressable_data(0)
    return np.asarray(x)


def params_checksum(tree: PyTree) -> str | None:
    """SHA-256 (hex) of the contents of a pytree of arrays, independent of where they live.

    Leaves are taken in the order of their key paths (``conv/kernel``); each contributes its
    path, shape and values, integers (and booleans, PRNG key data) as int64 and floats as
    float64, so a value restored as another scalar type (a Python ``int`` saved, a 0-d array
    read back) hashes the same. Non-numeric leaves contribute their ``repr``.

    Returns:
      the hex digest, or None when a leaf is sharded over several processes (no process sees
      all of it, so there is nothing local to hash).
    """
    items = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        array = _host_array(leaf)
        if array is None:
            return None
        items.append((_path_name(path), array))
    digest = hashlib.sha256()
    for name, array in sorted(items, key=lambda item: item[0]):
        with np.errstate(invalid="ignore"):  # damaged data may hold signalling NaNs
            if jax.dtypes.issubdtype(array.dtype, np.bool_) or jax.dtypes.issubdtype(array.dtype, np.integer):
                data = np.ascontiguousarray(array, dtype=np.int64).tobytes()
            elif jax.dtypes.issubdtype(array.dtype, np.floating):
                data = np.ascontiguousarray(array, dtype=np.float64).tobytes()
            elif jax.dtypes.issubdtype(array.dtype, np.complexfloating):
                data = np.ascontiguousarray(array, dtype=np.complex128).tobytes()
            else:
                data = repr(array.tolist()).encode()
        digest.update(f"{name}|{list(array.shape)}|".encode())
        digest.update(data)
        digest.update(b"\n")
    return digest.hexdigest()


def _verify_checksum(tree: PyTree, recorded: Any, what: str, where: str) -> None:
    """Raise :class:`CheckpointError` when ``tree`` does not hash to the ``recorded`` digest
    (nothing recorded: a checkpoint written before checksums were, or one not hashable)."""
    if not isinstance(recorded, str):
        return
    got = params_checksum(tree)
    if got is not None and got != recorded:
        raise CheckpointError(
            f"{where}: the restored {what} differ from the ones saved (SHA-256 {got[:16]}..., recorded "
            f"{recorded[:16]}...): the checkpoint files were damaged after they were written"
        )


def _check_finite(params: PyTree, where: str) -> None:
    """Raise :class:`CheckpointError` naming the floating-point leaves with NaN / inf values."""
    bad = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        array = _host_array(leaf)
        if array is None or not jax.dtypes.issubdtype(array.dtype, np.inexact):
            continue
        finite = np.isfinite(array)
        if not finite.all():
            bad.append(f"{_path_name(path)} ({int(finite.size - finite.sum())} of {finite.size} values)")
    if bad:
        raise CheckpointError(
            f"{where}: the restored parameters are not finite in {', '.join(bad[:6])}"
            + (f" and {len(bad) - 6} more" if len(bad) > 6 else "")
        )


def _first_line(err: BaseException, limit: int = 300) -> str:
    """``"<type>: <first line of the message>"``, without tensorstore's multi-page spec dump."""
    text = str(err).strip().splitlines()[0] if str(err).strip() else ""
    text = text.split(" See full TensorStore details")[0]
    text = text[:limit] + ("..." if len(text) > limit else "")
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


# tensorstore reports damaged files as ValueErrors with an absl status code, or naming the
# driver / database it could not read
_STORAGE_ERRORS = ("OUT_OF_RANGE:", "DATA_LOSS:", "FAILED_PRECONDITION:", "NOT_FOUND:", "UNAVAILABLE:",
                   "INTERNAL:", "UNKNOWN:", "ABORTED:")
_STORAGE_PHRASES = ("Error reading", "Error opening", "OCDBT", "TensorStore")


def _is_storage_error(err: ValueError) -> bool:
    text = str(err).lstrip()
    return text.startswith(_STORAGE_ERRORS) or any(phrase in text for phrase in _STORAGE_PHRASES)


def _is_orphaned_read_noise(unraisable: Any) -> bool:
    """An unraisable exception left by orbax's abandoned reads of a damaged checkpoint: orbax
    gathers the reads of all arrays and, when one fails, leaves the others running; collected
    later, each prints a page of ``Exception ignored`` / ``Event loop is closed``."""
    return "_read_array_index" in repr(getattr(unraisable, "object", None)) or (
        isinstance(getattr(unraisable, "exc_value", None), RuntimeError)
        and "Event loop is closed" in str(unraisable.exc_value)
    )


class _QuietOrphanedReads:
    """``sys.unraisablehook`` installed after the first damaged read: drops that noise only."""

    def __init__(self, previous: Any) -> None:
        self.previous = previous

    def __call__(self, unraisable: Any) -> None:
        if not _is_orphaned_read_noise(unraisable):
            self.previous(unraisable)


def _quiet_orphaned_reads() -> None:
    if not isinstance(sys.unraisablehook, _QuietOrphanedReads):
        sys.unraisablehook = _QuietOrphanedReads(sys.unraisablehook)


@contextlib.contextmanager
def _reading(where: str) -> Iterator[None]:
    """Turn what orbax / tensorstore raise on damaged files into a :class:`CheckpointError`.

    A ``ValueError`` other than a JSON decoding or storage error is orbax refusing the restore
    target (tree structure, shapes); it is re-raised as a ``ValueError`` naming ``where``.
    """
    damage: str | None = None
    try:
        yield
    except CheckpointError:
        raise
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        damage = f"a metadata file of the checkpoint is not valid JSON ({_first_line(err)})"
    except ValueError as err:
        if not _is_storage_error(err):
            raise ValueError(f"{where}: checkpoint does not match the restore target: {err}") from err
        damage = f"cannot read the checkpoint, its files are damaged or truncated ({_first_line(err)})"
    except FileNotFoundError as err:
        damage = f"a file of the checkpoint is missing ({_first_line(err)})"
    except Exception as err:  # tensorstore raises bare Exceptions on truncated / damaged data
        damage = f"cannot read the checkpoint, its files are damaged or truncated ({_first_line(err)})"
    if damage is None:
        return
    # outside the except blocks, so that orbax's frames (and its orphaned reads) can be collected
    _quiet_orphaned_reads()
    gc.collect()
    raise CheckpointError(f"{where}: {damage}")


def _check_json_files(step_dir: Path, items: tuple[str, ...]) -> None:
    """Parse the small JSON files orbax keeps beside the array data of ``items``.

    Done before orbax reads them: when one of them is damaged, orbax fails with array reads still
    in flight, and their coroutines print pages of ``Event loop is closed`` tracebacks.
    """
    for item in items:
        folder = step_dir / item
        files = [folder / name for name in ("_METADATA", "_sharding", _METADATA)]
        files += sorted((folder / "array_metadatas").glob("*"))
        for path in files:
            if not path.is_file():
                continue
            try:
                json.loads(path.read_bytes())
            except (ValueError, UnicodeDecodeError) as err:
                raise CheckpointError(
                    f"{step_dir}: the metadata file {path.relative_to(step_dir)} is not valid JSON "
                    f"({_first_line(err)}): the checkpoint was damaged after it was written"
                ) from None


def _remove_unfinished(directory: Path) -> None:
    """Remove the ``*.orbax-checkpoint-tmp*`` left in ``directory`` by a process killed mid-save.

    Done here, before the manager is built, because orbax's own cleanup runs in a background
    thread: a caller listing the folder right after opening the store could still see them.
    """
    if jax.process_index() != 0 or not directory.is_dir():
        return
    for path in directory.iterdir():
        if _TMP_MARKER in path.name:
            log.warning("removing %s, left by a save that did not finish", path)
            if path.is_dir():
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink(missing_ok=True)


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
        _remove_unfinished(directory)  # synchronously (orbax's cleanup_tmp_directories is asynchronous)
        options = ocp.CheckpointManagerOptions(
            max_to_keep=max_to_keep,
            create=True,
            cleanup_tmp_directories=False,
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
    so a later, worse metric does not replace it. Opening also repairs what a kill can leave:
    unfinished ``*.orbax-checkpoint-tmp*`` directories are removed, and when a step of ``last/``
    has a better recorded metric than ``best/`` (the process died between the two saves) it is
    copied into ``best/``; a ``best/`` step whose metadata cannot be read is moved to
    ``damaged/``. A read-only store changes nothing and serves such a step from ``last/``
    (``best_step()``, ``restore(which="best")``), with a warning.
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
        # where the best step is: ("best", step), or ("latest", step) for a read-only store whose
        # best/ is behind last/ (see the class docstring)
        self._best_ref: tuple[str, int] | None = None
        self._keep_best = keep_best and not read_only
        if self._best is not None:
            self._find_best()

    # -- best step bookkeeping ------------------------------------------------------------------

    def _folder(self, which: str) -> Path:
        return self.directory / (_BEST_DIR if which == "best" else _LAST_DIR)

    def _find_best(self) -> None:
        """Locate the best step among ``best/`` and ``last/`` and, when writable, make ``best/``
        hold exactly that one (see the class docstring)."""
        assert self._best is not None
        metric, mode = self.best_metric, self.best_mode
        best_steps = sorted(self._best.all_steps())
        candidates: list[tuple[float, int, int, str]] = []  # (rank, best/ first, step, which)
        unreadable: list[tuple[int, CheckpointError]] = []
        for which, steps in (("best", best_steps), ("latest", sorted(self._last.all_steps()))):
            for step in steps:
                try:
                    meta = self.metadata(step, which=which)
                except CheckpointError as err:
                    if which == "best":
                        unreadable.append((step, err))
                    else:  # restore_latest_intact deals with it when it is restored
                        log.warning("%s", err)
                    continue
                if which == "best" and self.read_only and isinstance(meta.get(_BEST_BY), Mapping):
                    # a read-only store judges by the metric the run was saved with
                    metric = str(meta[_BEST_BY].get("metric", metric))
                    mode = "max" if meta[_BEST_BY].get("mode") == "max" else "min"
                try:
                    value = _metric_value(meta.get("metrics"), metric)
                except ValueError:  # a non-scalar entry under that name: not a candidate
                    value = None
                if value is not None:
                    rank = value if mode == "min" else -value
                    candidates.append((rank, 0 if which == "best" else 1, step, which))
        if self.read_only:
            if best_steps and not any(c[3] == "best" for c in candidates):
                # best/ is unreadable, or holds no value of the metric: serve it as it is (its
                # restore raises a CheckpointError naming the damage, if any)
                self._best_ref = ("best", best_steps[-1])
                return
            if candidates:
                rank, _, step, which = min(candidates)
                self._best_ref, self._best_value = (which, step), (rank if mode == "min" else -rank)
                if which == "latest":
                    log.warning(
                        "%s holds step %s, but %s has the better %s %s (a save of best/ did not finish); "
                        "serving that step as the best one", self._folder("best"), best_steps,
                        self._folder("latest") / str(step), metric, self._best_value,
                    )
            return
        if jax.process_index() == 0:
            for step, err in unreadable:
                self._quarantine("best", step, err)
        while candidates:  # the best candidate whose parameters read back intact
            rank, order, step, which = min(candidates)
            try:
                self._params_and_metadata(step, which)
                break
            except CheckpointError as err:
                candidates.remove((rank, order, step, which))
                if which == "best" and jax.process_index() == 0:
                    self._quarantine("best", step, err)
                else:  # restore_latest_intact deals with a damaged step of last/
                    log.warning("%s", err)
        if not candidates:
            return
        if jax.process_index() == 0:
            if which == "latest":
                self._copy_to_best(step)
            for other in self._best.all_steps():
                if other != step:
                    shutil.rmtree(self._folder("best") / str(other), ignore_errors=True)
            self._best.reload()
        self._best_ref, self._best_value = ("best", step), (rank if mode == "min" else -rank)

    def _copy_to_best(self, step: int) -> None:
        """Copy ``last/<step>`` into ``best/<step>`` atomically (a temporary copy, then a rename)."""
        src, dst = self._folder("latest") / str(step), self._folder("best") / str(step)
        tmp = dst.with_name(f"{step}{_TMP_MARKER}-{time.time_ns()}")  # removed on open if a kill cuts the copy
        shutil.copytree(src, tmp)
        if dst.exists():  # an unreadable best/<step> of the same number: keep it for inspection
            self._quarantine("best", step, CheckpointError(f"{dst}: replaced by a copy of {src}"), reload=False)
        os.rename(tmp, dst)
        log.warning("%s was behind %s (a save of best/ did not finish): copied step %d into it",
                    self._folder("best"), self._folder("latest"), step)

    def _quarantine(self, which: str, step: int, reason: BaseException, reload: bool = True) -> Path:
        """Move the step directory ``<which>/<step>`` to ``damaged/`` (never deleted) with a note."""
        src = self._folder(which) / str(step)
        damaged = self.directory / _DAMAGED_DIR
        damaged.mkdir(exist_ok=True)
        stamp = time.strftime("%Y%m%dT%H%M%S")
        dest = damaged / f"{src.parent.name}-{step}-{stamp}"
        n = 1
        while dest.exists():
            n += 1
            dest = damaged / f"{src.parent.name}-{step}-{stamp}-{n}"
        os.rename(src, dest)
        (damaged / f"{dest.name}.txt").write_text(f"moved from {src}:\n{reason}\n")
        log.warning("moved the damaged checkpoint %s to %s: %s", src, dest, reason)
        if reload:
            self._manager(which).reload()
        return dest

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
            cfg.to_dict()}``); the keys ``"step"``, ``"metrics"``, ``"checksums"`` and
            ``"best_by"`` are reserved (the store writes them: the checksums of the parameters
            and of the rest of the state, :func:`params_checksum`, and the best metric's name
            and mode).

        Returns:
          True when something was written (last and/or best).
        """
        if self.read_only:
            raise ValueError(f"CheckpointStore {self.directory} was opened read_only; cannot save")
        params, rest = _split_state(state, f"CheckpointStore.save(step={step}) state")
        metrics_json = to_jsonable(dict(metrics or {}), nonfinite="keep", strict=True, where="metrics")
        meta: dict[str, Any] = {"step": int(step), "metrics": metrics_json}
        for key, value in (metadata or {}).items():
            if key in _RESERVED_METADATA_KEYS:
                raise ValueError(
                    f"CheckpointStore.save metadata: key {key!r} is reserved ({_RESERVED_METADATA_KEYS})"
                )
            meta[str(key)] = to_jsonable(value, nonfinite="keep", strict=True, where=f"metadata.{key}")
        value = _metric_value(metrics, self.best_metric)  # validated before anything is written
        # read back and compared by every restore (a damaged file never restores silently)
        meta[_CHECKSUMS] = {_PARAMS: params_checksum(params), _REST: params_checksum(rest) if rest else None}
        meta[_BEST_BY] = {"metric": self.best_metric, "mode": self.best_mode}
        items = {_PARAMS: ocp.args.StandardSave(params), _METADATA: ocp.args.JsonSave(meta)}
        if rest:
            items[_REST] = ocp.args.StandardSave(rest)
        args = ocp.args.Composite(**items)

        saved = False
        if step not in self._last.all_steps():
            saved = bool(self._last.save(int(step), args=args, force=force))
        if self._keep_best and self._best is not None and value is not None and self._is_better(value):
            if step not in self._best.all_steps():
                # `force`: the decision is ours; max_to_keep=1 drops the previous best after the
                # new one is renamed into place.
                saved = bool(self._best.save(int(step), args=args, force=True)) or saved
                self._best_value = value
                self._best_ref = ("best", int(step))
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
        """The step kept in ``best/`` (for a read-only store, possibly a better one of ``last/``,
        see the class docstring), or None."""
        return None if self._best is None or self._best_ref is None else self._best_ref[1]

    def best_value(self) -> float | None:
        """The best finite value of ``best_metric`` seen so far (or read back on re-opening)."""
        return self._best_value

    def all_steps(self, which: Which = "latest") -> list[int]:
        """Steps kept in ``last/`` (``which="latest"``) or ``best/`` (``"best"``), ascending."""
        return sorted(self._manager(which).all_steps())

    def _resolve_step(self, step: int | None, which: str) -> int:
        manager = self._manager(which)
        steps = manager.all_steps()
        folder = self._folder(which)
        if step is None:
            if not steps:
                raise FileNotFoundError(f"no checkpoint steps saved in {folder}")
            return max(steps)
        if step not in steps:
            raise FileNotFoundError(f"step {step} not found in {folder}; saved steps: {sorted(steps)}")
        return int(step)

    def _locate(self, step: int | None, which: str) -> tuple[ocp.CheckpointManager, int, str]:
        """``(manager, step, step directory)`` of a request; the best step may live in ``last/``."""
        if which == "best" and step is None:
            self._manager("best")  # raises when no best steps are kept
            if self._best_ref is None:
                raise FileNotFoundError(f"no checkpoint steps saved in {self._folder('best')}")
            which, step = self._best_ref
        manager = self._manager(which)
        step = self._resolve_step(step, which)
        return manager, step, f"{self._folder(which)}/{step}"

    def metadata(self, step: int | None = None, which: Which = "latest") -> dict[str, Any]:
        """The JSON metadata of a step: ``{"step", "metrics", "checksums", "best_by", ...}``
        (latest step by default).

        Raises:
          CheckpointError: the metadata file is missing, truncated or not JSON.
        """
        manager, step, where = self._locate(step, which)
        args = ocp.args.Composite(**{_METADATA: ocp.args.JsonRestore()})
        with _reading(f"{where}/{_METADATA}"):
            out = manager.restore(step, args=args)
        if not isinstance(out[_METADATA], Mapping):
            raise CheckpointError(f"{where}/{_METADATA}: expected a JSON object, found {type(out[_METADATA]).__name__}")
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

        Raises:
          CheckpointError: the step's files are damaged or truncated, or the restored values
            differ from the checksums recorded at save time, or the parameters are not finite.
          ValueError: the target does not match the checkpoint (names the leaves).
        """
        manager, step, where = self._locate(step, which)
        params_t, rest_t = _split_state(target, f"restore target for {where}")
        _check_json_files(Path(where), (_PARAMS, _REST, _METADATA) if rest_t else (_PARAMS, _METADATA))
        with _reading(where):
            saved_meta = manager.item_metadata(step)
        if saved_meta.get(_PARAMS) is None:
            raise CheckpointError(f"{where}: no readable '{_PARAMS}' item (found {sorted(saved_meta.keys())})")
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
        items[_METADATA] = ocp.args.JsonRestore()
        with _reading(where):
            out = manager.restore(step, args=ocp.args.Composite(**items))
        checksums = _recorded_checksums(out[_METADATA], where)
        _verify_checksum(out[_PARAMS], checksums.get(_PARAMS), "parameters", where)
        if rest_t:
            _verify_checksum(out[_REST], checksums.get(_REST), f"state entries {sorted(rest_t)}", where)
        _check_finite(out[_PARAMS], where)
        state = dict(_like_target(rest_t, out[_REST])) if rest_t else {}
        state[_PARAMS] = _like_target(params_t, out[_PARAMS])
        return {key: state[key] for key in target}

    def restore_latest(self, target_state: Mapping[str, PyTree]) -> dict[str, PyTree]:
        """Restore the newest step of ``last/`` onto ``target_state`` (see ``restore``)."""
        return self.restore(target_state, which="latest")

    def restore_best(self, target_state: Mapping[str, PyTree]) -> dict[str, PyTree]:
        """Restore the step kept in ``best/`` onto ``target_state`` (see ``restore``)."""
        return self.restore(target_state, which="best")

    def restore_latest_intact(self, target_state: Mapping[str, PyTree]) -> tuple[int, dict[str, PyTree]]:
        """Restore the newest step of ``last/`` that reads back intact (what a resumed run uses).

        A step that raises :class:`CheckpointError` (damaged or truncated files, bad metadata, a
        checksum that differs, non-finite parameters) is moved to ``<directory>/damaged/`` with a
        note saying why, and the next older step is tried. A target that does not fit the
        checkpoint (``ValueError``) is not damage: it is raised at once.

        Returns:
          ``(step, state)``.
        Raises:
          FileNotFoundError: no step saved in ``last/``.
          CheckpointError: every step is damaged (all were moved to ``damaged/``); with several
            processes, the first damaged step (nothing is moved: the processes must agree).
        """
        if self.read_only:
            raise ValueError(f"CheckpointStore {self.directory} was opened read_only; cannot move damaged steps")
        errors = []
        for step in sorted(self._last.all_steps(), reverse=True):
            try:
                return step, self.restore(target_state, step=step, which="latest")
            except CheckpointError as err:
                if jax.process_count() > 1:
                    raise
                errors.append(str(err))
                self._quarantine("latest", step, err)
        if not errors:
            raise FileNotFoundError(f"no checkpoint steps saved in {self._folder('latest')}")
        raise CheckpointError(
            f"{self._folder('latest')}: no intact step left, all were moved to {self.directory / _DAMAGED_DIR}: "
            + " | ".join(errors)
        )

    def restore_params(
        self, step: int | None = None, which: Which = "latest", target: PyTree | None = None
    ) -> PyTree:
        """Restore only the ``"params"`` subtree (no optimizer state, no optax needed).

        Args:
          step: step to restore (default: the newest in the chosen folder).
          which: ``"latest"`` or ``"best"``.
          target: optional params tree giving shapes/dtypes/shardings; by default the saved
            shapes and dtypes are used and arrays are placed on ``jax.devices()[0]``.

        Raises:
          CheckpointError / ValueError: as ``restore``.
        """
        return self._params_and_metadata(step, which, target)[0]

    def _params_and_metadata(
        self, step: int | None, which: str, target: PyTree | None = None
    ) -> tuple[PyTree, dict[str, Any]]:
        manager, step, where = self._locate(step, which)
        _check_json_files(Path(where), (_PARAMS, _METADATA))
        with _reading(where):
            saved_items = manager.item_metadata(step)
        if saved_items.get(_PARAMS) is None:
            raise CheckpointError(f"{where}: no readable '{_PARAMS}' item (found {sorted(saved_items.keys())})")
        saved = saved_items[_PARAMS].tree
        if target is None:
            abstract = _default_abstract(saved)
        else:
            _check_against_saved(target, saved, f"{where}/{_PARAMS}")
            abstract = _abstract(target)
        args = ocp.args.Composite(**{_PARAMS: ocp.args.StandardRestore(abstract), _METADATA: ocp.args.JsonRestore()})
        with _reading(where):
            out = manager.restore(step, args=args)
        _verify_checksum(out[_PARAMS], _recorded_checksums(out[_METADATA], where).get(_PARAMS), "parameters", where)
        _check_finite(out[_PARAMS], where)
        params = out[_PARAMS] if target is None else _like_target(target, out[_PARAMS])
        return params, dict(out[_METADATA] or {})


def _recorded_checksums(meta: Any, where: str) -> dict[str, Any]:
    """The ``"checksums"`` entry of a step's metadata ({} for a checkpoint saved without)."""
    if meta is None:
        return {}
    if not isinstance(meta, Mapping):
        raise CheckpointError(f"{where}/{_METADATA}: expected a JSON object, found {type(meta).__name__}")
    checksums = meta.get(_CHECKSUMS) or {}
    return dict(checksums) if isinstance(checksums, Mapping) else {}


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
      step's dict ``{"step", "metrics", "checksums", ...}`` (e.g. ``"config"`` as saved by
      training).

    Raises:
      FileNotFoundError: ``path`` does not exist, or no step was saved there.
      CheckpointError: the step's files are damaged or truncated, its parameters differ from
        the checksum recorded when it was saved, or they are not finite (the message names the
        step directory; ``which="latest"`` or a step directory picks another step).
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
        return _restore_step_dir(path)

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
        return store._params_and_metadata(None, which)
    finally:
        store.close()


def _restore_step_dir(path: Path) -> tuple[PyTree, dict[str, Any]]:
    """Parameters and metadata of one step directory, checked like ``CheckpointStore.restore``."""
    where = str(path)
    _check_json_files(path, (_PARAMS, _METADATA))
    checkpointer = ocp.Checkpointer(ocp.CompositeCheckpointHandler(**_item_handlers()))
    try:
        with _reading(where):
            items = checkpointer.metadata(path).item_metadata
        if items is None or items.get(_PARAMS) is None:
            raise CheckpointError(f"{where}: no readable '{_PARAMS}' item")
        args = ocp.args.Composite(
            **{
                _PARAMS: ocp.args.StandardRestore(_default_abstract(items[_PARAMS].tree)),
                _METADATA: ocp.args.JsonRestore(),
            }
        )
        with _reading(where):
            out = checkpointer.restore(path, args=args)
    finally:
        checkpointer.close()
    _verify_checksum(out[_PARAMS], _recorded_checksums(out[_METADATA], where).get(_PARAMS), "parameters", where)
    _check_finite(out[_PARAMS], where)
    return out[_PARAMS], dict(out[_METADATA] or {})


def export_inference_checkpoint(
    src: str | os.PathLike,
    out_dir: str | os.PathLike,
    which: Literal["auto", "latest", "best"] = "auto",
    extra_metadata: Mapping[str, Any] | None = None,
    *,
    overwrite: bool = False,
) -> Path:
    """Write the parameters and metadata of a run as one small, self-contained step directory.

    The result holds only ``params/`` (orbax, no pickle, the saved dtypes) and ``metadata/``
    (JSON: the source step's ``"step"``, ``"metrics"``, ``"config"`` and other entries, with
    ``"checksums": {"params": <SHA-256>}`` recomputed, see :func:`params_checksum`); no
    optimizer state, no absolute paths. :func:`restore_for_inference` (and so
    ``fmat_jax.predict.load_predictor``) restores it, from a read-only folder too (e.g. inside
    an installed package: restoring writes nothing).

    The folder is written to a temporary directory beside ``out_dir``, read back and checked
    against the checksum, then renamed into place: an interrupted export leaves ``out_dir`` as
    it was (a stale ``.<name>.export-tmp-*`` beside it is removed by the next export).

    Args:
      src: as for :func:`restore_for_inference`: a run directory, its ``checkpoints/`` folder, or
        one step directory.
      out_dir: the step directory to write (its parent is created).
      which: ``"auto"`` (best if kept, else latest), ``"best"`` or ``"latest"``.
      extra_metadata: more JSON entries for the metadata (``"step"``, ``"metrics"`` and
        ``"checksums"`` are reserved).
      overwrite: replace an existing ``out_dir`` that is a checkpoint step directory (or empty).

    Returns:
      ``out_dir`` as an absolute path.
    Raises:
      FileExistsError: ``out_dir`` exists and ``overwrite`` is False, or it is not a step
        directory (never replaced).
      CheckpointError / FileNotFoundError / ValueError: as :func:`restore_for_inference`, or an
        ``extra_metadata`` key is reserved / not JSON-serializable.
    """
    out = Path(out_dir).expanduser().absolute()
    if out.exists():
        replaceable = out.is_dir() and (_is_step_dir(out) or not any(out.iterdir()))
        if not replaceable:
            raise FileExistsError(f"export_inference_checkpoint: {out} exists and is not a checkpoint step directory")
        if not overwrite:
            raise FileExistsError(f"export_inference_checkpoint: {out} exists; pass overwrite=True to replace it")
    params, src_meta = restore_for_inference(src, which=which)  # checked: checksum, finite
    meta: dict[str, Any] = {"step": src_meta.get("step"), "metrics": src_meta.get("metrics") or {}}
    meta.update({k: v for k, v in src_meta.items() if k not in (*_RESERVED_METADATA_KEYS,)})
    for key, value in (extra_metadata or {}).items():
        if key in ("step", "metrics", _CHECKSUMS):
            raise ValueError(f"export_inference_checkpoint extra_metadata: key {key!r} is reserved")
        meta[str(key)] = to_jsonable(value, nonfinite="keep", strict=True, where=f"extra_metadata.{key}")
    checksum = params_checksum(params)
    meta[_CHECKSUMS] = {_PARAMS: checksum}

    out.parent.mkdir(parents=True, exist_ok=True)
    prefix = f".{out.name}.export-tmp-"
    for stale in out.parent.glob(prefix + "*"):  # left by an export that was killed
        shutil.rmtree(stale, ignore_errors=True)
    tmp = out.parent / f"{prefix}{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        checkpointer = ocp.Checkpointer(ocp.CompositeCheckpointHandler(**_item_handlers()))
        try:
            items = {_PARAMS: ocp.args.StandardSave(params), _METADATA: ocp.args.JsonSave(meta)}
            checkpointer.save(tmp, args=ocp.args.Composite(**items))
        finally:
            checkpointer.close()
        for marker in tmp.rglob("commit_success.txt"):  # orbax's notes name the temporary path
            marker.unlink()
        back, _ = _restore_step_dir(tmp)
        if params_checksum(back) != checksum:
            raise CheckpointError(f"export_inference_checkpoint: {tmp} did not read back equal to {src}")
        if out.exists():
            old = out.parent / f"{prefix}old-{uuid.uuid4().hex[:8]}"
            os.rename(out, old)
            os.rename(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return out
