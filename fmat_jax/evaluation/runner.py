"""One evaluation end to end (:func:`evaluate`): the runs, the pairs and the rows, the per-pair loop
with its resumable record ``partial.jsonl`` (:func:`evaluation_fingerprint`, :func:`read_partial`),
the batched timing, and the writing of ``results.md``, ``results.json`` and the pictures."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import re
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import ml_collections
import numpy as np

from fmat_jax import compare
from fmat_jax.data.manifest import PairRecord
from fmat_jax.data.sources import load_splits
from fmat_jax.evaluation.methods import PRIOR, Method, build_methods
from fmat_jax.evaluation.pairs import EvalPair, input_pair, load_eval_records, native_pair
from fmat_jax.evaluation.prior import PriorF, build_prior
from fmat_jax.evaluation.report import format_tables, prior_margins, resolution_header
from fmat_jax.evaluation.runs import LoadedRun, load_runs
from fmat_jax.evaluation.scoring import aggregate_rows, pair_metrics
from fmat_jax.evaluation.settings import ROW_FREE_SETTINGS, eval_settings
from fmat_jax.evaluation.timing import machine_info, throughput_batch_size, time_batched, utc_now
from fmat_jax.io import atomic_write_json, atomic_write_text, to_jsonable

__all__ = ["PARTIAL", "evaluate", "evaluation_fingerprint", "read_partial", "safe_name"]

log = logging.getLogger("fmat_jax.evaluation")

#: per-pair rows of an evaluation in progress, in its out_dir (see the package docstring)
PARTIAL = "partial.jsonl"


def safe_name(name: str) -> str:
    """``name`` with every character other than ``A-Za-z0-9_.+-`` replaced by ``_`` (a file name)."""
    return re.sub(r"[^A-Za-z0-9_.+-]", "_", name)


def _plain(v: Any) -> Any:
    """JSON types for ``partial.jsonl``, keeping NaN and ±inf (``json`` writes and reads them back)."""
    return to_jsonable(v, nonfinite="keep")


def evaluation_fingerprint(records: Sequence[PairRecord], method_names: Sequence[str],
                           runs: Sequence[LoadedRun], settings: Mapping[str, Any],
                           num_points: int, image_size: Sequence[int]) -> str:
    """SHA-256 of what decides an evaluation's per-pair rows: the pairs (image paths and F), the
    rows in order, each run (path, step, input size, overrides), the ``eval`` settings that reach
    the rows, the GT point count and the model input size. Equal fingerprints: a partial
    evaluation can be resumed."""
    spec = {
        "pairs": [[str(r.image1), str(r.image2), np.round(np.asarray(r.F, np.float64), 12).tolist()] for r in records],
        "methods": list(method_names),
        "runs": [[n, str(p), pr.step, list(pr.image_size), {k: pr.overrides[k] for k in sorted(pr.overrides)}]
                 for n, p, pr in runs],
        "settings": {k: v for k, v in sorted(settings.items()) if k not in ROW_FREE_SETTINGS},
        "num_points": int(num_points), "image_size": [int(v) for v in image_size],
    }
    return hashlib.sha256(json.dumps(_plain(spec), sort_keys=True, default=str).encode()).hexdigest()


def read_partial(path: Path, fingerprint: str) -> dict[int, dict[str, Any]] | None:
    """The finished pairs of ``partial.jsonl`` (pair index → ``{"sizes", "rows"}``) when its first
    line carries ``fingerprint``; ``None`` when the file is missing, empty or of another evaluation.
    A line cut short by the interruption (and anything after it) is ignored."""
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        return None
    try:
        head = json.loads(lines[0]) if lines else None
    except ValueError:
        head = None
    if not isinstance(head, dict) or head.get("fingerprint") != fingerprint:
        return None
    done: dict[int, dict[str, Any]] = {}
    for line in lines[1:]:
        try:
            item = json.loads(line)
            done[int(item["index"])] = {"sizes": item["sizes"], "rows": item["rows"]}
        except (ValueError, KeyError, TypeError):
            break
    return done


def _start_partial(path: Path, fingerprint: str, num_pairs: int, resume: bool,
                   note: Callable[[str], None]) -> dict[int, dict[str, Any]] | None:
    """The pairs finished by an interrupted run of this same evaluation (``resume``), and
    ``path`` rewritten with its header and those pairs only (without a cut-short last line)."""
    done = read_partial(path, fingerprint) if resume else None
    if done:
        note(f"Resumed: {len(done)} of {num_pairs} pairs from {path} (an interrupted run of this evaluation).")
    keep = [json.dumps({"fingerprint": fingerprint, "num_pairs": num_pairs})]
    keep += [json.dumps({"index": i, **_plain(d)}) for i, d in sorted((done or {}).items())]
    atomic_write_text(path, "".join(line + "\n" for line in keep))
    return done


@dataclasses.dataclass
class _Collected:
    """What the per-pair loop gathers, per resolution: every method's rows (in pair order), each
    pair's image sizes, and the stacks of same-size images for the batched timing."""

    rows: dict[str, dict[str, list[dict[str, Any]]]]
    sizes: dict[str, list]
    stacks: dict[str, tuple[list, list]]


def _score_pair(pair: EvalPair, methods: Sequence[Method], num_points: int
                ) -> tuple[dict[str, dict[str, Any]], dict[str, np.ndarray | None]]:
    """Every method's metrics row on ``pair`` and its estimate (F or None), by method name."""
    rows, estimates = {}, {}
    for m in methods:
        est = m.run(pair)
        rows[m.name] = pair_metrics(est, pair, num_points)
        estimates[m.name] = est.F
    return rows, estimates


def _draw_pictures(folder: Path, pair: EvalPair, estimates: Mapping[str, np.ndarray | None], resolution: str) -> None:
    """Epipolar lines of every estimate on ``pair``: one PNG per method and one grid."""
    from fmat_jax import viz

    i = pair.index
    for name, F in estimates.items():
        viz.draw_epipolar_pair(pair.image1, pair.image2, pair.points1, pair.points2, F, pair.F,
                               path=folder / f"pair{i:03d}_{safe_name(name)}.png",
                               title=f"{name}, pair {i} ({resolution}): {pair.label}")
    viz.draw_method_grid(pair.image1, pair.image2, pair.points1, pair.points2, dict(estimates), pair.F,
                         path=folder / f"pair{i:03d}_all.png", title=f"pair {i} ({resolution}): {pair.label}")


def _run_pairs(records: Sequence[PairRecord], methods: Sequence[Method], settings: Mapping[str, Any],
               num_points: int, model_input: tuple[int, int], out_dir: Path,
               done: Mapping[int, Mapping[str, Any]] | None, progress: bool, desc: str) -> _Collected:
    """Every method on every pair at every resolution (``model_input = (H, W)`` for ``"input"``).

    The pairs of ``done`` are read back, not computed (their images still fill the timing stacks);
    every computed pair's rows are appended to ``out_dir/partial.jsonl`` as soon as it is done. The
    first pair of each resolution is run once before its timed run (compilation, OpenCV's code paths).
    """
    from tqdm import tqdm

    resolutions = settings["resolutions"]
    got = _Collected(rows={r: {m.name: [] for m in methods} for r in resolutions},
                     sizes={r: [] for r in resolutions}, stacks={r: ([], []) for r in resolutions})
    n_pictures = int(settings["num_pictures"])
    B = max(1, int(settings["throughput_batch"]))
    warm = set()
    # closed (every line flushed) on an interruption too
    with (out_dir / PARTIAL).open("a", encoding="utf-8") as log_file:
        for i, record in enumerate(tqdm(records, desc=desc, unit="pair", disable=not progress,
                                        file=sys.stderr, dynamic_ncols=True)):
            resumed = bool(done) and i in done
            if resumed:
                for resolution in resolutions:
                    got.sizes[resolution].append(tuple(tuple(v) for v in done[i]["sizes"][resolution]))
                    for m in methods:
                        got.rows[resolution][m.name].append(done[i]["rows"][resolution][m.name])
                if all(len(got.stacks[r][0]) >= B for r in resolutions):
                    continue  # the timing stacks still want this pair's images otherwise
            native = native_pair(record, i, num_points)
            line: dict[str, Any] = {"index": i, "sizes": {}, "rows": {}}
            for resolution in resolutions:
                pair = native if resolution == "native" else input_pair(native, model_input)
                s1, s2 = got.stacks[resolution]
                if len(s1) < B and (not s1 or (s1[0].shape, s2[0].shape) == (pair.image1.shape, pair.image2.shape)):
                    s1.append(pair.image1)
                    s2.append(pair.image2)
                if resumed:
                    continue
                got.sizes[resolution].append((pair.size1, pair.size2))
                if resolution not in warm:  # warm-up: not timed
                    for m in methods:
                        m.run(pair)
                    warm.add(resolution)
                rows, estimates = _score_pair(pair, methods, num_points)
                for name, row in rows.items():
                    got.rows[resolution][name].append(row)
                line["sizes"][resolution] = [pair.size1, pair.size2]
                line["rows"][resolution] = rows
                if i < n_pictures:
                    _draw_pictures(out_dir / "pictures" / resolution, pair, estimates, resolution)
            if not resumed:
                log_file.write(json.dumps(_plain(line)) + "\n")
                log_file.flush()
    return got


def _pairs_to_evaluate(config: ml_collections.ConfigDict, settings: Mapping[str, Any],
                       manifest: str | os.PathLike | None) -> tuple[list[PairRecord], str, dict | None]:
    """The records, the data's name (split, or manifest stem / folder) and the splits if loaded."""
    if manifest is None:
        splits = load_splits(config.data)
        return load_eval_records(config, splits=splits, num_pairs=settings["num_pairs"]), settings["split"], splits
    records = load_eval_records(config, manifest, num_pairs=settings["num_pairs"])
    m = Path(manifest)
    return records, (m.stem if m.stem != "pairs" else m.parent.resolve().name), None


def _prior_row(config: ml_collections.ConfigDict, splits: Mapping | None, manifest: str | os.PathLike | None,
               note: Callable[[str], None]) -> PriorF | None:
    """PriorF of the config's train / val splits; None with a note when the train split is empty,
    or (evaluating a manifest) when the splits cannot be loaded."""
    try:
        splits = splits if splits is not None else load_splits(config.data)
        if splits.get("train"):
            return build_prior(config, splits)
        note("PriorF: not computed, the config's train split is empty.")
    except (FileNotFoundError, ValueError) as exc:
        if manifest is None:
            raise
        note(f"PriorF: not computed, the config's train/val splits could not be loaded ({exc}).")
    return None


def _compiled_sizes(runs: Sequence[LoadedRun], note: Callable[[str], None]) -> dict[str, int]:
    """Input shapes each network was compiled for at batch 1 (a note for each run other than its number of
    passes: 1, or 2 with the guided second pass)."""
    compiled = {run.name: run.predictor.compiled_sizes() for run in runs}
    for run in runs:
        n, want = compiled[run.name], run.predictor.passes
        if n != want:
            note(f"{run.name}: the network was compiled for {n} input shapes during the per-pair loop "
                 f"(expected {want}).")
    return compiled


def _results_head(config: ml_collections.ConfigDict, settings: Mapping[str, Any], manifest: str | os.PathLike | None,
                  data_name: str, num_pairs: int, runs: Sequence[LoadedRun], compiled: Mapping[str, int],
                  prior: PriorF | None, notes: list[str]) -> dict[str, Any]:
    """``results.json`` but its ``resolutions``: when and on what it ran, the data, runs, prior, notes, settings."""
    H, W = (int(v) for v in config.data.image_size)
    return {
        # when and on what this ran (the ms/pair columns depend on it; paper.py report prints it)
        "written_utc": utc_now(),
        "machine": machine_info(),
        "title": f"{data_name} ({num_pairs} pairs)" + (f", runs: {', '.join(r.name for r in runs)}" if runs else
                                                       ", no trained run"),
        "data": {"manifest": str(manifest) if manifest is not None else None,
                 "split": None if manifest is not None else settings["split"], "num_pairs": num_pairs,
                 "num_points": int(config.data.num_points),
                 "source": "manifest" if manifest is not None else config.data.source},
        "model_input_size": [W, H],
        "runs": [{"name": n, "path": p, "model": pr.name, "step": pr.step, "image_size": list(pr.image_size),
                  "compiled_sizes_batch1": compiled[n]} for n, p, pr in runs],
        "prior": prior.to_json() if prior is not None else None,
        "notes": notes,
        "eval_config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in settings.items()},
        "resolutions": {},
    }


def _resolution_results(resolution: str, methods: Sequence[Method], got: _Collected, runs: Sequence[LoadedRun],
                        prior: PriorF | None, settings: Mapping[str, Any], num_points: int,
                        model_input: tuple[int, int], out_dir: Path) -> dict[str, Any]:
    """``results.json`` of one resolution: header, every method's aggregate and pairs, margins over
    PriorF, the learned rows' batched timing, the paired comparison; and its recall-curve picture."""
    from fmat_jax import viz

    rows = got.rows[resolution]
    H, W = model_input
    res: dict[str, Any] = {"header": resolution_header(resolution, got.sizes[resolution], (W, H)),
                           "num_pairs": len(got.sizes[resolution]), "num_points": num_points,
                           "methods": {}, "margins": {}, "throughput": {}}
    for m in methods:
        res["methods"][m.name] = {"kind": m.kind, "aggregate": aggregate_rows(rows[m.name]), "pairs": rows[m.name]}
    s1, s2 = got.stacks[resolution]
    for run in runs:
        batch1 = float(res["methods"][run.name]["aggregate"]["ms_per_pair"])
        b = throughput_batch_size(run.predictor, len(s1), max(1, int(settings["throughput_batch"])), batch1,
                                  float(settings["throughput_memory_mb"]), float(settings["throughput_seconds"]))
        batched = time_batched(run.predictor, s1[:b], s2[:b])
        res["throughput"][run.name] = {"batch1_ms": batch1, "batched_ms_per_pair": batched, "batch": b}
    if prior is not None:
        res["margins"] = prior_margins(res["methods"], PRIOR)
    ref = str(settings["paired_reference"] or "")
    if ref and int(settings["paired_resamples"]) > 0:
        if ref in res["methods"]:
            res["paired"] = {"reference": ref, "rows": compare.compare_results(
                res, ref, num_resamples=int(settings["paired_resamples"]))}
        else:
            log.warning("eval.paired_reference %r is not a row of this evaluation (rows: %s): no paired "
                        "comparison in the tables", ref, ", ".join(res["methods"]))
    viz.plot_recall_curves({n: [r["NSGD"] for r in rows[n]] for n in rows}, path=out_dir / f"recall_{resolution}.png")
    return res


def evaluate(
    config: ml_collections.ConfigDict,
    workdir: str | os.PathLike | None = None,
    *,
    run_name: str | None = None,
    manifest: str | os.PathLike | None = None,
    out_dir: str | os.PathLike | None = None,
    num_pairs: int | None = None,
    progress: bool = True,
    verbose: bool = True,
) -> dict[str, Any]:
    """Evaluate every method on the pairs and write ``results.md``, ``results.json`` and pictures.

    Args:
      config: the evaluation config (its ``data`` and ``eval`` sections; each learned row builds its
        model from its own run's saved config).
      workdir: the run to evaluate (no checkpoint there: the non-learned rows only, with a note).
      run_name: the name of the ``workdir`` row (default: its model name).
      manifest: a ``pairs.jsonl`` to evaluate instead of the config's split.
      out_dir: where to write (default ``<workdir>/eval_<split or manifest name>``, or
        ``eval_<...>`` in the current folder without a workdir).
      num_pairs: overrides ``config.eval.num_pairs`` (0 = all).
      progress: show a tqdm bar over pairs.
      verbose: print the tables and notes to stdout.
    Returns:
      the dict written to ``results.json`` (see :func:`~fmat_jax.evaluation.report.format_tables`
      for the parts it reads), with ``out_dir``.
    """
    e = eval_settings(config)
    if num_pairs is not None:
        e["num_pairs"] = int(num_pairs)
    num_points = int(config.data.num_points)
    model_input = tuple(int(v) for v in config.data.image_size)
    notes: list[str] = []

    def note(text: str) -> None:
        notes.append(text)
        log.warning(text)

    runs, run_notes = load_runs(config, workdir, run_name)  # first: a bad checkpoint fails fast
    for n in run_notes:
        note(n)
    records, data_name, splits = _pairs_to_evaluate(config, e, manifest)  # train / val only for the prior
    prior = _prior_row(config, splits, manifest, note)
    methods = build_methods(config, e, runs, prior, note)
    if out_dir is None:
        out_dir = (Path(workdir) if workdir is not None else Path(".")) / f"eval_{safe_name(data_name)}"
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)

    fingerprint = evaluation_fingerprint(records, [m.name for m in methods], runs, e, num_points, model_input)
    done = _start_partial(out_dir / PARTIAL, fingerprint, len(records), e["resume"], note)
    got = _run_pairs(records, methods, e, num_points, model_input, out_dir, done, progress, f"eval {data_name}")
    compiled = _compiled_sizes(runs, note)

    results = _results_head(config, e, manifest, data_name, len(records), runs, compiled, prior, notes)
    for resolution in e["resolutions"]:
        results["resolutions"][resolution] = _resolution_results(resolution, methods, got, runs, prior, e,
                                                                 num_points, model_input, out_dir)
    results = to_jsonable(results)  # NaN, ±inf -> null (a failed pair's pose error is flagged by ``failed``)
    text = format_tables(results)
    atomic_write_text(out_dir / "results.md", text)
    atomic_write_json(out_dir / "results.json", results, indent=1, allow_nan=False)
    (out_dir / PARTIAL).unlink(missing_ok=True)  # every pair is in results.json now
    results["out_dir"] = str(out_dir)
    if verbose:
        print(text)
        print(f"wrote {out_dir / 'results.md'}, {out_dir / 'results.json'} and {out_dir / 'pictures'}/")
    return results
