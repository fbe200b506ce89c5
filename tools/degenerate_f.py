"""Which estimates of an eval are near rank 1? The singular-value ratio of each pair's F.

A fundamental matrix has rank 2 and, in coordinates where the images span [-1, 1]², two
comparable singular values (``σ₂/σ₁`` near 1 for similar cameras; H&Z §9.2.4, §9.6). An estimate
fitted to matches that lie near one line in an image can come out close to rank 1: ``σ₂/σ₁``
near 0, epipolar lines that barely depend on the point, and an M_ED of 10⁵–10¹² px² on that pair.
This script reads an eval's ``results.json`` and prints, per method, the ``σ₂/σ₁`` of the F of
each pair (:func:`fmat_jax.geometry.singular_value_ratio`: ``F_n = T₂⁻ᵀ F T₁⁻¹``, ``T`` the
[-1, 1]² map of each image): its median, and the pairs with the smallest
ratios beside their M_ED. ``GroundTruth`` shows the range of the true matrices.

``--fallback ROW=NET --thresholds 0.1,0.3`` also recomputes ROW's aggregates as if every pair
whose F has ``σ₂/σ₁`` under a threshold had taken NET's estimate instead: what the predictor
override ``subpix_min_sv_ratio`` does, when NET is the same network with the same head and
``consensus_seed`` as ROW without the refinement (its fallback). Entries ``ROW#k=NET#k`` pair each
seed; ``ROW=NET`` with ``#`` rows pairs them seed by seed.

Usage::

    python tools/degenerate_f.py runs/paper/tum/eval_seeds_val/results.json --lowest 4
    python tools/degenerate_f.py runs/paper/tum/eval_seeds_seed3/results.json \
        --fallback e2e_w8pt_long_ft2x_cons+sub_tau1=e2e_w8pt_long_ft2x_cons --thresholds 0.1,0.3,0.5
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from fmat_jax.geometry import singular_value_ratio


def singular_ratio(F: np.ndarray, size1, size2) -> float:
    """:func:`fmat_jax.geometry.singular_value_ratio` of one pair (float64), NaN for F = 0."""
    F = np.asarray(F, np.float64)
    if not np.any(F):
        return float("nan")
    return float(singular_value_ratio(F, np.asarray(size1, np.float64), np.asarray(size2, np.float64)))


def ratio_lines(methods: dict, lowest: int = 3) -> list[str]:
    """Markdown lines: per method, the median ``σ₂/σ₁`` and the ``lowest`` pairs with their M_ED."""
    out = [f"| method | median σ₂/σ₁ | lowest {lowest}: pair σ₂/σ₁ (M_ED px²) |", "|---|---:|---|"]
    for name, entry in methods.items():
        pairs = entry.get("pairs") or []
        r = [(singular_ratio(p["F"], p["size1"], p["size2"]), p) for p in pairs if p.get("F") is not None]
        r = [(v, p) for v, p in r if v == v]
        if not r:
            continue
        r.sort(key=lambda vp: vp[0])
        low = ", ".join(f"{p['index']}: {v:.2g} ({p['M_ED']:.2g})" if p.get("M_ED") is not None
                        else f"{p['index']}: {v:.2g} (–)" for v, p in r[:lowest])
        out.append(f"| {name} | {np.median([v for v, _ in r]):.2f} | {low} |")
    return out


def with_fallback(row: dict, net: dict, threshold: float) -> tuple[list[dict], int]:
    """ROW's per-pair metrics with NET's on the pairs whose F has ``σ₂/σ₁ < threshold``
    (pairs matched by index); and how many pairs fell back."""
    by_index = {p["index"]: p for p in net["pairs"]}
    out, n = [], 0
    for p in row["pairs"]:
        F = p.get("F")
        r = singular_ratio(F, p["size1"], p["size2"]) if F is not None else float("nan")
        if r == r and r < threshold:
            if p["index"] not in by_index:
                raise ValueError(f"pair {p['index']}: not in the fallback row")
            out.append(by_index[p["index"]])
            n += 1
        else:
            out.append(p)
    return out, n


def fallback_lines(methods: dict, spec: str, thresholds: list[float], net_methods: dict | None = None) -> list[str]:
    """Markdown lines: the target columns of ROW with the fallback to NET at each threshold (NET's
    rows from ``net_methods``, another eval of the same pairs, if given)."""
    from fmat_jax.evaluation import aggregate_rows

    nets = methods if net_methods is None else net_methods

    row, sep, net = spec.partition("=")
    if not sep:
        raise ValueError(f"--fallback: expected ROW=NET, got {spec!r}")
    pairs = [(row, net)] if row in methods else [
        (name, f"{net}#{name.rsplit('#', 1)[1]}") for name in methods if name.startswith(row + "#")]
    missing = [r for r, _ in pairs if r not in methods] + [n for _, n in pairs if n not in nets]
    if not pairs or missing:
        raise ValueError(f"--fallback {spec!r}: rows {missing or [row]} are not in the results")
    cols = (("M_ED_median", "M_ED med"), ("M_ED", "M_ED mean"), ("M_EA", "M_EA"),
            ("EA_coverage_points", "EA cov. pts"), ("recall@0.01", "R@.01"), ("recall@0.05", "R@.05"))
    out = ["| row | σ₂/σ₁ threshold | pairs falling back | " + " | ".join(c for _, c in cols) + " |",
           "|---|---:|---:|" + "---:|" * len(cols)]
    for r, n in pairs:
        for t in [0.0] + list(thresholds):
            rows, k = with_fallback(methods[r], nets[n], t)
            a = aggregate_rows(rows)
            out.append(f"| {r} | {t:g} | {k} | " + " | ".join(f"{a.get(c, float('nan')):.4g}" for c, _ in cols) + " |")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("results", nargs="+", help="results.json of eval.py")
    ap.add_argument("--lowest", type=int, default=3, help="how many lowest-ratio pairs to list per method")
    ap.add_argument("--fallback", default=None, help="ROW=NET: recompute ROW with NET's estimate on degenerate pairs")
    ap.add_argument("--fallback_from", default=None,
                    help="results.json of an eval of the same pairs that holds NET (default: the same file)")
    ap.add_argument("--thresholds", default="0.1,0.2,0.3,0.5", help="σ₂/σ₁ thresholds of --fallback")
    args = ap.parse_args(argv)
    try:
        thresholds = [float(v) for v in args.thresholds.split(",") if v.strip()]
    except ValueError:
        raise SystemExit(f"--thresholds: expected numbers separated by commas, got {args.thresholds!r}") from None
    import jax

    jax.config.update("jax_enable_x64", True)  # float64 ratios: the degenerate ones are 1e-17
    for path in args.results:
        try:
            resolutions = json.loads(Path(path).read_text())["resolutions"]
        except (OSError, ValueError, KeyError) as e:
            raise SystemExit(f"{path}: not an eval results.json ({e})") from None
        for res_name, res in resolutions.items():
            print(f"\n{path} [{res_name}, {res.get('num_pairs')} pairs]\n")
            print("\n".join(ratio_lines(res["methods"], args.lowest)))
            if args.fallback:
                try:
                    nets = None
                    if args.fallback_from:
                        nets = json.loads(Path(args.fallback_from).read_text())["resolutions"][res_name]["methods"]
                    print("\n" + "\n".join(fallback_lines(res["methods"], args.fallback, thresholds, nets)))
                except (OSError, KeyError, ValueError) as e:
                    raise SystemExit(f"{path}: {e}") from None
    return 0


if __name__ == "__main__":
    sys.exit(main())
