"""Choose the test-time sub-pixel refinement's settings for a trained run on a *validation* split.

The refinement (``fmat_jax.subpixel``, predictor overrides ``subpix_*``) has no parameters, so
its settings can be chosen after training. This script runs the network once per pair, then for
each setting ``radius:search:min_score`` the predictor's own refinement + F head on those
outputs (``Predictor.estimate``, exactly what ``predict`` does with the overrides), and scores
it with ``fmat_jax.evaluation.pair_metrics`` at native size. It prints one row per setting and
names the one with the lowest median M_ED. Use the ``val`` split: choosing on ``test`` would
tune on the numbers being reported.

``--control`` adds the classical rows with the same refinement of their SIFT matches (the first
setting), to show how much of a gain is the refinement's and how much the network's matches'.

Usage (the choice of ``configs/paper/common.py``'s ``SUBPIX``, on the tum_indoor val split)::

    python tools/subpix_sweep.py --run runs/paper/tum/e2e_w8pt_long_ft2x_cons --preset tum_indoor \
        --split val --num_pairs 100
    python tools/subpix_sweep.py --run runs/paper/tum/e2e_w8pt_long_ft2x_cons --preset tum_indoor \
        --split test --settings 7:3:0.7 --control       # the SIFT control beside the chosen setting
    python tools/subpix_sweep.py --run runs/paper/tum/e2e_w8pt_long_ft2x_cons --preset tum_indoor \
        --split val --image_size 192x256 --settings 7:3:0.7:16:0,7:3:0.7:16:-1   # coarse to fine or not

A fifth field sets ``subpix_levels`` (coarse pyramid levels; -1: from the resize, the default), a
sixth ``subpix_threshold_px`` (the F head's MSAC threshold on the refined matches in image pixels;
0: the model's times the resize, the default).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import numpy as np

from fmat_jax import baselines
from fmat_jax import evaluation as E
from fmat_jax.predict import load_predictor

DEFAULT_SETTINGS = "5:3:0.5,5:3:0.6,5:3:0.7,5:3:0.8,5:3:0.9,7:3:0.7,4:3:0.7,5:2:0.7,5:4:0.7"
# (the default minimum of gated matches, inference.SUBPIX_DEFAULTS, unless a fourth field sets it)


def parse_settings(text: str) -> list[dict]:
    """``"r:search:min_score[:min_matches[:levels[:threshold_px]]],..."`` → list of ``subpix_*`` override dicts."""
    out = []
    for item in filter(None, text.split(",")):
        try:
            r, s, m, *rest = item.split(":")
            d = {"subpix_radius": int(r), "subpix_search": int(s), "subpix_min_score": float(m)}
            if len(rest) > 3:
                raise ValueError
            for (key, kind), v in zip((("subpix_min_matches", int), ("subpix_levels", int),
                                       ("subpix_threshold_px", float)), rest):
                d[key] = kind(v)
            out.append(d)
        except ValueError:
            raise SystemExit(f"--settings: expected items 'radius:search:min_score[:min_matches[:levels"
                             f"[:threshold_px]]]', got {item!r}") from None
    return out


def setting_name(s: dict) -> str:
    return (f"r={s['subpix_radius']} search={s['subpix_search']} min={s['subpix_min_score']:g}"
            + (f" n>={s['subpix_min_matches']}" if "subpix_min_matches" in s else "")
            + (f" levels={s['subpix_levels']}" if "subpix_levels" in s else "")
            + (f" tau={s['subpix_threshold_px']:g}px" if "subpix_threshold_px" in s else ""))


def sift_control_rows(pair, bc, s0: dict, refine_jit, num_points: int) -> dict[str, dict]:
    """The SIFT control of one pair: SIFT + RANSAC / MAGSAC++ on its ratio-test matches, and on
    those matches refined with setting ``s0`` (``refine_jit``: the jitted ``subpixel.refine_matches``)."""
    from fmat_jax import subpixel
    from fmat_jax.data.features import sift_matches
    from fmat_jax.predict import gray_image

    p1, p2, _ = sift_matches(pair.image1, pair.image2, ratio=bc.ratio, max_features=bc.max_features,
                             mutual=bc.mutual)
    if len(p1):  # padded to a power of two, so the jitted refinement compiles for few sizes
        n = len(p1)
        k = subpixel.padded_size(n)

        def pad(p):
            return np.float32(np.concatenate([p, np.repeat(p[:1], k - n, axis=0)]))

        q2, score, valid = (np.asarray(v)[:n] for v in refine_jit(
            gray_image(pair.image1, "image1"), gray_image(pair.image2, "image2"), pad(p1), pad(p2),
            radius=s0["subpix_radius"], search=s0["subpix_search"]))
        keep = np.asarray(subpixel.match_gate(score, valid, s0["subpix_min_score"])) > 0
        q1, q2 = p1[keep], np.asarray(q2, np.float64)[keep]
    else:
        q1, q2 = p1, p2
    rows = {}
    for method in ("sift_ransac", "sift_magsac"):
        for suffix, (a, b) in (("", (p1, p2)), ("+sub", (q1, q2))):
            res = baselines.estimate_from_matches(method, a, b, bc)
            rows[method + suffix] = E.pair_metrics(E.checked_estimate(res.F if res.ok else None, res.reason, 0.0),
                                                   pair, num_points)
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="trained E2E (w8pt head) or SIFT + PointCN run directory")
    ap.add_argument("--preset", required=True, help="synthetic preset of the split (data.preset)")
    ap.add_argument("--split", default="val", choices=("val", "test", "train"))
    ap.add_argument("--seed", type=int, default=0, help="data.seed of the synthetic set")
    ap.add_argument("--num_pairs", type=int, default=100)
    ap.add_argument("--settings", default=DEFAULT_SETTINGS, help="radius:search:min_score items, comma-separated")
    ap.add_argument("--control", action="store_true", help="also SIFT + RANSAC / MAGSAC++ on refined SIFT matches")
    ap.add_argument("--image_size", default=None,
                    help="run the (size-free) network at this input size 'HxW' instead of its trained one")
    ap.add_argument("--out", default=None, help="write the rows as JSON here")
    args = ap.parse_args(argv)
    settings = parse_settings(args.settings)

    from configs import quickstart
    from configs.paper.common import CONSENSUS  # the eval-time head the refined matches go through

    cfg = quickstart.get_config()
    cfg.data.preset = args.preset
    cfg.data.seed = args.seed
    cfg.data.num_train, cfg.data.num_val, cfg.data.num_test = 800, 100, 200  # configs/paper/common.py's splits
    cfg.eval.split = args.split
    plain = load_predictor(args.run, image_size=args.image_size, overrides=CONSENSUS)
    refined = [load_predictor(args.run, image_size=args.image_size, overrides={**CONSENSUS, **s}) for s in settings]
    records = E.load_eval_records(cfg, num_pairs=args.num_pairs)
    num_points = int(cfg.data.num_points)
    names = ["as evaluated (CONSENSUS)"] + [setting_name(s) for s in settings]
    rows: dict[str, list] = {n: [] for n in names}
    if args.control:
        from fmat_jax import subpixel

        refine_jit = jax.jit(subpixel.refine_matches, static_argnames=("radius", "search"))
        bc = E.classical_config(cfg)  # the classical rows' settings, as eval.py runs them
        for n in ("sift_ransac", "sift_ransac+sub", "sift_magsac", "sift_magsac+sub"):
            rows[n] = []
    print(f"{args.run} at {plain.image_size}; {len(records)} pairs of split {args.split!r} of {args.preset} "
          f"(seed {args.seed})", flush=True)
    t0 = time.perf_counter()
    for i, rec in enumerate(records):
        pair = E.native_pair(rec, i, num_points)
        inputs, S1, S2 = plain.prepare([pair.image1], [pair.image2])
        out = plain.forward(inputs)
        F = plain.to_original(out["F"][0], S1[0], S2[0])
        rows[names[0]].append(E.pair_metrics(E.checked_estimate(F, "", 0.0), pair, num_points))
        for name, pred in zip(names[1:], refined):
            F = pred.estimate(out, 0, S1[0], S2[0], pair.image1, pair.image2)["F"]
            rows[name].append(E.pair_metrics(E.checked_estimate(F, "", 0.0), pair, num_points))
        if args.control:
            for name, row in sift_control_rows(pair, bc, settings[0], refine_jit, num_points).items():
                rows[name].append(row)
        if (i + 1) % 20 == 0:
            print(f"  {i + 1} pairs, {time.perf_counter() - t0:.0f} s", flush=True)

    print("| setting | M_ED med | M_ED mean | M_EA | EA cov. pts | R@.01 | R@.05 | fail |\n"
          "|---|---:|---:|---:|---:|---:|---:|---:|")
    results = []
    for name, r in rows.items():
        a = E.aggregate_rows(r)
        results.append({"name": name, **{k: a[k] for k in ("M_ED_median", "M_ED", "M_EA", "EA_coverage_points",
                                                           "recall@0.01", "recall@0.05", "failures")}})
        print(f"| {name} | {a['M_ED_median']:.3g} | {a['M_ED']:.4g} | {a['M_EA']:.3g} | "
              f"{a['EA_coverage_points']:.3f} | "
              f"{a['recall@0.01']:.3f} | {a['recall@0.05']:.3f} | {a['failures']:.0f} |", flush=True)
    grid = results[1:1 + len(settings)]
    k = min(range(len(grid)), key=lambda j: grid[j]["M_ED_median"])
    print(f"\nlowest median M_ED on {args.split}: {grid[k]['name']} -> {json.dumps(settings[k])}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"run": args.run, "preset": args.preset, "split": args.split, "seed": args.seed,
                       "rows": results, "best": settings[k]}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.path.insert(0, ".")  # configs/
    sys.exit(main())
