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
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fmat_jax import baselines, metrics  # noqa: E402
from fmat_jax.data import synthetic  # noqa: E402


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
        spread = float(synthetic.f_variation(geo, size=(W, H))["gap_px_mean"])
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
