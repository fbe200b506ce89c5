"""Running time of the classical baselines (SIFT + 8-point / RANSAC / MAGSAC++ / LMedS / PoseLib).

Times ``fmat_jax.baselines.estimate`` per pair — SIFT detection + matching + estimation, with the
split — as the median over repeats after one warm-up call, at the stated image sizes. The default
pair is scikit-image's rectified Middlebury stereo pair (``skimage.data.stereo_motorcycle``, shipped
offline), resized to each size; ``--image1/--image2`` time another pair instead.

Because the default pair is rectified (``F ∝ [[0,0,0],[0,0,-1],[0,1,0]]`` up to sub-pixel
calibration error), each row also reports a sanity value: the median squared symmetric epipolar
distance (px²), under the estimated F, of the matches whose rows agree to 1 px (a proxy GT set).

Usage::

    python benchmarks/bench_classical.py --sizes 1242x375,416x128 --repeats 5 --out bench.json
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import statistics
import sys
from pathlib import Path

import cv2
import numpy as np

from fmat_jax import baselines
from fmat_jax.data.features import read_gray, to_uint8_gray
from fmat_jax.data.npgeom import symmetric_epipolar_sq
from fmat_jax.io import atomic_write_json


def _parse_sizes(text: str) -> list[tuple[int, int]]:
    sizes = []
    for item in text.split(","):
        try:
            w, h = (int(v) for v in item.lower().split("x"))
        except ValueError as e:
            raise SystemExit(f"--sizes: expected WxH[,WxH...], found {item!r}") from e
        sizes.append((w, h))
    return sizes


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1242x375,416x128", help="image sizes WxH, comma separated")
    ap.add_argument("--repeats", type=int, default=5, help="timed calls per method and size")
    ap.add_argument("--methods", default=",".join(baselines.available_methods()))
    ap.add_argument("--image1", type=Path, default=None)
    ap.add_argument("--image2", type=Path, default=None)
    ap.add_argument("--threads", type=int, default=1, help="cv2.setNumThreads (1: single core)")
    ap.add_argument("--out", type=Path, default=None, help="write the rows as JSON here")
    args = ap.parse_args(argv)

    cv2.setNumThreads(args.threads)
    if (args.image1 is None) != (args.image2 is None):
        raise SystemExit("--image1 and --image2 go together")
    if args.image1 is not None:
        src1, src2, rectified = read_gray(args.image1), read_gray(args.image2), False
        src1, src2 = to_uint8_gray(src1), to_uint8_gray(src2)
    else:
        import skimage.data

        left, right, _ = skimage.data.stereo_motorcycle()
        src1 = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY)  # skimage gives RGB; features assume BGR
        src2, rectified = cv2.cvtColor(right, cv2.COLOR_RGB2GRAY), True
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    cfg = baselines.ClassicalConfig()
    rows = []
    for w, h in _parse_sizes(args.sizes):
        img1 = cv2.resize(src1, (w, h), interpolation=cv2.INTER_AREA)
        img2 = cv2.resize(src2, (w, h), interpolation=cv2.INTER_AREA)
        for method in methods:
            baselines.estimate(method, img1, img2, cfg)  # warm-up
            runs = [baselines.estimate(method, img1, img2, cfg) for _ in range(args.repeats)]
            last = runs[-1]
            row = {
                "method": method, "width": w, "height": h, "ok": last.ok, "reason": last.reason,
                "num_matches": last.num_matches, "num_inliers": last.num_inliers,
                "time_ms_median": statistics.median(r.time_ms for r in runs),
                "time_ms_features_median": statistics.median(r.time_ms_features for r in runs),
                "time_ms_estimate_median": statistics.median(r.time_ms_estimate for r in runs),
            }
            if rectified and last.ok:
                proxy = np.abs(last.pts1[:, 1] - last.pts2[:, 1]) <= 1.0
                if proxy.any():
                    d = symmetric_epipolar_sq(last.F, last.pts1[proxy], last.pts2[proxy])
                    row["proxy_med_sed_px2"] = float(np.median(d))
            rows.append(row)
            print(f"{method:12s} {w:5d}x{h:<5d} ok={last.ok!s:5s} matches={last.num_matches:5d} "
                  f"inliers={last.num_inliers:5d} total={row['time_ms_median']:8.1f} ms "
                  f"(features {row['time_ms_features_median']:.1f}, estimate {row['time_ms_estimate_median']:.1f})"
                  + (f" proxy M_ED={row['proxy_med_sed_px2']:.3f}" if "proxy_med_sed_px2" in row else ""),
                  flush=True)
    if args.out is not None:
        report = {"machine": platform.platform(), "processor": platform.processor(),
                  "cpu_count": os.cpu_count(), "cv2": cv2.__version__, "threads": args.threads,
                  "repeats": args.repeats, "config": dataclasses.asdict(cfg), "rows": rows}
        atomic_write_json(args.out, report, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
