"""Evaluation: every method over the pairs of a split, the paper's tables, per-pair dumps, pictures.

    from fmat_jax.evaluation import evaluate
    results = evaluate(config, "runs/quickstart", run_name="quickstart")   # writes runs/quickstart/eval_test/

Rows ("methods") of the tables:

* the classical baselines of ``config.eval.classical`` (:func:`fmat_jax.baselines.estimate` on the
  images; a failure, ``ok=False``, is recorded as a failure, never dropped);
* every trained run: the ``workdir`` run (named ``run_name``, e.g. the config file stem) and the
  ``config.eval.checkpoints`` entries (:class:`~fmat_jax.evaluation.runs.RunEntry`:
  ``{"name": ..., "path": ...}``), through :func:`fmat_jax.predict.load_predictor` (the run's own
  saved config builds its model; an entry's ``"image_size": (H, W)`` runs it at another input size,
  its ``"options": {"consensus_hypotheses": 512, "consensus_threshold_px": 2}`` with other values of
  the parameter-free head fields, :data:`fmat_jax.inference.INFERENCE_FIELDS`, which include the
  test-time sub-pixel refinement of :data:`fmat_jax.inference.SUBPIX_DEFAULTS`, e.g. ``subpix_radius``;
  on the command line also the text ``"name=path[@HxW][?field=value&...]"``);
* ``<run>+MAGSAC`` (``config.eval.net_magsac``): the run's putative correspondences with weight
  above ``config.eval.net_min_weight`` fed to MAGSAC++ (:func:`fmat_jax.baselines.estimate_from_matches`)
  — whether the network's *matches* are good, independently of its F head (not for entries with
  head overrides: their matches are those of the same run without them);
* ``PriorF``: one constant F of the mean *training* geometry (see :func:`compute_prior`), the
  score a network reaches by memorizing the training distribution without looking at the images;
* ``GroundTruth``: F_gt itself, the floor set by the noise of the GT points.

Per pair (the GT points are the first ``config.data.num_points`` stored GT correspondences, the same
for every method): M_EC, M_ED, M_EA with its EA-inlier count, NSGD (``jax.random.PRNGKey(pair
index)``, 1000 virtual points), pose errors when K1/K2/R/t are known, the failure flag and reason,
and the wall time. A failed pair has NSGD = 1, pose error = inf, 0 EA-inliers and NaN M_EC / M_ED /
M_EA (left out of those means, counted in the failures column).

Two resolutions (``config.eval.resolutions``): ``"native"`` (images as stored, metrics in their
pixels; learned models resize inside ``predict`` and map F back) and ``"input"`` (every method runs
on the images resized to ``config.data.image_size`` with ``cv2.INTER_AREA`` as the training
pipeline does; GT F, points and intrinsics are rescaled to that frame).

Outputs in ``out_dir`` (default ``<workdir>/eval_<split>``): ``results.md`` (tables),
``results.json`` (aggregates and every pair's metrics of every method and resolution),
``pictures/<resolution>/`` (epipolar lines of the first ``config.eval.num_pictures`` pairs, one PNG
per method and one grid per pair) and ``recall_<resolution>.png``. Beside the tables, every method
is paired against ``config.eval.paired_reference`` (SIFT + RANSAC by default) on the same pairs:
a bootstrap interval of each target column's difference, the fraction of resamples it wins, and
M_EA on the pairs both cover (:mod:`fmat_jax.compare`; ``results.json``: ``paired``).

An interrupted evaluation loses nothing: every finished pair's rows are appended to
``out_dir/partial.jsonl`` as it goes, and the same evaluation run again with the same ``out_dir``
(same pairs, rows, runs and settings: a fingerprint on the file's first line says) computes only
the pairs that are missing; the file is removed once ``results.json`` is written. Any change to the
evaluation starts it afresh (``config.eval.resume = False`` always does).

Modules: :mod:`~fmat_jax.evaluation.settings` (the ``eval`` fields and defaults),
:mod:`~fmat_jax.evaluation.pairs`, :mod:`~fmat_jax.evaluation.prior`, :mod:`~fmat_jax.evaluation.runs`,
:mod:`~fmat_jax.evaluation.methods` (the rows), :mod:`~fmat_jax.evaluation.scoring` (per-pair metrics,
aggregates), :mod:`~fmat_jax.evaluation.report` (``results.md``, pure), :mod:`~fmat_jax.evaluation.timing`
and :mod:`~fmat_jax.evaluation.runner` (:func:`evaluate`).

Metric definitions: :mod:`fmat_jax.metrics` and ``docs/RESULTS.md`` ("Protocol"); conventions (``x2ᵀ F x1 = 0``,
pixel centres, the resize map ``S``): ``docs/ARCHITECTURE.md``.
"""

from __future__ import annotations

from fmat_jax.evaluation.methods import (
    GROUND_TRUTH,
    PRIOR,
    ClassicalMethod,
    Estimate,
    GroundTruthMethod,
    LearnedMagsacMethod,
    LearnedMethod,
    Method,
    PriorMethod,
    SiftCache,
    build_methods,
    checked_estimate,
    has_matches,
)
from fmat_jax.evaluation.pairs import (
    EvalPair,
    check_pairs_readable,
    image_file_size,
    input_pair,
    load_eval_records,
    native_pair,
)
from fmat_jax.evaluation.prior import PriorF, build_prior, chordal_mean_rotation, compute_prior
from fmat_jax.evaluation.report import format_tables, prior_margins, resolution_header, sizes_header
from fmat_jax.evaluation.runner import PARTIAL, evaluate, evaluation_fingerprint, read_partial, safe_name
from fmat_jax.evaluation.runs import ENTRY_FIELDS, LoadedRun, RunEntry, load_runs, run_entries
from fmat_jax.evaluation.scoring import AUC_THRESHOLDS, NSGD_NUM, RECALL_THRESHOLDS, aggregate_rows, pair_metrics
from fmat_jax.evaluation.settings import EVAL_DEFAULTS, RESOLUTIONS, ROW_FREE_SETTINGS, classical_config, eval_settings
from fmat_jax.evaluation.timing import cpu_model, machine_info, throughput_batch_size, time_batched, utc_now

__all__ = [
    "RESOLUTIONS",
    "EVAL_DEFAULTS",
    "ROW_FREE_SETTINGS",
    "eval_settings",
    "classical_config",
    "EvalPair",
    "native_pair",
    "input_pair",
    "load_eval_records",
    "check_pairs_readable",
    "image_file_size",
    "PriorF",
    "chordal_mean_rotation",
    "compute_prior",
    "build_prior",
    "ENTRY_FIELDS",
    "RunEntry",
    "LoadedRun",
    "run_entries",
    "load_runs",
    "GROUND_TRUTH",
    "PRIOR",
    "Estimate",
    "checked_estimate",
    "Method",
    "SiftCache",
    "ClassicalMethod",
    "LearnedMethod",
    "LearnedMagsacMethod",
    "GroundTruthMethod",
    "PriorMethod",
    "has_matches",
    "build_methods",
    "RECALL_THRESHOLDS",
    "AUC_THRESHOLDS",
    "NSGD_NUM",
    "pair_metrics",
    "aggregate_rows",
    "format_tables",
    "sizes_header",
    "resolution_header",
    "prior_margins",
    "throughput_batch_size",
    "time_batched",
    "cpu_model",
    "machine_info",
    "utc_now",
    "PARTIAL",
    "evaluation_fingerprint",
    "read_partial",
    "safe_name",
    "evaluate",
]
