"""``CheckpointStore``: the last steps and the best one of a training run, resume and repair.

A store is a folder with ``last/`` (the last ``max_to_keep`` steps) and ``best/`` (the step with
the best validation metric), each a :class:`~fmat_jax.checkpoint.orbax_io.StepFolder`; steps
that do not read back intact are moved to ``damaged/``. Every save records the checksums of
:mod:`fmat_jax.checkpoint.integrity` and every restore checks them (see the package docstring).
"""

# over 500 lines: one class whose methods share the state of the two step folders and of the
# best step (a quarter of it docstrings); the orbax calls and the integrity checks live beside it

from __future__ import annotations

import logging
import math
import os
import shutil
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import jax
import numpy as np

from fmat_jax.checkpoint.integrity import (
    CheckpointError,
    check_against_saved,
    check_finite,
    check_json_files,
    params_checksum,
    recorded_checksums,
    verify_checksum,
)
from fmat_jax.checkpoint.layout import (
    BEST_BY,
    BEST_DIR,
    CHECKSUMS,
    DAMAGED_DIR,
    LAST_DIR,
    METADATA,
    PARAMS,
    RESERVED_METADATA_KEYS,
    REST,
    TMP_MARKER,
)
from fmat_jax.checkpoint.orbax_io import StepFolder, abstract, default_abstract
from fmat_jax.io import to_jsonable

log = logging.getLogger("fmat_jax.checkpoint")

PyTree = Any
Which = Literal["latest", "best"]


def _split_state(state: PyTree, where: str) -> tuple[PyTree, dict[str, Any]]:
    """Split a state mapping into its ``"params"`` subtree and a dict of everything else."""
    if not isinstance(state, Mapping):
        raise ValueError(f"{where}: expected a mapping with a 'params' entry, found {type(state).__name__}")
    if PARAMS not in state:
        raise ValueError(f"{where}: expected a 'params' entry, found keys {sorted(map(str, state))}")
    rest = {k: v for k, v in state.items() if k != PARAMS}
    return state[PARAMS], rest


def _like_target(target: PyTree, restored: PyTree) -> PyTree:
    """Give numpy-scalar target leaves back as numpy scalars (orbax returns 0-d arrays)."""
    return jax.tree.map(lambda t, r: np.asarray(r)[()] if isinstance(t, np.generic) else r, target, restored)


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
        self._last = StepFolder(
            self.directory / LAST_DIR, max_to_keep=max_to_keep, async_save=async_save, read_only=read_only
        )
        best_dir = self.directory / BEST_DIR
        self._best: StepFolder | None = None
        if (keep_best and not read_only) or (read_only and best_dir.is_dir()):
            self._best = StepFolder(best_dir, max_to_keep=1, async_save=async_save, read_only=read_only)
        self._best_value: float | None = None
        # where the best step is: ("best", step), or ("latest", step) for a read-only store whose
        # best/ is behind last/ (see the class docstring)
        self._best_ref: tuple[str, int] | None = None
        self._keep_best = keep_best and not read_only
        if self._best is not None:
            self._find_best()

    # -- best step bookkeeping ------------------------------------------------------------------

    def _folder(self, which: str) -> Path:
        return self.directory / (BEST_DIR if which == "best" else LAST_DIR)

    def _find_best(self) -> None:
        """Locate the best step among ``best/`` and ``last/`` and, when writable, make ``best/``
        hold exactly that one (see the class docstring)."""
        assert self._best is not None
        best_steps = sorted(self._best.all_steps())
        candidates, unreadable, metric, mode = self._best_candidates(best_steps)
        if self.read_only:
            self._serve_best(best_steps, candidates, metric, mode)
        else:
            self._keep_only_best(candidates, unreadable, mode)

    def _best_candidates(
        self, best_steps: list[int]
    ) -> tuple[list[tuple[float, int, int, str]], list[tuple[int, CheckpointError]], str, str]:
        """``(candidates, unreadable, metric, mode)``: a ``(rank, best/ first, step, which)`` for
        every step of ``best/`` and ``last/`` with a finite value of the metric (lowest rank is
        best), the steps of ``best/`` whose metadata cannot be read, and the metric judged by."""
        metric, mode = self.best_metric, self.best_mode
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
                if which == "best" and self.read_only and isinstance(meta.get(BEST_BY), Mapping):
                    # a read-only store judges by the metric the run was saved with
                    metric = str(meta[BEST_BY].get("metric", metric))
                    mode = "max" if meta[BEST_BY].get("mode") == "max" else "min"
                try:
                    value = _metric_value(meta.get("metrics"), metric)
                except ValueError:  # a non-scalar entry under that name: not a candidate
                    value = None
                if value is not None:
                    rank = value if mode == "min" else -value
                    candidates.append((rank, 0 if which == "best" else 1, step, which))
        return candidates, unreadable, metric, mode

    def _serve_best(self, best_steps: list[int], candidates: list[tuple[float, int, int, str]], metric: str,
                    mode: str) -> None:
        """Read-only: point at the best candidate, wherever it is; change nothing on disk."""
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

    def _keep_only_best(self, candidates: list[tuple[float, int, int, str]],
                        unreadable: list[tuple[int, CheckpointError]], mode: str) -> None:
        """Writable: make ``best/`` hold exactly the best candidate whose parameters read back
        intact (copied from ``last/`` when it is there); damaged steps of ``best/`` are moved."""
        assert self._best is not None
        if jax.process_index() == 0:
            for step, err in unreadable:
                self._quarantine("best", step, err)
        while candidates:  # the best candidate whose parameters read back intact
            rank, order, step, which = min(candidates)
            try:
                self.restore_params_and_metadata(step, which)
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
        tmp = dst.with_name(f"{step}{TMP_MARKER}-{time.time_ns()}")  # removed on open if a kill cuts the copy
        shutil.copytree(src, tmp)
        if dst.exists():  # an unreadable best/<step> of the same number: keep it for inspection
            self._quarantine("best", step, CheckpointError(f"{dst}: replaced by a copy of {src}"), reload=False)
        os.rename(tmp, dst)
        log.warning("%s was behind %s (a save of best/ did not finish): copied step %d into it",
                    self._folder("best"), self._folder("latest"), step)

    def _quarantine(self, which: str, step: int, reason: BaseException, reload: bool = True) -> Path:
        """Move the step directory ``<which>/<step>`` to ``damaged/`` (never deleted) with a note."""
        src = self._folder(which) / str(step)
        damaged = self.directory / DAMAGED_DIR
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
            self._step_folder(which).reload()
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
            if key in RESERVED_METADATA_KEYS:
                raise ValueError(
                    f"CheckpointStore.save metadata: key {key!r} is reserved ({RESERVED_METADATA_KEYS})"
                )
            meta[str(key)] = to_jsonable(value, nonfinite="keep", strict=True, where=f"metadata.{key}")
        value = _metric_value(metrics, self.best_metric)  # validated before anything is written
        # read back and compared by every restore (a damaged file never restores silently)
        meta[CHECKSUMS] = {PARAMS: params_checksum(params), REST: params_checksum(rest) if rest else None}
        meta[BEST_BY] = {"metric": self.best_metric, "mode": self.best_mode}

        saved = False
        if step not in self._last.all_steps():
            saved = self._last.save(int(step), params, meta, rest, force=force)
        if self._keep_best and self._best is not None and value is not None and self._is_better(value):
            if step not in self._best.all_steps():
                # `force`: the decision is ours; max_to_keep=1 drops the previous best after the
                # new one is renamed into place.
                saved = self._best.save(int(step), params, meta, rest, force=True) or saved
                self._best_value = value
                self._best_ref = ("best", int(step))
        return saved

    def wait(self) -> None:
        """Block until pending asynchronous saves are finished."""
        self._last.wait()
        if self._best is not None:
            self._best.wait()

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

    def _step_folder(self, which: str) -> StepFolder:
        if which == "latest":
            return self._last
        if which == "best":
            if self._best is None:
                raise ValueError(
                    f"CheckpointStore {self.directory}: no best checkpoints kept "
                    f"(keep_best=False or no {BEST_DIR}/ folder)"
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
        return sorted(self._step_folder(which).all_steps())

    def _resolve_step(self, step: int | None, which: str) -> int:
        steps = self._step_folder(which).all_steps()
        folder = self._folder(which)
        if step is None:
            if not steps:
                raise FileNotFoundError(f"no checkpoint steps saved in {folder}")
            return max(steps)
        if step not in steps:
            raise FileNotFoundError(f"step {step} not found in {folder}; saved steps: {sorted(steps)}")
        return int(step)

    def _locate(self, step: int | None, which: str) -> tuple[StepFolder, int, str]:
        """``(folder, step, step directory)`` of a request; the best step may live in ``last/``."""
        if which == "best" and step is None:
            self._step_folder("best")  # raises when no best steps are kept
            if self._best_ref is None:
                raise FileNotFoundError(f"no checkpoint steps saved in {self._folder('best')}")
            which, step = self._best_ref
        folder = self._step_folder(which)
        step = self._resolve_step(step, which)
        return folder, step, f"{self._folder(which)}/{step}"

    def metadata(self, step: int | None = None, which: Which = "latest") -> dict[str, Any]:
        """The JSON metadata of a step: ``{"step", "metrics", "checksums", "best_by", ...}``
        (latest step by default).

        Raises:
          CheckpointError: the metadata file is missing, truncated or not JSON.
        """
        folder, step, where = self._locate(step, which)
        meta = folder.restore_metadata(step, f"{where}/{METADATA}")
        if not isinstance(meta, Mapping):
            raise CheckpointError(f"{where}/{METADATA}: expected a JSON object, found {type(meta).__name__}")
        return dict(meta)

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
        folder, step, where = self._locate(step, which)
        params_t, rest_t = _split_state(target, f"restore target for {where}")
        check_json_files(Path(where), (PARAMS, REST, METADATA) if rest_t else (PARAMS, METADATA))
        saved = folder.saved_trees(step, where)
        targets = {PARAMS: abstract(params_t)}
        if rest_t:
            if REST not in saved:
                raise ValueError(
                    f"{where}: target has entries {sorted(rest_t)} besides 'params' "
                    "but the checkpoint holds only 'params'"
                )
            targets[REST] = abstract(rest_t)
        for name in targets:
            part = params_t if name == PARAMS else rest_t
            check_against_saved(part, saved[name], f"{where}/{name}")
        out = folder.restore(step, where, targets[PARAMS], targets.get(REST))
        checksums = recorded_checksums(out[METADATA], where)
        verify_checksum(out[PARAMS], checksums.get(PARAMS), "parameters", where)
        if rest_t:
            verify_checksum(out[REST], checksums.get(REST), f"state entries {sorted(rest_t)}", where)
        check_finite(out[PARAMS], where)
        state = dict(_like_target(rest_t, out[REST])) if rest_t else {}
        state[PARAMS] = _like_target(params_t, out[PARAMS])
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
            f"{self._folder('latest')}: no intact step left, all were moved to {self.directory / DAMAGED_DIR}: "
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
        return self.restore_params_and_metadata(step, which, target)[0]

    def restore_params_and_metadata(
        self, step: int | None = None, which: Which = "latest", target: PyTree | None = None
    ) -> tuple[PyTree, dict[str, Any]]:
        """``(params, metadata)`` of a step: ``restore_params`` and the step's JSON metadata.

        Raises:
          CheckpointError / ValueError: as ``restore``.
        """
        folder, step, where = self._locate(step, which)
        check_json_files(Path(where), (PARAMS, METADATA))
        saved = folder.saved_trees(step, where)[PARAMS]
        if target is None:
            params_target = default_abstract(saved)
        else:
            check_against_saved(target, saved, f"{where}/{PARAMS}")
            params_target = abstract(target)
        out = folder.restore(step, where, params_target)
        verify_checksum(out[PARAMS], recorded_checksums(out[METADATA], where).get(PARAMS), "parameters", where)
        check_finite(out[PARAMS], where)
        params = out[PARAMS] if target is None else _like_target(target, out[PARAMS])
        return params, dict(out[METADATA] or {})

