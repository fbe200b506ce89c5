"""The one module of the project that imports orbax: step folders, their items, and orbax's errors.

A step directory holds three items (names in :mod:`fmat_jax.checkpoint.layout`): ``params`` and
``rest`` (orbax ``StandardSave``: the arrays of the parameters and of the rest of a state) and
``metadata`` (``JsonSave``). :class:`StepFolder` is a folder of numbered steps (an orbax
``CheckpointManager``; saves are atomic, a temporary directory renamed once complete), and
:func:`write_step_dir` / :func:`read_step_dir` write and read one step directory on its own.

Every read runs inside :func:`reading`, which turns what orbax / tensorstore raise on damaged
or truncated files into a :class:`~fmat_jax.checkpoint.integrity.CheckpointError` naming the
step, and keeps the pages of noise left by orbax's abandoned reads out of the output. Tested
with orbax-checkpoint 0.12.13.
"""

from __future__ import annotations

import contextlib
import gc
import json
import logging
import os
import shutil
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from fmat_jax.checkpoint.integrity import CheckpointError, first_line
from fmat_jax.checkpoint.layout import METADATA, PARAMS, REST, TMP_MARKER

log = logging.getLogger("fmat_jax.checkpoint")

PyTree = Any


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
def reading(where: str) -> Iterator[None]:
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
        damage = f"a metadata file of the checkpoint is not valid JSON ({first_line(err)})"
    except ValueError as err:
        if not _is_storage_error(err):
            raise ValueError(f"{where}: checkpoint does not match the restore target: {err}") from err
        damage = f"cannot read the checkpoint, its files are damaged or truncated ({first_line(err)})"
    except FileNotFoundError as err:
        damage = f"a file of the checkpoint is missing ({first_line(err)})"
    except Exception as err:  # tensorstore raises bare Exceptions on truncated / damaged data
        damage = f"cannot read the checkpoint, its files are damaged or truncated ({first_line(err)})"
    if damage is None:
        return
    # outside the except blocks, so that orbax's frames (and its orphaned reads) can be collected
    _quiet_orphaned_reads()
    gc.collect()
    raise CheckpointError(f"{where}: {damage}")


def _remove_unfinished(directory: Path) -> None:
    """Remove the ``*.orbax-checkpoint-tmp*`` left in ``directory`` by a process killed mid-save.

    Done here, before the manager is built, because orbax's own cleanup runs in a background
    thread: a caller listing the folder right after opening the store could still see them.
    """
    if jax.process_index() != 0 or not directory.is_dir():
        return
    for path in directory.iterdir():
        if TMP_MARKER in path.name:
            log.warning("removing %s, left by a save that did not finish", path)
            if path.is_dir():
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink(missing_ok=True)


def _item_handlers() -> dict[str, ocp.CheckpointHandler]:
    """Handlers of the three items, given explicitly so a fresh manager can restore any item."""
    return {
        PARAMS: ocp.StandardCheckpointHandler(),
        REST: ocp.StandardCheckpointHandler(),
        METADATA: ocp.JsonCheckpointHandler(),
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


class StepFolder:
    """A folder of numbered step directories with the items ``params``, ``rest`` and ``metadata``.

    Args:
      directory: the folder (created unless ``read_only``).
      max_to_keep: number of most recent steps kept (None: all).
      async_save: write in a background thread (:meth:`wait` blocks until written).
      read_only: nothing created or deleted; otherwise the unfinished saves a kill left in the
        folder are removed before this returns.

    Reads take ``where``, the name their errors give (see :func:`reading`).
    """

    def __init__(self, directory: Path, *, max_to_keep: int | None, async_save: bool, read_only: bool) -> None:
        self._manager = _make_manager(directory, max_to_keep=max_to_keep, async_save=async_save,
                                      read_only=read_only)

    def all_steps(self) -> Sequence[int]:
        return self._manager.all_steps()

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def save(self, step: int, params: PyTree, meta: Any, rest: PyTree | None = None, *, force: bool = False) -> bool:
        """Write step ``step`` (``rest`` only when not empty); False when orbax's policy skips it."""
        items = {PARAMS: ocp.args.StandardSave(params), METADATA: ocp.args.JsonSave(meta)}
        if rest:
            items[REST] = ocp.args.StandardSave(rest)
        return bool(self._manager.save(step, args=ocp.args.Composite(**items), force=force))

    def saved_trees(self, step: int, where: str) -> dict[str, PyTree]:
        """The saved array metadata (shapes, dtypes) of ``params`` and, when saved, of ``rest``."""
        with reading(where):
            items = self._manager.item_metadata(step)
        if items.get(PARAMS) is None:
            raise CheckpointError(f"{where}: no readable '{PARAMS}' item (found {sorted(items.keys())})")
        return {name: items[name].tree for name in (PARAMS, REST) if items.get(name) is not None}

    def restore(self, step: int, where: str, params: PyTree, rest: PyTree | None = None) -> Any:
        """Read ``params`` (and ``rest`` unless None) onto abstract targets (:func:`abstract`,
        :func:`default_abstract`), and ``metadata``; the result is indexed by item name."""
        items = {PARAMS: ocp.args.StandardRestore(params)}
        if rest is not None:
            items[REST] = ocp.args.StandardRestore(rest)
        items[METADATA] = ocp.args.JsonRestore()
        with reading(where):
            return self._manager.restore(step, args=ocp.args.Composite(**items))

    def restore_metadata(self, step: int, where: str) -> Any:
        """The JSON value of the ``metadata`` item of ``step``."""
        args = ocp.args.Composite(**{METADATA: ocp.args.JsonRestore()})
        with reading(where):
            out = self._manager.restore(step, args=args)
        return out[METADATA]

    def reload(self) -> None:
        """Read the list of steps from disk again (after steps were moved by hand)."""
        self._manager.reload()

    def wait(self) -> None:
        """Block until pending asynchronous saves are finished."""
        self._manager.wait_until_finished()

    def close(self) -> None:
        """Wait for pending saves and release orbax's resources."""
        self._manager.close()


def write_step_dir(path: Path, params: PyTree, meta: Any) -> None:
    """Write one step directory at ``path`` with the items ``params`` and ``metadata`` only."""
    checkpointer = ocp.Checkpointer(ocp.CompositeCheckpointHandler(**_item_handlers()))
    try:
        items = {PARAMS: ocp.args.StandardSave(params), METADATA: ocp.args.JsonSave(meta)}
        checkpointer.save(path, args=ocp.args.Composite(**items))
    finally:
        checkpointer.close()


def read_step_dir(path: Path, where: str) -> tuple[PyTree, Any]:
    """``(params, metadata)`` of one step directory, params placed as :func:`default_abstract` says."""
    checkpointer = ocp.Checkpointer(ocp.CompositeCheckpointHandler(**_item_handlers()))
    try:
        with reading(where):
            items = checkpointer.metadata(path).item_metadata
        if items is None or items.get(PARAMS) is None:
            raise CheckpointError(f"{where}: no readable '{PARAMS}' item")
        args = ocp.args.Composite(
            **{
                PARAMS: ocp.args.StandardRestore(default_abstract(items[PARAMS].tree)),
                METADATA: ocp.args.JsonRestore(),
            }
        )
        with reading(where):
            out = checkpointer.restore(path, args=args)
    finally:
        checkpointer.close()
    return out[PARAMS], out[METADATA]

def abstract(tree: PyTree) -> PyTree:
    """Shape/dtype/sharding skeleton of a target tree (jax arrays keep their sharding; numpy
    scalars such as ``np.int32(3)`` become 0-d numpy targets, given back as scalars by the store)."""

    def leaf(x: Any) -> Any:
        if isinstance(x, np.generic):
            return jax.ShapeDtypeStruct((), x.dtype)
        return ocp.utils.to_shape_dtype_struct(x)

    return jax.tree.map(leaf, tree)


def default_abstract(saved: PyTree) -> PyTree:
    """Targets from saved array metadata, placed on the first local device (whatever the saved
    sharding was, so a run trained on several devices restores on one)."""
    sharding = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])

    def leaf(meta: Any) -> Any:
        if hasattr(meta, "shape") and hasattr(meta, "dtype") and meta.shape is not None:
            return jax.ShapeDtypeStruct(tuple(meta.shape), meta.dtype, sharding=sharding)
        return meta

    return jax.tree.map(leaf, saved)
