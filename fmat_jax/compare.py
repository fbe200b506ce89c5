"""How sure is a win in the table? A paired bootstrap over the test pairs.

A row of Table 1 is one statistic over a couple of hundred pairs, and two rows differ by the luck
of those pairs as much as by the methods (the consensus head's draw alone moves the M_ED median by
8–37 %: ``tools/seed_spread.py``). This module resamples the pairs with replacement, the **same**
resample for both methods (a paired bootstrap: Efron & Tibshirani, *An Introduction to the
Bootstrap*, 1993, §6 and §16.4), and recomputes every target column exactly as
:func:`fmat_jax.metrics.aggregate` computes it on the full set (failures left out of the means
and medians, M_EA over the pairs with an EA-inlier, EA coverage as Σ inliers / Σ points, recall
with a failure as a miss). Each column then comes with the difference, a percentile interval of
it, and the fraction of resamples in which the row wins by the target's rule.

It also gives M_EA on the pairs **both** methods cover. M_EA is a mean over the pairs that have
an EA-inlier, so a method that covers more pairs averages over harder ones: the common-pair
mean separates an angle that is worse from coverage that is better.

The resampling takes the pairs as independent draws. That holds for the synthetic sets (scene and
motion are drawn per pair; only the calibration jitter is shared by a drive of 20 pairs), not for
pairs cut from a few real sequences (e.g. the 30 real photograph pairs of two scenes), where the
intervals come out too narrow.

Post-processing of the per-pair rows that ``eval.py`` writes (``results.json`` →
``resolutions.<r>.methods.<name>.pairs``); plain NumPy, float64.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

# (aggregate key, rule): "lower" = the row wins when its value is lower, "higher" = higher,
# "higher_eq" = at least as high (the EA-coverage target)
COLUMNS = (("M_ED_median", "lower"), ("M_ED", "lower"), ("M_EA", "lower"),
           ("EA_coverage_points", "higher_eq"), ("recall@0.01", "higher"), ("recall@0.05", "higher"))
_FIELDS = ("M_ED", "M_EA", "n_inliers", "n_points", "NSGD", "failed")
_COMPARED_KINDS = ("learned", "learned+magsac", "classical")
_CHUNK_ELEMENTS = 4_000_000  # pair indexes drawn per chunk of resamples (bounds the memory)


def per_pair(rows: Sequence[Mapping[str, Any]], name: str = "rows") -> dict[str, np.ndarray]:
    """The per-pair values the target columns need, as float64 arrays ``(P,)`` in pair order.

    Args:
      rows: one method's pair rows of ``results.json`` (each with ``index``, ``M_ED``, ``M_EA``,
        ``n_inliers``, ``n_points``, ``NSGD``, ``failed``; ``None`` read as NaN).
      name: what the rows are, for the error message.
    Returns:
      ``index`` (int), ``M_ED``, ``M_EA``, ``n_inliers``, ``n_points``, ``NSGD``, ``failed`` (bool).
    """
    if not rows:
        raise ValueError(f"{name}: no pair rows")
    for i, r in enumerate(rows):
        missing = [k for k in ("index", *_FIELDS) if k not in r]
        if missing:
            raise ValueError(f"{name}: pair row {i} has no {', '.join(missing)} (expected eval.py's per-pair rows)")
    order = sorted(range(len(rows)), key=lambda i: rows[i]["index"])
    out = {"index": np.asarray([rows[i]["index"] for i in order], np.int64)}
    for k in _FIELDS:
        vals = [rows[i][k] for i in order]
        out[k] = (np.asarray(vals, bool) if k == "failed"
                  else np.asarray([np.nan if v is None else v for v in vals], np.float64))
    return out


def table_stats(per: Mapping[str, np.ndarray], idx: np.ndarray) -> dict[str, np.ndarray]:
    """The target columns on each resample of the pairs.

    Args:
      per: :func:`per_pair` arrays ``(P,)``.
      idx: ``(B, P')`` int pair positions, one resample per row (``np.arange(P)[None]``: the table).
    Returns:
      each key of :data:`COLUMNS` → ``(B,)`` float64 (NaN where a resample has no value, e.g. no
      pair with an EA-inlier), computed as :func:`fmat_jax.metrics.aggregate` does.
    """
    idx = np.asarray(idx)
    if idx.ndim != 2:
        raise ValueError(f"idx: expected shape (B, P), got {idx.shape}")
    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN resamples give NaN, as intended
        med = per["M_ED"][idx]
        med = np.where(np.isfinite(med), med, np.nan)
        out["M_ED_median"] = np.nanmedian(med, axis=1)
        out["M_ED"] = np.nanmean(med, axis=1)
        ea = per["M_EA"][idx]
        out["M_EA"] = np.nanmean(np.where(np.isfinite(ea), ea, np.nan), axis=1)
    n_in = np.nan_to_num(per["n_inliers"][idx]).sum(axis=1)
    n_pts = np.nan_to_num(per["n_points"][idx]).sum(axis=1)
    out["EA_coverage_points"] = n_in / np.maximum(n_pts, 1.0)
    nsgd = per["NSGD"][idx]
    for t in (0.01, 0.02, 0.05):
        out[f"recall@{t:g}"] = np.mean(np.where(np.isfinite(nsgd), nsgd < t, False), axis=1)
    return out


def _wins(a: np.ndarray, b: np.ndarray, how: str) -> np.ndarray:
    ok = np.isfinite(a) & np.isfinite(b)
    with np.errstate(invalid="ignore"):
        w = a < b if how == "lower" else (a >= b if how == "higher_eq" else a > b)
    return ok & w


def paired_bootstrap(rows_a: Sequence[Mapping[str, Any]], rows_b: Sequence[Mapping[str, Any]], *,
                     num_resamples: int = 2000, seed: int = 0, level: float = 0.95,
                     columns: Sequence[tuple[str, str]] = COLUMNS, names: tuple[str, str] = ("a", "b")) -> dict:
    """Row ``a`` against row ``b`` on the same pairs, each target column with a paired interval.

    Args:
      rows_a, rows_b: the two methods' pair rows (:func:`per_pair`), over the same pair indexes.
      num_resamples: bootstrap resamples ``B`` (the pairs drawn with replacement, shared by a and b).
      seed: of the resampling (``numpy.random.default_rng``); the result is a function of it.
      level: of the percentile interval of each difference.
      columns: ``(key, rule)`` pairs as in :data:`COLUMNS`.
      names: the rows' names, for error messages.
    Returns:
      ``pairs``, ``resamples``, ``level``; ``columns`` → key → ``a``, ``b`` (the table's values),
      ``delta`` (a − b), ``low`` / ``high`` (the interval of a − b), ``p_win`` (fraction of
      resamples in which a wins by the rule; NaN values never win), ``rule``; ``common_M_EA`` →
      ``pairs`` (covered by both), ``a``, ``b``, ``delta``, ``low``, ``high`` (interval of the mean
      difference, resampling the common pairs), ``p_lower`` (fraction of resamples with a's mean
      lower), ``a_lower_pairs`` (pairs on which a's angle is lower).
    """
    if int(num_resamples) < 1:
        raise ValueError(f"num_resamples: expected at least 1, got {num_resamples}")
    if not 0.0 < float(level) < 1.0:
        raise ValueError(f"level: expected a value in (0, 1), got {level}")
    a, b = per_pair(rows_a, names[0]), per_pair(rows_b, names[1])
    if a["index"].shape != b["index"].shape or not np.array_equal(a["index"], b["index"]):
        raise ValueError(f"{names[0]} and {names[1]} are not on the same pairs "
                         f"({a['index'].size} and {b['index'].size} pair indexes, or different ones)")
    known = {k for k, _ in COLUMNS} | {"recall@0.02"}
    bad = [k for k, how in columns if k not in known or how not in ("lower", "higher", "higher_eq")]
    if bad:
        raise ValueError(f"columns: unknown {bad}; expected keys of {sorted(known)} with rule lower/higher/higher_eq")
    P, B = a["index"].size, int(num_resamples)
    rng = np.random.default_rng(seed)
    full = np.arange(P)[None]
    ta, tb = table_stats(a, full), table_stats(b, full)
    # resamples in chunks of at most _CHUNK_ELEMENTS drawn pair indexes, so the memory stays bounded
    # for any number of pairs (up to 2,000 pairs, 2,000 resamples are one chunk)
    chunk = max(1, min(B, _CHUNK_ELEMENTS // P))
    parts_a, parts_b = [], []
    for start in range(0, B, chunk):
        idx = rng.integers(0, P, size=(min(chunk, B - start), P))
        parts_a.append(table_stats(a, idx))
        parts_b.append(table_stats(b, idx))
    sa = {k: np.concatenate([t[k] for t in parts_a]) for k in parts_a[0]}
    sb = {k: np.concatenate([t[k] for t in parts_b]) for k in parts_b[0]}
    q = [100 * (1 - level) / 2, 100 * (1 + level) / 2]
    out: dict[str, Any] = {"pairs": P, "resamples": B, "level": float(level), "seed": int(seed), "columns": {}}
    for key, how in columns:
        d = sa[key] - sb[key]
        d = d[np.isfinite(d)]
        lo, hi = (np.percentile(d, q) if d.size else (math.nan, math.nan))
        out["columns"][key] = {"rule": how, "a": float(ta[key][0]), "b": float(tb[key][0]),
                               "delta": float(ta[key][0] - tb[key][0]), "low": float(lo), "high": float(hi),
                               "p_win": float(np.mean(_wins(sa[key], sb[key], how)))}
    both = np.flatnonzero(np.isfinite(a["M_EA"]) & np.isfinite(b["M_EA"]))
    common: dict[str, Any] = {"pairs": int(both.size)}
    if both.size:
        da = a["M_EA"][both] - b["M_EA"][both]
        boot = da[rng.integers(0, both.size, size=(B, both.size))].mean(axis=1)
        lo, hi = np.percentile(boot, q)
        common.update(a=float(a["M_EA"][both].mean()), b=float(b["M_EA"][both].mean()), delta=float(da.mean()),
                      low=float(lo), high=float(hi), p_lower=float(np.mean(boot < 0)),
                      a_lower_pairs=int(np.sum(da < 0)))
    else:
        common.update(a=math.nan, b=math.nan, delta=math.nan, low=math.nan, high=math.nan, p_lower=math.nan,
                      a_lower_pairs=0)
    out["common_M_EA"] = common
    return out


def compare_results(resolution_entry: Mapping[str, Any], reference: str, rows: Sequence[str] | None = None,
                    **kwargs) -> dict[str, dict]:
    """Every compared row of one resolution of ``results.json`` against ``reference``.

    Args:
      resolution_entry: ``results["resolutions"][r]`` (``methods`` → name → ``kind``, ``pairs``).
      reference: the method to compare against (e.g. ``"sift_ransac"``).
      rows: the rows to compare (default: every learned / learned+MAGSAC / classical row but the
        reference; the prior and ground-truth rows are not methods to compare).
      **kwargs: passed to :func:`paired_bootstrap`.
    Returns:
      row name → :func:`paired_bootstrap` of that row against the reference; ``{}`` when the
      reference is not in the table.
    """
    methods = resolution_entry["methods"]
    if reference not in methods:
        return {}
    if rows is None:
        rows = [n for n, e in methods.items() if n != reference and e.get("kind") in _COMPARED_KINDS]
    unknown = [n for n in rows if n not in methods]
    if unknown:
        raise ValueError(f"rows {unknown} are not in the table (it has {sorted(methods)})")
    return {n: paired_bootstrap(methods[n]["pairs"], methods[reference]["pairs"], names=(n, reference), **kwargs)
            for n in rows if n != reference}


def _ok(v: Any) -> bool:
    """A number to print (results.json stores NaN as null)."""
    return v is not None and math.isfinite(v)


def _num(v: float) -> str:
    if not _ok(v):
        return "–"
    return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"


def _cell(key: str, c: Mapping[str, Any]) -> str:
    pct = key.startswith("EA_coverage") or key.startswith("recall")
    f = (lambda v: "–" if not _ok(v) else f"{100 * v:+.1f}") if pct else (
        lambda v: "–" if not _ok(v) else (f"{v:+.3g}" if abs(v) < 1000 else f"{v:+.0f}"))
    return f"{f(c['delta'])} [{f(c['low'])}, {f(c['high'])}] {_pct(c['p_win'])}"


def _pct(p: float) -> str:
    """A fraction of resamples as a percentage that never rounds a near-certainty to a certainty."""
    if not _ok(p):
        return "–"
    if 0.0 < p < 0.005:
        return "<1%"
    if 0.995 <= p < 1.0:
        return ">99%"
    return f"{100 * p:.0f}%"


def format_paired(paired: Mapping[str, Mapping[str, Any]], reference: str) -> list[str]:
    """:func:`compare_results` as markdown lines: per row and target column, the difference to the
    reference (percentage points for coverage and recall), its interval and P(win); then M_EA on
    the pairs both cover. ``[]`` when there is nothing to show."""
    if not paired:
        return []
    first = next(iter(paired.values()))
    keys = list(first["columns"])
    lines = [f"Paired against `{reference}` ({first['pairs']} pairs, {first['resamples']} bootstrap resamples "
             f"of the pairs, {100 * first['level']:.0f}% intervals): each cell is row − {reference} "
             "[interval] and the fraction of resamples in which the row wins that column (coverage and "
             "recall in percentage points). Last column: M_EA on the pairs both cover.", "",
             "| row | " + " | ".join(f"Δ {k}" for k in keys) + " | M_EA on common pairs |",
             "|---|" + "---:|" * (len(keys) + 1)]
    for name, p in paired.items():
        cm = p["common_M_EA"]
        common = (f"{_num(cm['a'])} vs {_num(cm['b'])} on {cm['pairs']} (Δ {cm['delta']:+.2f} "
                  f"[{cm['low']:+.2f}, {cm['high']:+.2f}], lower on {cm['a_lower_pairs']})") if cm["pairs"] else "–"
        lines.append(f"| {name} | " + " | ".join(_cell(k, p["columns"][k]) for k in keys) + f" | {common} |")
    return lines
