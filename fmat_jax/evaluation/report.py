"""``results.md`` from the results of an evaluation: Table 1 per resolution with its caption, the
margin over PriorF, running times, the paired comparison and the paper's ablation tables; and the
parts of ``results.json`` computed from aggregates (resolution headers, margins over PriorF).

Pure functions of their arguments (no I/O, no clock): the same results give the same text.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from typing import Any

from fmat_jax import compare

__all__ = ["format_tables", "sizes_header", "resolution_header", "prior_margins"]


def _fmt(v: Any, kind: str = "num") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    v = float(v)
    if kind == "frac":
        return f"{v:.2f}"
    if kind == "pct":
        return f"{100 * v:.0f}%"
    if kind == "ms":
        return f"{v:.1f}"
    a = abs(v)
    if a == 0:
        return "0"
    if a >= 100:
        return f"{v:.0f}"
    if a >= 1:
        return f"{v:.2f}"
    if a >= 1e-3:
        return f"{v:.4f}"
    return f"{v:.2e}"


def _signed(v: Any) -> str:
    return "–" if v is None or not math.isfinite(float(v)) else f"{float(v):+.2f}"


_TABLE1 = (
    ("M_EC", "M_EC", "num"), ("M_ED", "M_ED", "num"), ("M_ED med", "M_ED_median", "num"),
    ("M_EA", "M_EA", "num"), ("M_EA med", "M_EA_median", "num"),
    ("EA cov. (points / pairs)", None, "cov"), ("NSGD med", "NSGD_median", "num"),
    ("Recall@.01", "recall@0.01", "frac"), ("Recall@.02", "recall@0.02", "frac"),
    ("Recall@.05", "recall@0.05", "frac"),
)
_AUC_COLS = (("AUC@5", "auc@5", "frac"), ("AUC@10", "auc@10", "frac"), ("AUC@20", "auc@20", "frac"))
_ABLATION_COLS = (
    ("M_EC", "M_EC", "num"), ("M_ED", "M_ED", "num"), ("M_ED med", "M_ED_median", "num"),
    ("M_EA", "M_EA", "num"), ("EA cov. (points / pairs)", None, "cov"), ("Recall@.05", "recall@0.05", "frac"),
)


def _cell(agg: Mapping[str, Any], key: str | None, kind: str) -> str:
    if kind == "cov":
        return f"{_fmt(agg.get('EA_coverage_points'), 'pct')} / {_fmt(agg.get('EA_coverage_pairs'), 'pct')}"
    return _fmt(agg.get(key), kind)


def _ms_cell(entry: Mapping[str, Any]) -> str:
    if entry.get("kind") in ("groundtruth", "prior"):
        return "–"
    return _fmt(entry["aggregate"].get("ms_per_pair"), "ms")


def _markdown_table(methods: Mapping[str, Mapping[str, Any]], cols, with_fail_ms: bool = True) -> list[str]:
    head = ["method"] + [c[0] for c in cols] + (["fail", "ms/pair"] if with_fail_ms else [])
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|"]
    for name, entry in methods.items():
        agg = entry["aggregate"]
        cells = [name] + [_cell(agg, key, kind) for _, key, kind in cols]
        if with_fail_ms:
            cells += [f"{int(agg.get('failures', 0))}/{int(agg.get('pairs', 0))}", _ms_cell(entry)]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _ablations(methods: Mapping[str, Mapping[str, Any]]) -> list[tuple[str, list[str]]]:
    """The paper's two ablation tables, when their rows exist (identified by config names)."""
    names = [n for n, e in methods.items() if e.get("kind") == "learned"]
    out = []
    if "e2e_no_le" in names:
        full = [n for n in names if re.fullmatch(r"e2e(_.+)?", n) and n != "e2e_no_le"]
        if full:
            out.append(("E2E vs E2E without l_e", full + ["e2e_no_le"]))
    if "deepf_le" in names:
        base = [n for n in names if re.fullmatch(r"deepf(_.+)?", n) and n != "deepf_le"]
        if base:
            out.append(("DeepF vs DeepF + l_e", base + ["deepf_le"]))
    return out


def _caption(res: Mapping[str, Any], prior: Mapping[str, Any] | None, has_pose: bool) -> str:
    parts = [
        "M_EC: mean |x2ᵀ F x1| with F max-abs normalized. M_ED: squared symmetric epipolar distance "
        "(px²), mean and median over pairs. M_EA: inlier epipolar angle (degrees) over the EA-inliers "
        "(points with squared symmetric epipolar distance < 0.1 px² under the estimate); a pair without "
        "EA-inliers is left out of M_EA, so EA cov. gives the fraction of GT points / of pairs that are "
        "EA-inliers. NSGD: FM-Bench's normalized symmetric geometric distance (median over pairs); "
        "Recall@t: fraction of pairs with NSGD < t.",
    ]
    if has_pose:
        parts.append("AUC@5/10/20: area under the recall curve of the pose error max(rotation, translation "
                     "direction) in degrees, pose from E = K2ᵀ F K1 (pairs with known K1/K2/R/t).")
    parts.append(
        f"GT points: the first {res.get('num_points', 40)} stored GT correspondences of each pair, the same "
        "for every method. A failure (no F) is counted, never dropped: NSGD = 1, pose error = ∞ and 0 "
        "EA-inliers (so it lowers recall, AUC and EA coverage), while M_EC / M_ED / M_EA are undefined and "
        "left out of those means; `fail` counts such pairs. GroundTruth = F_gt itself (the floor set by "
        "the point noise).")
    if prior is not None:
        vm = prior.get("val_median_M_ED", {})
        what = ("mean intrinsics and mean relative pose" if prior["choice"] == "mean_pose"
                else "sign-aligned mean of the train F, rank 2")
        parts.append(
            f"PriorF = one constant F of the mean training geometry: candidate `{prior['choice']}` "
            f"({what}), "
            f"chosen on the val split ({prior['reason']}; val median M_ED: "
            + ", ".join(f"{k} {_fmt(v)} px²" for k, v in vm.items()) + "); train split only, never test.")
    parts.append("ms/pair: median wall time per pair after a warm-up (features + estimation for the classical "
                 "rows; preprocessing + network + mapping back for the learned rows, batch 1).")
    return " ".join(parts)


def format_tables(results: Mapping[str, Any]) -> str:
    """``results.md``: per resolution, Table 1, the margin over PriorF, running times and the ablations.

    Args:
      results: the dict :func:`evaluate` returns (``resolutions`` -> ``header``, ``methods`` ->
        name -> ``{"kind", "aggregate"}``, optional ``margins``, ``throughput``; ``prior``).
    """
    lines = [f"# Evaluation: {results.get('title', '')}".rstrip(), ""]
    for note in results.get("notes", []):
        lines += [f"> {note}", ""]
    prior = results.get("prior")
    for resolution, res in results["resolutions"].items():
        methods = res["methods"]
        has_pose = any(e["aggregate"].get("pose_pairs", 0) > 0 for e in methods.values())
        cols = _TABLE1 + (_AUC_COLS if has_pose else ())
        lines += [f"## Resolution: {resolution} — {res.get('header', '')}".rstrip(" —"), ""]
        lines += [f"Table 1 ({resolution}, {res.get('num_pairs', '?')} pairs).", ""]
        lines += _markdown_table(methods, cols)
        lines += ["", _caption(res, prior, has_pose), ""]
        margins = res.get("margins", {})
        if margins:
            sent = []
            for name, m in margins.items():
                sent.append(f"{name}: M_ED med {_fmt(m['M_ED_median'])} px² vs {_fmt(m['prior_M_ED_median'])} "
                            f"(Δ {_fmt(m['delta_M_ED_median'])}), recall@0.01 {_fmt(m['recall@0.01'], 'frac')} vs "
                            f"{_fmt(m['prior_recall@0.01'], 'frac')} (Δ {_signed(m['delta_recall@0.01'])})")
            lines += ["Margin over PriorF (negative Δ M_ED and positive Δ recall mean the model beats the "
                      "constant prior): " + "; ".join(sent) + ".", ""]
        tp = res.get("throughput", {})
        if tp:
            lines += [f"Running time of the learned rows ({resolution}):", "",
                      "| method | batch-1 latency (ms/pair, median) | batched (ms/pair) | batch |",
                      "|---|---:|---:|---:|"]
            for name, t in tp.items():
                lines.append(f"| {name} | {_fmt(t.get('batch1_ms'), 'ms')} "
                             f"| {_fmt(t.get('batched_ms_per_pair'), 'ms')} | {t.get('batch', '–')} |")
            lines.append("")
        paired = res.get("paired")
        if paired and paired.get("rows"):
            lines += compare.format_paired(paired["rows"], paired["reference"]) + [""]
        for title, rows in _ablations(methods):
            lines += [f"Ablation ({resolution}): {title}.", ""]
            lines += _markdown_table({n: methods[n] for n in rows}, _ABLATION_COLS, with_fail_ms=True)
            lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def sizes_header(pairs_sizes: Sequence[tuple[tuple[int, int], tuple[int, int]]]) -> str:
    """``"248x75 (4 pairs), 640x480 / 320x240 (1 pairs)"``: the image sizes ``(W, H)`` of the pairs, counted."""
    counts: dict[str, int] = {}
    for s1, s2 in pairs_sizes:
        key = f"{s1[0]}x{s1[1]}" if s1 == s2 else f"{s1[0]}x{s1[1]} / {s2[0]}x{s2[1]}"
        counts[key] = counts.get(key, 0) + 1
    return ", ".join(f"{k} ({n} pairs)" for k, n in counts.items())


def resolution_header(resolution: str, pairs_sizes: Sequence[tuple[tuple[int, int], tuple[int, int]]],
                      model_input: Sequence[int]) -> str:
    """The header of a resolution's tables: what the images were (``pairs_sizes`` for ``"native"``,
    the model input ``(W, H)`` for ``"input"``) and in which pixels the metrics are."""
    if resolution == "native":
        return (f"images as stored: {sizes_header(pairs_sizes)}; metrics in those pixels (learned "
                "models resize to their input inside predict and map F back)")
    W, H = model_input
    return (f"every method on the images resized to the model input {W}x{H} (cv2.INTER_AREA); GT F and "
            "points rescaled; metrics in those pixels")


def prior_margins(methods: Mapping[str, Mapping[str, Any]], prior: str) -> dict[str, dict[str, float]]:
    """Each learned row's M_ED median and recall@0.01 beside those of row ``prior`` and the differences.

    Args:
      methods: name -> ``{"kind", "aggregate"}`` of one resolution (``prior`` among them).
    """
    pa = methods[prior]["aggregate"]
    margins = {}
    for name, entry in methods.items():
        if entry["kind"] in ("learned", "learned+magsac"):
            a = entry["aggregate"]
            margins[name] = {
                "M_ED_median": a["M_ED_median"], "prior_M_ED_median": pa["M_ED_median"],
                "delta_M_ED_median": a["M_ED_median"] - pa["M_ED_median"],
                "recall@0.01": a["recall@0.01"], "prior_recall@0.01": pa["recall@0.01"],
                "delta_recall@0.01": a["recall@0.01"] - pa["recall@0.01"]}
    return margins
