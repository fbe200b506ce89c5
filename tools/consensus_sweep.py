"""Choose the consensus F head's settings for a trained w8pt run on a *validation* split.

The consensus head (``fmat_jax.geometry.consensus_eight_point``, model fields
``consensus_*``) has no parameters, so its settings can be chosen after training. This script
runs the network once per pair (its matches and PointCN weights are the same for every
setting), then the head of ``fmat_jax.models.w8pt_head.weighted_eight_point_head`` for each point of
a grid on those outputs (batch 1, so the sampling key is the one ``predict`` uses), maps F back
to the native pixels and scores it with ``fmat_jax.evaluation.pair_metrics``. It prints one row
per setting and names the one with the lowest median M_ED (ties: fewer hypotheses). Use the
``val`` split: choosing on ``test`` would tune on the numbers being reported.

Usage (the choice of ``configs/paper/common.py``'s ``CONSENSUS``, on the tum_indoor val split)::

    python tools/consensus_sweep.py --run runs/paper/tum/e2e_w8pt_long_ft2x --preset tum_indoor \
        --split val --num_pairs 100
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time

import jax
import numpy as np

from fmat_jax import evaluation as E
from fmat_jax.models import w8pt_head
from fmat_jax.predict import load_predictor


def _ints(text: str) -> list[int]:
    return [int(v) for v in text.split(",") if v]


def _floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",") if v]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="trained w8pt run directory")
    ap.add_argument("--preset", required=True, help="synthetic preset of the split (data.preset)")
    ap.add_argument("--split", default="val", choices=("val", "test", "train"))
    ap.add_argument("--num_pairs", type=int, default=100)
    ap.add_argument("--hypotheses", default="512,1024")
    ap.add_argument("--thresholds", default="1.5,2,3", help="consensus_threshold_px values")
    ap.add_argument("--refine_iters", default="4,8")
    ap.add_argument("--top", type=int, default=8)
    ap.add_argument("--out", default=None, help="write the rows as JSON here")
    args = ap.parse_args(argv)

    from configs import quickstart

    cfg = quickstart.get_config()
    cfg.data.preset = args.preset
    cfg.data.num_train, cfg.data.num_val, cfg.data.num_test = 800, 100, 200  # configs/paper/common.py's splits
    cfg.eval.split = args.split
    pred = load_predictor(args.run)
    if pred.name != "e2e" or pred.config.model.head != "w8pt":
        raise SystemExit(f"{args.run}: expected an E2E run with head='w8pt', got {pred.name} / "
                         f"{pred.config.model.get('head')}")
    H, W = pred.image_size
    records = E.load_eval_records(cfg, num_pairs=args.num_pairs)
    num_points = int(cfg.data.num_points)
    print(f"{args.run} at {H}x{W}; {len(records)} pairs of split {args.split!r} of {args.preset}", flush=True)
    cache = []
    t0 = time.perf_counter()
    for i, rec in enumerate(records):
        pair = E.native_pair(rec, i, num_points)
        inputs, S1, S2 = pred.prepare([pair.image1], [pair.image2])
        out = pred.forward(inputs)
        cache.append((pair, S1[0], S2[0], out["pts1"], out["pts2"], out["weights"], out["F"][0]))
    print(f"network: {time.perf_counter() - t0:.0f} s", flush=True)

    def score(fn) -> dict:
        rows = []
        for pair, S1, S2, p1, p2, w, F_trained in cache:
            F = pred.to_original(np.asarray(fn(p1, p2, w, F_trained), np.float64), S1, S2)
            rows.append(E.pair_metrics(E.checked_estimate(F, "", 0.0), pair, num_points))
        return E.aggregate_rows(rows)

    results = []
    header = "| setting | M_ED med | M_EA | EA cov. pts | R@.01 | R@.05 | s |"
    print(header + "\n|---|---:|---:|---:|---:|---:|---:|")

    def show(name: str, setting: dict | None, fn) -> None:
        t = time.perf_counter()
        a = score(fn)
        row = {"setting": setting, "name": name, **{k: a[k] for k in ("M_ED_median", "M_EA", "EA_coverage_points",
                                                                    "recall@0.01", "recall@0.05")}}
        results.append(row)
        print(f"| {name} | {a['M_ED_median']:.3g} | {a['M_EA']:.3g} | {a['EA_coverage_points']:.3f} | "
              f"{a['recall@0.01']:.3f} | {a['recall@0.05']:.3f} | {time.perf_counter() - t:.0f} |", flush=True)

    show("as trained", None, lambda p1, p2, w, F: F)
    for K, tau, it in itertools.product(_ints(args.hypotheses), _floats(args.thresholds), _ints(args.refine_iters)):
        setting = {"consensus_hypotheses": K, "consensus_threshold_px": tau, "consensus_top": args.top,
                   "consensus_refine_iters": it}
        head = jax.jit(lambda p1, p2, w, s=setting: w8pt_head.weighted_eight_point_head(
            p1, p2, w, width=W, height=H, **s)[0][0])
        show(f"K={K} τ={tau:g} iters={it}", setting, lambda p1, p2, w, F, h=head: h(p1, p2, w))
    grid = [r for r in results if r["setting"] is not None]
    best = min(grid, key=lambda r: (r["M_ED_median"], r["setting"]["consensus_hypotheses"]))
    print(f"\nlowest median M_ED on {args.split}: {best['name']} -> {json.dumps(best['setting'])}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"run": args.run, "preset": args.preset, "split": args.split, "rows": results,
                       "best": best["setting"]}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.path.insert(0, ".")  # configs/
    sys.exit(main())
