"""An evaluation's table split by a field of its manifest (KITTI test: ``kind`` temporal / cross / stereo).

    python scripts/by_kind.py runs/tables/kitti_test/results.json ../shared/realdata/kitti_test.jsonl
    python scripts/by_kind.py RESULTS.json MANIFEST --field kind --exclude stereo --resolution native

For every value of the field (and, with ``--exclude``, for all pairs but those values) each row
of ``results.json`` gets the target columns recomputed on those pairs exactly as the table
computes them (``fmat_jax.compare.table_stats``: failures count as misses in recall, medians and
means over the pairs with an estimate), and the paired bootstrap against ``--reference`` on the
same subset. Pairs are matched to the manifest by index, and their names are checked
(``manifest.pair_label``), so a results file given with the wrong manifest is refused.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from fmat_jax import compare
from fmat_jax.data.manifest import check_pair_label

_COLS = (("M_ED_median", "M_ED med", "{:.3g}"), ("M_ED", "M_ED mean", "{:.3g}"), ("M_EA", "M_EA °", "{:.2f}"),
         ("EA_coverage_points", "EA cov.", "{:.1%}"), ("recall@0.01", "R@.01", "{:.2f}"),
         ("recall@0.02", "R@.02", "{:.2f}"), ("recall@0.05", "R@.05", "{:.2f}"))


def load(results_path: Path, manifest_path: Path, field: str, resolution: str):
    """``(methods, values)``: the rows' pair lists and the field's value per pair index."""
    try:
        res = json.loads(Path(results_path).read_text())["resolutions"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{results_path}: not a results.json written by eval.py ({e})") from None
    if resolution not in res:
        raise ValueError(f"{results_path}: no resolution {resolution!r} (it has {sorted(res)})")
    methods = {n: m["pairs"] for n, m in res[resolution]["methods"].items() if m.get("pairs")}
    try:
        lines = [json.loads(x) for x in Path(manifest_path).read_text().splitlines() if x.strip()]
    except (OSError, ValueError) as e:
        raise ValueError(f"{manifest_path}: not a JSON-lines manifest ({e})") from None
    values = {}
    for rows in methods.values():
        for p in rows:
            i = p["index"]
            if i >= len(lines):
                raise ValueError(f"{results_path}: pair {i} is not in {manifest_path} ({len(lines)} lines)")
            m = lines[i]
            check_pair_label(p.get("label", ""), m["image1"], m["image2"], i, results_path, manifest_path)
            if field not in m:
                raise ValueError(f"{manifest_path}: line {i + 1} has no field {field!r}")
            values[i] = str(m[field])
    return methods, values


def subset_table(methods, values, keep, reference: str | None, resamples: int = 2000) -> list[str]:
    """Markdown rows of every method on the pairs whose field value is in ``keep``."""
    head = "| method | pairs | " + " | ".join(c[1] for c in _COLS) + " |"
    out = [head, "|" + "---|" * (len(_COLS) + 2)]
    ref_rows = methods.get(reference) if reference else None
    for name, rows in methods.items():
        sub = [p for p in rows if values[p["index"]] in keep]
        if not sub:
            continue
        per = compare.per_pair(sub, name)
        st = compare.table_stats(per, np.arange(len(sub))[None])
        cells = []
        for key, _, fmt in _COLS:
            v = float(st[key][0])
            cells.append(fmt.format(v) if np.isfinite(v) else "–")
        out.append(f"| {name} | {len(sub)} | " + " | ".join(cells) + " |")
    if ref_rows:
        ref_sub = [p for p in ref_rows if values[p["index"]] in keep]
        out.append("")
        out.append(f"P(win) against {reference} (paired bootstrap, {resamples} resamples of these pairs):")
        out.append("")
        out.append("| method | " + " | ".join(c for c, _ in compare.COLUMNS) + " |")
        out.append("|" + "---|" * (len(compare.COLUMNS) + 1))
        for name, rows in methods.items():
            if name == reference:
                continue
            sub = [p for p in rows if values[p["index"]] in keep]
            if sorted(p["index"] for p in sub) != sorted(p["index"] for p in ref_sub):
                continue
            b = compare.paired_bootstrap(sub, ref_sub, num_resamples=resamples, names=(name, reference))
            out.append(f"| {name} | " + " | ".join(
                f"{b['columns'][c]['p_win']:.0%}" if c in b["columns"] else "–" for c, _ in compare.COLUMNS) + " |")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("results", type=Path)
    ap.add_argument("manifest", type=Path)
    ap.add_argument("--field", default="kind")
    ap.add_argument("--exclude", default="", help="comma-separated values: also a table of all pairs but these")
    ap.add_argument("--resolution", default="native")
    ap.add_argument("--reference", default="sift_ransac", help="paired bootstrap against this row ('' = none)")
    ap.add_argument("--resamples", type=int, default=2000)
    args = ap.parse_args(argv)
    try:
        methods, values = load(args.results, args.manifest, args.field, args.resolution)
    except ValueError as e:
        print(f"by_kind: error: {e}", file=sys.stderr)
        return 2
    groups = [(v, {v}) for v in sorted(set(values.values()))]
    if args.exclude:
        drop = {x.strip() for x in args.exclude.split(",") if x.strip()}
        groups.append((f"all but {', '.join(sorted(drop))}", set(values.values()) - drop))
    for title, keep in groups:
        print(f"\n### {args.field} = {title} ({args.resolution} resolution)\n")
        print("\n".join(subset_table(methods, values, keep, args.reference or None, args.resamples)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
