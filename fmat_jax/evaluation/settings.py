"""The ``eval`` section of a config: its fields and defaults (:data:`EVAL_DEFAULTS`, which
``configs/base.py`` builds ``config.eval`` from) and the validated settings an evaluation runs with."""

from __future__ import annotations

import types
from typing import Any

import ml_collections

from fmat_jax import baselines
from fmat_jax.data.sources import SPLITS

__all__ = ["RESOLUTIONS", "EVAL_DEFAULTS", "ROW_FREE_SETTINGS", "eval_settings", "classical_config"]

RESOLUTIONS = ("native", "input")

#: every ``config.eval`` field with its default, read-only (``configs/base.py``: ``c.eval`` is built
#: from it; a config that lacks a field gets its default here too)
EVAL_DEFAULTS = types.MappingProxyType({
    # classical rows of the table (fmat_jax.baselines.METHODS)
    "classical": ("sift_8point", "sift_ransac", "sift_magsac", "poselib"),
    # extra trained runs to evaluate beside --workdir: entries {"name": ..., "path": ...} with optional
    # "image_size": (H, W) (a size-free model, E2E w8pt or SIFT+PointCN, at another input size) and
    # "options": {field: value} (inference settings, fmat_jax.inference.INFERENCE_FIELDS); on the command
    # line also the text "name=path[@HxW][?field=value&...]" (fmat_jax.evaluation.runs.RunEntry)
    "checkpoints": (),
    # split to evaluate ("test" by default)
    "split": "test",
    # pairs to evaluate (0 = all of the split)
    "num_pairs": 0,
    # pairs drawn with epipolar-line pictures
    "num_pictures": 4,
    # RANSAC-family settings of the classical rows
    "ransac_threshold": 1.0,
    "max_iters": 10000,
    # resolutions of the tables: "native" (images as stored) and/or "input" (resized to data.image_size)
    "resolutions": RESOLUTIONS,
    # add a "<run>+MAGSAC" row: the network's matches (weight > net_min_weight) fed to MAGSAC++
    "net_magsac": True,
    "net_min_weight": 1e-3,
    # learned rows: batched throughput measured on stacks of up to this many same-size pairs
    "throughput_batch": 32,
    # ... capped per row: at most this many MiB of its largest per-pair tensor (an E2E model's match
    # logits: 32 pairs on a stride-4 keypoint grid at 384x512 would need 4.5 GiB), and a stack its
    # four timed calls run through in about this many seconds at its batch-1 latency (<= 0: no cap)
    "throughput_memory_mb": 4096,
    "throughput_seconds": 60.0,
    # an interrupted evaluation continues from out_dir/partial.jsonl when run again unchanged
    "resume": True,
    # results.md / results.json: every method paired against this row on the same pairs (bootstrap
    # intervals of each target column's difference and the fraction of resamples it wins;
    # fmat_jax.compare); "" or 0 resamples: none
    "paired_reference": "sift_ransac",
    "paired_resamples": 2000,
})

#: settings that change no per-pair row: a resumed evaluation may differ in them
ROW_FREE_SETTINGS = ("num_pictures", "throughput_batch", "throughput_memory_mb", "throughput_seconds", "resume",
                     "paired_reference", "paired_resamples")


def eval_settings(config: ml_collections.ConfigDict) -> dict[str, Any]:
    """``config.eval`` as a dict of every field of :data:`EVAL_DEFAULTS` (missing ones at their default).

    Raises:
      ValueError: ``eval.resolutions`` not a non-empty subset of :data:`RESOLUTIONS`, or
        ``eval.split`` not one of the data splits.
    """
    e = config.get("eval", None) or {}
    out = {k: (e.get(k, d) if hasattr(e, "get") else d) for k, d in EVAL_DEFAULTS.items()}
    out["resolutions"] = tuple(out["resolutions"])
    bad = [r for r in out["resolutions"] if r not in RESOLUTIONS]
    if bad or not out["resolutions"]:
        raise ValueError(f"eval.resolutions: expected a non-empty subset of {RESOLUTIONS}, "
                         f"found {out['resolutions']!r}")
    if out["split"] not in SPLITS:
        raise ValueError(f"eval.split: expected one of {SPLITS}, found {out['split']!r}")
    return out


def classical_config(config: ml_collections.ConfigDict) -> baselines.ClassicalConfig:
    """The classical rows' settings of ``config.eval`` (RANSAC threshold, iterations), as the eval runs them."""
    e = eval_settings(config)
    return baselines.ClassicalConfig(ransac_threshold=float(e["ransac_threshold"]), max_iters=int(e["max_iters"]))
