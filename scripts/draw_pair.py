"""Epipolar lines of an evaluation's rows on any one of its pairs (``eval.py`` draws the first few only).

    python scripts/draw_pair.py runs/tables/kitti_test/results.json $FMAT_REALDATA/kitti_test.jsonl \\
        --pair 165 --rows sift_ransac,e2e_kitti_real_cross+peak+refiner --out pair165.png
    python scripts/draw_pair.py RESULTS MANIFEST --worst ROW --out worst.png   # the pair of ROW's largest M_ED

One row of the picture per results row (``fmat_jax.viz.draw_method_grid``): the estimate's epipolar
lines (solid) and the ground truth's (dashed) through the pair's GT points, the title giving its
M_ED. The F of each row is the one ``eval.py`` stored for the pair (native resolution). The pair is
matched to the manifest line of the same index and its name checked (``manifest.pair_label``), as
``scripts/by_kind.py`` does; the GT points are the evaluation's (the manifest's ``matches``, else the
verified SIFT matches that ``eval.py`` caches under ``data_cache/gt_matches``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from configs import base  # noqa: E402
from fmat_jax.data.manifest import check_pair_label  # noqa: E402

_SKIP = ("PriorF", "GroundTruth")


def load_rows(results_path: Path) -> dict[str, dict[int, dict]]:
    """Row name -> pair index -> the pair's entry, at native resolution."""
    try:
        res = json.loads(Path(results_path).read_text())["resolutions"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{results_path}: not a results.json written by eval.py ({e})") from None
    if "native" not in res:
        raise ValueError(f"{results_path}: no native-resolution table (it has {sorted(res)}); the pictures are "
                         f"drawn on the images as they are")
    return {n: {int(p["index"]): p for p in m.get("pairs", [])} for n, m in res["native"]["methods"].items()}


def pick(rows: dict[str, dict[int, dict]], names: list[str] | None, pair: int | None, worst: str | None,
         where: str) -> tuple[list[str], int]:
    """The row names to draw and the pair index (``worst``: where that row's M_ED is largest)."""
    names = names or [n for n in rows if n not in _SKIP]
    for n in names + ([worst] if worst else []):
        if n not in rows:
            raise ValueError(f"{where}: no row {n!r} (rows: {', '.join(rows)})")
    if worst:
        done = {i: p for i, p in rows[worst].items() if not p.get("failed") and np.isfinite(p.get("M_ED", np.nan))}
        if not done:
            raise ValueError(f"{where}: row {worst!r} has no pair with an estimate")
        pair = max(done, key=lambda i: done[i]["M_ED"])
    if pair is None:
        raise ValueError("give --pair INDEX or --worst ROW")
    for n in names:
        if pair not in rows[n]:
            raise ValueError(f"{where}: row {n!r} has no pair {pair}")
    return names, pair


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("results", type=Path)
    ap.add_argument("manifest", type=Path)
    ap.add_argument("--pair", type=int, default=None, help="the pair's index in the manifest")
    ap.add_argument("--worst", default="", help="draw the pair where this row's M_ED is largest")
    ap.add_argument("--rows", default="", help="comma-separated row names (default: every row but PriorF, GroundTruth)")
    ap.add_argument("--out", type=Path, required=True, help="the PNG to write")
    ap.add_argument("--max_lines", type=int, default=8)
    args = ap.parse_args(argv)
    try:
        rows = load_rows(args.results)
        names, i = pick(rows, [r.strip() for r in args.rows.split(",") if r.strip()] or None, args.pair,
                        args.worst or None, str(args.results))
        from fmat_jax import viz
        from fmat_jax.evaluation.pairs import load_eval_records, native_pair

        config = base.get_config()
        records = load_eval_records(config, manifest=args.manifest, num_pairs=0)
        if not 0 <= i < len(records):
            raise ValueError(f"{args.manifest}: no pair {i} ({len(records)} pairs)")
        expected = check_pair_label(rows[names[0]][i].get("label", ""), records[i].image1, records[i].image2, i,
                                    args.results, args.manifest)
        pair = native_pair(records[i], i, int(config.data.num_points))
        estimates = {}
        for n in names:
            p = rows[n][i]
            F = None if p.get("failed") or p.get("F") is None else np.asarray(p["F"], np.float64)
            estimates[n if F is None else f"{n} (M_ED {p['M_ED']:.3g} px²)"] = F
        args.out.parent.mkdir(parents=True, exist_ok=True)
        viz.draw_method_grid(pair.image1, pair.image2, pair.points1, pair.points2, estimates, pair.F, path=args.out,
                             title=f"pair {i}: {expected}", max_lines=args.max_lines)
    except (ValueError, FileNotFoundError) as e:
        print(f"draw_pair: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {args.out} (pair {i}: {', '.join(names)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
