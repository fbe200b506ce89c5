"""What makes a restored checkpoint trustworthy: checksums, finiteness, readable JSON, fitting targets.

:func:`params_checksum` is recorded with every save; a restore recomputes it
(:func:`verify_checksum`), refuses non-finite parameters (:func:`check_finite`), parses orbax's
small JSON files before orbax reads them (:func:`check_json_files`) and refuses a target whose
shapes or dtypes differ from the saved ones (:func:`check_against_saved`). Damage is reported as
:class:`CheckpointError`, naming the step directory. Plain jax / NumPy; no orbax here.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np

from fmat_jax.checkpoint.layout import CHECKSUMS, METADATA

PyTree = Any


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


def verify_checksum(tree: PyTree, recorded: Any, what: str, where: str) -> None:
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


def check_finite(params: PyTree, where: str) -> None:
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


def first_line(err: BaseException, limit: int = 300) -> str:
    """``"<type>: <first line of the message>"``, without tensorstore's multi-page spec dump."""
    text = str(err).strip().splitlines()[0] if str(err).strip() else ""
    text = text.split(" See full TensorStore details")[0]
    text = text[:limit] + ("..." if len(text) > limit else "")
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


def check_json_files(step_dir: Path, items: tuple[str, ...]) -> None:
    """Parse the small JSON files orbax keeps beside the array data of ``items``.

    Done before orbax reads them: when one of them is damaged, orbax fails with array reads still
    in flight, and their coroutines print pages of ``Event loop is closed`` tracebacks.
    """
    for item in items:
        folder = step_dir / item
        files = [folder / name for name in ("METADATA", "_sharding", METADATA)]
        files += sorted((folder / "array_metadatas").glob("*"))
        for path in files:
            if not path.is_file():
                continue
            try:
                json.loads(path.read_bytes())
            except (ValueError, UnicodeDecodeError) as err:
                raise CheckpointError(
                    f"{step_dir}: the metadata file {path.relative_to(step_dir)} is not valid JSON "
                    f"({first_line(err)}): the checkpoint was damaged after it was written"
                ) from None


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


def check_against_saved(target: PyTree, saved: PyTree, where: str) -> None:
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


def recorded_checksums(meta: Any, where: str) -> dict[str, Any]:
    """The ``"checksums"`` entry of a step's metadata ({} for a checkpoint saved without)."""
    if meta is None:
        return {}
    if not isinstance(meta, Mapping):
        raise CheckpointError(f"{where}/{METADATA}: expected a JSON object, found {type(meta).__name__}")
    checksums = meta.get(CHECKSUMS) or {}
    return dict(checksums) if isinstance(checksums, Mapping) else {}
