"""Checkpoints of the training state: save, restore latest / best, restore for inference.

Only :mod:`fmat_jax.checkpoint.orbax_io` imports orbax; everything else passes plain pytrees
(dicts of jax / numpy arrays). The package: ``layout`` (the names on disk), ``integrity``
(checksums, finiteness, :class:`CheckpointError`), ``orbax_io`` (step folders and orbax's errors),
``store`` (:class:`CheckpointStore`), ``inference`` (restore and export for inference).

A training state is a mapping with a ``"params"`` entry, e.g.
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

from fmat_jax.checkpoint.inference import export_inference_checkpoint, restore_for_inference
from fmat_jax.checkpoint.integrity import CheckpointError, params_checksum
from fmat_jax.checkpoint.store import CheckpointStore

__all__ = [
    "CheckpointError",
    "CheckpointStore",
    "export_inference_checkpoint",
    "params_checksum",
    "restore_for_inference",
]
