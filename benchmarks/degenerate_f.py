"""Which estimates of an eval are near rank 1? The singular-value ratio of each pair's F.

A fundamental matrix has rank 2 and, in coordinates where the images span [-1, 1]², two
comparable singular values (``σ₂/σ₁`` near 1 for similar cameras; H&Z §9.2, §11.1). An estimate
fitted to matches that lie near one line in an image can come out close to rank 1: ``σ₂/σ₁``
near 0, epipolar lines that barely depend on the point, and an M_ED of 10⁵–10¹² px² on that pair.
This script reads an eval's ``results.json`` and prints, per method, the ``σ₂/σ₁`` of the F of
each pair (``F_n = T₂⁻ᵀ F T₁⁻¹``, ``T`` the [-1, 1]² map of each image,
``fmat_jax.models.layers.normalization_matrix``): its median, and the pairs with the smallest
ratios beside their M_ED. ``GroundTruth`` shows the range of the true matrices.

Usage (docs/RESULTS.md §8.12)::

    python benchmarks/degenerate_f.py runs/paper/tum/eval_seeds_val/results.json --lowest 4
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from fmat_jax.models.layers import normalization_matrix


def singular_ratio(F: np.ndarray, size1, size2) -> float:
    """``σ₂/σ₁`` of ``T₂⁻ᵀ F T₁⁻¹`` for images of ``size = (W, H)``; in ``[0, 1]``, NaN for F = 0."""
    T1 = np.asarray(normalization_matrix(*size1), np.float64)
    T2 = np.asarray(normalization_matrix(*size2), np.float64)
    s = np.linalg.svd(np.linalg.inv(T2).T @ np.asarray(F, np.float64) @ np.linalg.inv(T1), compute_uv=False)
    return float(s[1] / s[0]) if s[0] > 0 else float("nan")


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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("results", nargs="+", help="results.json of eval.py")
    ap.add_argument("--lowest", type=int, default=3, help="how many lowest-ratio pairs to list per method")
    args = ap.parse_args(argv)
    for path in args.results:
        try:
            resolutions = json.loads(Path(path).read_text())["resolutions"]
        except (OSError, ValueError, KeyError) as e:
            raise SystemExit(f"{path}: not an eval results.json ({e})") from None
        for res_name, res in resolutions.items():
            print(f"\n{path} [{res_name}, {res.get('num_pairs')} pairs]\n")
            print("\n".join(ratio_lines(res["methods"], args.lowest)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
