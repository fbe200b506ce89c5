"""Restoring a run for inference, and exporting it as one small self-contained step directory.

:func:`restore_for_inference` takes a run directory, its ``checkpoints/`` folder or one step
directory and gives back the parameters and JSON metadata (no optimizer state);
:func:`export_inference_checkpoint` writes what it restores as one step directory (parameters
and metadata only) that it restores again, from a read-only location too.
"""

from __future__ import annotations

import os
import shutil
import uuid
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

from fmat_jax.checkpoint.integrity import (
    CheckpointError,
    check_finite,
    check_json_files,
    params_checksum,
    recorded_checksums,
    verify_checksum,
)
from fmat_jax.checkpoint.layout import (
    BEST_DIR,
    CHECKSUMS,
    LAST_DIR,
    METADATA,
    PARAMS,
    RESERVED_METADATA_KEYS,
    RUN_SUBDIR,
    STEP_MARKER,
    TMP_MARKER,
)
from fmat_jax.checkpoint.orbax_io import read_step_dir, write_step_dir
from fmat_jax.checkpoint.store import CheckpointStore
from fmat_jax.io import to_jsonable

PyTree = Any


def _is_step_dir(path: Path) -> bool:
    return (path / STEP_MARKER).is_file() and (path / PARAMS).is_dir()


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
    if TMP_MARKER in path.name:
        raise ValueError(f"restore_for_inference: {path} is an unfinished save (orbax temporary directory)")

    if _is_step_dir(path):
        return _restore_step_dir(path)

    ckpt_dir = path / RUN_SUBDIR if (path / RUN_SUBDIR).is_dir() else path
    if not ((ckpt_dir / LAST_DIR).is_dir() or (ckpt_dir / BEST_DIR).is_dir()):
        found = sorted(p.name for p in path.iterdir())[:20]
        raise ValueError(
            f"restore_for_inference: {path} is not a checkpoint; looked for {path / RUN_SUBDIR}/, "
            f"{path / LAST_DIR}/ or {path / BEST_DIR}/, or a step directory with {STEP_MARKER} "
            f"and {PARAMS}/; found {found}"
        )
    store = CheckpointStore(ckpt_dir, read_only=True)
    try:
        if which == "auto":
            which = "best" if store.best_step() is not None else "latest"
        if which == "latest" and not (ckpt_dir / LAST_DIR).is_dir():
            raise FileNotFoundError(f"restore_for_inference: no {ckpt_dir / LAST_DIR}/ folder")
        if which == "best" and store.best_step() is None:
            raise FileNotFoundError(f"no checkpoint steps saved in {ckpt_dir / BEST_DIR}")
        return store.restore_params_and_metadata(None, which)
    finally:
        store.close()


def _restore_step_dir(path: Path) -> tuple[PyTree, dict[str, Any]]:
    """Parameters and metadata of one step directory, checked like ``CheckpointStore.restore``."""
    where = str(path)
    check_json_files(path, (PARAMS, METADATA))
    params, meta = read_step_dir(path, where)
    verify_checksum(params, recorded_checksums(meta, where).get(PARAMS), "parameters", where)
    check_finite(params, where)
    return params, dict(meta or {})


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
    meta.update({k: v for k, v in src_meta.items() if k not in (*RESERVED_METADATA_KEYS,)})
    for key, value in (extra_metadata or {}).items():
        if key in ("step", "metrics", CHECKSUMS):
            raise ValueError(f"export_inference_checkpoint extra_metadata: key {key!r} is reserved")
        meta[str(key)] = to_jsonable(value, nonfinite="keep", strict=True, where=f"extra_metadata.{key}")
    checksum = params_checksum(params)
    meta[CHECKSUMS] = {PARAMS: checksum}

    out.parent.mkdir(parents=True, exist_ok=True)
    prefix = f".{out.name}.export-tmp-"
    for stale in out.parent.glob(prefix + "*"):  # left by an export that was killed
        shutil.rmtree(stale, ignore_errors=True)
    tmp = out.parent / f"{prefix}{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        write_step_dir(tmp, params, meta)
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
