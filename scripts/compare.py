"""How sure is a win? Pair the rows of eval.py's results.json against a reference row.

For every results.json given (e.g. one per test set), every row (or ``--rows``) is compared with
``--reference`` on the same pairs by a paired bootstrap (:mod:`fmat_jax.compare`): per target
column the difference, its interval and the fraction of resamples in which the row wins, then M_EA
on the pairs both rows cover. eval.py writes the same table into results.md for its own
``eval.paired_reference``; this script runs it on any finished evaluation, older ones included.

Usage::

    python scripts/compare.py runs/paper/tum/eval_kp_seed*/results.json \\
        --reference sift_ransac --rows 'e2e_w8pt_long_ft2x_cons_kp4*'
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import sys
from pathlib import Path

from fmat_jax import compare


def pooled(loaded: list[tuple[str, dict]]) -> dict:
    """The resolutions every file has, with the rows every file has, their pairs concatenated (a
    pair's index becomes ``file number * 10**7 + index``, so that pairs of different files differ)."""
    out = {}
    for r in set.intersection(*(set(res) for _, res in loaded)):
        names = [n for n in loaded[0][1][r]["methods"] if all(n in res[r]["methods"] for _, res in loaded)]
        out[r] = {"methods": {n: {"kind": loaded[0][1][r]["methods"][n].get("kind"),
                                  "pairs": [dict(row, index=f * 10**7 + row["index"])
                                            for f, (_, res) in enumerate(loaded)
                                            for row in res[r]["methods"][n]["pairs"]]}
                              for n in names}}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("results", nargs="+", type=Path, help="results.json files written by eval.py")
    p.add_argument("--reference", default="sift_ransac", help="the row every other row is paired against")
    p.add_argument("--rows", type=lambda v: [r for r in v.split(",") if r], default=None,
                   help="comma-separated rows to compare, shell-style patterns allowed ('net#*'); each must "
                        "match a row of every file (default: every classical and learned row)")
    p.add_argument("--resolution", default=None, help="native / input (default: every one in the file)")
    p.add_argument("--resamples", type=int, default=2000, help="bootstrap resamples of the pairs")
    p.add_argument("--seed", type=int, default=0, help="seed of the resampling")
    p.add_argument("--pool", action="store_true",
                   help="also compare on the pairs of every file together (e.g. several test sets as one), "
                        "for the rows that every file has")
    p.add_argument("--json", type=Path, default=None, help="also write every comparison to this JSON file")
    a = p.parse_args(argv)
    dump = {}
    loaded = []
    for path in a.results:
        try:
            results = json.loads(path.read_text())
            resolutions = results["resolutions"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            p.error(f"{path}: not a results.json written by eval.py ({type(e).__name__}: {e})")
        loaded.append((str(path), resolutions))
    if a.pool and len(loaded) > 1:
        loaded.append((f"pooled over {len(loaded)} files", pooled(loaded)))
    for path, resolutions in loaded:
        names = [a.resolution] if a.resolution else list(resolutions)
        for r in names:
            if r not in resolutions:
                p.error(f"{path}: no resolution {r!r} (it has {sorted(resolutions)})")
            res = resolutions[r]
            if a.reference not in res["methods"]:
                p.error(f"{path} ({r}): no row {a.reference!r} to compare against (it has {sorted(res['methods'])})")
            rows = None
            if a.rows is not None:
                rows = []
                for pattern in a.rows:
                    hit = [n for n in res["methods"] if fnmatch.fnmatchcase(n, pattern) and n != a.reference]
                    rows += hit or [pattern]  # no match: compare_results names it
                rows = list(dict.fromkeys(rows))
            try:
                paired = compare.compare_results(res, a.reference, rows=rows, num_resamples=a.resamples, seed=a.seed)
            except ValueError as e:
                p.error(f"{path} ({r}): {e}")
            print(f"## {path} ({r})\n")
            print("\n".join(compare.format_paired(paired, a.reference)) + "\n")
            dump[f"{path}:{r}"] = paired
    if a.json is not None:
        a.json.write_text(json.dumps(dump, indent=1))
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
