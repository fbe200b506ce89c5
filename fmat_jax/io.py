"""Atomic file writes and the conversion of results to JSON types.

Every file the package writes in one piece goes through :func:`atomic_write_bytes`: the data
goes to a temporary file in the target's folder (``tempfile.mkstemp``), is flushed and
``fsync``-ed, made readable by everyone (``0o644``) and moved over the target with
``os.replace``, so a reader (or a process killed mid-write) sees the old file or the new one,
never a part; on any error the temporary file is removed and the target left as it was.

:func:`to_jsonable` turns nested results (NumPy arrays and scalars, tuples, paths) into plain
JSON types, with a choice of what a NaN or an infinity becomes.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["NONFINITE", "atomic_write_bytes", "atomic_write_text", "atomic_write_json", "to_jsonable"]

#: what :func:`to_jsonable` does with a NaN or an infinity: ``"null"`` writes ``None``, ``"keep"``
#: keeps the float (``json`` writes ``NaN`` / ``Infinity``, which Python's ``json`` reads back),
#: ``"raise"`` raises ``ValueError``
NONFINITE = ("null", "keep", "raise")


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (module docstring), creating the folder if needed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes owner-only files; data files are for everyone to read
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` to ``path`` atomically as UTF-8 (:func:`atomic_write_bytes`), as given (no newline added)."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike[str], obj: Any, *, indent: int | None = None,
                      sort_keys: bool = False, allow_nan: bool = True, newline: bool = False) -> None:
    """Write ``json.dumps(obj, indent=, sort_keys=, allow_nan=)`` to ``path`` atomically.

    ``obj`` must already hold JSON types (see :func:`to_jsonable`); ``newline`` appends ``"\\n"``.
    Nothing is written when ``json.dumps`` raises (e.g. a NaN with ``allow_nan=False``).
    """
    text = json.dumps(obj, indent=indent, sort_keys=sort_keys, allow_nan=allow_nan)
    atomic_write_text(path, text + "\n" if newline else text)


def to_jsonable(value: Any, *, nonfinite: str = "null", strict: bool = False, where: str = "value") -> Any:
    """``value`` with plain JSON types only, recursively.

    Mappings become dicts with ``str`` keys, lists and tuples lists, NumPy arrays nested lists,
    NumPy and Python bools, integers and floats ``bool``, ``int`` and ``float``, paths (any
    ``os.PathLike``) ``str``; ``None`` and strings are kept. A NaN or an infinity becomes what
    ``nonfinite`` says (:data:`NONFINITE`).

    Any other object is returned as it is unless ``strict``; with ``strict`` an object with a
    ``to_dict()`` (``ml_collections.ConfigDict``) is converted through it, an array-like with
    ``__array__`` (``jax.Array``) through ``np.asarray``, and anything else raises ``ValueError``.

    Args:
      value: what to convert.
      nonfinite: one of :data:`NONFINITE`.
      strict: convert or reject the objects JSON has no type for.
      where: the name of ``value`` in error messages; nested entries are named ``where.key`` and
        ``where[i]``.
    Returns:
      the converted value (new containers; ``value`` is not modified).
    Raises:
      ValueError: a non-finite float with ``nonfinite="raise"``, an object JSON has no type for
        with ``strict``, or an unknown ``nonfinite``.
    """
    if nonfinite not in NONFINITE:
        raise ValueError(f"nonfinite: expected one of {NONFINITE}, got {nonfinite!r}")
    return _jsonable(value, nonfinite, strict, where, strict or nonfinite == "raise")


def _jsonable(value: Any, nonfinite: str, strict: bool, where: str, named: bool) -> Any:
    """:func:`to_jsonable`; ``named``: build the names of nested entries (only an error uses them)."""
    if value is None or isinstance(value, str):
        return value
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v, nonfinite, strict, f"{where}.{k}" if named else where, named)
                for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v, nonfinite, strict, f"{where}[{i}]" if named else where, named)
                for i, v in enumerate(value)]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist(), nonfinite, strict, where, named)
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        x = float(value)
        if math.isfinite(x) or nonfinite == "keep":
            return x
        if nonfinite == "null":
            return None
        raise ValueError(f"{where}: expected a finite number, found {x} (JSON has no NaN or infinity)")
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if not strict:
        return value
    if callable(getattr(value, "to_dict", None)):  # ml_collections.ConfigDict
        return _jsonable(value.to_dict(), nonfinite, strict, where, named)
    if hasattr(value, "__array__"):  # jax.Array and other array-likes
        return _jsonable(np.asarray(value), nonfinite, strict, where, named)
    raise ValueError(f"{where}: expected a JSON value (None, bool, number, str, list, mapping, NumPy array or "
                     f"scalar, path), found {type(value).__name__} {value!r}, which is not JSON-serializable")
