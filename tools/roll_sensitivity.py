"""How much does in-plane rotation cost? Rows evaluated on the same pairs with camera 2 rolled further.

Each pair of a manifest is evaluated as stored and with camera 2 rolled by each of ``--angles``
degrees about its optical axis (:func:`fmat_jax.data.examples.roll_camera2` on the images as
stored: image 2 warped by ``H = K2 Rz K2⁻¹``, ``F' = H⁻ᵀ F``, the GT points of image 2 mapped by
``H`` and those leaving the image dropped; an exact new pair). Every row sees the same rolled
pairs: learned entries as eval.py writes them (``name=path[@HxW][?field=value&...]``,
``RunEntry.parse``), classical rows by name (``sift_ransac``, ``sift_magsac``, ...). Metrics as the
eval's (``fmat_jax.evaluation``, native pixels); per angle the M_ED median and mean, EA coverage and
R@.05, so a row whose matcher is not rotation invariant shows it as a curve over the angle where
SIFT's stays flat.

Usage::

    python tools/roll_sensitivity.py --manifest $FMAT_REALDATA/tum_val.jsonl --angles 0,10,20,30 \\
        --entry "tum_fine=tum_fine?keypoint_stride=4&consensus_hypotheses=512&consensus_threshold_px=2.0" \\
        --classical sift_ransac --out runs/roll_tum_val.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from fmat_jax import baselines
from fmat_jax import evaluation as E
from fmat_jax.data.examples import roll_camera2
from fmat_jax.predict import load_predictor

COLUMNS = (("M_ED_median", "M_ED med", "{:.3g}"), ("M_ED", "M_ED mean", "{:.3g}"),
           ("EA_coverage_points", "EA cov.", "{:.1%}"), ("recall@0.05", "R@.05", "{:.2f}"))


def rolled_pair(pair, angle_deg: float):
    """``pair`` (an :class:`fmat_jax.evaluation.EvalPair`, images as stored) with camera 2 rolled by
    ``angle_deg`` (positive: clockwise as shown); ``pair`` itself for 0."""
    if float(angle_deg) == 0.0:
        return pair
    d = roll_camera2({"image2": pair.image2, "F": pair.F, "K2": pair.K2, "R": pair.R, "t": pair.t,
                      "points1": pair.points1, "points2": pair.points2, "query2": np.zeros((0, 2))}, angle_deg)
    return E.EvalPair(index=pair.index, label=pair.label, image1=pair.image1, image2=d["image2"], F=d["F"],
                      points1=d["points1"], points2=d["points2"], K1=pair.K1, K2=pair.K2, R=d.get("R"),
                      t=d.get("t"), size1=pair.size1, size2=pair.size2)


def parse_angles(text: str) -> list[float]:
    """``"0,10,20"`` → ``[0.0, 10.0, 20.0]`` (``ValueError`` naming ``--angles``)."""
    try:
        angles = [float(a) for a in text.split(",") if a.strip()]
    except ValueError:
        raise ValueError(f"--angles: expected comma-separated degrees, got {text!r}") from None
    if not angles or not all(np.isfinite(a) and abs(a) <= 180.0 for a in angles):
        raise ValueError(f"--angles: expected degrees in [-180, 180], got {text!r}")
    return angles


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--manifest", required=True, help="pairs.jsonl of real pairs with K2 (e.g. tum_val.jsonl)")
    ap.add_argument("--entry", action="append", default=[],
                    help="learned row 'name=path[@HxW][?field=value&...]' (eval.py's entry text)")
    ap.add_argument("--classical", default="sift_ransac", help="comma-separated classical rows ('' for none)")
    ap.add_argument("--angles", default="0,10,20,30", help="added roll of camera 2, degrees")
    ap.add_argument("--num_pairs", type=int, default=None, help="first N pairs (default: all)")
    ap.add_argument("--out", default=None, help="write the per-pair metrics and the summary as JSON here")
    args = ap.parse_args(argv)

    from configs import quickstart

    try:
        angles = parse_angles(args.angles)
        entries = [E.RunEntry.parse(e, "--entry") for e in args.entry]
        classical = [c for c in args.classical.split(",") if c]
        for c in classical:
            if c not in baselines.available_methods():
                raise ValueError(f"--classical: {c!r} is not one of {baselines.available_methods()}")
        preds = {e.name: load_predictor(e.path, image_size=e.image_size, overrides=e.options) for e in entries}
    except (FileNotFoundError, ValueError) as e:
        raise SystemExit(str(e)) from None
    if not preds and not classical:
        raise SystemExit("nothing to evaluate: give --entry and/or --classical")
    cfg = quickstart.get_config()
    records = E.load_eval_records(cfg, args.manifest, num_pairs=args.num_pairs)
    num_points = int(cfg.data.num_points)
    bc = E.classical_config(cfg)
    rows = list(preds) + classical
    per: dict[str, dict[str, list]] = {r: {str(a): [] for a in angles} for r in rows}
    t0 = time.perf_counter()
    for i, rec in enumerate(records):
        base = E.native_pair(rec, i, num_points)
        if base.K2 is None:
            raise SystemExit(f"{args.manifest}: pair {i} ({base.label}) has no K2: the roll needs camera 2's "
                             "intrinsics")
        for a in angles:
            pair = rolled_pair(base, a)
            for name, pred in preds.items():
                est = E.checked_estimate(pred.predict(pair.image1, pair.image2), "", 0.0)
                per[name][str(a)].append(E.pair_metrics(est, pair, num_points))
            for c in classical:
                r = baselines.estimate(c, pair.image1, pair.image2, bc)
                est = E.checked_estimate(r.F if r.ok else None, r.reason, 0.0)
                per[c][str(a)].append(E.pair_metrics(est, pair, num_points))
        print(f"  {i + 1}/{len(records)} pairs, {time.perf_counter() - t0:.0f} s", flush=True)
    summary = {r: {a: E.aggregate_rows(v) for a, v in by.items()} for r, by in per.items()}
    print(f"\n{args.manifest}: {len(records)} pairs, camera 2 rolled by a further {args.angles} degrees\n")
    print("| row | added roll | " + " | ".join(h for _, h, _ in COLUMNS) + " |")
    print("|---|---:|" + "---:|" * len(COLUMNS))
    for r in rows:
        for a in angles:
            s = summary[r][str(a)]
            print(f"| {r} | {a:g}° | " + " | ".join(fmt.format(s[k]) for k, _, fmt in COLUMNS) + " |")
    if args.out:
        Path(args.out).write_text(json.dumps({"manifest": args.manifest, "angles": angles, "entries": args.entry,
                                              "summary": summary, "per_pair": per}, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.path[:0] = [str(Path(__file__).resolve().parents[1])]  # configs/
    sys.exit(main())
