"""The synthetic world, measured: rendering speed and how the classical pipeline does on each preset.

    python benchmarks/bench_synthetic.py [--pairs 20] [--presets kitti_stereo,kitti_odometry,tum_indoor,walkaround]

Renders ``--pairs`` test-split pairs per preset at native size (one process), then runs SIFT
(ratio 0.8) + RANSAC and + MAGSAC++ on them and scores with NSGD and the GT correspondences'
squared symmetric epipolar distance. Also reports how much F varies over the pairs (mean
epipolar-line distance in pixels between each pair's F and the first pair's, over 200 pairs). Prints a table.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fmat_jax import baselines, metrics  # noqa: E402
from fmat_jax.data import synthetic  # noqa: E402


def epipolar_gap_px(Fa: np.ndarray, Fb: np.ndarray, size: tuple[int, int], n: int = 12) -> float:
    """Mean pixel disagreement of two Fs over an ``n x n`` grid of image-1 points: each point
    ``x1`` gets the point ``x2`` of its line ``Fa x1`` nearest to the image centre; the score is
    the mean of ``d(x2, Fb x1)`` and ``d(x1, Fbᵀ x2)`` (0 when the two Fs are the same geometry)."""
    W, H = size
    gx, gy = np.meshgrid(np.linspace(0, W - 1, n), np.linspace(0, H - 1, n))
    x1 = np.c_[gx.ravel(), gy.ravel(), np.ones(n * n)]
    la = x1 @ Fa.T
    c = np.array([(W - 1) / 2.0, (H - 1) / 2.0, 1.0])
    nrm2 = la[:, 0] ** 2 + la[:, 1] ** 2
    s = (la @ c) / nrm2
    x2 = np.c_[c[0] - s * la[:, 0], c[1] - s * la[:, 1], np.ones(n * n)]
    lb2 = x1 @ Fb.T
    lb1 = x2 @ Fb
    d2 = np.abs(np.sum(x2 * lb2, 1)) / np.hypot(lb2[:, 0], lb2[:, 1])
    d1 = np.abs(np.sum(x1 * lb1, 1)) / np.hypot(lb1[:, 0], lb1[:, 1])
    return float(np.mean(0.5 * (d1 + d2)))


def f_variation(
    records: Iterable[Mapping[str, Any] | np.ndarray], size: tuple[int, int] | None = None
) -> dict[str, float]:
    """How much F varies over a set of pairs (to check that a preset is not one constant F).

    Each F (from a record's ``"F"`` or a (3, 3) array) is scaled to unit Frobenius norm and given
    the sign that agrees with the first one; distances are Frobenius norms. Entry-space distances
    exaggerate tiny geometric changes (a 1-px principal-point change of a rectified rig moves
    ``F33`` as much as ``F23``), so with ``size`` the geometric spread is reported too.

    Args:
      records: dicts with ``"F"`` (3, 3), or (3, 3) arrays.
      size: image size ``(W, H)`` (optional).

    Returns:
      ``num``; ``mean_dist`` / ``max_dist``: entry-space distance of each F to the (re-normalized)
      mean F; ``max_pairwise``: largest entry-space distance between two Fs; ``entry_std``: largest
      per-entry std; with ``size``: ``gap_px_mean`` / ``gap_px_max``: mean and largest pixel
      disagreement (see ``epipolar_gap_px``) of each F with the first one.
    """
    Fs = []
    for r in records:
        F = np.asarray(r["F"] if isinstance(r, Mapping) else r, np.float64)
        if F.shape != (3, 3):
            raise ValueError(f"f_variation: expected F of shape (3, 3), got {F.shape}")
        Fs.append(F / np.linalg.norm(F))
    if not Fs:
        raise ValueError("f_variation: expected at least one record, got none")
    A = np.stack(Fs)
    signs = np.sign(np.einsum("nij,ij->n", A, A[0]))
    A = A * np.where(signs == 0, 1.0, signs)[:, None, None]
    mean = A.mean(0)
    mean /= np.linalg.norm(mean)
    d = np.linalg.norm(A - mean, axis=(1, 2))
    pair = np.linalg.norm(A[:, None] - A[None, :], axis=(2, 3))
    pair = np.minimum(pair, np.linalg.norm(A[:, None] + A[None, :], axis=(2, 3)))
    out = {
        "num": float(len(A)),
        "mean_dist": float(d.mean()),
        "max_dist": float(d.max()),
        "max_pairwise": float(pair.max()),
        "entry_std": float(A.std(0).max()),
    }
    if size is not None:
        gaps = [epipolar_gap_px(F, A[0], size) for F in A[1:]] or [0.0]
        out["gap_px_mean"] = float(np.mean(gaps))
        out["gap_px_max"] = float(np.max(gaps))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=int, default=20)
    ap.add_argument("--presets", default="kitti_stereo,kitti_odometry,tum_indoor,walkaround")
    ap.add_argument("--seed", type=int, default=12345)
    args = ap.parse_args()
    cfg = baselines.ClassicalConfig()
    print(f"{args.pairs} test-split pairs per preset at native size, SIFT ratio 0.8, threshold "
          f"{cfg.ransac_threshold} px\n")
    print("| preset | size | render pairs/s | F spread (px) | method | matches (median) | NSGD median | recall@.01 | "
          "recall@.05 | GT M_ED median (px²) | failures |")
    print("|---|---|---:|---:|---|---:|---:|---:|---:|---:|---:|")
    for preset in args.presets.split(","):
        t0 = time.perf_counter()
        pairs = [synthetic.render_pair(preset, args.seed, i, "test") for i in range(args.pairs)]
        pps = args.pairs / (time.perf_counter() - t0)
        W, H = pairs[0]["image1"].shape[1], pairs[0]["image1"].shape[0]
        size = np.array([W, H], np.float64)
        # F spread over 200 pairs (10 KITTI "drives"), from the geometry alone (no rendering)
        geo = [synthetic.pair_geometry(preset, args.seed, i) for i in range(200)]
        spread = float(f_variation(geo, size=(W, H))["gap_px_mean"])
        for method in ("sift_ransac", "sift_magsac"):
            nsgd, med, nm, fails = [], [], [], 0
            for i, p in enumerate(pairs):
                r = baselines.estimate(method, p["image1"], p["image2"], cfg)
                nm.append(r.num_matches)
                if not r.ok:
                    fails += 1
                    nsgd.append(1.0)
                    continue
                nsgd.append(float(metrics.nsgd(p["F"], r.F, size, size, jax.random.PRNGKey(i))))
                med.append(float(metrics.symmetric_epipolar_distance(r.F, p["points1"][:40], p["points2"][:40])))
            nsgd = np.array(nsgd)
            print(f"| {preset} | {W}x{H} | {pps:.1f} | {spread:.1f} | {method} | {np.median(nm):.0f} | "
                  f"{np.median(nsgd):.4f} | {np.mean(nsgd < 0.01):.2f} | {np.mean(nsgd < 0.05):.2f} | "
                  f"{np.median(med) if med else float('nan'):.3f} | {fails} |")


if __name__ == "__main__":
    main()
